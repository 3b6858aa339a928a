"""`clearfield serve` as `make demo` runs it: a process that prints its address and token,
serves the dashboard and the API, runs a trial, and stops cleanly on Ctrl-C."""

from __future__ import annotations

import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import time

import httpx
import pytest

from tests.app.conftest import wait_for


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@pytest.mark.parametrize("token_from_env", [False, True])
def test_serve_prints_its_address_and_runs_a_trial(tmp_path, token_from_env):
    port, viser_port = free_port(), free_port()
    env = {k: v for k, v in os.environ.items() if k != "CLEARFIELD_TOKEN"}
    if token_from_env:
        env["CLEARFIELD_TOKEN"] = "from-the-environment-0123"
    process = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--viser-port",
         str(viser_port), "--db", str(tmp_path / "records.db"), "--mode", "paper"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=tmp_path,
        start_new_session=True)
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = process.stdout.readline()
            lines.append(line)
            if "ClearField supervision: open" in line or not line:
                break
        address = re.search(r"open (http://127\.0\.0\.1:\d+)/#token=(\S+)", "".join(lines))
        assert address, "".join(lines)
        url, token = address.groups()
        if token_from_env:
            assert token == "from-the-environment-0123"
        def healthy():  # the address is printed just before uvicorn binds
            try:
                return httpx.get(f"{url}/api/health").json()
            except httpx.ConnectError:
                return None
        assert wait_for(healthy, 30, "the server") == {"status": "ok"}
        assert httpx.get(f"{url}/api/state").status_code == 401
        auth = {"Authorization": f"Bearer {token}"}
        state = wait_for(lambda: httpx.get(f"{url}/api/state", headers=auth).json()
                         if httpx.get(f"{url}/api/state", headers=auth).json()["trial"]
                         else None, 30, "the first trial")
        assert state["trial"]["injection"] == "top-left" and state["trial"]["mode"] == "paper"
        config = httpx.get(f"{url}/api/config", headers=auth).json()
        assert config["viser_url"] == "/viser/"
        assert httpx.get(f"{url}/viser/").status_code == 401  # behind the token
        view = httpx.get(f"{url}/viser/", headers=auth)
        assert view.status_code == 200 and "<html" in view.text.lower()
        # Decisions cross into the engine process and its refusals come back as they were.
        assert httpx.post(f"{url}/api/proposals/nope/approve", headers=auth).status_code == 404
        def proposal():
            r = httpx.get(f"{url}/api/proposals/current", headers=auth)
            return r.json() if r.status_code == 200 else None
        pid = wait_for(proposal, 60, "a proposal")["id"]
        first = httpx.post(f"{url}/api/proposals/{pid}/approve", headers=auth).json()
        again = httpx.post(f"{url}/api/proposals/{pid}/approve", headers=auth).json()
        assert first["changed"] is True and again["changed"] is False
        stop = httpx.post(f"{url}/api/abort", headers=auth).json()
        assert stop["aborted"] is True and stop["proposal_id"] == pid
        late = httpx.post(f"{url}/api/proposals/{pid}/veto", headers=auth)
        assert late.status_code == 409 and "aborted" in late.json()["detail"]
    finally:
        # Ctrl-C as a terminal sends it: to the whole process group, the engine included.
        os.killpg(process.pid, signal.SIGINT)
        output, _ = process.communicate(timeout=30)
    assert process.returncode == 0, output
    assert "Traceback" not in output and "KeyboardInterrupt" not in output, output
    assert "ClearField supervision stopped." in output
    # The shutdown ran: the trial was ended and recorded, not left "running".
    with sqlite3.connect(tmp_path / "records.db") as db:
        rows = db.execute("SELECT status, error FROM trials").fetchall()
    assert rows == [("aborted", "the server stopped")]
    # The token is printed once, in the address a person opens; no log line carries it.
    everything = ("".join(lines) + output).splitlines()
    assert [line for line in everything if token in line] == [
        line for line in everything if "ClearField supervision: open" in line]
