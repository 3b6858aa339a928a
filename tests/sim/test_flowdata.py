"""Tests for sim.flowdata: the learned flow's training triplets and their ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sim.flowdata import FlowDataGenerator


@pytest.fixture(scope="module")
def samples() -> list:
    gen = FlowDataGenerator(seed=5, height=64, width=96, bank=2)
    return [gen.sample() for _ in range(40)]


def test_shapes_and_types(samples: list) -> None:
    for s in samples:
        assert s.frames.shape == (3, 64, 96) and s.frames.dtype == np.uint8
        assert s.flow.shape == (64, 96, 2) and s.flow.dtype == np.float32
        assert s.blood.shape == s.tool.shape == (64, 96) and s.blood.dtype == bool
        assert np.isfinite(s.flow).all()
        assert not (s.blood & s.tool).any()


def test_deterministic_and_streams_apart() -> None:
    a = FlowDataGenerator(seed=1, height=48, width=64, bank=1).sample()
    b = FlowDataGenerator(seed=1, height=48, width=64, bank=1).sample()
    c = FlowDataGenerator(seed=1, stream="validation", height=48, width=64, bank=1).sample()
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.flow, b.flow)
    assert not np.array_equal(a.frames, c.frames)


def test_the_mix_has_still_and_moving_scenes_blood_and_tools(samples: list) -> None:
    still = [s for s in samples if not (s.blood | s.tool).all()
             and np.abs(s.flow[~(s.blood | s.tool)]).max() == 0]
    assert 3 <= len(still) < len(samples) - 10  # still tissue (as in the benchmark) and not
    assert sum(s.blood.any() for s in samples) > 15
    assert sum(s.tool.any() for s in samples) > 10
    speed = np.concatenate([np.hypot(*s.flow.reshape(-1, 2).T) for s in samples])
    assert np.percentile(speed, 99) > 4.0  # some large motion, too


def test_true_flow_agrees_with_a_classical_estimate(samples: list) -> None:
    """On moving tissue, Farneback's flow from frame 1 to 2 is close to the ground truth: the
    truth is the motion the images show (noise, flicker, highlights, the vignette fixed to
    the scope and occlusions keep it from matching everywhere)."""
    agree = moving = 0
    for s in samples:
        tissue = ~(s.blood | s.tool)
        tissue[:10], tissue[-10:], tissue[:, :10], tissue[:, -10:] = False, False, False, False
        speed = np.median(np.hypot(*s.flow[tissue].T)) if tissue.any() else 0.0
        if not 1.0 <= speed <= 6.0:
            continue
        moving += 1
        est = cv2.calcOpticalFlowFarneback(s.frames[1], s.frames[2], None, 0.5, 3, 15, 3, 5,
                                           1.2, 0)
        agree += np.median(np.hypot(*(est - s.flow)[tissue].T)) < 0.6 * speed
    assert moving >= 5 and agree >= 0.7 * moving


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="stream"):
        FlowDataGenerator(stream="benchmark")
    with pytest.raises(ValueError, match="32x32"):
        FlowDataGenerator(height=16)
