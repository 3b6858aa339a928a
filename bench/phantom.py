"""What each chosen value of the `paper-phantom` scene does: paper-mode trials at its four
injection points with one value changed at a time (sim/scenes.py `PhantomShape`, the liquid,
the syringe's rate, the arm's lag). docs/simulator.md, "The paper's phantom", gives every
value's source; this measures the ones the paper does not state.

Every trial: paper mode, stereo depth, the registration fixed at the true calibration, the
arm's joints trailing by the lag the Table I run uses, 320x240 (the detector's 160 px grid),
seeds 0..SEEDS-1. `python -m bench phantom` (not part of `all`; about 10 minutes on 2 cores).
"""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from app.lab.suction_bench import BENCH_CONFIG, INJECTIONS
from sim.fluid import FluidParams
from sim.scenes import SCENES, WATER_ON_SILICONE, PhantomShape, Scene, paper_phantom
from sim.trial import Trial

SEEDS = 2
ARM_LAG_S = 0.05  # the Table I run's (docs/results.md, "Table I like for like")
BASE = dataclasses.replace(BENCH_CONFIG, scene="paper-phantom", arm_lag_s=ARM_LAG_S,
                           loop=dataclasses.replace(BENCH_CONFIG.loop, registration="fixed"))
SHAPE = PhantomShape()


def _variants() -> list[tuple[str, Scene | None, dict]]:
    """(label, scene or None for the shipped one, TrialConfig changes)."""
    def shape(**changes) -> Scene:
        return paper_phantom(dataclasses.replace(SHAPE, **changes), name="phantom-variant")

    def liquid(params: FluidParams) -> Scene:
        return dataclasses.replace(paper_phantom(SHAPE, name="phantom-variant"), liquid=params)

    x0, y0, x1, y1 = SHAPE.floor_mm
    return [
        ("as shipped", None, {}),
        ("tilt 1.5 mm", shape(tilt_mm=1.5), {}),
        ("tilt 6 mm", shape(tilt_mm=6.0), {}),
        ("inlets 4 mm from the corner", shape(inlet_mm=4.0), {}),
        ("inlets 14 mm from the corner", shape(inlet_mm=14.0), {}),
        ("floor 8 mm smaller each side", shape(floor_mm=(x0 + 8, y0 + 8, x1 - 8, y1 - 8)), {}),
        ("rim 6 mm", shape(rim_mm=6.0), {}),
        ("blood's viscosity (3.3 mm^2/s)", liquid(FluidParams()), {}),
        ("edge pinned at 4.4 mm (water on silicone)", liquid(WATER_ON_SILICONE), {}),
        ("edge pinned at 2 mm", liquid(dataclasses.replace(WATER_ON_SILICONE, front_mm=2.0)),
         {}),
        ("syringe 1.25 mL/s", None, {"injection_rate_ml_s": 1.25}),
        ("syringe 5 mL/s", None, {"injection_rate_ml_s": 5.0}),
        ("arm lag 0 (kinematic)", None, {"arm_lag_s": 0.0}),
        ("arm lag 25 ms", None, {"arm_lag_s": 0.025}),
        ("arm lag 100 ms", None, {"arm_lag_s": 0.1}),
    ]


def _trial(job: tuple[int, str, int]) -> dict:
    index, injection, seed = job
    label, scene, changes = _variants()[index]
    config = dataclasses.replace(BASE, injection=injection, seed=seed, **changes)
    if scene is not None:
        SCENES[scene.name] = scene  # this worker's own catalogue
        config = dataclasses.replace(config, scene=scene.name)
    with Trial(config) as trial:
        m = trial.run()
    return {"variant": label, "injection": injection, "seed": seed,
            "suctioned_pct": m.liquid_suctioned_pct, "react_s": m.time_to_react_s,
            "execute_s": m.time_to_execute_s, "penetration_mm": m.max_penetration_mm}


def run(out=None, seeds: int = SEEDS) -> dict:
    variants = _variants()
    jobs = [(i, injection, seed) for i in range(len(variants)) for injection in INJECTIONS
            for seed in range(seeds)]
    tic = time.perf_counter()
    with ProcessPoolExecutor(max_workers=min(2, os.cpu_count() or 1)) as pool:
        trials = list(pool.map(_trial, jobs))
    print(f"== paper-phantom: one value changed at a time; paper mode, stereo, registration "
          f"fixed, arm lag {1000 * ARM_LAG_S:g} ms unless changed, {seeds} seeds a point "
          f"({time.perf_counter() - tic:.0f} s)")
    print(f"{'variant':>32} | " + " | ".join(f"{p:>20}" for p in INJECTIONS))
    print(f"{'':>32} | " + " | ".join(f"{'% sucked  exec s':>20}" for _ in INJECTIONS))
    rows = []
    for label, _, _ in variants:
        cells, row = [], {"variant": label}
        for injection in INJECTIONS:
            mine = [t for t in trials if t["variant"] == label and t["injection"] == injection]
            pct = float(np.mean([t["suctioned_pct"] for t in mine]))
            runs = [t["execute_s"] for t in mine if t["execute_s"] is not None]
            execute = float(np.mean(runs)) if runs else None
            row[injection] = {"suctioned_pct": pct, "execute_s": execute}
            cells.append(f"{pct:8.1f} {'-' if execute is None else f'{execute:8.1f}':>8}   ")
        rows.append(row)
        print(f"{label:>32} | " + " | ".join(f"{c:>20}" for c in cells))
    return {"rows": rows, "trials": trials, "seeds": seeds}
