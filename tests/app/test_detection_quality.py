"""Issue-level check: on the procedural clips (stains, flicker, a twinkling clamp, sensor
noise, texture moving with the flow) the default pipeline reaches a mean IoU of 0.5 and
beats the threshold-only baseline; the paper's settings with classical flow do not; the
learned observation model (core.observation) as the HMM's evidence does better still.
Seed 9 was used neither for choosing the defaults (seed 5) nor by the benchmark (seed 2)."""

import numpy as np
import pytest

from app.lab.evaluation import score_stream
from core import PipelineConfig
from sim.clips import CLIP_NAMES, ClipSpec, make_clip


@pytest.fixture(scope="module")
def scores():
    out = {}
    for scene in CLIP_NAMES:
        clip = make_clip(ClipSpec(scene, seed=9))
        truth = dict(enumerate(clip.masks))
        for preset, config in (("default", PipelineConfig()), ("paper", PipelineConfig.paper()),
                               ("learned", PipelineConfig(observation="learned"))):
            result = score_stream(clip.frames, truth, config)
            out[scene, preset] = {m: float(np.mean(list(v.values()))) for m, v in result.items()}
    return out


@pytest.mark.slow
def test_default_reaches_half_iou_and_beats_threshold(scores):
    pipeline = np.mean([scores[s, "default"]["pipeline"] for s in CLIP_NAMES])
    threshold = np.mean([scores[s, "default"]["threshold"] for s in CLIP_NAMES])
    assert pipeline >= 0.5, scores
    assert pipeline > threshold + 0.1, scores
    for scene in CLIP_NAMES:  # the temporal filter helps in every scene
        assert scores[scene, "default"]["pipeline"] > scores[scene, "default"]["threshold"]


@pytest.mark.slow
def test_paper_settings_with_classical_flow_stay_below_half(scores):
    assert np.mean([scores[s, "paper"]["pipeline"] for s in CLIP_NAMES]) < 0.5


@pytest.mark.slow
def test_learned_evidence_beats_the_threshold_on_the_clips(scores):
    # Seed 9, measured: 0.744 against 0.609 (the observation model never saw sim.clips).
    learned = np.mean([scores[s, "learned"]["pipeline"] for s in CLIP_NAMES])
    default = np.mean([scores[s, "default"]["pipeline"] for s in CLIP_NAMES])
    assert learned > default + 0.05, scores
