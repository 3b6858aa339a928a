"""Issue 14's figures: the suction benchmark on the sweep machinery (Ray) with one worker and
with two, in one run: the speed-up, and that both give the same figures per seed."""

from __future__ import annotations

import time

from app.lab.suction_bench import COLUMNS, run_suction_benchmark

TRIALS = 10


def run(out=None) -> dict:
    print(f"== clearfield bench suction --trials {TRIALS} (paper mode, the four injection "
          "points) on a local Ray, --workers 1 then --workers 2")
    results, seconds = {}, {}
    for workers in (1, 2):
        tic = time.perf_counter()
        results[workers] = run_suction_benchmark(TRIALS, ["paper"], workers=workers)
        seconds[workers] = time.perf_counter() - tic
        print(f"--workers {workers}: {seconds[workers]:.0f} s for "
              f"{len(results[workers]['trials'])} trials")
    same, differ = 0, []
    for a, b in zip(results[1]["trials"], results[2]["trials"], strict=True):
        key = (a["injection"], a["seed"])
        assert key == (b["injection"], b["seed"])
        if all(a[c] == b[c] for c in COLUMNS):
            same += 1
        else:
            differ.append({"trial": key, **{c: (a[c], b[c]) for c in COLUMNS if a[c] != b[c]}})
    speedup = seconds[1] / seconds[2]
    print(f"speed-up x{speedup:.2f}; {same} of {len(results[1]['trials'])} trials give the "
          f"same figures to the last bit" + (f"; differing: {differ}" if differ else ""))
    return {"seconds": seconds, "speedup": speedup, "same_trials": same, "differ": differ,
            "rows": {w: r["rows"] for w, r in results.items()}}
