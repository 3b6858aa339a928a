"""End-point error of every flow backend (`python -m bench.flow_epe`).

Three test sets, none of them seen in training:

- held-out triplets of sim.flowdata (its "test" stream, seed 0) at 160x120: moving and
  deforming tissue, blood, instruments, flying objects;
- the simulated field (sim.field) on the six detection scenes at seeds 7000+ (the
  benchmark uses 1000-1005), frames 10-39 of each, at the pipeline's working resolution
  (640x480 input, flow at 160x120, the truth area-averaged and scaled by 1/4): still
  tissue, flowing blood;
- the four FlyingChairs pairs of ../shared/flow-samples (512x384, skipped when missing);
  the CNN gets (img0, img0, img1), a stream's first triplet.

Every backend runs with the parameters the pipeline gives it (PipelineConfig().with_flow),
on the chairs with its own defaults as well (the figures the samples' README quotes).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from bench.machine import describe
from core import PipelineConfig
from core.flow import FLOW_BACKENDS, LucasKanadeFlow, LucasKanadeParams, flow_magnitude, make_flow
from sim.field import SurgicalField
from sim.flowdata import FlowDataGenerator
from sim.scenes import DETECTION_SCENES

SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "flow-samples"
CHAIRS = ("0000000", "0000002", "0000004", "0000006")
FIELD_SEED0 = 7000  # not a benchmark seed (app.lab.detect_bench.BENCH_SEEDS: 1000-1005)


def _pipeline_estimator(name: str):
    return make_flow(name, PipelineConfig().with_flow(name).flow_params)


def _flow(est, frames: list[np.ndarray]) -> np.ndarray:
    """The estimator's flow from frames[-2] to frames[-1], given three frames."""
    return est.estimate(frames[-est.num_frames:])


def flowdata_epe(names, samples: int = 200) -> dict:
    gen = FlowDataGenerator(seed=0, stream="test", height=120, width=160)
    data = [gen.sample() for _ in range(samples)]
    out = {}
    for name in names:
        est = _pipeline_estimator(name)
        sums = {"all": [], "blood": [], "tools": [], "still tissue": [], "zero flow": []}
        for s in data:
            err = flow_magnitude(_flow(est, list(s.frames)) - s.flow)
            sums["all"].append(err.mean())
            if s.blood.any():
                sums["blood"].append(err[s.blood].mean())
            if s.tool.any():
                sums["tools"].append(err[s.tool].mean())
            tissue = ~(s.blood | s.tool)
            if tissue.any() and np.abs(s.flow[tissue]).max() == 0:
                sums["still tissue"].append(err[tissue].mean())
            sums["zero flow"].append(flow_magnitude(s.flow).mean())
        out[name] = {k: float(np.mean(v)) for k, v in sums.items()}
    return out


def field_epe(names, frames: range = range(10, 40)) -> dict:
    """EPE at 160x120 on the simulated field; blood pixels: those mostly covered by blood."""
    per = {n: {"all": [], "blood": []} for n in names}
    zero = {"all": [], "blood": []}
    estimators = {n: _pipeline_estimator(n) for n in names}
    for i, scene in enumerate(DETECTION_SCENES):
        field = SurgicalField(scene, seed=FIELD_SEED0 + i)
        grays, truths = [], []
        for _ in range(frames.stop):
            frame = field.next_frame()
            gray = cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY)
            grays.append(cv2.resize(gray, (160, 120), interpolation=cv2.INTER_AREA))
            truths.append((cv2.resize(frame.flow_px, (160, 120), interpolation=cv2.INTER_AREA)
                           * 0.25, cv2.resize(frame.mask.astype(np.float32), (160, 120),
                                              interpolation=cv2.INTER_AREA) > 0.5))
        for t in frames:
            gt, blood = truths[t]  # truth of frame t: the motion from t-1 to t
            # Endoscope.render's flow is the blood surface's velocity in frame t; the flow
            # from t-1 to t is the same velocity (it changes slowly).
            zero["all"].append(flow_magnitude(gt).mean())
            if blood.any():
                zero["blood"].append(flow_magnitude(gt)[blood].mean())
            for name, est in estimators.items():
                err = flow_magnitude(_flow(est, grays[t - 2:t + 1]) - gt)
                per[name]["all"].append(err.mean())
                if blood.any():
                    per[name]["blood"].append(err[blood].mean())
    out = {n: {k: float(np.mean(v)) for k, v in d.items()} for n, d in per.items()}
    out["zero flow"] = {k: float(np.mean(v)) for k, v in zero.items()}
    return out


def chairs_epe(names) -> dict | None:
    if not SAMPLES.is_dir():
        return None
    pairs = []
    for n in CHAIRS:
        a = cv2.imread(str(SAMPLES / f"chairs-{n}-img0.png"), cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(str(SAMPLES / f"chairs-{n}-img1.png"), cv2.IMREAD_GRAYSCALE)
        with np.load(SAMPLES / f"chairs-{n}-flow.npz") as data:
            pairs.append((a, b, data["flow"]))
    own = {"lk": lambda: LucasKanadeFlow(LucasKanadeParams(levels=5))}  # as in test_flow
    out = {}
    for name in names:
        for label, make in (("pipeline parameters", lambda n=name: _pipeline_estimator(n)),
                            ("own defaults", own.get(name, lambda n=name: make_flow(n)))):
            est = make()
            errs = [flow_magnitude(_flow(est, [a, a, b]) - gt).mean() for a, b, gt in pairs]
            out.setdefault(name, {})[label] = float(np.mean(errs))
    out["zero flow"] = {"own defaults": float(np.mean([flow_magnitude(gt).mean()
                                                       for *_, gt in pairs]))}
    return out


def _print(title: str, table: dict, columns: list[str]) -> None:
    print(title)
    print(f"{'backend':>10} " + " ".join(f"{c:>20}" for c in columns))
    for name, row in table.items():
        print(f"{name:>10} " + " ".join(f"{row[c]:20.3f}" if c in row else f"{'-':>20}"
                                        for c in columns))
    print()


def run(out: Path = Path("bench-out")) -> dict:
    names = list(FLOW_BACKENDS)
    tic = time.perf_counter()
    results = {"flowdata": flowdata_epe(names), "field": field_epe(names),
               "chairs": chairs_epe(names)}
    _print("== EPE px, held-out sim.flowdata triplets (test stream), 200 at 160x120",
           results["flowdata"], ["all", "blood", "tools", "still tissue", "zero flow"])
    _print("== EPE px, simulated field, 6 detection scenes at seeds 7000-7005, frames 10-39, "
           "at 160x120 (640x480 input)", results["field"], ["all", "blood"])
    if results["chairs"] is None:
        print(f"FlyingChairs samples not found at {SAMPLES}: skipped\n")
    else:
        _print("== EPE px, the four FlyingChairs pairs at 512x384", results["chairs"],
               ["pipeline parameters", "own defaults"])
    results["seconds"] = time.perf_counter() - tic
    out.mkdir(parents=True, exist_ok=True)
    (out / "flow_epe.json").write_text(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    print(f"machine: {describe()}\n")
    run(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("bench-out"))
