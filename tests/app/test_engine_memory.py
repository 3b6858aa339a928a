"""The engine process's memory stays flat from trial to trial (app.web.engine).

Each trial's objects refer to one another in cycles, which only CPython's full collection
frees; the engine collects after each new trial has started. Without that, each trial it
replaced stayed in memory (about 12 MB a paper-mode trial, docs/results.md).
"""

from __future__ import annotations

import statistics
from pathlib import Path

import pytest

from app.supervision.session import TrialRequest
from app.web.engine import EngineClient
from app.web.settings import Settings
from tests.app.conftest import TOKEN, wait_for

TRIALS = 7
WARM_UP = 2  # the first two grow the allocator's pools (170-179, 199-210 MB)
# The slope allowed from the warm-up's end on, MB a trial (least squares over the other
# readings). With the collection: 0.4-3.2 (243 MB and flat after 3-4 trials); without it,
# each replaced trial stays, 10-20 MB after 2 simulated seconds at 320x240: 15.3.
BOUND_MB_PER_TRIAL = 6.0
RUN_S = 2.0  # simulated seconds each trial runs before the next one replaces it


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for process {pid}")


@pytest.mark.slow
def test_the_engine_frees_each_replaced_trial(tmp_path):
    engine = EngineClient(Settings(token=TOKEN, db_path=str(tmp_path / "clearfield.db"),
                                   viser_port=0, start_trial=False))
    engine.start()
    try:
        pid = engine._process.pid
        ids, memory_mb = [], []
        for seed in range(TRIALS):
            trial_id = engine.start_trial(TrialRequest(mode="paper", realtime=False,
                                                       seed=seed))
            ids.append(trial_id)
            wait_for(lambda: engine.trial_status(ids[-1])["time_s"] >= RUN_S, 60,
                     f"trial {seed} to run {RUN_S:g} s")
            memory_mb.append(rss_mb(pid))
        assert engine._process.pid == pid and engine.health() is None  # one engine throughout
        # Each replaced trial ended as the docs say, and its records are there.
        for old, new in zip(ids, ids[1:], strict=False):
            row = engine.trial_status(old)
            assert row["status"] == "aborted" and row["error"] == f"replaced by trial {new}"
        assert engine.trial_status(ids[-1])["status"] == "running"
        # The median step, not a fitted line: one trial's transient (seen on CI: 226, 196,
        # 242 MB in a row, then flat) tilts a line over five points past the bound; a leak
        # grows every step (14.7 MB a trial before the fix).
        after = memory_mb[WARM_UP:]
        slope = statistics.median(b - a for a, b in zip(after, after[1:], strict=False))
        assert slope <= BOUND_MB_PER_TRIAL, (
            f"the engine grows {slope:.1f} MB a trial (bound {BOUND_MB_PER_TRIAL:g} MB); its "
            "RSS 2 s into each trial, MB: " + ", ".join(f"{m:.0f}" for m in memory_mb))
    finally:
        engine.stop()
