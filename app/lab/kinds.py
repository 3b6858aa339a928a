"""The kinds of task the lab runs, each with the benchmark that owns it: "suction" (a
closed-loop or paper trial, app.lab.suction_bench) and "detect" (a detection stream scored
against its truth, app.lab.detect_bench). `build` turns a task's parameters into its
configuration and `run_task` runs it; the executor (app.lab.executor) only calls them."""

from __future__ import annotations

from typing import Any

from app.lab.detect_bench import detect_config, run_detect_task
from app.lab.executor import Task
from app.lab.params import SpecError
from app.lab.suction_bench import run_suction_task, suction_config

__all__ = ["KINDS", "build", "run_task"]

_BUILD = {"suction": suction_config, "detect": detect_config}
_RUN = {"suction": run_suction_task, "detect": run_detect_task}
KINDS: tuple[str, ...] = tuple(_BUILD)


def build(kind: str, params: dict[str, Any], seed: int):
    """The task's configuration: (TrialConfig,) for suction, (scene, frames, PipelineConfig)
    for detection; SpecError for a name or value that does not fit."""
    if kind not in _BUILD:
        raise SpecError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    return _BUILD[kind](params, seed)


def run_task(task: Task) -> dict:
    """A task's metrics, run in this process (on a worker, by the executor)."""
    return _RUN[task.kind](task)
