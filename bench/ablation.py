"""How each of the default config's departures from the paper changes detection, one at a
time: first on the procedural clips the first departures were chosen on (sim.clips, seed
5), then on the benchmark's still scenes and its motion scenes (app.lab.detect_bench:
a moving scope, foreign instruments, smoke, fog)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from app.lab.detect_bench import ALL_SCENES, BENCH_FRAMES, scene_frames
from app.lab.evaluation import score_stream
from core import PipelineConfig
from core.hmm import HMMParams
from sim.clips import CLIP_NAMES, ClipSpec, make_clip
from sim.scenes import DETECTION_SCENES
from sim.scope import MOTION_SCENES

SEED = 5  # the clips the first defaults were chosen on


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
    add("+ instruments found in the image", instruments=default.instruments)
    if default.observation != "threshold":
        add(f"+ {default.observation} evidence", observation=default.observation,
            observation_params=default.observation_params)
    assert out[-1][1] == default, "the steps must end at the default config"
    return out


def _mean_iou(streams: list[tuple[list, dict]], config: PipelineConfig) -> dict[str, float]:
    means = {"pipeline": [], "threshold": []}
    for frames, truth in streams:
        scores = score_stream(frames, truth, config)
        for method, values in scores.items():
            means[method].append(float(np.mean(list(values.values()))))
    return {m: float(np.mean(v)) for m, v in means.items()}


def run(out=None) -> dict:
    tic = time.perf_counter()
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
    print(f"{'step':>36} {'clips':>13} {'still scenes':>13} {'motion scenes':>14}")
    rows = []
    for label, config in steps():
        row = {"step": label}
        for group, streams in groups.items():
            row[group] = _mean_iou(streams, config)
        rows.append(row)
        print(f"{label:>36} " + " ".join(
            f"{row[g]['pipeline']:6.3f}/{row[g]['threshold']:.3f}" for g in groups))
    print(f"({time.perf_counter() - tic:.0f} s)")
    return {"seed": SEED, "rows": rows}
