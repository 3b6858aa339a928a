"""ClearField's CRTK client against `clearfield sim ros`, over a real roscore: the
semantics of ../shared/CRTK.md (stamps, busy, 1 s staleness) from both sides."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from tests.ros.conftest import wait_until

pytestmark = pytest.mark.slow


@pytest.fixture
def arm(ral, sim_ros):
    from app.ros.crtk import CrtkArm

    arm = CrtkArm(ral, "PSM1")
    arm.wait_connected(30.0)
    return arm


def test_a_client_enables_homes_moves_and_streams(arm, ral):
    state = arm.operating_state()
    assert state.state.value == "DISABLED" and not state.is_homed  # as a real arm starts
    with pytest.raises(TimeoutError):
        arm.home(1.0)  # refused while disabled: the wait times out, nothing moves
    arm.enable(5.0)
    arm.home(10.0)
    state = arm.operating_state()
    assert state.state.value == "ENABLED" and state.is_homed and not state.is_busy
    start, t_s = arm.measured_cp()
    assert abs(ral.now_s() - t_s) < 0.5  # stamped now, on the clock given (ROS time here)
    # A repeated home does not move the arm.
    arm.home(1.0)
    assert np.allclose(arm.measured_cp()[0][:3, 3], start[:3, 3], atol=1e-6)
    # move_cp: busy, then idle at the goal.
    goal = start[:3, 3] + [0.0, 0.0, 0.004]
    arm.move_cp(goal)
    arm.wait_move(5.0)
    assert np.linalg.norm(arm.measured_cp()[0][:3, 3] - goal) < 2e-4
    # servo_cp: setpoint_cp echoes it, measured_cp follows.
    for i in range(1, 21):
        arm.servo_cp(goal - [0.0, 0.0, 0.004 * i / 20])
        time.sleep(0.01)
    # The last setpoint is the start itself: both come back to it (to rounding).
    wait_until(lambda: np.linalg.norm(arm.setpoint_cp()[0][:3, 3] - start[:3, 3]) < 1e-6, 2,
               "setpoint_cp to echo the last servo_cp")
    wait_until(lambda: np.linalg.norm(arm.measured_cp()[0][:3, 3] - start[:3, 3]) < 1e-6, 2,
               "the arm back at its start")
    # hold: the setpoint becomes where it is.
    arm.servo_cp(start[:3, 3] + [0.0, 0.0, 0.003])
    arm.hold()
    time.sleep(0.2)
    held = arm.measured_cp()[0][:3, 3]
    time.sleep(0.2)
    assert np.linalg.norm(arm.measured_cp()[0][:3, 3] - held) < 1e-6


def test_an_unreachable_goal_faults_the_arm(arm):
    arm.enable(5.0)
    arm.home(10.0)
    start = arm.measured_cp()[0][:3, 3]
    arm.move_cp(start * 5.0)  # far beyond the insertion limit
    wait_until(lambda: arm.operating_state().state.value == "FAULT", 3, "FAULT")
    assert np.linalg.norm(arm.measured_cp()[0][:3, 3] - start) < 1e-4  # nothing moved


def test_a_silent_arm_is_stale_within_a_second(arm, sim_ros):
    from app.ros.crtk import CrtkTimeout

    arm.measured_cp()
    sim_ros.kill()
    killed = time.monotonic()
    wait_until(lambda: _raises(arm.measured_cp, CrtkTimeout), 3, "a stale measured_cp")
    assert time.monotonic() - killed < 1.6  # 1 s staleness, and the last message's age
    with pytest.raises(CrtkTimeout):
        arm.operating_state()


def test_the_valve_and_the_ground_truth(arm, ral):
    from std_msgs.msg import Bool, String

    truths = []
    ral.subscriber("/clearfield_sim/ground_truth", String,
                   lambda m: truths.append(json.loads(m.data)))
    valve = ral.publisher("/PSM1/suction", Bool, latch=True)
    wait_until(lambda: len(truths) >= 3, 10, "the ground truth")
    assert {"injected_ml", "removed_ml", "time_s"} <= set(truths[-1])
    first = truths[-1]["time_s"]
    wait_until(lambda: truths[-1]["time_s"] > first + 0.5, 5, "time to pass")
    assert truths[-1]["valve_open"] is False
    valve.publish(Bool(data=True))
    wait_until(lambda: truths[-1]["valve_open"], 5, "the valve to open")


def test_images_and_camera_info(ral, sim_ros):
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import String

    seen: dict[str, list] = {"left": [], "right": [], "info": []}
    truths: list[dict] = []
    ral.subscriber("/endoscope/left/image_raw", Image, lambda m: seen["left"].append(m))
    ral.subscriber("/endoscope/right/image_raw", Image, lambda m: seen["right"].append(m))
    ral.subscriber("/endoscope/right/camera_info", CameraInfo,
                   lambda m: seen["info"].append(m))
    ral.subscriber("/clearfield_sim/ground_truth", String,
                   lambda m: truths.append((len(seen["left"]), json.loads(m.data))))
    wait_until(lambda: len(seen["left"]) >= 10 and seen["right"] and seen["info"], 30,
               "ten frames")
    wait_until(lambda: truths and truths[-1][1]["time_s"] > truths[0][1]["time_s"] + 2.0, 30,
               "two seconds of the simulation's time")
    (seen0, t0), (seen1, t1) = truths[0], truths[-1]
    # The camera exposes at 30 Hz of the simulation's clock: a frame it could not render
    # before the next was exposed is dropped and counted (the arm's 100 Hz never waits on
    # pictures). What it published, the test received.
    exposed = (t1["frames_published"] + t1["frames_dropped"]
               - t0["frames_published"] - t0["frames_dropped"])
    rate = exposed / (t1["time_s"] - t0["time_s"])
    assert 27.0 < rate < 33.0, rate
    published = t1["frames_published"] - t0["frames_published"]
    assert abs((seen1 - seen0) - published) <= 3, (seen1 - seen0, published)
    stamps = [m.header.stamp.to_sec() for m in seen["left"]]
    assert all(np.diff(stamps) > 0)
    print(f"camera: {rate:.1f} exposures per simulated second, {published} published, "
          f"{t1['frames_dropped'] - t0['frames_dropped']} dropped; the simulation "
          f"{t1['lag_s']:.2f} s behind real time")
    image = seen["left"][-1]
    assert image.encoding == "bgr8" and len(image.data) == image.height * image.step
    info = seen["info"][-1]
    assert info.P[3] < 0  # the right camera's baseline, as ROS's stereo convention has it
    registration = json.loads(sim_ros.registration.read_text())
    assert "T_base_camera_m" in registration


def _raises(call, kind) -> bool:
    try:
        call()
    except kind:
        return True
    return False
