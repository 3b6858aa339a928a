"""Issue 12's fault figures, measured again: an abort with the records' store locked by another
process (its answer and the hold), and a killed engine until /api/health answers 503.

    python -m bench.faults      (about a minute; not part of `python -m bench all`)

Uses the test suite's fixtures: a real server with its engine process, on loopback.
"""

from __future__ import annotations

import os
import signal
import statistics
import tempfile
import time

import httpx

from app.web.settings import Settings
from tests.app.conftest import AUTH, TOKEN, LiveServer
from tests.app.test_faults import Locked, executing

RUNS = 3


def _once(figures: dict[str, list[float]]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(token=TOKEN, db_path=f"{tmp}/records.db", viser_port=0,
                            allowed_hosts=("127.0.0.1", "localhost"), start_trial=False,
                            expiry_s=60.0, cooldown_s=0.5)
        with LiveServer(settings) as server:
            api = httpx.Client(base_url=server.url, headers=AUTH, timeout=10)
            executing(api)
            with Locked(settings.db_path):
                asked = time.perf_counter()
                result = api.post("/api/abort").json()
                figures["abort answered, ms"].append(1000 * (time.perf_counter() - asked))
                figures["arm held, ms"].append(result["hold_latency_ms"])
            time.sleep(0.5)
            executing(api)
            os.kill(server.app.state.supervisor._process.pid, signal.SIGKILL)
            killed = time.perf_counter()
            while api.get("/api/health").status_code != 503:
                time.sleep(0.005)
            figures["engine killed to 503, ms"].append(1000 * (time.perf_counter() - killed))


def main() -> None:
    figures: dict[str, list[float]] = {"abort answered, ms": [], "arm held, ms": [],
                                       "engine killed to 503, ms": []}
    for _ in range(RUNS):
        _once(figures)
    print(f"== faults, {RUNS} runs (the store locked by BEGIN EXCLUSIVE; the engine killed)")
    for name, values in figures.items():
        print(f"{name:>26}: median {statistics.median(values):6.1f}  max {max(values):6.1f}")


if __name__ == "__main__":
    main()
