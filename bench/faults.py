"""Issue 12's fault figures, measured again, each as the review measured it:

- an abort with the records' store locked by another process (BEGIN EXCLUSIVE): its answer
  and the arm's hold;
- an abort with 50 clients reading /api/trials;
- a killed engine until /api/health answers 503;
- the server's memory after four unauthenticated 100 MB bodies;
- an abort through 400 idle connections, on a server allowed 256 descriptors;
- `clearfield serve` with a bad --db: how long until it exits, and what it says;
- schemathesis against a live server: its failures.

    python -m bench.faults      (about four minutes; part of `python -m bench all`)

Uses the test suite's fixtures: a real server with its engine process, on loopback.
"""

from __future__ import annotations

import os
import re
import resource
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

from app.web.settings import Settings
from bench.soak import rss_mb
from tests.app.conftest import AUTH, TOKEN, LiveServer
from tests.app.test_faults import Locked, executing
from tests.app.test_serve_cli import free_port

RUNS = 3


def _settings(tmp: str) -> Settings:
    return Settings(token=TOKEN, db_path=f"{tmp}/records.db", viser_port=0,
                    allowed_hosts=("127.0.0.1", "localhost"), start_trial=False,
                    expiry_s=60.0, cooldown_s=0.5)


def _in_process(figures: dict[str, list[float]]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        settings = _settings(tmp)
        with LiveServer(settings) as server:
            api = httpx.Client(base_url=server.url, headers=AUTH, timeout=10)
            executing(api)
            with Locked(settings.db_path):
                asked = time.perf_counter()
                result = api.post("/api/abort").json()
                figures["store locked: abort answered, ms"].append(
                    1000 * (time.perf_counter() - asked))
                figures["store locked: arm held, ms"].append(result["hold_latency_ms"])
            time.sleep(0.5)
            executing(api)
            stop = threading.Event()

            def read():
                with httpx.Client(base_url=server.url, headers=AUTH, timeout=30) as reader:
                    while not stop.is_set():
                        reader.get("/api/trials")

            readers = [threading.Thread(target=read, daemon=True) for _ in range(50)]
            for thread in readers:
                thread.start()
            time.sleep(1.0)
            asked = time.perf_counter()
            result = api.post("/api/abort").json()
            figures["50 readers: abort answered, ms"].append(
                1000 * (time.perf_counter() - asked))
            figures["50 readers: arm held, ms"].append(result["hold_latency_ms"])
            stop.set()
            for thread in readers:
                thread.join(timeout=30)
            time.sleep(0.5)
            executing(api)
            os.kill(server.app.state.supervisor._process.pid, signal.SIGKILL)
            killed = time.perf_counter()
            while api.get("/api/health").status_code != 503:
                time.sleep(0.005)
            figures["engine killed to 503, ms"].append(1000 * (time.perf_counter() - killed))


def _serve(tmp: str, port: int, nofile: int | None = None) -> subprocess.Popen:
    limit = (lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))) \
        if nofile else None
    server = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--viser-port", "0",
         "--db", f"{tmp}/records.db", "--headless", "--no-trial"],
        stdout=subprocess.DEVNULL, stderr=open(f"{tmp}/server.log", "wb"),
        env={**os.environ, "CLEARFIELD_TOKEN": TOKEN}, preexec_fn=limit)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/health").status_code == 200:
                return server
        except httpx.TransportError:
            time.sleep(0.1)
    raise RuntimeError("the server did not start")


def _oversized_bodies() -> dict[str, float]:
    """Four unauthenticated 100 MB bodies (Content-Length), sent as far as the server reads
    them, then one chunked body with the token; the server's RSS before and after."""
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        server = _serve(tmp, port)
        try:
            before = rss_mb(server.pid)
            chunk = b"x" * (1 << 20)
            sent_mb = []
            for auth in (b"", b"", b"", b"", f"Authorization: Bearer {TOKEN}\r\n".encode()):
                with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
                    length = b"Transfer-Encoding: chunked\r\n" if auth else \
                        b"Content-Length: 104857600\r\n"
                    s.sendall(b"POST /api/trials HTTP/1.1\r\nHost: 127.0.0.1\r\n" + auth
                              + length + b"Content-Type: application/json\r\n\r\n")
                    sent = 0
                    try:
                        for _ in range(100):
                            s.sendall((b"%x\r\n" % len(chunk)) + chunk + b"\r\n" if auth
                                      else chunk)
                            sent += 1
                    except OSError:
                        pass
                    sent_mb.append(sent)
            time.sleep(1.0)
            return {"before_mb": before, "after_mb": rss_mb(server.pid),
                    "sent_mb_before_refused": sent_mb}
        finally:
            server.terminate()
            server.wait(timeout=30)


def _idle_flood() -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        server = _serve(tmp, port, nofile=256)
        flood = []
        try:
            for _ in range(400):
                flood.append(socket.create_connection(("127.0.0.1", port)))
            time.sleep(0.5)
            asked = time.perf_counter()
            status = httpx.post(f"http://127.0.0.1:{port}/api/abort", headers=AUTH,
                                timeout=30).status_code
            abort_ms = 1000 * (time.perf_counter() - asked)
            asked = time.perf_counter()
            health = httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=30).status_code
            health_ms = 1000 * (time.perf_counter() - asked)
        finally:
            for s in flood:
                s.close()
            server.terminate()
            server.wait(timeout=30)
        return {"abort_ms": abort_ms, "abort_status": status, "health_ms": health_ms,
                "health_status": health, "log_bytes": Path(f"{tmp}/server.log").stat().st_size}


def _bad_databases() -> list[tuple[str, float, str]]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cases = {"not a database": Path(tmp, "text.db"), "corrupt": Path(tmp, "corrupt.db"),
                 "a folder": Path(tmp, "folder.db"),
                 "a missing folder": Path(tmp, "nowhere", "records.db"),
                 "an unwritable place": Path("/proc/clearfield.db")}
        cases["not a database"].write_text("hello")
        cases["corrupt"].write_bytes(b"SQLite format 3\x00" + os.urandom(8192))
        cases["a folder"].mkdir()
        for name, path in cases.items():
            started = time.monotonic()
            result = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--db",
                                     str(path), "--viser-port", "0", "--port", "0"],
                                    capture_output=True, text=True, timeout=120)
            rows.append((name, time.monotonic() - started,
                         result.stderr.strip().splitlines()[-1] if result.stderr.strip()
                         else f"(exit {result.returncode}, nothing said)"))
    return rows


def _schemathesis() -> str:
    with tempfile.TemporaryDirectory() as tmp:
        from app.supervision.session import TrialRequest

        settings = Settings(token=TOKEN, db_path=f"{tmp}/records.db", viser_port=0,
                            trial=TrialRequest(realtime=False), start_trial=True)
        with LiveServer(settings) as server:
            run = subprocess.run(
                [str(Path(sys.executable).with_name("schemathesis")), "run",
                 f"{server.url}/openapi.json", "-H", f"Authorization: Bearer {TOKEN}",
                 "--checks", "all", "--exclude-path", "/api/video.mjpg", "--max-examples",
                 "50", "--workers", "1", "--no-color"], capture_output=True, text=True,
                timeout=900, cwd=tmp)
    report = run.stdout + run.stderr
    cases = re.search(r"Test cases:\s+(.*)", report)
    failures = re.search(r"(\d+) failures?", report.splitlines()[-1] if report else "")
    return (f"{failures[1] if failures else 0} failures (exit {run.returncode}); "
            f"{cases[1] if cases else '?'}")


def run(out_dir: Path | None = None) -> dict:
    figures: dict[str, list[float]] = {
        "store locked: abort answered, ms": [], "store locked: arm held, ms": [],
        "50 readers: abort answered, ms": [], "50 readers: arm held, ms": [],
        "engine killed to 503, ms": []}
    for _ in range(RUNS):
        _in_process(figures)
    print(f"== faults, {RUNS} runs each")
    for name, values in figures.items():
        print(f"{name:>34}: median {statistics.median(values):6.1f}  max {max(values):6.1f}")
    bodies = _oversized_bodies()
    print(f"{'server RSS, 4 x 100 MB bodies':>34}: {bodies['before_mb']:.0f} MB before, "
          f"{bodies['after_mb']:.0f} MB after (MB sent before each was refused: "
          f"{bodies['sent_mb_before_refused']})")
    flood = _idle_flood()
    print(f"{'400 idle connections, 256 fds':>34}: abort {flood['abort_status']} in "
          f"{flood['abort_ms']:.0f} ms, health {flood['health_status']} in "
          f"{flood['health_ms']:.0f} ms; server log {flood['log_bytes']} bytes")
    bad = _bad_databases()
    for name, seconds, line in bad:
        print(f"{'bad --db, ' + name:>34}: {seconds:.2f} s: {line}")
    contract = _schemathesis()
    print(f"{'schemathesis, every check':>34}: {contract}")
    return {"figures": figures, "oversized_bodies": bodies, "idle_flood": flood,
            "bad_db": bad, "schemathesis": contract}


if __name__ == "__main__":
    run()
