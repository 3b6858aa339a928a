"""Issue 23 in `bench detect`: the path's end point against each scene's true bleeding source."""

import numpy as np
import pytest

from app.lab.detect_bench import (
    SOURCE_KEYS,
    _composite_source,
    _moving_source,
    moving_source_px,
    run_detection_benchmark,
    source_summary,
    table,
)
from sim.composite import Composite, CompositeConfig
from sim.scope import MovingScope


def test_the_summary_by_hand():
    """A stand-in source: px the end point's row, mm its column, in view on even frames."""
    def locate(index, end):
        return float(end[0]), float(end[1]), index % 2 == 0

    ends = [None, (np.array([3.0, 1.0]), False), (np.array([5.0, 2.0]), True),
            (np.array([7.0, 4.0]), True), None]
    out = source_summary(ends, locate)
    assert set(out) == set(SOURCE_KEYS)
    assert out["source_frames"] == 3 and out["source_in_view"] == 1  # frames 1, 2, 3; only 2
    assert out["source_error_px_median"] == 5.0 and out["source_error_mm_median"] == 2.0
    assert out["source_first_frame"] == 2  # the first ready path
    assert (out["source_error_px_first"], out["source_error_mm_first"]) == (5.0, 2.0)
    nothing = source_summary(ends, None)
    assert nothing["source_frames"] == 0 and nothing["source_error_mm_median"] is None
    never_ready = source_summary([(np.array([1.0, 1.0]), False)], locate)
    assert never_ready["source_error_px_median"] == 1.0
    assert never_ready["source_first_frame"] is None
    assert never_ready["source_error_px_first"] is None


def _composite(camera: np.ndarray) -> Composite:
    t, h, w = len(camera), 100, 160
    frames = np.zeros((t, h, w, 3), np.uint8)
    masks = np.zeros((t, h, w), bool)
    return Composite(frames, masks, masks, masks, camera, 0, (10.0, 20.0), (0.05, (1.0, 0.0)))


def test_a_composite_s_source_by_hand():
    """Frame 1 is the first magnified 2x and shifted (5, 3) px: the source (row 10, col 20)
    lands at (23, 45); 10 px away there is 5 first-frame px, at 160 mm over 160 px 5 mm."""
    camera = np.array([[[1.0, 0, 0], [0, 1.0, 0]], [[2.0, 0, 5.0], [0, 2.0, 3.0]],
                       [[1.0, 0, -100.0], [0, 1.0, 0]]])
    locate = _composite_source(_composite(camera), CompositeConfig(view_width_mm=160.0))
    px, mm, seen = locate(1, np.array([23.0 + 6.0, 45.0 + 8.0]))
    assert px == pytest.approx(10.0) and mm == pytest.approx(5.0) and seen
    assert locate(0, np.array([10.0, 20.0]))[:2] == pytest.approx((0.0, 0.0))
    assert not locate(2, np.array([10.0, 20.0]))[2]  # shifted 100 px left: out of the view


@pytest.mark.parametrize("name", ["smoke", "pan"])
def test_a_moving_scope_s_source_is_where_its_truth_shows_blood(name):
    """The source carried into each frame of a motion scene: where it is in view, the frame's
    own truth (warped by sim.scope) is blood there once the bleed has started, and lifting
    that pixel back gives the source; out of view, the flag says so."""
    scope = MovingScope(name, seed=7)
    locate = _moving_source(scope)
    checked = 0
    for index in range(12):
        frame = scope.next_frame()
        row, col = moving_source_px(scope, index)
        px, mm, seen = locate(index, np.array([row, col]))
        inside = 0 <= round(row) < frame.mask.shape[0] and 0 <= round(col) < frame.mask.shape[1]
        assert seen == inside
        assert px == pytest.approx(0.0, abs=1e-6)
        if seen:
            assert mm < 0.2
            if index >= 6:
                assert frame.mask[round(row), round(col)]
                checked += 1
    if name == "smoke":  # a still view over the middle of shallow-spread: the source is seen
        assert checked == 6
    else:  # the channel's source at the field's left edge, outside the panning 65 % view
        assert checked == 0


def test_the_benchmark_rows_and_table_carry_the_source():
    result = run_detection_benchmark(["dis"], scenes=("channel",), frames=12)
    pipeline, threshold = result["rows"]
    assert pipeline["method"] == "pipeline" and threshold["method"] == "threshold"
    assert set(SOURCE_KEYS) <= set(pipeline) and not set(SOURCE_KEYS) & set(threshold)
    assert 1 <= pipeline["source_frames"] <= 12
    assert pipeline["source_in_view"] == pipeline["source_frames"]  # a still view of it all
    # Inside the 640x480 frame and the 120 x 90 mm field.
    assert 0.0 <= pipeline["source_error_px_median"] < 800.0
    assert 0.0 <= pipeline["source_error_mm_median"] < 150.0
    header, line = table(result["rows"]).splitlines()[:2]
    assert "source px/mm median" in header and "in view" in header
    assert f"{pipeline['source_in_view']}/{pipeline['source_frames']}" in line
