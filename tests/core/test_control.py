import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from core.arm import OperatingState
from core.control import ControlParams, TrajectoryController, expand_goals, step_towards
from core.kinematics import IKError, ik_tip
from tests.mocks.arm import HOME_M, FakeArm

STEP_M = 0.75e-3
coords = st.floats(-0.1, 0.1, allow_nan=False)
points = st.tuples(coords, coords, coords).map(np.array)


def run(controller, max_ticks=20_000):
    ticks = 0
    while controller.tick():
        ticks += 1
        assert ticks < max_ticks, "controller never finished"
    return ticks


PATH_M = HOME_M + 1e-3 * np.array([[5.0, 0.0, 0.0], [15.0, 8.0, -3.0], [10.0, 20.0, 4.0]])


def test_params_validate():
    for bad in ({"step_m": 0.0}, {"rate_hz": -1.0}, {"reach_m": math.nan},
                {"probe_depth_m": -1e-3}, {"gravity_base": (0.0, 0.0, -2.0)},
                {"workspace_min_m": (0.0, 0.0, 0.0), "workspace_max_m": (0.1, 0.1, 0.0)},
                {"timeout_s": 0.0}, {"progress_m": 0.0}):
        with pytest.raises(ValueError):
            ControlParams(**bad)
    assert ControlParams().period_s == pytest.approx(0.01)


@settings(max_examples=200, deadline=None)
@given(st.tuples(st.floats(-0.07, 0.07), st.floats(-0.07, 0.07), st.floats(-0.19, -0.06)))
def test_the_default_workspace_is_reachable_everywhere(p):
    ik_tip(np.array(p))


@settings(max_examples=200, deadline=None)
@given(points, points, st.floats(1e-5, 5e-3))
def test_step_never_exceeds_gamma_s_and_arrives_exactly(current, goal, step_m):
    nxt = step_towards(current, goal, step_m)
    distance = np.linalg.norm(goal - current)
    assert np.linalg.norm(nxt - current) <= step_m * (1 + 1e-12)
    if distance <= step_m:
        assert np.array_equal(nxt, goal)
    else:  # on the segment, exactly step_m closer
        assert np.linalg.norm(goal - nxt) == pytest.approx(distance - step_m, abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(points, points)
def test_ticks_to_cover_a_distance(current, goal):
    distance = float(np.linalg.norm(goal - current))
    ratio = distance / STEP_M
    assume(abs(ratio - round(ratio)) > 1e-6)  # exact multiples are at the mercy of rounding
    ticks, position = 0, current
    while not np.array_equal(position, goal):
        position, ticks = step_towards(position, goal, STEP_M), ticks + 1
    assert ticks == math.ceil(ratio)


def test_expand_goals_probes_along_gravity():
    w = np.array([[0.0, 0.0, -0.1], [0.01, 0.0, -0.1]])
    goals = expand_goals(w, ControlParams())
    np.testing.assert_allclose(goals, [[0, 0, -0.1], [0, 0, -0.105], [0, 0, -0.1],
                                       [0.01, 0, -0.1], [0.01, 0, -0.105], [0.01, 0, -0.1]])
    sideways = ControlParams(gravity_base=(1.0, 0.0, 0.0), probe_depth_m=2e-3)
    assert expand_goals(w[:1], sideways)[1].tolist() == [0.002, 0.0, -0.1]
    np.testing.assert_array_equal(expand_goals(w, ControlParams(probe=False)), w)
    with pytest.raises(ValueError):
        expand_goals(np.zeros((0, 3)))


@pytest.mark.parametrize("lag", [1.0, 0.3])
def test_follows_every_waypoint_and_probes(lag):
    arm = FakeArm(lag=lag)
    controller = TrajectoryController(arm)
    controller.start(PATH_M)
    progress = [controller.progress]
    while controller.tick():
        progress.append(controller.progress)
    assert controller.done and not controller.aborted and controller.fault is None
    assert controller.progress == 1.0 and progress == sorted(progress)
    trace = np.array(arm.trace_m)
    for goal in controller.goals:  # every waypoint and probe goal within 2 mm
        assert np.linalg.norm(trace - goal, axis=1).min() <= 2e-3
    servos = np.array(arm.servos)
    steps = np.linalg.norm(servos - trace[:len(servos)], axis=1)  # trace[i]: tip at send i
    assert steps.max() <= STEP_M + 1e-12  # every setpoint is within gamma_s of the tip
    travelled = np.linalg.norm(np.diff(trace, axis=0), axis=1).sum()
    assert controller.path_length_m == pytest.approx(travelled)
    assert controller.elapsed_s == pytest.approx(len(arm.servos) / 100.0)


def test_probes_the_full_depth_when_reach_is_tight():
    arm = FakeArm()
    controller = TrajectoryController(arm, ControlParams(reach_m=1e-5))
    controller.start(PATH_M)
    run(controller)
    trace = np.array(arm.trace_m)
    for w in PATH_M:
        near = np.linalg.norm((trace - w)[:, :2], axis=1) < 1e-4  # right above or below w
        assert (w[2] - trace[near, 2]).max() == pytest.approx(5e-3, abs=1e-5)  # 5 mm down


def test_tick_count_matches_the_step_law():
    arm = FakeArm()
    goal = HOME_M + np.array([0.0, 0.01, 0.0])  # 10 mm: ceil(10 / 0.75) = 14 steps
    controller = TrajectoryController(arm, ControlParams(probe=False, reach_m=1e-6))
    controller.start(goal[None])
    assert run(controller) == 14 and len(arm.servos) == 14
    assert np.array_equal(arm.position_m, goal)


@pytest.mark.parametrize(("waypoints", "error", "words"), [
    (np.array([HOME_M, [0.0, 0.0, -0.05]]), ValueError, "waypoint 1"),  # above the box
    (np.array([[0.0, 0.0, -0.19]]), ValueError, "probe goal of waypoint 0"),  # probe below
    (np.array([HOME_M, HOME_M, [0.0, 0.0, -0.23]]), IKError, "waypoint 2"),  # too deep
])
def test_bad_goals_are_rejected_before_moving(waypoints, error, words):
    arm = FakeArm()
    params = ControlParams(workspace_min_m=(-0.2, -0.2, -0.25))
    params = params if error is IKError else ControlParams()
    controller = TrajectoryController(arm, params)
    with pytest.raises(error, match=words):
        controller.start(waypoints)
    assert arm.calls == [] and not controller.tick() and arm.calls == []


def test_start_refuses_a_disabled_arm_or_a_tip_outside_the_box():
    for arm in (FakeArm(state=OperatingState.DISABLED), FakeArm(start_m=[0.0, 0.0, -0.2])):
        with pytest.raises(ValueError):
            TrajectoryController(arm).start(PATH_M)
        assert arm.calls == []


def test_abort_stops_within_one_tick():
    arm = FakeArm()
    controller = TrajectoryController(arm)
    controller.start(PATH_M)
    for _ in range(5):
        assert controller.tick()
    with pytest.raises(RuntimeError):
        controller.start(PATH_M)
    controller.abort()
    assert arm.calls[-1] == ("hold", None) and len(arm.servos) == 5
    assert not controller.tick() and not controller.tick()
    assert len(arm.calls) == 6 and controller.aborted and not controller.done


def test_a_stuck_arm_times_out_and_holds():
    arm = FakeArm(lag=0.0)
    controller = TrajectoryController(arm, ControlParams(timeout_s=0.2))
    controller.start(PATH_M)
    ticks = run(controller)
    assert ticks == 20 and len(arm.servos) == 20  # 0.2 s at 100 Hz, then the fault
    assert arm.calls[-1] == ("hold", None)
    assert "not reached within 0.2 s" in controller.fault and "waypoint 0" in controller.fault
    assert not controller.done and not controller.tick() and len(arm.calls) == 21


def test_a_slow_arm_that_keeps_coming_closer_does_not_time_out():
    # An arm that covers a tenth of each step (a PID trailing its setpoint) takes ~10x the
    # kinematic time, longer than the timeout, over the first 25 mm leg; it is not stuck.
    arm = FakeArm(lag=0.1)
    controller = TrajectoryController(arm, ControlParams(timeout_s=0.5))
    far = HOME_M + np.array([[0.025, 0.0, 0.0], [0.025, 0.005, 0.0]])
    controller.start(far)
    ticks = run(controller)
    assert controller.done and controller.fault is None
    assert ticks * controller.params.period_s > 2 * controller.params.timeout_s


def test_an_arm_that_stops_halfway_times_out_from_where_it_stopped():
    arm = FakeArm(lag=1.0)
    controller = TrajectoryController(arm, ControlParams(timeout_s=0.3, probe=False))
    controller.start(HOME_M + np.array([[0.03, 0.0, 0.0], [0.03, 0.01, 0.0]]))
    for _ in range(20):  # 15 mm of the 30 mm leg
        assert controller.tick()
    arm.lag = 0.0  # blocked from here on
    ticks = run(controller)
    assert ticks == 30 and "not reached within 0.3 s" in controller.fault
    assert "waypoint 0" in controller.fault and "15.0 mm away" in controller.fault


def test_an_arm_that_leaves_enabled_faults_the_controller():
    arm = FakeArm()
    controller = TrajectoryController(arm)
    controller.start(PATH_M)
    assert controller.tick()
    arm.state = OperatingState.FAULT
    assert not controller.tick()
    assert "left ENABLED" in controller.fault and arm.calls[-1] == ("hold", None)
