"""Detection quality on the procedural clips: IoU of the pipeline against the
threshold-only baseline, per scene, flow backend and preset (the paper's Fig. 5)."""

from __future__ import annotations

import time

import numpy as np

from app.evaluation import METHODS, score_stream
from core import PipelineConfig
from core.flow import FLOW_BACKENDS
from sim.clips import CLIP_NAMES, ClipSpec, make_clip

SEED = 2  # fixed: the benchmark's clips; tests use other seeds
PRESETS = {"default": PipelineConfig(), "paper": PipelineConfig.paper()}


def evaluate(scenes=CLIP_NAMES, flows=FLOW_BACKENDS, presets=PRESETS, seed: int = SEED) -> list:
    rows = []
    for scene in scenes:
        clip = make_clip(ClipSpec(scene, seed=seed))
        truth = dict(enumerate(clip.masks))
        for flow in flows:
            for preset, base in presets.items():
                config = base.with_flow(flow)
                scores = score_stream(clip.frames, truth, config, METHODS)
                for method in METHODS:
                    values = np.array(list(scores[method].values()))
                    rows.append({"scene": scene, "flow": flow, "preset": preset,
                                 "method": method, "mean_iou": float(values.mean()),
                                 "median_iou": float(np.median(values))})
    return rows


def run() -> dict:
    tic = time.perf_counter()
    rows = evaluate()
    print(f"== detection IoU on the procedural clips (61 frames, 640x480, seed {SEED}), "
          "mean / median over all frames")
    print(f"{'scene':>10} {'flow':>9} {'preset':>8} {'pipeline':>13} {'threshold':>13}")
    index = {(r["scene"], r["flow"], r["preset"], r["method"]): r for r in rows}
    for scene in CLIP_NAMES:
        for flow in FLOW_BACKENDS:
            for preset in PRESETS:
                cells = [index[(scene, flow, preset, m)] for m in METHODS]
                print(f"{scene:>10} {flow:>9} {preset:>8} "
                      + " ".join(f"{c['mean_iou']:6.3f}/{c['median_iou']:.3f}" for c in cells))
    print(f"\n{'all scenes':>10} {'flow':>9} {'preset':>8} {'pipeline':>13} {'threshold':>13}")
    for flow in FLOW_BACKENDS:
        for preset in PRESETS:
            means = [np.mean([r["mean_iou"] for r in rows if r["flow"] == flow
                              and r["preset"] == preset and r["method"] == m]) for m in METHODS]
            print(f"{'':>10} {flow:>9} {preset:>8} " + " ".join(f"{m:13.3f}" for m in means))
    print(f"({time.perf_counter() - tic:.0f} s)")
    return {"seed": SEED, "rows": rows}
