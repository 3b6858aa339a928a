"""The second security review (issue 24): revocation closes what is open, a cookie is bound
to its credential and expires, only a surgeon's answering dashboard keeps the dead-man
satisfied, open sockets cannot keep an abort out, the system's names are reserved."""

from __future__ import annotations

import dataclasses
import threading
import time

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from app.cli import main
from app.web.api.deps import COOKIE
from app.web.application import create_app
from app.web.deadman import Heartbeats
from app.web.streams import PER_CREDENTIAL
from app.web.users import (
    OBSERVER,
    RESERVED,
    Credentials,
    Grant,
    UserBook,
    UserError,
    digest,
    session_cookie,
)
from tests.app.conftest import AUTH, TOKEN, LiveServer, wait_for
from tests.fixtures.dashboard import LiveDashboard as Dashboard

TRIAL = {"scene": "cavity", "injection": "top-left", "seed": 1, "mode": "paper",
         "realtime": True}


def bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def with_cookie(value: str) -> dict:
    return {"Cookie": f"{COOKIE}={value}"}


def cookie_of(url: str, token: str) -> str:
    response = httpx.post(f"{url}/api/session", headers=bearer(token))
    assert response.status_code == 200, response.text
    return response.cookies[COOKIE]


class Stream(threading.Thread):
    """Reads a stream until it ends; counts messages and notes when it ended."""

    def __init__(self, read) -> None:
        super().__init__(daemon=True)
        self.read, self.count, self.ended_s = read, 0, None

    def run(self) -> None:
        try:
            for _ in self.read():
                self.count += 1
        except Exception:  # noqa: BLE001 - a closed stream ends however the client says
            pass
        self.ended_s = time.monotonic()


def live_messages(url: str, headers: dict):
    with connect(url.replace("http://", "ws://") + "/api/live", open_timeout=10,
                 additional_headers={"Origin": url, **headers}) as ws:
        while True:
            message = ws.recv(timeout=30)
            if not isinstance(message, str):
                ws.send("ack")
            yield message


def mjpeg_chunks(url: str, headers: dict):
    with httpx.stream("GET", f"{url}/api/video.mjpg", headers=headers, timeout=30) as r:
        assert r.status_code == 200
        yield from r.iter_bytes()


# -- finding 1: revoking closes every open stream ------------------------------------------
@pytest.mark.slow
def test_revoking_closes_every_open_stream_within_two_seconds(settings):
    with UserBook(settings.db_path) as book:
        alice = book.add("alice")
    with LiveServer(settings) as server:
        assert httpx.post(f"{server.url}/api/trials", json=TRIAL, headers=AUTH
                          ).status_code == 201
        cookie = {"Cookie": f"{COOKIE}={cookie_of(server.url, alice)}"}
        streams = [Stream(lambda: live_messages(server.url, bearer(alice))),
                   Stream(lambda: live_messages(server.url, cookie)),
                   Stream(lambda: mjpeg_chunks(server.url, cookie))]
        witness = Stream(lambda: live_messages(server.url, bearer(TOKEN)))  # not revoked
        for stream in (*streams, witness):
            stream.start()
        wait_for(lambda: all(s.count >= 3 for s in (*streams, witness)), 60,
                 "every stream to deliver")
        assert main(["users", "revoke", "alice", "--db", settings.db_path]) == 0
        revoked_s = time.monotonic()
        wait_for(lambda: all(s.ended_s for s in streams), 10, "alice's streams to close")
        closed_s = max(s.ended_s for s in streams) - revoked_s
        print(f"revoke to every open stream closed: {closed_s:.2f} s "
              f"({[s.count for s in streams]} messages before)")
        assert closed_s < 2.0
        assert witness.ended_s is None  # the operator's own stream goes on
        assert httpx.get(f"{server.url}/api/state", headers=cookie).status_code == 403


# -- finding 2: a cookie is bound to its credential, and expires ----------------------------
def test_an_old_cookie_does_not_come_back_when_the_name_is_issued_again(settings):
    with UserBook(settings.db_path) as book:
        first = book.add("bob")
    with TestClient(create_app(settings)) as client:
        old = client.post("/api/session", headers=bearer(first)).cookies[COOKIE]
        client.cookies.clear()
        assert client.get("/api/state", headers=with_cookie(old)).status_code == 200
        with UserBook(settings.db_path) as book:
            book.revoke("bob")
            second = book.add("bob")
        wait_for(lambda: client.get("/api/state", headers=bearer(second)).status_code == 200,
                 6, "bob's new credential to work")
        assert client.get("/api/state", headers=with_cookie(old)).status_code == 403
        assert client.get("/api/state", headers=bearer(first)).status_code == 403
        new = client.post("/api/session", headers=bearer(second)).cookies[COOKIE]
        client.cookies.clear()
        assert new != old and client.get("/api/state", headers=with_cookie(new)).status_code == 200
    # A server started again with the same token does not revive the revoked session.
    with TestClient(create_app(settings)) as client:
        assert client.get("/api/state", headers=with_cookie(old)).status_code == 403
        assert client.get("/api/state", headers=with_cookie(new)).status_code == 200


def test_a_cookie_expires_and_cannot_be_forged_or_stretched(tmp_path):
    db = str(tmp_path / "r.db")
    with UserBook(db) as book:
        token = book.add("carol")
    credentials = Credentials(TOKEN, db, cookie_lifetime_s=3600.0)
    sha = digest(token)
    now = time.time()
    fresh = session_cookie(TOKEN, "carol", sha, now - 10)
    grant = credentials.grant_for_cookie(fresh)
    assert grant is not None and grant.name == "carol" and grant.expires_s > now
    assert credentials.grant_for_cookie(session_cookie(TOKEN, "carol", sha, now - 3700)) is None
    assert credentials.grant_for_cookie(session_cookie(TOKEN, "carol", sha, now + 600)) is None
    name, issued, mac = fresh.split(".")
    assert credentials.grant_for_cookie(f"{name}.{int(issued) + 3000}.{mac}") is None
    assert credentials.grant_for_cookie(f"dave.{issued}.{mac}") is None
    other_server = session_cookie("another-token-0123456789abcdefXYZ", "carol", sha, now)
    assert credentials.grant_for_cookie(other_server) is None
    for junk in ("", "x", "a.b", "carol.notanumber.ff", "carol." + "9" * 40 + ".ff"):
        assert credentials.grant_for_cookie(junk) is None
    # A grant stops holding when it expires, as an open stream sees.
    assert credentials.valid(grant)
    assert not credentials.valid(dataclasses.replace(grant, expires_s=now - 1))


# -- finding 4: only a surgeon's answering dashboard keeps an execution going ---------------
def test_heartbeats_count_only_answering_surgeons_with_valid_credentials():
    revoked: set[str] = set()
    beats = Heartbeats(valid=lambda grant: grant.name not in revoked)
    surgeon, observer = Grant("sam", "s1"), Grant("olga", "o1", OBSERVER)
    assert beats.age_s() == float("inf")
    watching = beats.connect(observer)
    watching.alive()
    assert beats.age_s() == float("inf")  # an observer keeps nothing alive
    deaf = beats.connect(surgeon)
    deaf.alive()
    deaf.sent()  # a frame it never acknowledges
    time.sleep(0.3)
    deaf.alive()
    assert beats.age_s() >= 0.3  # alive, but not receiving
    deaf.acked()
    assert beats.age_s() < 0.05
    revoked.add("sam")
    assert beats.age_s() == float("inf")
    beats.disconnect(deaf)  # revoked: its last answer counts for nothing after it has gone
    assert beats.age_s() == float("inf")
    assert "olga (observer)" in beats.describe()
    # A surgeon's dashboard that goes: the limit counts from its last answer, not at once
    # (a reloaded page is back within the second).
    back = beats.connect(Grant("tom", "t1"))
    back.alive()
    beats.disconnect(back)
    assert 0.0 <= beats.age_s() < 0.05
    time.sleep(0.2)
    assert 0.2 <= beats.age_s() < 0.3


def _execute(api: httpx.Client) -> tuple[str, float]:
    """Start a paper-mode trial, approve its first proposal; (its id, when approved)."""
    assert api.post("/api/trials", json=TRIAL).status_code == 201

    def current():
        r = api.get("/api/proposals/current")
        return r.json() if r.status_code == 200 and r.json() else None

    pid = wait_for(current, 60, "a proposal")["id"]
    approved = api.post(f"/api/proposals/{pid}/approve")
    approved_s = time.monotonic()
    assert approved.status_code == 200
    return pid, approved_s


def _held_after(api: httpx.Client, pid: str, approved_s: float) -> float:
    wait_for(lambda: api.get(f"/api/proposals/{pid}").json()["status"] != "executing", 20,
             "the execution to end")
    held_s = time.monotonic() - approved_s
    proposal = api.get(f"/api/proposals/{pid}").json()
    assert proposal["status"] == "aborted" and proposal["decided_by"] == "dead-man", proposal
    return held_s


@pytest.mark.slow
def test_the_dead_man_counts_a_surgeon_who_answers_and_nobody_else(settings):
    settings = dataclasses.replace(settings, deadman_s=1.0)
    with UserBook(settings.db_path) as book:
        olga = book.add("olga", OBSERVER)
        sam = book.add("sam")
    with LiveServer(settings) as server:
        api = httpx.Client(base_url=server.url, headers=bearer(sam), timeout=10)
        # An observer's dashboard, answering and acknowledging, keeps nothing alive: the
        # silent approver's execution holds within the limit.
        watching = Dashboard(server.url, cookie_of(server.url, olga))
        try:
            pid, approved_s = _execute(api)
            held_s = _held_after(api, pid, approved_s)
        finally:
            watching.close()
        print(f"dead-man, a read-only dashboard saying alive: held {held_s:.2f} s after "
              "the approval")
        assert held_s < 2.0
        # A surgeon's dashboard that says alive but acknowledges no frame: held too.
        deaf = Dashboard(server.url, cookie_of(server.url, sam), ack=False)
        try:
            pid, approved_s = _execute(api)
            held_s = _held_after(api, pid, approved_s)
        finally:
            deaf.close()
        print(f"dead-man, a dashboard that acknowledges no frame: held {held_s:.2f} s after")
        assert held_s < 2.5
        # The control: a surgeon's dashboard that answers keeps the execution going.
        surgeon = Dashboard(server.url, cookie_of(server.url, sam))
        try:
            pid, _ = _execute(api)
            time.sleep(2.5)
            assert api.get(f"/api/proposals/{pid}").json()["decided_by"] != "dead-man"
        finally:
            surgeon.close()
        aborts = [e for e in api.get("/api/events").json() if e["kind"] == "abort"]
        assert [e["actor"] for e in aborts][:2] == ["dead-man", "dead-man"]


def test_an_observer_may_watch_but_not_decide_or_abort(settings):
    with UserBook(settings.db_path) as book:
        olga = book.add("olga", OBSERVER)
    with TestClient(create_app(settings)) as client:
        session = client.post("/api/session", headers=bearer(olga))
        assert session.status_code == 200 and session.json()["role"] == OBSERVER
        assert client.get("/api/state", headers=bearer(olga)).status_code == 200
        for path in ("/api/abort", "/api/proposals/p1/approve", "/api/proposals/p1/veto"):
            refused = client.post(path, headers=bearer(olga))
            assert refused.status_code == 403 and "observer" in refused.json()["detail"]
        assert client.post("/api/trials", json=TRIAL, headers=bearer(olga)).status_code == 403
        assert client.post("/api/abort", headers=AUTH).status_code == 200


# -- finding 5: open sockets never keep an abort out ---------------------------------------
@pytest.mark.slow
def test_two_hundred_and_ten_sockets_on_one_cookie_do_not_keep_an_abort_out(settings):
    with UserBook(settings.db_path) as book:
        olga = book.add("olga", OBSERVER)
    with LiveServer(settings) as server:
        cookie = cookie_of(server.url, olga)
        headers = {"Origin": server.url, "Cookie": f"{COOKIE}={cookie}"}
        opened, refused = [], 0
        try:
            for _ in range(210):
                try:
                    opened.append(connect(server.url.replace("http://", "ws://") + "/api/live",
                                          additional_headers=headers, open_timeout=10))
                except InvalidStatus as error:
                    assert error.response.status_code == 403
                    refused += 1
            assert len(opened) == PER_CREDENTIAL and refused == 210 - PER_CREDENTIAL
            assert httpx.get(f"{server.url}/api/video.mjpg", headers={"Cookie": headers[
                "Cookie"]}, timeout=10).status_code == 429  # the share is used up
            latencies = []
            for _ in range(5):
                asked = time.perf_counter()
                abort = httpx.post(f"{server.url}/api/abort", headers=AUTH, timeout=5)
                latencies.append(1000 * (time.perf_counter() - asked))
                assert abort.status_code == 200
            assert httpx.get(f"{server.url}/api/health", timeout=5).status_code == 200
            assert httpx.get(f"{server.url}/api/state", headers=AUTH, timeout=5
                             ).status_code == 200
            print(f"abort with 210 sockets asked for ({len(opened)} open): median "
                  f"{np.median(latencies):.1f} ms, max {max(latencies):.1f} ms")
            assert max(latencies) < 1000.0
        finally:
            for ws in opened:
                ws.close()
        # The share is given back as they close.
        wait_for(lambda: not server.app.state.streams.counts(), 10, "the streams to close")


# -- findings 12 and 13: reserved names; --db on either side --------------------------------
@pytest.mark.parametrize("name", sorted(RESERVED))
def test_the_systems_names_are_reserved(tmp_path, name):
    with UserBook(tmp_path / "r.db") as book, pytest.raises(UserError, match="system|server"):
        book.add(name)


def test_users_takes_db_before_or_after_the_action(tmp_path, capsys):
    db = str(tmp_path / "r.db")
    assert main(["users", "add", "erin", "--db", db]) == 0
    assert main(["users", "--db", db, "add", "fay", "--role", "observer"]) == 0
    assert main(["users", "list", "--db", db]) == 0
    listing = capsys.readouterr().out
    assert "erin" in listing and "fay" in listing and "observer" in listing
    assert main(["users", "revoke", "erin", "--db", db]) == 0
    with UserBook(db) as book:
        assert {u.name: u.active for u in book.users()} == {"erin": False, "fay": True}
    assert main(["users", "add", "dead-man", "--db", db]) == 2
    assert "system acts under" in capsys.readouterr().err


def test_a_stream_open_before_the_revocation_cannot_outlive_it(settings):
    """The grant a stream holds is checked while it is open, not only when it opened."""
    with UserBook(settings.db_path) as book:
        gus = book.add("gus")
    credentials = Credentials(TOKEN, settings.db_path)
    grant = credentials.grant(gus)
    assert grant is not None and credentials.valid(grant)
    with UserBook(settings.db_path) as book:
        book.revoke("gus")
    credentials.refresh()
    assert not credentials.valid(grant)
