"""How each of the default config's departures from the paper changes detection, one at a
time: first on the procedural clips the first departures were chosen on (sim.clips, seed
5), then on the benchmark's still scenes and its motion scenes (app.lab.detect_bench:
a moving scope, foreign instruments, smoke, fog), then, where ../shared/data/real/ is
there, on real footage: the share of the frame flagged on the clips without flowing blood
(their first REAL_FLAG_FRAMES frames, as `bench real` counts it) and the mean IoU of the
composites (app.lab.composite_bench)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from app.lab.composite_bench import composite_clip, read_frames, score_composite, unscored
from app.lab.detect_bench import ALL_SCENES, BENCH_FRAMES, scene_frames
from app.lab.evaluation import score_stream
from app.lab.real_bench import NO_FLOWING_BLOOD, SHARED_REAL, find_clips
from core import Pipeline, PipelineConfig
from core.hmm import HMMParams
from sim.clips import CLIP_NAMES, ClipSpec, make_clip
from sim.scenes import DETECTION_SCENES
from sim.scope import MOTION_SCENES

SEED = 5  # the clips the first defaults were chosen on
REAL_FLAG_FRAMES = 400  # frames of each, at most 640 px wide (read_frames)


def steps() -> list[tuple[str, PipelineConfig]]:
    """The paper's config, then each departure added in turn, ending at the default."""
    paper, default = PipelineConfig.paper(), PipelineConfig()
    out = [("paper settings", paper)]

    def add(label: str, **change) -> None:
        out.append((label, dataclasses.replace(out[-1][1], **change)))

    add("+ DIS at the working resolution", flow_params=default.flow_params)
    add(f"+ gamma_o {default.hmm.gamma_o:g}", hmm=HMMParams(gamma_o=default.hmm.gamma_o))
    add(f"+ texture gate {default.min_texture:g}", min_texture=default.min_texture)
    add(f"+ grid {default.work_width} px wide", work_width=default.work_width, flow_scale=None)
    add("+ tissue motion taken out", motion=default.motion)
    add("+ instruments found in the image",
        instruments=dataclasses.replace(default.instruments, smear_px=0))
    if default.observation != "threshold":
        add(f"+ {default.observation} evidence", observation=default.observation,
            observation_params=default.observation_params)
    add("+ flow beside moving instruments checked", instruments=default.instruments)
    add("+ the scope's black frame: beside it unobserved, in it no blood, as the view moves",
        border=default.border)
    assert out[-1][1] == default, "the steps must end at the default config"
    return out


def _mean_iou(streams: list[tuple[list, dict]], config: PipelineConfig) -> dict[str, float]:
    means = {"pipeline": [], "threshold": []}
    for frames, truth in streams:
        scores = score_stream(frames, truth, config)
        for method, values in scores.items():
            means[method].append(float(np.mean(list(values.values()))))
    return {m: float(np.mean(v)) for m, v in means.items()}


def _real(config: PipelineConfig, negatives: dict[str, list], composites: list) -> dict:
    """Mean share flagged per clip without flowing blood, and the composites' mean IoU."""
    flagged = {}
    for name, frames in negatives.items():
        pipeline = Pipeline(config)
        flagged[name] = float(np.mean([pipeline.step(f).mask.mean() for f in frames]))
    ious = [score_composite(c, config)["composite_iou"] for c in composites]
    return {"flagged": flagged, "composite_iou": float(np.mean(ious)) if ious else None}


def run(out=None) -> dict:
    tic = time.perf_counter()
    clips_real = find_clips([SHARED_REAL]) if SHARED_REAL.is_dir() else []
    negatives = {p.name: read_frames(p, REAL_FLAG_FRAMES)[0] for p in clips_real
                 if p.name in NO_FLOWING_BLOOD}
    composites = [c for c in (composite_clip(p)[0] for p in clips_real) if unscored(c) is None]
    clips = [make_clip(ClipSpec(name, seed=SEED)) for name in CLIP_NAMES]
    clip_streams = [(list(c.frames), dict(enumerate(c.masks))) for c in clips]
    scenes = {name: scene_frames(name, BENCH_FRAMES) for name in ALL_SCENES}
    groups = {"clips": clip_streams,
              "still": [scenes[n] for n in DETECTION_SCENES],
              "motion": [scenes[n] for n in MOTION_SCENES]}
    print(f"== the defaults' departures from the paper, one at a time: mean IoU, pipeline / "
          f"threshold-only, over the {len(clips)} procedural clips (seed {SEED}), the "
          f"{len(DETECTION_SCENES)} still scenes and the {len(MOTION_SCENES)} motion scenes "
          f"of the detection benchmark ({BENCH_FRAMES} frames each, 640x480, DIS)")
    if negatives:
        print(f"   real: % of the frame flagged on the clips without flowing blood (first "
              f"{REAL_FLAG_FRAMES} frames), mean IoU of the {len(composites)} composites")
    print(f"{'step':>42} {'clips':>13} {'still scenes':>13} {'motion scenes':>14}"
          + "".join(f" {NO_FLOWING_BLOOD[n]:>9}" for n in negatives)
          + (f" {'composites':>10}" if composites else ""))
    rows = []
    for label, config in steps():
        row = {"step": label}
        for group, streams in groups.items():
            row[group] = _mean_iou(streams, config)
        if negatives or composites:
            row["real"] = _real(config, negatives, composites)
        rows.append(row)
        real = row.get("real")
        print(f"{label:>42} " + " ".join(
            f"{row[g]['pipeline']:6.3f}/{row[g]['threshold']:.3f}" for g in groups)
            + ("" if real is None else
               "".join(f" {100 * real['flagged'][n]:8.2f}%" for n in negatives)
               + (f" {real['composite_iou']:10.3f}" if composites else "")), flush=True)
    print(f"({time.perf_counter() - tic:.0f} s)")
    return {"seed": SEED, "rows": rows}
