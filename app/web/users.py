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

__all__ = ["OPERATOR", "Credentials", "User", "UserBook", "UserError", "check_name",
           "session_cookie"]

log = logging.getLogger("clearfield.users")

OPERATOR = "operator"  # the name the server's own token acts under
_NAME = re.compile(r"[a-z][a-z0-9._-]{0,31}")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS users (
    name TEXT PRIMARY KEY,
    token_sha256 TEXT NOT NULL UNIQUE,  -- hex; the token itself is never stored
    created_at REAL NOT NULL,           -- wall clock, Unix seconds
    revoked_at REAL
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
    return name


def digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def session_cookie(operator_token: str, name: str) -> str:
    """The dashboard's session cookie for `name` on a server with this token: derived from
    both, never a token itself."""
    key = hashlib.sha256(b"clearfield-session:" + operator_token.encode()).digest()
    return hmac.new(key, name.encode(), hashlib.sha256).hexdigest()


@dataclass(frozen=True)
class User:
    name: str
    created_at: float
    revoked_at: float | None

    @property
    def active(self) -> bool:
        return self.revoked_at is None


class UserBook:
    """The users table of one records file (the same SQLite file as the trials).

    Args:
        path: the records file; it must exist or its folder must (as for `Store`).
    """

    def __init__(self, path: str | Path) -> None:
        from app.web.store import StoreError, _cause, _prepare

        self.path = Path(path)
        _prepare(self.path)
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None, timeout=5.0)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.executescript(_SCHEMA)
        except sqlite3.Error as error:
            raise StoreError(f"{self.path}: {_cause(error)}") from None

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> UserBook:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def add(self, name: str) -> str:
        """A new credential for `name`; the token, which is shown only now."""
        check_name(name)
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
                                 "created_at, revoked_at) VALUES (?, ?, ?, NULL)",
                                 (name, digest(token), time.time()))
                self._audit("user_added", name)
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
        rows = self._db.execute("SELECT name, created_at, revoked_at FROM users "
                                "ORDER BY name").fetchall()
        return [User(*row) for row in rows]

    def _audit(self, kind: str, name: str) -> None:
        """The change in the audit log, when this file holds one already."""
        if self._db.execute("SELECT 1 FROM sqlite_master WHERE name='events'").fetchone():
            self._db.execute("INSERT INTO events (at, kind, actor, detail) VALUES (?, ?, ?, ?)",
                             (time.time(), kind, "clearfield users", json.dumps({"name": name})))


class Credentials:
    """The server's credentials in memory: the operator's token and the users' digests.

    Args:
        operator_token: the server's own token (acts as "operator").
        db_path: the records file whose users table is read (None: the operator only).
        refresh_s: how often `start()`'s thread reads the table again.
    """

    def __init__(self, operator_token: str, db_path: str | None = None,
                 refresh_s: float = 2.0) -> None:
        self._token = operator_token
        self.db_path, self.refresh_s = db_path, refresh_s
        self._by_digest: dict[str, str] = {}
        self._cookies: dict[str, str] = {self.cookie_for(OPERATOR): OPERATOR}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.refresh()

    def identify(self, token: str | bytes | None) -> str | None:
        """The name a bearer token belongs to, or None."""
        if not token:
            return None
        raw = token if isinstance(token, bytes) else token.encode()
        if hmac.compare_digest(raw, self._token.encode()):
            return OPERATOR
        return self._by_digest.get(hashlib.sha256(raw).hexdigest())

    def cookie_for(self, name: str) -> str:
        return session_cookie(self._token, name)

    def identify_cookie(self, value: str | None) -> str | None:
        return self._cookies.get(value) if value else None

    def refresh(self) -> None:
        """Read the users table again; on any error keep what was read last."""
        if self.db_path is None or self.db_path == ":memory:" or not Path(self.db_path).exists():
            return
        try:
            db = sqlite3.connect(f"file:{self.db_path}?mode=ro", uri=True, timeout=0.5)
            try:
                rows = db.execute("SELECT name, token_sha256 FROM users "
                                  "WHERE revoked_at IS NULL").fetchall()
            finally:
                db.close()
        except sqlite3.Error as error:
            if "no such table" not in str(error):
                log.debug("users not read again: %s", error)
            return
        self._by_digest = {sha: name for name, sha in rows}
        cookies = {self.cookie_for(name): name for name, _ in rows}
        cookies[self.cookie_for(OPERATOR)] = OPERATOR
        self._cookies = cookies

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
    p.add_argument("--db", default="clearfield.db", help="the records file the server uses")
    actions = p.add_subparsers(dest="action", required=True)
    add = actions.add_parser("add", help="a credential for NAME (the token is shown once)")
    add.add_argument("name")
    add.add_argument("--host", default="127.0.0.1", help="the server's address, for the "
                     "dashboard link printed")
    add.add_argument("--port", type=int, default=8000)
    revoke = actions.add_parser("revoke", help="withdraw NAME's credential (within 2 s on a "
                                "running server)")
    revoke.add_argument("name")
    actions.add_parser("list", help="the names, when they were added, whether revoked")
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    with UserBook(args.db) as book:
        if args.action == "add":
            token = book.add(args.name)
            print(f"{args.name}: {token}\n  dashboard: http://{args.host}:{args.port}/"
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
                print(f"{user.name:<32} added {added}  {state}")
    return 0
