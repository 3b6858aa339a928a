"""Issue-level check: on the procedural clips (stains, flicker, a twinkling clamp, sensor
noise, texture moving with the flow; a renderer of their own, not the benchmark's) the
default pipeline (learned evidence, never trained on sim.clips) reaches a mean IoU of 0.5,
its filter helps on the mean and costs at most a hair in any clip, and it beats the paper's
threshold evidence; that threshold is itself lifted by the filter; the paper's settings with
classical flow stay far below.
Seed 9 was used neither for choosing the defaults (seed 5) nor by the benchmark (seed 2)."""

import numpy as np
import pytest

from app.lab.evaluation import ALL_METHODS, score_stream
from core import PipelineConfig
from sim.clips import CLIP_NAMES, ClipSpec, make_clip


@pytest.fixture(scope="module")
def scores():
    out = {}
    for scene in CLIP_NAMES:
        clip = make_clip(ClipSpec(scene, seed=9))
        truth = dict(enumerate(clip.masks))
        for preset, config in (("default", PipelineConfig()), ("paper", PipelineConfig.paper()),
                               ("threshold", PipelineConfig(observation="threshold"))):
            result = score_stream(clip.frames, truth, config, ALL_METHODS)
            out[scene, preset] = {m: float(np.mean(list(v.values()))) for m, v in result.items()}
    return out


def mean(scores, preset, method="pipeline"):
    return np.mean([scores[s, preset][method] for s in CLIP_NAMES])


@pytest.mark.slow
def test_default_reaches_half_iou_and_its_filter_helps_in_every_clip(scores):
    # Measured: 0.774, its evidence (q > 0.5) alone 0.723 (the issue 13 weights: 0.707 and
    # 0.666); the paper's |flow| > gamma_o on the same flow, 0.362.
    assert mean(scores, "default") >= 0.5, scores
    assert mean(scores, "default") > mean(scores, "default", "evidence") + 0.02, scores
    # Per clip the filter helps or costs at most a hair: the weights trained with real
    # footage too (issue 19) are sharper frame by frame, and on `branching` q > 0.5 alone
    # scores 0.824 against the filter's 0.822 (the filter gains 0.006-0.08 elsewhere).
    for scene in CLIP_NAMES:
        assert scores[scene, "default"]["pipeline"] > \
            scores[scene, "default"]["evidence"] - 0.01, scene


@pytest.mark.slow
def test_the_filter_lifts_the_papers_threshold_evidence(scores):
    # Measured: 0.651 against its evidence's 0.396 and the raw |flow| > gamma_o's 0.362.
    assert mean(scores, "threshold") > mean(scores, "threshold", "evidence") + 0.1, scores
    # ... and so the paper's own baseline, |flow| > gamma_o with nothing after it.
    assert mean(scores, "threshold") > mean(scores, "threshold", "threshold") + 0.1, scores


@pytest.mark.slow
def test_paper_settings_with_classical_flow_stay_below_half(scores):
    assert mean(scores, "paper") < 0.5


@pytest.mark.slow
def test_learned_evidence_beats_the_threshold_on_the_clips(scores):
    # Measured: 0.764 against 0.649 (the issue 13 weights: 0.707).
    assert mean(scores, "default") > mean(scores, "threshold") + 0.03, scores
