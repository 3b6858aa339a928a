"""The suction trials of the paper's Table I (paper mode, ten trials a point); the same code
as `clearfield bench suction`. The closed loop takes about a minute a trial: run it with
`clearfield bench suction --mode closed-loop`."""

from __future__ import annotations

from app.lab.suction_bench import run_suction_benchmark, table


def run(out=None, trials: int = 10) -> dict:
    result = run_suction_benchmark(trials, ["paper"])
    print(f"== suction trials in the simulated cavity, paper mode, {trials} a point, mean +- sd "
          f"({result['seconds']:.0f} s)")
    print(table(result["rows"]))
    return {"rows": result["rows"], "trials": result["trials"]}
