"""The suction benchmark: the paper's Table I (Sec. IV-D) reproduced in simulation."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from app.lab.executor import Task, execute
from app.lab.params import SpecError, configure
from core import PipelineConfig
from sim.trial import Trial, TrialConfig

__all__ = ["INJECTIONS", "PAPER_TABLE_I", "run_suction_benchmark", "table"]

INJECTIONS = ("top-left", "top-right", "bottom-left", "bottom-right")
# Table I: liquid suctioned %, time to react s, time to execute s (means of ten trials).
PAPER_TABLE_I = {"top-left": (96.7, 4.1, 45.3), "top-right": (93.6, 2.6, 47.4),
                 "bottom-left": (96.1, 4.7, 23.9), "bottom-right": (96.8, 6.4, 38.1)}
# The benchmark renders at 320x240: the detector works on the same 160x120 grid as at
# 640x480 (PipelineConfig.work_width), for a quarter of the rendering.
BENCH_CONFIG = TrialConfig(width=320, height=240, pipeline=PipelineConfig())
COLUMNS = ("liquid_suctioned_pct", "liquid_remaining_pct", "time_to_react_s", "time_to_execute_s",
           "max_penetration_mm", "path_length_mm", "registration_error_mm",
           "registration_within_s", "source_error_mm", "source_error_px")


def _changes(base: Any, bench: Any = BENCH_CONFIG, prefix: str = "trial.") -> dict:
    """base's fields that differ from BENCH_CONFIG, as a sweep's `trial.*` parameters (those
    of its loop, a core.autonomy.LoopConfig, as `trial.loop.*`)."""
    out = {}
    for f in dataclasses.fields(base):
        name, value = prefix + f.name, getattr(base, f.name)
        if name in ("trial.seed", "trial.injection", "trial.loop.mode") \
                or value == getattr(bench, f.name):
            continue
        if name == "trial.loop":
            out.update(_changes(value, bench.loop, "trial.loop."))
        elif name == "trial.pipeline" or not isinstance(value, int | float | str | tuple | None):
            raise ValueError(f"the benchmark on workers takes trial parameters a sweep can "
                             f"name; {name.removeprefix('trial.')} = {value!r} is not one")
        else:
            out[name] = list(value) if isinstance(value, tuple) else value
    return out


def suction_config(params: dict, seed: int) -> tuple[TrialConfig]:
    """A suction task's trial: BENCH_CONFIG at `seed` with its `trial.*` and `pipeline.*`
    parameters (app.lab.params); SpecError for one that does not fit."""
    pipeline, trial, _ = configure("suction", params, dataclasses.replace(BENCH_CONFIG,
                                                                          seed=seed))
    if "trial.pipeline" in params or "trial.seed" in params:
        raise SpecError("set the pipeline as pipeline.* and the seeds as seeds = [...], "
                        "not trial.pipeline or trial.seed")
    return (dataclasses.replace(trial, pipeline=pipeline),)


def run_suction_task(task: Task) -> dict:
    """One suction task's trial, run here: its metrics."""
    (config,) = suction_config(task.params, task.seed)
    with Trial(config) as trial:
        return trial.run().as_dict()


def _trials_on_workers(base: TrialConfig, trials: int, modes: Sequence[str],
                       injections: Sequence[str], workers: int, on_trial) -> dict:
    """Every trial as a task on Ray (app.lab.executor)."""

    fixed = _changes(base)
    tasks = [Task("suction", {**fixed, "trial.injection": injection, "trial.loop.mode": mode},
                  seed) for mode in modes for injection in injections for seed in range(trials)]
    results = {}

    def on_result(task: Task, outcome: dict) -> None:
        if outcome["status"] != "ok":
            raise RuntimeError(f"trial {task.params} seed {task.seed} failed: "
                               f"{outcome['error']}")
        results[task.key] = outcome["metrics"]
        if on_trial:
            on_trial(task.params["trial.loop.mode"], task.params["trial.injection"], task.seed,
                     outcome["metrics"])

    execute(tasks, on_result, run_suction_task, workers=workers)
    return {(t.params["trial.loop.mode"], t.params["trial.injection"], t.seed):
            results[t.key] for t in tasks}


def run_suction_benchmark(trials: int, modes: Sequence[str], *, base: TrialConfig | None = None,
                          injections: Sequence[str] = INJECTIONS,
                          on_trial: Callable[[str, str, int, dict], None] | None = None,
                          workers: int | None = None) -> dict:
    """`trials` trials (seeds 0..trials-1) per injection point and mode; in this process, or
    with `workers`, as that many tasks at once on a local Ray (app.lab.sweep).

    Returns {"rows": [...], "trials": [...]}: a row per injection and mode with the mean and
    the standard deviation ("*_sd") of each metric over its trials; every trial's metrics.
    """
    base = base or BENCH_CONFIG
    rows, every = [], []
    tic = time.perf_counter()
    done = None if workers is None else \
        _trials_on_workers(base, trials, modes, injections, workers, on_trial)
    for mode in modes:
        for injection in injections:
            runs = []
            for seed in range(trials):
                if done is not None:
                    metrics = dict(done[mode, injection, seed])
                else:
                    config = dataclasses.replace(
                        base, injection=injection, seed=seed,
                        loop=dataclasses.replace(base.loop, mode=mode))
                    with Trial(config) as trial:
                        metrics = trial.run().as_dict()
                metrics.update(injection=injection, mode=mode, seed=seed, depth=base.depth)
                runs.append(metrics)
                every.append(metrics)
                if on_trial and done is None:
                    on_trial(mode, injection, seed, metrics)
            row = {"injection": injection, "mode": mode, "depth": base.depth,
                   "registration": base.loop.registration,
                   "calibration_error_deg": base.calibration_error_deg,
                   "calibration_error_mm": base.calibration_error_mm, "trials": trials}
            for column in COLUMNS:
                values = np.array([r.get(column) for r in runs if r.get(column) is not None],
                                  float)
                row[column] = float(values.mean()) if values.size else None
                row[column + "_sd"] = float(values.std()) if values.size else None
            row["reacted"] = sum(r["time_to_react_s"] is not None for r in runs)
            row["min_suctioned_pct"] = min(r["liquid_suctioned_pct"] for r in runs)
            row["max_penetration_mm_max"] = max(r["max_penetration_mm"] for r in runs)
            within = [r["registration_within_s"] for r in runs]
            row["registration_within_s_max"] = (None if any(w is None for w in within)
                                                else max(within))
            rows.append(row)
    return {"rows": rows, "trials": every, "seconds": time.perf_counter() - tic}


def _cell(row: dict, column: str, fmt: str) -> str:
    value, spread = row.get(column), row.get(column + "_sd")
    return "-" if value is None else f"{value:{fmt}} +-{spread:{fmt}}"


def _source_cell(row: dict[str, Any]) -> str:
    """The first path's end point from the true source: mm at the tissue +- sd (px)."""
    mm, px = row.get("source_error_mm"), row.get("source_error_px")
    if mm is None or px is None:
        return "-"
    return f"{_cell(row, 'source_error_mm', '4.1f')} ({px:3.0f})"


def table(rows: list[dict]) -> str:
    """Table I of the paper beside ClearField's, per injection point and mode; `source mm
    (px)`: how far the first path's end point, the planner's estimate of the bleeding
    source, lies from the true injection point, at the tissue (mean +- sd) and in the
    image (mean, px at the trial's resolution)."""
    lines = [f"{'injection':>13} {'mode':>11} {'depth':>6} | {'suctioned %':>15} {'min %':>6} "
             f"{'left %':>6} {'react s':>13} {'execute s':>13} {'penetr. mm':>13} {'max':>5} "
             f"{'reg. err mm':>13} {'source mm (px)':>18} | paper: {'%':>5} {'react':>6} "
             f"{'execute':>7}"]
    for row in rows:
        paper = PAPER_TABLE_I[row["injection"]]
        lines.append(f"{row['injection']:>13} {row['mode']:>11} {row['depth']:>6} | "
                     f"{_cell(row, 'liquid_suctioned_pct', '5.1f'):>15} "
                     f"{row['min_suctioned_pct']:6.2f} "
                     f"{row['liquid_remaining_pct']:6.2f} "
                     f"{_cell(row, 'time_to_react_s', '4.1f'):>13} "
                     f"{_cell(row, 'time_to_execute_s', '4.1f'):>13} "
                     f"{_cell(row, 'max_penetration_mm', '4.1f'):>13} "
                     f"{row['max_penetration_mm_max']:5.2f} "
                     f"{_cell(row, 'registration_error_mm', '4.2f'):>13} "
                     f"{_source_cell(row):>18} | "
                     f"       {paper[0]:5.1f} {paper[1]:6.1f} {paper[2]:7.1f}")
    return "\n".join(lines)
