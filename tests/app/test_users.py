"""Per-person credentials: `clearfield users`, hashed tokens, names in the audit log."""

from __future__ import annotations

import sqlite3

import pytest
from fastapi.testclient import TestClient

from app.cli import main
from app.web.api.deps import COOKIE
from app.web.application import create_app
from app.web.users import OPERATOR, Credentials, UserBook, UserError
from tests.app.conftest import AUTH, wait_for
from tests.app.test_api import open_proposal, start


def bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def test_the_records_keep_only_a_digest(tmp_path):
    db = tmp_path / "records.db"
    with UserBook(db) as book:
        token = book.add("alice")
        assert [u.name for u in book.users()] == ["alice"] and book.users()[0].active
    raw = b"".join(p.read_bytes() for p in tmp_path.iterdir())
    assert token.encode() not in raw
    assert len(token) >= 32  # 192 random bits, url-safe


@pytest.mark.parametrize("name", ["", "Alice", "operator", "1bob", "a b", "x" * 33, "é"])
def test_bad_names_are_refused(tmp_path, name):
    with UserBook(tmp_path / "r.db") as book, pytest.raises(UserError):
        book.add(name)


def test_a_name_has_one_credential_until_revoked(tmp_path):
    with UserBook(tmp_path / "r.db") as book:
        first = book.add("bob")
        with pytest.raises(UserError, match="already"):
            book.add("bob")
        book.revoke("bob")
        with pytest.raises(UserError, match="no credential"):
            book.revoke("bob")
        second = book.add("bob")  # a new one, after the old was withdrawn
    credentials = Credentials("server-token-0123456789abcdefXYZ", str(tmp_path / "r.db"))
    assert credentials.identify(second) == "bob" and credentials.identify(first) is None


def test_cli_adds_lists_and_revokes(tmp_path, capsys):
    db = str(tmp_path / "r.db")
    assert main(["users", "--db", db, "add", "carol"]) == 0
    out = capsys.readouterr().out
    token = out.split(":", 1)[1].split()[0]
    assert f"#token={token}" in out
    assert Credentials("server-token-0123456789abcdefXYZ", db).identify(token) == "carol"
    assert main(["users", "--db", db, "list"]) == 0
    assert "carol" in capsys.readouterr().out
    assert main(["users", "--db", db, "revoke", "carol"]) == 0
    assert main(["users", "--db", db, "add", "Carol"]) == 2
    assert "not a valid user name" in capsys.readouterr().err
    assert main(["users", "--db", str(tmp_path / "missing" / "r.db"), "list"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_decisions_are_recorded_under_the_credentials_name(settings):
    with UserBook(settings.db_path) as book:
        alice = book.add("alice")
    with TestClient(create_app(settings)) as client:
        start(client)
        first = open_proposal(client)
        # A label the client sends is not who it is.
        spoof = {**bearer(alice), "X-Clearfield-Actor": "chief-surgeon"}
        assert client.post(f"/api/proposals/{first['id']}/veto", headers=spoof
                           ).status_code == 200
        second = open_proposal(client)
        assert client.post(f"/api/proposals/{second['id']}/approve", headers=AUTH
                           ).status_code == 200
        events = {e["kind"]: e for e in client.get("/api/events", headers=AUTH).json()}
        assert events["veto"]["actor"] == "alice"
        assert events["approve"]["actor"] == OPERATOR
        assert client.get(f"/api/proposals/{second['id']}", headers=AUTH
                          ).json()["decided_by"] == OPERATOR


def test_added_and_revoked_while_the_server_runs(settings):
    with TestClient(create_app(settings)) as client:
        with UserBook(settings.db_path) as book:
            dave = book.add("dave")
        # Picked up by the server's next reading of the table (every 2 s).
        wait_for(lambda: client.get("/api/state", headers=bearer(dave)).status_code == 200,
                 6, "the new credential to work")
        session = client.post("/api/session", headers=bearer(dave))
        assert session.json()["name"] == "dave"
        cookie = session.cookies[COOKIE]
        assert cookie != client.post("/api/session", headers=AUTH).cookies[COOKIE]
        client.cookies.clear()
        client.cookies.set(COOKIE, cookie)
        assert client.get("/api/state").status_code == 200
        with UserBook(settings.db_path) as book:
            book.revoke("dave")
        wait_for(lambda: client.post("/api/abort", headers=bearer(dave)).status_code == 403,
                 6, "the revoked credential to be refused")
        assert client.get("/api/state").status_code == 403
        kinds = [e["kind"] for e in client.get("/api/events", headers=AUTH).json()]
        assert "user_added" in kinds and "user_revoked" in kinds


def test_a_locked_store_does_not_stop_identification(settings):
    """Requests are identified from memory: a store locked by another process delays no
    one (an abort least of all)."""
    with UserBook(settings.db_path) as book:
        erin = book.add("erin")
    with TestClient(create_app(settings)) as client:
        blocker = sqlite3.connect(settings.db_path, isolation_level=None)
        blocker.execute("BEGIN EXCLUSIVE")
        try:
            response = client.post("/api/abort", headers=bearer(erin))
            assert response.status_code == 200 and response.json()["aborted"] is False
        finally:
            blocker.execute("ROLLBACK")
            blocker.close()
