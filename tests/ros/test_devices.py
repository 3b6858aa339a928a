"""The endoscope and the valve on ROS topics, against `clearfield sim ros`; the image
conversions without ROS."""

from __future__ import annotations

import json
import time
from types import SimpleNamespace

import numpy as np
import pytest

from app.ros.devices import image_to_bgr
from tests.ros.conftest import wait_until


def message(encoding: str, image: np.ndarray, pad: int = 0):
    h, w = image.shape[:2]
    channels = 1 if image.ndim == 2 else image.shape[2]
    rows = np.zeros((h, w * channels + pad), np.uint8)
    rows[:, :w * channels] = image.reshape(h, -1)
    return SimpleNamespace(height=h, width=w, step=w * channels + pad, encoding=encoding,
                           data=rows.tobytes())


def test_images_become_bgr_whatever_their_encoding():
    bgr = np.random.default_rng(0).integers(0, 255, (4, 5, 3), dtype=np.uint8)
    assert np.array_equal(image_to_bgr(message("bgr8", bgr)), bgr)
    assert np.array_equal(image_to_bgr(message("rgb8", bgr[:, :, ::-1].copy())), bgr)
    assert np.array_equal(image_to_bgr(message("bgr8", bgr, pad=3)), bgr)  # padded rows
    gray = bgr[:, :, 0].copy()
    assert np.array_equal(image_to_bgr(message("mono8", gray)), np.dstack([gray] * 3))
    with pytest.raises(ValueError, match="16UC1"):
        image_to_bgr(message("16UC1", gray))


@pytest.mark.slow
def test_the_stereo_camera_delivers_timestamped_pairs(ral, sim_ros):
    from app.ros.devices import RosStereoCamera, info_to_intrinsics

    camera = RosStereoCamera(ral, "endoscope", clock_now_s=time.monotonic)
    frames = []

    def collect():
        frame = camera.read()
        if frame is not None:
            frames.append(frame)
        return len(frames) >= 15
    wait_until(collect, 30, "fifteen stereo frames")
    frame = frames[-1]
    assert frame.image.shape == (240, 320, 3) and frame.right.shape == (240, 320, 3)
    assert not np.array_equal(frame.image, frame.right)  # two eyes
    assert 0.0 <= time.monotonic() - frame.time_s < 0.5  # on the clock given, its age kept
    assert [f.index for f in frames] == list(range(len(frames)))
    assert camera.read() is None or camera.read() is None  # nothing new twice in a row
    # camera_info has topics of its own: it may come after the first images.
    right = wait_until(lambda: camera.info("right"), 10, "the right camera_info")
    K, width, height, baseline_mm = info_to_intrinsics(right)
    registration = json.loads(sim_ros.registration.read_text())
    assert (width, height) == (320, 240)
    assert baseline_mm == pytest.approx(registration["baseline_mm"], rel=1e-6)


@pytest.mark.slow
def test_the_valve_opens_and_closes_the_simulated_tip(ral, sim_ros):
    from std_msgs.msg import String

    from app.ros.devices import RosValve

    truths = []
    ral.subscriber("/clearfield_sim/ground_truth", String,
                   lambda m: truths.append(json.loads(m.data)))
    wait_until(lambda: truths, 20, "the simulator")
    valve = RosValve(ral, "/PSM1/suction")
    valve.set_open(True)
    wait_until(lambda: truths[-1]["valve_open"] is True, 5, "the valve to open")
    valve.set_open(False)
    wait_until(lambda: truths[-1]["valve_open"] is False, 5, "the valve to close")


@pytest.mark.slow
def test_the_session_takes_intrinsics_from_camera_info_and_the_pose_from_the_file(sim_ros):
    from app.ros.session import RosSession
    from app.supervision.session import SourceSpec, TrialRequest
    from core.ports import Calibration

    wait_until(lambda: sim_ros.registration.exists(), 30, "the registration file")
    spec = SourceSpec("ros", None, "none", False, str(sim_ros.registration))
    session = RosSession(TrialRequest(), spec, 1.0)
    try:
        registration = Calibration.load(sim_ros.registration)
        calibration = session.calibration
        assert np.allclose(calibration.K, registration.K)  # the driver's, and the same here
        assert calibration.baseline_mm == pytest.approx(registration.baseline_mm, rel=1e-6)
        assert np.allclose(calibration.T_base_camera, registration.T_base_camera)
        assert session.describe()["advisory"] is True and session.arm() is None
        for _ in range(20):
            session.tick()
        assert session.loop.last_frame is not None
    finally:
        session.close()
