"""Detection quality on the six still simulated scenes (the paper's Fig. 5) and the eight
motion scenes (a moving scope, foreign instruments, smoke, fog), every flow backend,
ClearField's defaults and the paper's settings; the same code as `clearfield bench detect`.
With the defaults, DIS also runs with the paper's threshold evidence beside the learned
observation model, side by side."""

from __future__ import annotations

from pathlib import Path

from app.lab.detect_bench import box_plot, run_detection_benchmark, table
from core import PipelineConfig
from core.flow import FLOW_BACKENDS
from sim.scenes import DETECTION_SCENES
from sim.scope import MOTION_SCENES


def run(out: Path = Path("bench-out")) -> dict:
    results = {}
    for preset, config in (("default", PipelineConfig()), ("paper", PipelineConfig.paper())):
        result = run_detection_benchmark(list(FLOW_BACKENDS), config,
                                         observations=(config.observation,))
        if preset == "default":
            other = "threshold" if config.observation == "learned" else "learned"
            side = run_detection_benchmark(["dis"], config, observations=(other,))
            result["rows"] += side["rows"]
            result["per_frame"].update(side["per_frame"])
            result["seconds"] += side["seconds"]
        print(f"== detection IoU, preset {preset}: {len(DETECTION_SCENES)} still and "
              f"{len(MOTION_SCENES)} motion scenes x {result['frames']} frames at 640x480, "
              f"mean / median over frames ({result['seconds']:.0f} s)")
        print(table(result["rows"]))
        box_plot(result, out / f"detect-{preset}.png")
        print(f"box plot: {out / f'detect-{preset}.png'}\n")
        results[preset] = {"rows": result["rows"], "seeds": result["seeds"]}
    return results
