"""The app under a real uvicorn on 127.0.0.1: DNS rebinding, WebSocket origins, the MJPEG
feed, and the token kept out of every log."""

from __future__ import annotations

import http.client
import logging

import httpx
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from app.supervision.frames import split_packet
from tests.app.conftest import AUTH, TOKEN, wait_for

TRIAL = {"scene": "cavity", "injection": "top-right", "seed": 2, "mode": "closed-loop",
         "realtime": True}


def raw_get(port: int, path: str, headers: dict) -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", path, headers=headers)
    status = conn.getresponse().status
    conn.close()
    return status


def session_cookie(url: str) -> str:
    response = httpx.post(f"{url}/api/session", headers=AUTH)
    assert response.status_code == 200
    return f"clearfield_session={response.cookies['clearfield_session']}"


def test_dns_rebinding_is_refused(live_server):
    assert raw_get(live_server.port, "/api/health", {"Host": f"127.0.0.1:{live_server.port}"}) \
        == 200
    assert raw_get(live_server.port, "/api/health", {"Host": "attacker.example"}) == 400
    assert raw_get(live_server.port, "/api/state", {"Host": "attacker.example", **AUTH}) == 400


def test_websocket_origin_and_credentials(live_server):
    httpx.post(f"{live_server.url}/api/trials", json=TRIAL, headers=AUTH)
    ws_url = f"ws://127.0.0.1:{live_server.port}/api/live"
    cookie = session_cookie(live_server.url)
    own = f"http://127.0.0.1:{live_server.port}"
    for headers in ({"Origin": "http://attacker.example", "Cookie": cookie},  # foreign page
                    {"Origin": own},  # no credentials
                    {"Origin": own, "Cookie": "clearfield_session=forged"}):
        with pytest.raises(InvalidStatus) as refused:
            connect(ws_url, additional_headers=headers, open_timeout=10).close()
        assert refused.value.response.status_code == 403
    with connect(ws_url, additional_headers={"Origin": own, "Cookie": cookie},
                 open_timeout=10) as ws:
        for _ in range(100):
            message = ws.recv(timeout=10)
            if isinstance(message, bytes):
                header, jpeg, _ = split_packet(message)
                assert jpeg[:2] == b"\xff\xd8" and header["seq"] >= 1
                break
        else:
            pytest.fail("no frame in 100 messages")


def test_mjpeg_feed(live_server):
    httpx.post(f"{live_server.url}/api/trials", json=TRIAL, headers=AUTH)
    assert raw_get(live_server.port, "/api/video.mjpg", {}) == 401
    with httpx.stream("GET", f"{live_server.url}/api/video.mjpg",
                      headers={"Cookie": session_cookie(live_server.url)}, timeout=20) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("multipart/x-mixed-replace")
        data = b""
        for chunk in r.iter_bytes():
            data += chunk
            if data.count(b"--clearfield-frame") >= 2:
                break
    first = data.split(b"\r\n\r\n", 1)[1]
    assert first[:2] == b"\xff\xd8"


def test_token_never_in_logs(live_server, caplog, capfd):
    caplog.set_level(logging.DEBUG)
    httpx.post(f"{live_server.url}/api/trials", json=TRIAL, headers=AUTH)
    httpx.get(f"{live_server.url}/api/state", headers={"Authorization": f"Bearer {TOKEN}x"})
    wait_for(lambda: httpx.get(f"{live_server.url}/api/state", headers=AUTH).json()
             ["figures"]["time_s"] > 0.5, 20, "the trial to run")
    out, err = capfd.readouterr()
    logged = caplog.text + out + err
    assert TOKEN not in logged
    assert live_server.settings.session_value not in logged


def test_the_engine_process_is_not_given_the_access_token(settings, monkeypatch):
    """The trial loop's process holds no credential: its settings carry a throwaway token
    and its 3D view the proxy's key, derived one way from the real one."""
    import multiprocessing

    from app.web.engine import EngineClient
    from app.web.view_gate import view_key

    captured = {}

    class Stop(Exception):
        pass

    class Context:
        def __init__(self, real) -> None:
            self.real = real

        def Pipe(self, duplex=True):  # noqa: N802 - multiprocessing's name
            return self.real.Pipe(duplex)

        def Process(self, target, name, args, daemon):  # noqa: N802 - multiprocessing's name
            captured["args"] = args

            class Process:
                def start(self) -> None:
                    raise Stop

            return Process()

    real = multiprocessing.get_context("spawn")
    monkeypatch.setattr(multiprocessing, "get_context", lambda method: Context(real))
    try:
        EngineClient(settings).start()
    except Stop:
        pass
    engine_settings, key = captured["args"][:2]
    assert engine_settings.token != settings.token and settings.token not in repr(
        captured["args"])
    assert key == view_key(settings.token) and settings.token not in key
