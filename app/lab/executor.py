"""The lab's executor: tasks (a kind, dotted parameters, a seed) run on Ray, each by the
function its caller names, results handed back as they finish. It knows no benchmark:
`app.lab.kinds` says what a kind runs. Ray is imported here only (`pip install
clearfield[sweep]`)."""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.io.progress import Progress

__all__ = ["Task", "execute", "guarded"]


@dataclass(frozen=True)
class Task:
    """One point of the grid at one seed."""

    kind: str
    params: dict[str, Any]  # dotted name -> value, the grid's and the fixed ones
    seed: int

    @property
    def key(self) -> str:
        """The config hash: kind, parameters and seed, canonically."""
        text = json.dumps({"kind": self.kind, "params": self.params, "seed": self.seed},
                          sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def guarded(run: Callable[[Task], dict], task: Task) -> dict:
    """`run(task)` in this process: {"status", "metrics" | "error", "seconds"}."""
    tic = time.perf_counter()
    try:
        metrics = run(task)
    except Exception as error:  # noqa: BLE001 - a failed point is a result, not the sweep's end
        return {"status": "failed", "error": f"{type(error).__name__}: {error}",
                "seconds": time.perf_counter() - tic}
    return {"status": "ok", "metrics": metrics, "seconds": time.perf_counter() - tic}


def execute(tasks: Sequence[Task], on_result: Callable[[Task, dict], None],
            run: Callable[[Task], dict], *, workers: int | None = None,
            address: str | None = None, progress: Progress | None = None) -> None:
    """Run each task as `run(task)` (its metrics) on Ray, calling on_result(task, outcome)
    in this process as each one finishes; `run` is a module-level function the workers
    import. A local Ray of `workers` CPUs is started and stopped here unless `address`
    names a running cluster; at most `workers` tasks run at once either way."""
    import ray

    if not tasks:
        return
    started = not ray.is_initialized()
    if started:
        # The driver's own environment reaches the workers: this checkout on sys.path.
        root = str(Path(__file__).resolve().parents[2])
        env = {"env_vars": {"PYTHONPATH": os.pathsep.join(
            p for p in (root, os.environ.get("PYTHONPATH")) if p)}}
        # "local": a Ray of this command's own, even where another runs on the machine.
        kwargs = {"address": address or "local", "runtime_env": env,
                  "include_dashboard": False, "logging_level": "ERROR", "log_to_driver": False}
        if address is None:
            kwargs["num_cpus"] = workers or os.cpu_count() or 1
        ray.init(**kwargs)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(guarded)
        limit = workers or int(ray.cluster_resources().get("CPU", 1))
        waiting, running, tic = list(tasks), {}, time.perf_counter()
        done = failed = 0

        def fill() -> None:
            while waiting and len(running) < limit:
                task = waiting.pop(0)
                running[remote.remote(run, task)] = task

        fill()
        while running:
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                task = running.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception as error:  # noqa: BLE001 - the worker itself died
                    outcome = {"status": "failed", "error": f"{type(error).__name__}: {error}"}
                on_result(task, outcome)
                done += 1
                failed += outcome["status"] == "failed"
                fill()
                if progress is not None:
                    rate = done / max(time.perf_counter() - tic, 1e-9)
                    left = (len(waiting) + len(running)) / rate
                    progress.label = (f"sweep ({len(running)} running, {failed} failed, "
                                      f"~{left / 60:.0f} min left)")
                    progress.advance()
    finally:
        if started:
            ray.shutdown()
