"""`python -m bench [NAME|all]`: ClearField's benchmark tables.

speed  - ms per frame per stage and for Pipeline.step at 640x480, 1280x720 and
         1920x1080, every flow backend and the paper's preset, a moving scope at 1080p;
         the planner alone on large regions; peak RSS of a 640x480 stream.
sim    - ms per fluid step and per 640x480 render of the simulated field, per scene.
detect - mean and median IoU per scene, backend and preset, pipeline against its
         unfiltered baseline, on the six still and the eight motion scenes; box plots.
ablation - the default config's departures from the paper, one at a time (the clips of
         seed 5, the still scenes, the motion scenes).
suction- the paper's Table I: ten suction trials at each of the cavity's injection points.
flow_epe - end-point error of every flow backend: held-out generated triplets, the
         simulated field, the four FlyingChairs pairs in ../shared/flow-samples/.
serve  - the supervision app under load: 10 dashboard clients (one slow) and a browser;
         control-loop lateness, frames/s and latency per client, proposal-to-browser time.
faults - issue 12's fault figures: aborts with the store locked and under 50 readers, a
         killed engine, oversized bodies, an idle-connection flood, bad databases,
         schemathesis.
soak   - 10 minutes of real-time closed-loop trials under 10 dashboard clients; memory
         and latency in the first and the last minute.
sweep  - bench suction --trials 10 on the sweep machinery (Ray), 1 worker then 2: the
         speed-up and whether both give the same figures per seed.
real   - the default detector and an advisory session over the real clips in
         ../shared/data/real/ (skipped without them): share of the frame flagged, frames
         with a path ready, proposals and the time to the first; contact sheets.
loco   - the observation model trained with the real clips' composites and their frames
         without flowing blood, one model per clip left out, scored on it (skipped
         without the clips).
suction_diagnosis - paper-mode trials with one change at a time (not part of all).
phantom - the paper-phantom scene's chosen values, one changed at a time (not part of all).
Results also go to bench-out/<name>.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bench import (
    ablation,
    detect,
    faults,
    flow_epe,
    loco,
    phantom,
    real,
    serve,
    sim,
    soak,
    speed,
    suction,
    suction_diagnosis,
    sweep,
)
from bench.machine import describe


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("which", nargs="?", default="all",
                        choices=("speed", "sim", "detect", "ablation", "flow_epe", "suction",
                                 "serve", "faults", "soak", "sweep", "real", "loco",
                                 "suction_diagnosis", "phantom",
                                 "all"))
    parser.add_argument("--out", type=Path, default=Path("bench-out"))
    args = parser.parse_args()
    print(f"machine: {describe()}\n")
    args.out.mkdir(parents=True, exist_ok=True)
    for name, module in (("speed", speed), ("sim", sim), ("detect", detect),
                         ("ablation", ablation), ("flow_epe", flow_epe), ("suction", suction),
                         ("serve", serve), ("faults", faults), ("soak", soak),
                         ("sweep", sweep), ("real", real), ("loco", loco)):
        if args.which in (name, "all"):
            results = module.run(args.out)
            (args.out / f"{name}.json").write_text(json.dumps(results, indent=1))
            print()
    for name, module in (("suction_diagnosis", suction_diagnosis), ("phantom", phantom)):
        if args.which == name:
            results = module.run(args.out)
            (args.out / f"{name}.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
