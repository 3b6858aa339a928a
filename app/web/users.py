"""Who may use the supervision app, each under a name of their own.

A person gets a credential with `clearfield users add NAME`: a random token, shown once,
kept in the records only as its SHA-256 (tokens are 192 random bits, so a fast hash is
enough: nobody can search that space). The audit log records the name the credential
belongs to, never a label a client sends. The server's own token (from $CLEARFIELD_TOKEN,
or generated at start-up) acts as the name "operator".

`UserBook` edits the users table of a records file (the command line); `Credentials` is
the server's view of it, in memory: every request is identified without touching the
database (a locked store must not delay an abort), and the table is read again every
couple of seconds, so a revoked credential stops working within that time.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import json
import logging
import re
import secrets
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["COOKIE_LIFETIME_S", "OBSERVER", "OPERATOR", "RESERVED", "ROLES", "SURGEON",
           "Credentials", "Grant", "User", "UserBook", "UserError", "check_name",
           "session_cookie"]

log = logging.getLogger("clearfield.users")

OPERATOR = "operator"  # the name the server's own token acts under
# The names the system itself acts under in the audit log: a person may not take one, or
# their aborts would read like the automatic holds'.
RESERVED = frozenset({OPERATOR, "dead-man", "auto-approve", "system", "clearfield", "engine",
                      "loop", "watchdog", "hold", "ros"})
SURGEON, OBSERVER = "surgeon", "observer"
ROLES = (SURGEON, OBSERVER)  # a surgeon decides and aborts; an observer only watches
COOKIE_LIFETIME_S = 12 * 3600.0  # a session cookie lasts a working day, then a new login
_NAME = re.compile(r"[a-z][a-z0-9._-]{0,31}")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS users (
    name TEXT PRIMARY KEY,
    token_sha256 TEXT NOT NULL UNIQUE,  -- hex; the token itself is never stored
    created_at REAL NOT NULL,           -- wall clock, Unix seconds
    revoked_at REAL,
    role TEXT NOT NULL DEFAULT 'surgeon'
);
"""


class UserError(ValueError):
    """A name that cannot be used, added or revoked; the message says why."""


def check_name(name: str) -> str:
    if not _NAME.fullmatch(name):
        raise UserError(f"{name!r} is not a valid user name: 1-32 characters, lower-case "
                        "letters, digits, '.', '_' or '-', starting with a letter")
    if name == OPERATOR:
        raise UserError(f"{OPERATOR!r} is the server's own token; choose another name")
    if name in RESERVED:
        raise UserError(f"{name!r} is a name the system acts under in the audit log; "
                        "choose another name")
    return name


def digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def session_cookie(operator_token: str, name: str, credential: str,
                   issued_s: float | None = None) -> str:
    """The dashboard's session cookie for one credential (`name`, its token's digest
    `credential`) on a server with this token, issued at `issued_s` (wall clock, now by
    default): "NAME.ISSUED.MAC", an HMAC of all three, never a token itself. Bound to the
    credential, it dies with it: a name issued again has a new digest, so an old cookie
    does not come back; and it expires `COOKIE_LIFETIME_S` after it was issued."""
    issued = int(time.time() if issued_s is None else issued_s)
    key = hashlib.sha256(b"clearfield-session:" + operator_token.encode()).digest()
    mac = hmac.new(key, f"{name}|{credential}|{issued}".encode(), hashlib.sha256).hexdigest()
    return f"{name}.{issued}.{mac}"


@dataclass(frozen=True)
class Grant:
    """Who a request or an open stream acts as: the credential's name, which credential
    (its token's digest), its role, and until when (a session cookie's end, wall clock;
    None for a bearer token, which lasts until it is revoked)."""
    name: str
    credential: str
    role: str = SURGEON
    expires_s: float | None = None

    @property
    def may_decide(self) -> bool:
        """Approve, veto, abort, start trials, and keep the dead-man satisfied."""
        return self.role == SURGEON


@dataclass(frozen=True)
class User:
    name: str
    created_at: float
    revoked_at: float | None
    role: str = SURGEON

    @property
    def active(self) -> bool:
        return self.revoked_at is None


class UserBook:
    """The users table of one records file (the same SQLite file as the trials).

    Args:
        path: the records file; it must exist or its folder must (as for `Store`).
    """

    def __init__(self, path: str | Path) -> None:
        from app.supervision.store import StoreError, _cause, _prepare

        self.path = Path(path)
        _prepare(self.path)
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None, timeout=5.0)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.executescript(_SCHEMA)
            columns = {row[1] for row in self._db.execute("PRAGMA table_info(users)")}
            if "role" not in columns:  # a records file from before roles: all surgeons
                self._db.execute("ALTER TABLE users ADD COLUMN role TEXT NOT NULL "
                                 "DEFAULT 'surgeon'")
        except sqlite3.Error as error:
            raise StoreError(f"{self.path}: {_cause(error)}") from None

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> UserBook:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def add(self, name: str, role: str = SURGEON) -> str:
        """A new credential for `name` in `role`; the token, which is shown only now."""
        check_name(name)
        if role not in ROLES:
            raise UserError(f"{role!r} is not a role: one of {', '.join(ROLES)}")
        token = secrets.token_urlsafe(24)
        try:
            with self._db:
                self._db.execute("BEGIN IMMEDIATE")
                row = self._db.execute("SELECT revoked_at FROM users WHERE name=?",
                                       (name,)).fetchone()
                if row is not None and row[0] is None:
                    raise UserError(f"{name!r} already has a credential (revoke it first: "
                                    f"clearfield users revoke {name})")
                self._db.execute("INSERT OR REPLACE INTO users (name, token_sha256, "
                                 "created_at, revoked_at, role) VALUES (?, ?, ?, NULL, ?)",
                                 (name, digest(token), time.time(), role))
                self._audit("user_added", name, role=role)
        except sqlite3.Error as error:
            raise UserError(f"{self.path}: {error}") from None
        return token

    def revoke(self, name: str) -> None:
        try:
            with self._db:
                self._db.execute("BEGIN IMMEDIATE")
                changed = self._db.execute("UPDATE users SET revoked_at=? WHERE name=? AND "
                                           "revoked_at IS NULL", (time.time(), name)).rowcount
                if not changed:
                    raise UserError(f"{name!r} has no credential to revoke")
                self._audit("user_revoked", name)
        except sqlite3.Error as error:
            raise UserError(f"{self.path}: {error}") from None

    def users(self) -> list[User]:
        rows = self._db.execute("SELECT name, created_at, revoked_at, role FROM users "
                                "ORDER BY name").fetchall()
        return [User(*row) for row in rows]

    def _audit(self, kind: str, name: str, **detail) -> None:
        """The change in the audit log, when this file holds one already."""
        if self._db.execute("SELECT 1 FROM sqlite_master WHERE name='events'").fetchone():
            self._db.execute("INSERT INTO events (at, kind, actor, detail) VALUES (?, ?, ?, ?)",
                             (time.time(), kind, "clearfield users",
                              json.dumps({"name": name, **detail})))


class Credentials:
    """The server's credentials in memory: the operator's token and the users' digests.

    Args:
        operator_token: the server's own token (acts as "operator", a surgeon).
        db_path: the records file whose users table is read (None: the operator only).
        refresh_s: how often `start()`'s thread reads the table again; an open stream
            checks `valid()` four times a second, so a revoked credential's streams close
            within refresh_s + 0.25 s.
        cookie_lifetime_s: how long a session cookie lasts after it was issued.
    """

    def __init__(self, operator_token: str, db_path: str | None = None,
                 refresh_s: float = 1.0, cookie_lifetime_s: float = COOKIE_LIFETIME_S) -> None:
        self._token = operator_token
        self.db_path, self.refresh_s = db_path, refresh_s
        self.cookie_lifetime_s = cookie_lifetime_s
        self.operator = Grant(OPERATOR, digest(operator_token))
        self._by_digest: dict[str, Grant] = {}
        self._by_name: dict[str, Grant] = {OPERATOR: self.operator}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.refresh()

    def grant(self, token: str | bytes | None) -> Grant | None:
        """Whom a bearer token belongs to, or None."""
        if not token:
            return None
        raw = token if isinstance(token, bytes) else token.encode()
        if hmac.compare_digest(raw, self._token.encode()):
            return self.operator
        return self._by_digest.get(hashlib.sha256(raw).hexdigest())

    def identify(self, token: str | bytes | None) -> str | None:
        """The name a bearer token belongs to, or None."""
        grant = self.grant(token)
        return grant.name if grant is not None else None

    def cookie_for(self, who: Grant | str) -> str:
        """A new session cookie for a credential (a Grant, or the name of an active one)."""
        grant = who if isinstance(who, Grant) else self._by_name[who]
        return session_cookie(self._token, grant.name, grant.credential)

    def grant_for_cookie(self, value: str | None) -> Grant | None:
        """Whom a session cookie belongs to, while its credential is active and the cookie
        has not expired; else None."""
        if not value or value.count(".") < 2:
            return None
        name, issued_text, _ = value.rsplit(".", 2)
        active = self._by_name.get(name)
        if active is None or not issued_text.isdigit() or len(issued_text) > 12:
            return None
        issued = int(issued_text)
        expected = session_cookie(self._token, name, active.credential, issued)
        if not hmac.compare_digest(value.encode(), expected.encode()):
            return None
        expires = issued + self.cookie_lifetime_s
        if not (issued - 60.0 <= time.time() < expires):  # a minute's clock skew at most
            return None
        return Grant(active.name, active.credential, active.role, expires)

    def identify_cookie(self, value: str | None) -> str | None:
        grant = self.grant_for_cookie(value)
        return grant.name if grant is not None else None

    def valid(self, grant: Grant) -> bool:
        """Whether what `grant` was given for still holds: its credential active (not
        revoked, not issued anew) and, for a cookie, not expired."""
        active = self._by_name.get(grant.name)
        if active is None or active.credential != grant.credential:
            return False
        return grant.expires_s is None or time.time() < grant.expires_s

    def refresh(self) -> None:
        """Read the users table again; on any error keep what was read last."""
        if self.db_path is None or self.db_path == ":memory:" or not Path(self.db_path).exists():
            return
        try:
            db = sqlite3.connect(f"file:{self.db_path}?mode=ro", uri=True, timeout=0.5)
            try:
                columns = {row[1] for row in db.execute("PRAGMA table_info(users)")}
                role = "role" if "role" in columns else f"'{SURGEON}'"
                rows = db.execute(f"SELECT name, token_sha256, {role} FROM users "
                                  "WHERE revoked_at IS NULL").fetchall()
            finally:
                db.close()
        except sqlite3.Error as error:
            if "no such table" not in str(error):
                log.debug("users not read again: %s", error)
            return
        grants = [Grant(name, sha, role if role in ROLES else OBSERVER)
                  for name, sha, role in rows]
        self._by_digest = {g.credential: g for g in grants}
        self._by_name = {**{g.name: g for g in grants}, OPERATOR: self.operator}

    def start(self) -> None:
        if self._thread is None and self.db_path is not None:
            self._thread = threading.Thread(target=self._run, name="clearfield-users",
                                            daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _run(self) -> None:
        while not self._stop.wait(self.refresh_s):
            self.refresh()


# -- `clearfield users` -------------------------------------------------------------------
def add_parser(commands) -> None:
    p = commands.add_parser("users", help="per-person credentials for the supervision app")
    db_help = "the records file the server uses (default clearfield.db)"
    p.add_argument("--db", default="clearfield.db", help=db_help)
    # `users --db F add NAME` and `users add NAME --db F` both work, as the docs show both.
    after = argparse.ArgumentParser(add_help=False)
    after.add_argument("--db", default=argparse.SUPPRESS, help=db_help)
    actions = p.add_subparsers(dest="action", required=True)
    add = actions.add_parser("add", parents=[after],
                             help="a credential for NAME (the token is shown once)")
    add.add_argument("name")
    add.add_argument("--role", choices=ROLES, default=SURGEON,
                     help="surgeon (default): approves, vetoes, aborts and keeps the "
                     "dead-man satisfied; observer: watches the dashboard only")
    add.add_argument("--host", default="127.0.0.1", help="the server's address, for the "
                     "dashboard link printed")
    add.add_argument("--port", type=int, default=8000)
    revoke = actions.add_parser("revoke", parents=[after],
                                help="withdraw NAME's credential: refused, and its open "
                                "streams closed, within 2 s on a running server")
    revoke.add_argument("name")
    actions.add_parser("list", parents=[after],
                       help="the names, their roles, when they were added, whether revoked")
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    with UserBook(args.db) as book:
        if args.action == "add":
            token = book.add(args.name, args.role)
            print(f"{args.name} ({args.role}): {token}\n  dashboard: http://{args.host}:{args.port}/"
                  f"#token={token}\n  (shown only now; {args.db} keeps only its SHA-256; "
                  f"the audit log records actions as {args.name!r})")
        elif args.action == "revoke":
            book.revoke(args.name)
            print(f"{args.name}: revoked")
        else:
            users = book.users()
            if not users:
                print(f"no users in {args.db} (only the server's own token, as "
                      f"{OPERATOR!r}); add one with: clearfield users add NAME")
            for user in users:
                added = time.strftime("%Y-%m-%d %H:%M", time.localtime(user.created_at))
                state = "active" if user.active else time.strftime(
                    "revoked %Y-%m-%d %H:%M", time.localtime(user.revoked_at))
                print(f"{user.name:<32} {user.role:<8} added {added}  {state}")
    return 0
