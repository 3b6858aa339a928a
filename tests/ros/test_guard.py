"""`PublisherGuard` without ROS: one publisher per topic, the same node throughout, a pose
that moves no faster than the arm can (the checks a ROS 2 layer reuses as they are)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.ros.guard import Cause, MotionBound, Publisher, PublisherGuard

ARM = "/PSM1/measured_cp"


def samples(guard: PublisherGuard, positions_m, caller="/dvrk", dt_s=0.01, t0_s=100.0):
    """Admit a 100 Hz pose stream; the admissions."""
    return [guard.admit(ARM, caller, [caller], p, t0_s + i * dt_s)
            for i, p in enumerate(positions_m)]


def test_the_bound_is_a_tick_of_the_fastest_motion_plus_slack():
    bound = MotionBound()
    assert bound.max_step_m(0.01) == pytest.approx(0.012)  # 1 m/s for 10 ms, 2 mm slack
    assert bound.max_step_m(0.0) == pytest.approx(0.012)  # same stamps: still one tick
    assert bound.max_step_m(-0.02) == pytest.approx(0.022)  # out of order: its size
    assert bound.max_step_m(0.05) == pytest.approx(0.052)
    assert bound.max_step_m(10.0) == pytest.approx(0.102)  # a long gap: no more than 100 ms
    with pytest.raises(ValueError, match="max_speed_m_s"):
        MotionBound(max_speed_m_s=0.0)
    with pytest.raises(ValueError, match="max_dt_s >= period_s"):
        MotionBound(period_s=0.2)


def test_the_first_node_is_trusted_and_another_faults_for_good():
    times = iter([5.0, 6.0])
    guard = PublisherGuard("/PSM1", clock_s=lambda: next(times))
    assert guard.admit("/PSM1/operating_state", "/dvrk", ["/dvrk"])
    assert guard.admit(ARM, "/dvrk", ["/dvrk"], (0.0, 0.0, -0.1), 1.0)
    assert guard.callers == {"/PSM1/operating_state": "/dvrk", ARM: "/dvrk"}
    assert guard.fault is None
    assert not guard.admit(ARM, "/spoofer", ["/dvrk", "/spoofer"], (0.0, 0.0, -0.1), 1.01)
    fault = guard.fault
    assert fault.cause is Cause.CALLER_CHANGED and fault.topic == ARM
    assert fault.callers == ("/dvrk", "/spoofer")
    assert "/spoofer" in str(fault) and "/dvrk" in str(fault) and ARM in str(fault)
    assert guard.fault_at_s == 5.0
    # Faulted: nothing more is admitted, not even from the trusted node, on any topic.
    assert not guard.admit(ARM, "/dvrk", ["/dvrk"], (0.0, 0.0, -0.1), 1.02)
    assert not guard.admit("/PSM1/operating_state", "/dvrk", ["/dvrk"])
    assert guard.fault is fault  # the first reason stays


def test_each_topic_pins_its_own_first_node():
    guard = PublisherGuard("/endoscope")
    assert guard.admit("/endoscope/left/image_raw", "/left_driver", ["/left_driver"])
    assert guard.admit("/endoscope/right/image_raw", "/right_driver", ["/right_driver"])
    assert guard.fault is None


def test_a_second_publisher_faults_even_before_it_speaks():
    guard = PublisherGuard("/PSM1")
    assert guard.admit(ARM, "/dvrk", ["/dvrk"], (0.0, 0.0, -0.1), 1.0)
    assert guard.check_publishers(ARM, ["/dvrk"]) is None
    assert guard.check_publishers(ARM, [None]) is None  # connecting: its name comes later
    fault = guard.check_publishers(ARM, ["/dvrk", "/spoofer"])
    assert fault.cause is Cause.SECOND_PUBLISHER and fault.callers == ("/dvrk", "/spoofer")
    assert "2 publishers" in str(fault) and "/spoofer" in str(fault)
    assert not guard.admit(ARM, "/dvrk", ["/dvrk"], (0.0, 0.0, -0.1), 1.01)


def test_a_message_with_two_publishers_connected_is_refused():
    guard = PublisherGuard("/PSM1")
    assert not guard.admit(ARM, "/dvrk", ["/dvrk", None], (0.0, 0.0, -0.1), 1.0)  # the first
    assert guard.fault.cause is Cause.SECOND_PUBLISHER


def test_a_publisher_not_yet_named_is_named_by_its_address():
    guard = PublisherGuard("/PSM1")
    assert guard.admit(ARM, "/dvrk", [Publisher("/dvrk", "http://rig:1/")])
    fault = guard.check_publishers(ARM, [Publisher(None, "http://intruder:2/"),
                                         Publisher("/dvrk", "http://rig:1/")])
    assert fault.callers == ("/dvrk", "the node at http://intruder:2/")
    assert "2 publishers, one expected: /dvrk, the node at http://intruder:2/" in str(fault)


def test_another_node_alone_where_the_first_was_faults():
    """The arm's node died and another took its place, silent so far."""
    guard = PublisherGuard("/PSM1")
    assert guard.admit(ARM, "/dvrk", ["/dvrk"], (0.0, 0.0, -0.1), 1.0)
    assert guard.check_publishers(ARM, []) is None  # died: the staleness limits see to it
    fault = guard.check_publishers(ARM, ["/spoofer"])
    assert fault.cause is Cause.CALLER_CHANGED and fault.callers == ("/dvrk", "/spoofer")


def test_a_pose_that_jumps_30_mm_in_a_tick_faults():
    guard = PublisherGuard("/PSM1")
    start = np.array([0.0, -0.055, -0.065])
    assert all(samples(guard, [start, start + [0.0005, 0, 0]]))  # 0.5 mm a tick: the loop's
    assert not guard.admit(ARM, "/dvrk", ["/dvrk"], start + [0.030, 0, 0], 100.02)
    fault = guard.fault
    assert fault.cause is Cause.JUMP and fault.callers == ("/dvrk",)
    assert "jumped 29.5 mm in 10 ms" in str(fault) and "12.0 mm" in str(fault)


def test_the_bound_scales_with_the_stamps():
    guard = PublisherGuard("/PSM1")
    assert guard.admit(ARM, "/dvrk", ["/dvrk"], (0.0, 0.0, -0.1), 1.0)
    assert guard.admit(ARM, "/dvrk", ["/dvrk"], (0.03, 0.0, -0.1), 1.05)  # 30 mm in 50 ms: 0.6 m/s
    assert not guard.admit(ARM, "/dvrk", ["/dvrk"], (0.06, 0.0, -0.1), 1.06)  # 30 mm in 10 ms
    assert guard.fault.cause is Cause.JUMP


def test_a_pose_that_is_not_finite_faults():
    guard = PublisherGuard("/PSM1")
    assert guard.admit(ARM, None, None, (0.0, 0.0, -0.1), 1.0)  # no caller id: other checks
    assert not guard.admit(ARM, None, None, (math.nan, 0.0, -0.1), 1.01)
    assert guard.fault.cause is Cause.JUMP and guard.fault.callers == ("an unknown node",)


def test_a_spoofer_that_ramps_away_is_caught_by_the_bound_alone():
    """A ramp interleaved with the arm's own pose, where neither the caller id nor the
    publishers tell the two apart (a forged header): caught once they are further apart than
    a tick's motion."""
    guard = PublisherGuard("/PSM1")
    tip = np.array([0.0, -0.055, -0.065])
    admitted = []
    for i in range(200):
        spoof = tip + [0.001 * i, 0.0, 0.0]  # 1 mm further each message: 0.1 m/s
        admitted.append(guard.admit(ARM, "/dvrk", ["/dvrk"], tip, 100.0 + 0.01 * i))
        admitted.append(guard.admit(ARM, "/dvrk", ["/dvrk"], spoof, 100.0 + 0.01 * i + 0.005))
        if guard.fault is not None:
            break
    assert guard.fault.cause is Cause.JUMP
    assert 10 <= i <= 13  # 12 mm apart: a 10 ms tick at 1 m/s plus 2 mm


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
                min_size=2, max_size=40),
       st.floats(0.1, 0.99), st.floats(0.01, 0.05))
def test_any_motion_within_the_arm_s_speed_is_admitted(directions, fraction, dt_s):
    """Property: a pose stream at most `fraction` of the bound's speed is never refused."""
    bound = MotionBound()
    guard = PublisherGuard("/PSM1", bound)
    p = np.array([0.0, -0.055, -0.065])
    for i, d in enumerate(directions):
        d = np.asarray(d)
        n = np.linalg.norm(d)
        step = d / n * fraction * bound.max_speed_m_s * dt_s if n > 1e-9 else np.zeros(3)
        p = p + step
        assert guard.admit(ARM, "/dvrk", ["/dvrk"], p, 10.0 + i * dt_s), guard.fault
