"""The outer wall on a real server: auth before the body, capped bodies, security headers,
wrong tokens rate-limited, API docs without a CDN, strict and short validation answers,
auto-approval only when the server allows it (issue 12: findings 5, 11, 12, 14, 15)."""

from __future__ import annotations

import logging
import socket
import time

import httpx
import pytest

from app.web.application import create_app
from app.web.serve import ServerThread
from tests.app.conftest import AUTH


@pytest.fixture
def server(settings):
    with ServerThread(create_app(settings)) as running:
        yield running


def answer_to_headers(server, head: bytes, timeout_s: float = 5.0) -> bytes:
    """Send only a request's headers and read the server's answer (its head at least)."""
    with socket.create_connection((server.host, server.port), timeout=timeout_s) as s:
        s.sendall(head)
        received = b""
        while b"\r\n\r\n" not in received:
            chunk = s.recv(65536)
            if not chunk:
                break
            received += chunk
        return received


def test_every_response_carries_the_security_headers(server):
    for path, headers in (("/", {}), ("/api/health", {}), ("/static/app.js", {}),
                          ("/api/state", {}), ("/api/state", AUTH), ("/nowhere", {})):
        r = httpx.get(server.url + path, headers=headers)
        csp = r.headers["content-security-policy"]
        assert "frame-ancestors 'none'" in csp, path
        script = next(d for d in csp.split(";") if d.strip().startswith("script-src"))
        assert "unsafe-inline" not in script
        assert r.headers["x-content-type-options"] == "nosniff"
        assert r.headers["referrer-policy"] == "no-referrer"


def test_an_unauthenticated_huge_body_is_refused_before_it_is_sent(server):
    head = (f"POST /api/trials HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json"
            f"\r\nContent-Length: {100 * 2**20}\r\n\r\n").encode()
    started = time.monotonic()
    answer = answer_to_headers(server, head)  # the 100 MB never follow
    assert answer.startswith(b"HTTP/1.1 401") and time.monotonic() - started < 2.0


def test_bodies_are_capped_with_413(server):
    big = b'{"reason": "' + b"x" * 70_000 + b'"}'
    r = httpx.post(f"{server.url}/api/proposals/x/veto", headers=AUTH, content=big)
    assert r.status_code == 413 and "larger than" in r.json()["detail"]

    def chunks():
        for _ in range(100):
            yield b"y" * 1024

    r = httpx.post(f"{server.url}/api/proposals/x/veto", headers=AUTH, content=chunks())
    assert r.status_code == 413


def test_wrong_tokens_are_rate_limited_and_logged_without_the_token(server, caplog):
    wrong = "not-the-token-but-long-enough"
    with caplog.at_level(logging.WARNING, logger="clearfield.guard"):
        codes = [httpx.post(f"{server.url}/api/abort",
                            headers={"Authorization": f"Bearer {wrong}"}).status_code
                 for _ in range(12)]
    assert codes[:10] == [403] * 10 and codes[-1] == 429
    locked = {"Authorization": f"Bearer {wrong}"}
    assert httpx.get(f"{server.url}/api/state", headers=locked).status_code == 429
    assert httpx.get(f"{server.url}/api/state").status_code == 429  # no credential either
    assert caplog.records and not any(wrong in r.getMessage() for r in caplog.records)
    # On loopback every client shares the address: a valid credential still gets through,
    # so someone's wrong guesses never keep the surgeon's abort out.
    assert httpx.post(f"{server.url}/api/abort", headers=AUTH).status_code == 200
    session = httpx.post(f"{server.url}/api/session", headers=AUTH)
    assert httpx.get(f"{server.url}/api/state", cookies=session.cookies).status_code == 200


def test_api_docs_come_from_this_server(server):
    page = httpx.get(f"{server.url}/docs", headers=AUTH)
    assert page.status_code == 200 and "/docs-assets/swagger-ui-bundle.js" in page.text
    assert "cdn" not in page.text.lower() and "<script>" not in page.text  # none inline
    asset = httpx.get(f"{server.url}/docs-assets/swagger-ui-bundle.js")
    assert asset.status_code == 200 and len(asset.content) > 100_000


def test_validation_answers_are_strict_and_do_not_echo_the_input(server):
    for body in ({"seed": "5"}, {"realtime": "yes"}, {"mode": 1}):
        r = httpx.post(f"{server.url}/api/trials", headers=AUTH, json=body)
        assert r.status_code == 422, body
    long_key = "k" * 10_000
    r = httpx.post(f"{server.url}/api/trials", headers=AUTH, json={long_key: 1})
    assert r.status_code == 422 and len(r.content) < 2_000 and long_key not in r.text


def test_auto_approve_needs_the_servers_own_switch(server):
    r = httpx.post(f"{server.url}/api/trials", headers=AUTH,
                   json={"auto_approve": True, "realtime": False})
    assert r.status_code == 403 and "--allow-auto-approve" in r.json()["detail"]


@pytest.mark.parametrize("weak", ["aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa", "0123456789abcdef0123",
                                  "password1234567890", "abababababababababababababababab"])
def test_weak_tokens_are_refused_with_a_way_out(weak):
    from app.web.settings import Settings

    with pytest.raises(ValueError, match="too easy to guess") as error:
        Settings(token=weak)
    assert "secrets.token_urlsafe" in str(error.value) and weak not in str(error.value)


def test_serve_refuses_a_weak_token_from_the_environment(tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "CLEARFIELD_TOKEN": "0123456789abcdef"}
    result = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--db",
                             str(tmp_path / "r.db")], capture_output=True, text=True,
                            env=env, timeout=60, cwd=tmp_path)
    assert result.returncode == 2 and "too easy to guess" in result.stderr
    assert "0123456789abcdef" not in result.stderr
