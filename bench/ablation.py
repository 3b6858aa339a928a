"""How each of the default config's departures from the paper changes detection, one at a
time, on the procedural clips the defaults were chosen on (sim.clips, seed 5)."""

from __future__ import annotations

import dataclasses

import numpy as np

from app.lab.evaluation import score_stream
from core import PipelineConfig
from core.hmm import HMMParams
from sim.clips import CLIP_NAMES, ClipSpec, make_clip

SEED = 5  # the clips the defaults were chosen on


def steps() -> list[tuple[str, PipelineConfig]]:
    """The paper's config, then each departure added in turn, ending at the default."""
    paper, default = PipelineConfig.paper(), PipelineConfig()
    dis_at_working = dataclasses.replace(paper, flow_params=default.flow_params)
    low_threshold = dataclasses.replace(dis_at_working, hmm=HMMParams(gamma_o=default.hmm.gamma_o))
    gated = dataclasses.replace(low_threshold, min_texture=default.min_texture)
    assert gated == default, "the steps must end at the default config"
    return [("paper settings", paper),
            ("+ DIS at the working resolution", dis_at_working),
            (f"+ gamma_o {default.hmm.gamma_o:g}", low_threshold),
            (f"+ texture gate {default.min_texture:g}", gated)]


def run(out=None) -> dict:
    clips = [make_clip(ClipSpec(name, seed=SEED)) for name in CLIP_NAMES]
    print(f"== the defaults' departures from the paper, one at a time: mean IoU over the "
          f"{len(clips)} procedural clips (seed {SEED}), pipeline / threshold-only")
    rows = []
    for label, config in steps():
        means = {"pipeline": [], "threshold": []}
        for clip in clips:
            scores = score_stream(clip.frames, dict(enumerate(clip.masks)), config)
            for method, values in scores.items():
                means[method].append(float(np.mean(list(values.values()))))
        row = {"step": label, **{m: float(np.mean(v)) for m, v in means.items()}}
        rows.append(row)
        print(f"{label:>34}: {row['pipeline']:.3f} / {row['threshold']:.3f}")
    return {"seed": SEED, "rows": rows}
