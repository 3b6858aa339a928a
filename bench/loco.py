"""The observation model trained with real footage, judged leave-one-clip-out on the clips in
../shared/data/real/ (app.lab.observation_loco), beside the default configuration's figures
on the same clips. Skipped, with a line saying so, where that folder is missing."""

from __future__ import annotations

import json
from pathlib import Path

from app.lab.observation_loco import run_leave_one_clip_out, table
from app.lab.real_bench import SHARED_REAL, find_clips
from core.observation import SHIPPED_OBSERVATION


def run(out: Path = Path("bench-out"), clips: Path = SHARED_REAL) -> dict:
    if not clips.is_dir():
        print(f"== leave-one-clip-out: skipped, no clips at {clips}")
        return {"skipped": f"no clips at {clips}"}
    # The shipped weights' settings (core/weights/observation.json: hidden units, steps).
    meta = json.loads(SHIPPED_OBSERVATION.with_suffix(".json").read_text())
    result = run_leave_one_clip_out(find_clips([clips]), weights_dir=out / "loco",
                                    hidden=meta["hidden"], iterations=meta["iterations"],
                                    on_step=lambda line: print(f"   {line}", flush=True))
    print(f"== the observation model trained with real footage, leave-one-clip-out "
          f"({clips}, {result['seconds']:.0f} s)")
    print(table(result))
    return result
