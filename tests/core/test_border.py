import dataclasses

import cv2
import numpy as np
import pytest

from core import Pipeline, PipelineConfig, iou
from core.border import BorderParams, border_margin, scope_border
from tests.core.test_pipeline import panned
from tests.mocks.world import H, W, growing_stream

TISSUE = (60, 70, 160)


def letterboxed(shape=(60, 90), bar=12, level=10):
    frame = np.full((*shape, 3), TISSUE, np.uint8)
    frame[:, :bar] = level
    frame[:, -bar:] = level
    return frame


def test_the_letterbox_is_the_border_and_the_lit_picture_is_not():
    frame = letterboxed()
    border = scope_border(frame)
    assert border[:, :12].all() and border[:, -12:].all()
    assert not border[:, 12:-12].any()
    margin = border_margin(border, BorderParams(margin_px=4))
    assert margin[:, 12:16].all() and margin[:, -16:-12].all()
    assert not (margin & border).any() and not margin[:, 17:-17].any()


def test_dark_tissue_inside_the_picture_and_small_dark_specks_at_its_edge_are_not():
    frame = np.full((60, 90, 3), TISSUE, np.uint8)
    frame[20:40, 30:60] = 8  # a dark pool in the middle: not touching the edge
    frame[0:3, 40:43] = 8  # a crevice at the edge, 9 px of 5400: under min_area's 1 %
    assert not scope_border(frame).any()
    # Red blood in shadow is not black: its red channel is above max_value.
    frame = letterboxed()
    frame[:, 12:20] = (10, 10, 40)
    assert not scope_border(frame)[:, 12:20].any()


def test_disabled_or_bad_input():
    assert not scope_border(letterboxed(), BorderParams(enabled=False)).any()
    with pytest.raises(ValueError, match="uint8 BGR"):
        scope_border(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="max_value"):
        BorderParams(max_value=300)
    with pytest.raises(ValueError, match="margin_px"):
        BorderParams(margin_px=-1)
    with pytest.raises(ValueError, match="min_area"):
        BorderParams(min_area=2.0)


def _framed_pan(frames=24):
    """The test stream seen by a panning scope whose picture sits between black bars that
    do not move (a letterboxed camera): (frames, truth masks, the bars)."""
    frames, masks = panned(*growing_stream(frames=frames), margin=100)
    bars = np.zeros((H, W), bool)
    bars[:, :40] = True
    bars[:, -40:] = True
    frames = [np.where(bars[..., None], np.uint8(12), f) for f in frames]
    return frames, [m & ~bars for m in masks], bars


def test_a_panning_view_inside_a_still_black_frame():
    """With the border found the black bars hold no blood and the tissue beside them is
    unobserved while the view moves; without it the stream's blood, carried with the tissue
    into the bars, stays there, and the bars' stillness reads as flow beside them."""
    frames, masks, bars = _framed_pan()
    found = Pipeline()
    blind = Pipeline(dataclasses.replace(PipelineConfig(), border=BorderParams(enabled=False)))
    for frame in frames:
        a, b = found.step(frame), blind.step(frame)
    assert a.background.moving
    assert not a.mask[bars].any() and b.mask[bars].any()
    outside = ~masks[-1]
    assert a.mask[outside].sum() < b.mask[outside].sum()
    assert iou(a.mask, masks[-1]) > iou(b.mask, masks[-1])


def test_a_still_view_is_left_as_it_was():
    """In a still view the frame's stillness is the tissue's: nothing changes, so blood in
    a dark corner of a still simulated view is still seen (the simulator's `dim-clamp`)."""
    frames, _ = growing_stream(frames=12)
    corner = np.zeros((H, W), bool)
    corner[:, :30] = True
    frames = [np.where(corner[..., None], np.uint8(5), f) for f in frames]
    found = Pipeline()
    blind = Pipeline(dataclasses.replace(PipelineConfig(), border=BorderParams(enabled=False)))
    for frame in frames:
        a, b = found.step(frame), blind.step(frame)
    assert not a.background.moving
    assert scope_border(cv2.resize(frames[-1], (160, 120), interpolation=cv2.INTER_AREA)).any()
    # (Two pipelines of one configuration differ by 1e-6 at most: OpenCV's threads.)
    np.testing.assert_allclose(a.probability, b.probability, atol=1e-5)
    assert a.mask.any() and (a.mask != b.mask).mean() < 1e-3


def test_the_paper_preset_has_no_border():
    assert not PipelineConfig.paper().border.enabled and PipelineConfig().border.enabled
