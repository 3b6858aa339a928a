"""The ports' pure parts: frames, calibration files, depth filling, stereo depth, clocks."""

import json

import cv2
import numpy as np
import pytest

from core.ports import (
    Calibration,
    Frame,
    SteppingClock,
    StereoDepth,
    WallClock,
    smooth_depth,
)
from tests.mocks.world import calibration, texture


def test_frame_checks_its_image_and_renders_the_right_eye_once():
    calls = []

    def right():
        calls.append(1)
        return np.zeros((4, 6, 3), np.uint8)

    frame = Frame(np.zeros((4, 6, 3), np.uint8), 0.5, 3, right=right)
    assert frame.has_right and frame.shape == (4, 6) and not calls
    assert frame.right.shape == (4, 6, 3) and frame.right is frame.right
    assert calls == [1]
    with pytest.raises(ValueError, match="uint8"):
        Frame(np.zeros((4, 6), np.float32), 0.0, 0)


def test_calibration_round_trips_through_json(tmp_path):
    cal = calibration()
    path = tmp_path / "calibration.json"
    cal.save(path)
    data = json.loads(path.read_text())
    assert set(data) >= {"K", "T_base_camera_m", "workspace_min_m", "baseline_mm"}
    back = Calibration.load(path)
    np.testing.assert_array_equal(back.K, cal.K)
    np.testing.assert_array_equal(back.T_base_camera, cal.T_base_camera)
    assert back.workspace_min_m == cal.workspace_min_m and back.baseline_mm == 5.0


@pytest.mark.parametrize("content, message", [
    (None, "no such calibration file"), ("{not json", "not a readable JSON"),
    ('{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}', "lacks"),
    ('{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "width_px": 4, "height_px": 3, "fov": 1}',
     "unknown calibration fields"),
    ('{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "width_px": 4, "height_px": 3, '
     '"T_base_camera_m": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]}', "rigid"),
])
def test_bad_calibration_files_say_what_is_wrong(tmp_path, content, message):
    path = tmp_path / "cal.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ValueError, match=message) as error:
        Calibration.load(path)
    assert str(path) in str(error.value)


def test_scaled_calibration_scales_the_intrinsics():
    cal = calibration().scaled(640, 480)
    assert cal.K[0, 0] == pytest.approx(512.0) and cal.camera.shape == (480, 640)


def test_smooth_depth_fills_only_the_holes_it_is_asked_to():
    depth = np.full((40, 60), 80.0, np.float32)
    depth[10:20, 20:30] = np.nan  # an instrument
    depth[:, :5] = np.nan  # a margin the other eye cannot see
    hole = np.zeros(depth.shape, bool)
    hole[10:20, 20:30] = True
    out = smooth_depth(depth, 3.0, fill=hole)
    np.testing.assert_allclose(out[10:20, 20:30], 80.0, rtol=1e-5)
    assert np.isnan(out[:, :5]).all()
    np.testing.assert_allclose(out[:, 5:], 80.0, rtol=1e-5)
    assert np.isnan(smooth_depth(np.full((4, 4), np.nan))).all()


def test_stereo_depth_recovers_a_plane_from_a_shifted_pair():
    cal = calibration()
    fb = cal.K[0, 0] * 5.0
    disparity = 14  # px: a plane at f * b / 14 mm
    wide = texture((240, 320 + disparity), 3, sigma=1.0).astype(np.uint8)
    # A point at left column u appears at u - disparity on the right: right(u) = left(u + d).
    left = cv2.cvtColor(wide[:, :320], cv2.COLOR_GRAY2BGR)
    right = cv2.cvtColor(wide[:, disparity:], cv2.COLOR_GRAY2BGR)
    stereo = StereoDepth(cal.camera, 5.0, 60.0, 120.0)
    depth = stereo.depth_mm(Frame(left, 0.0, 0, right=right))
    inner = depth[20:-20, stereo.min_disparity + stereo.num_disparities + 10:-20]
    assert np.isfinite(inner).mean() > 0.95
    np.testing.assert_allclose(np.nanmedian(inner), fb / disparity, rtol=0.01)
    with pytest.raises(ValueError, match="right eye"):
        stereo.depth_mm(Frame(left, 0.0, 0))


def test_clocks():
    clock = SteppingClock()
    clock.advance(0.01)
    assert clock.now_s() == pytest.approx(0.01) and not clock.realtime
    with pytest.raises(ValueError):
        clock.advance(0.0)
    wall = WallClock()
    assert wall.realtime and 0.0 <= wall.now_s() < 1.0


GOOD = {"K": [[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]], "width_px": 64,
        "height_px": 48}


@pytest.mark.parametrize("fields, message", [
    ({"width_px": 0}, "width_px 0 is not an image size: it must be 1..16384 px"),
    ({"height_px": -48}, "height_px -48 is not an image size"),
    ({"width_px": 20000}, "width_px 20000 is not an image size"),
    ({"width_px": 64.5}, "width_px must be a whole number of pixels, got 64.5"),
    ({"width_px": float("inf")}, "width_px must be a whole number of pixels, got inf"),
    ({"K": [[float("nan")] * 3] * 3}, "K must be finite numbers"),
    ({"workspace_min_m": [float("-inf"), -0.07, -0.19]}, "workspace_min_m must be finite"),
    ({"workspace_min_m": 5}, r"workspace_min_m must be a \(3,\) array of numbers, got 5"),
    ({"workspace_min_m": [-70, -70, -190], "workspace_max_m": [70, 70, -60]},
     r"workspace box \(workspace_min_m..workspace_max_m\) \[-70.0, -70.0, -190.0\]..\[70.0, "
     r"70.0, -60.0\] has a side of 140 m, more than 1 m: it looks like millimetres"),
    ({"workspace_min_m": [4.0, 0.0, 0.0], "workspace_max_m": [4.1, 0.1, 0.1]},
     "reaches 4.1 m from the arm's base, more than 3 m"),
    ({"T_base_camera_m": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 150], [0, 0, 0, 1]]},
     "T_base_camera_m puts the camera 150 m from the arm's base, more than 3 m: it looks "
     "like millimetres"),
    ({"T_base_camera_m": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, float("nan")], [0, 0, 0, 1]]},
     "T_base_camera_m must be finite numbers"),
    ({"baseline_mm": 0.005}, r"baseline_mm 0.005 is not a stereo endoscope's baseline "
     r"\(1-20 mm; the da Vinci's is about 4-5.5 mm\): it looks like metres"),
    ({"baseline_mm": 50.0}, r"baseline_mm 50.0 is not a stereo endoscope's baseline \(1-20"),
    ({"baseline_mm": float("inf")}, "baseline_mm must be a finite number"),
    ({"baseline_mm": "5"}, "baseline_mm must be a number, got '5'"),
])
def test_implausible_calibrations_are_refused_naming_field_value_and_reason(fields, message):
    with pytest.raises(ValueError, match=message):
        Calibration.from_dict({**GOOD, **fields})


def test_plausible_calibrations_pass_and_sizes_become_integers():
    cal = Calibration.from_dict({**GOOD, "width_px": 64.0, "baseline_mm": 4.5,
                                 "workspace_min_m": [-0.5, -0.5, -0.9],
                                 "workspace_max_m": [0.5, 0.5, 0.1]})
    assert cal.width_px == 64 and isinstance(cal.width_px, int) and cal.baseline_mm == 4.5
    assert calibration().scaled(640, 480).baseline_mm == 5.0


@pytest.mark.parametrize("text, message", [
    ('{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "width_px": 1e400, "height_px": 3}',
     "width_px must be a whole number of pixels, got inf"),
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ('{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "width_px": 4, "height_px": 3, '
     '"workspace_max_m": [0.07, Infinity, -0.06]}', "workspace_max_m must be finite"),
])
def test_calibration_files_that_break_the_parser_say_what_is_wrong(tmp_path, text, message):
    path = tmp_path / "cal.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as error:
        Calibration.load(path)
    assert str(error.value).startswith(f"{path}: ")
