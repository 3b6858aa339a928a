"""sim.psm: the URDF against the DH chain, and SimPSM's states, commands and moves."""

import itertools
import math

import numpy as np
import pybullet
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.arm import ArmState, OperatingState
from core.kinematics import JOINT_LIMITS, IKError, fk, fk_tip, ik_tip
from sim.psm import MAX_JOINT_SPEED, URDF_PATH, SimPSM

HOME_TIP_M = fk_tip(np.array([0.0, 0.0, 0.12]))  # (0, 0, -0.1044)


@pytest.fixture
def client():
    cid = pybullet.connect(pybullet.DIRECT)
    yield cid
    pybullet.disconnect(cid)


@pytest.fixture
def arm(client):
    """An arm enabled and homed, ready for commands."""
    psm = SimPSM(client)
    psm.enable()
    psm.home()
    return psm


@pytest.fixture(scope="module")
def bare_urdf():
    """The URDF alone in its own client: (client, body, tip link index)."""
    cid = pybullet.connect(pybullet.DIRECT)
    body = pybullet.loadURDF(str(URDF_PATH), useFixedBase=True, physicsClientId=cid)
    names = {pybullet.getJointInfo(body, j, physicsClientId=cid)[12].decode(): j
             for j in range(pybullet.getNumJoints(body, physicsClientId=cid))}
    yield cid, body, names["tool_tip"]
    pybullet.disconnect(cid)


def urdf_tip_pose(bare_urdf, q):
    cid, body, tip = bare_urdf
    for j, value in enumerate(q):  # joints 0, 1, 2 are yaw, pitch, insertion
        pybullet.resetJointState(body, j, value, physicsClientId=cid)
    state = pybullet.getLinkState(body, tip, computeForwardKinematics=True, physicsClientId=cid)
    return np.array(state[4]), np.reshape(pybullet.getMatrixFromQuaternion(state[5]), (3, 3))


def random_rigid(seed):
    rng = np.random.default_rng(seed)
    Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q @ np.diag(np.sign(np.diag(R)))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Q, rng.uniform(-0.5, 0.5, 3)
    return T


# --- the URDF ------------------------------------------------------------------------------

@settings(max_examples=30, deadline=None)
@given(st.tuples(*(st.floats(float(lo), float(hi)) for lo, hi in JOINT_LIMITS)))
def test_urdf_tip_matches_the_dh_chain(bare_urdf, q):
    position_m, R = urdf_tip_pose(bare_urdf, q)
    np.testing.assert_allclose(position_m, fk_tip(np.array(q)), atol=1e-6)
    np.testing.assert_allclose(position_m, fk(np.array(q))[:3, 3], atol=1e-6)
    np.testing.assert_allclose(R, fk(np.array(q))[:3, :3], atol=1e-6)


@pytest.mark.parametrize("q", list(itertools.product(*JOINT_LIMITS)))
def test_urdf_tip_matches_at_the_limit_corners(bare_urdf, q):
    position_m, R = urdf_tip_pose(bare_urdf, q)
    np.testing.assert_allclose(position_m, fk_tip(np.array(q)), atol=1e-6)
    np.testing.assert_allclose(R, fk(np.array(q))[:3, :3], atol=1e-6)


def test_urdf_joint_limits_are_the_kinematics_limits(bare_urdf):
    cid, body, _ = bare_urdf
    for j, (lo, hi) in enumerate(JOINT_LIMITS):
        info = pybullet.getJointInfo(body, j, physicsClientId=cid)
        assert (info[8], info[9]) == (lo, hi)


def test_only_the_shaft_collides(client):
    body = SimPSM(client).body_id
    shapes = [pybullet.getCollisionShapeData(body, link, physicsClientId=client)
              for link in range(-1, pybullet.getNumJoints(body, physicsClientId=client))]
    colliding = [s for link_shapes in shapes for s in link_shapes]
    assert len(colliding) == 1 and colliding[0][2] == pybullet.GEOM_CYLINDER
    assert colliding[0][3][1] == pytest.approx(0.0025)  # radius: a 5 mm shaft


# --- placement and measurements -------------------------------------------------------------

def test_measured_cp_is_the_urdf_tip_in_the_base_frame(client):
    T_world_base = random_rigid(3)
    psm = SimPSM(client, T_world_base)
    np.testing.assert_allclose(psm.measured_js(), [0.0, 0.0, 0.12], atol=1e-12)
    np.testing.assert_allclose(psm.measured_cp(), fk(np.array([0.0, 0.0, 0.12])), atol=1e-6)
    np.testing.assert_allclose(psm.tip_world_m(), T_world_base[:3, :3] @ HOME_TIP_M
                               + T_world_base[:3, 3], atol=1e-6)
    rcm_world_m, tip_world_m = psm.shaft_world_m()
    np.testing.assert_allclose(rcm_world_m, T_world_base[:3, 3])
    np.testing.assert_allclose(tip_world_m, psm.tip_world_m())


def test_placement_is_honoured_after_moving(client):
    T_world_base = random_rigid(7)
    psm = SimPSM(client, T_world_base)
    psm.enable()
    psm.home()
    target_m = np.array([0.03, -0.02, -0.15])
    psm.servo_cp(target_m)
    psm.tick()
    np.testing.assert_allclose(psm.measured_cp()[:3, 3], target_m, atol=1e-6)
    np.testing.assert_allclose(psm.tip_world_m(), (T_world_base @ [*target_m, 1.0])[:3],
                               atol=1e-6)


@pytest.mark.parametrize("T", [np.eye(3), np.diag([1.0, 1.0, -1.0, 1.0]), 2 * np.eye(4)])
def test_a_bad_placement_is_refused(client, T):
    with pytest.raises(ValueError, match="T_world_base"):
        SimPSM(client, T)


def test_a_bad_home_is_refused(client):
    with pytest.raises(ValueError, match="home_q"):
        SimPSM(client, home_q=(0.0, 0.0, 0.3))
    with pytest.raises(IKError, match="RCM"):
        SimPSM(client, home_q=(0.0, 0.0, 0.05))  # within limits, but 33 mm from the RCM


# --- the state machine ----------------------------------------------------------------------

def test_commands_need_enabled_and_homed(client):
    psm = SimPSM(client)
    assert psm.operating_state().state is OperatingState.DISABLED
    assert not psm.operating_state().is_homed
    for command in (psm.servo_cp, psm.move_cp):
        with pytest.raises(ValueError, match="DISABLED"):
            command(HOME_TIP_M)
    with pytest.raises(ValueError, match="ENABLED"):
        psm.home()
    psm.enable()
    assert psm.operating_state().state is OperatingState.ENABLED
    with pytest.raises(ValueError, match="not homed"):
        psm.servo_cp(HOME_TIP_M)
    psm.home()
    state = psm.operating_state()
    assert state.is_homed and not state.is_busy
    np.testing.assert_allclose(psm.measured_js(), psm.home_q)
    psm.servo_cp(HOME_TIP_M + [0.0, 0.0, -0.01])


def test_disable_needs_homing_again(arm):
    arm.disable()
    assert arm.operating_state().state is OperatingState.DISABLED
    arm.enable()
    with pytest.raises(ValueError, match="not homed"):
        arm.servo_cp(HOME_TIP_M)


def test_fault_refuses_commands_until_disable_enable_home(arm):
    arm.move_cp(HOME_TIP_M + [0.02, 0.0, 0.0])
    arm.tick()
    arm.fault("watchdog")
    held = arm.measured_js()
    assert arm.operating_state() == ArmState(OperatingState.FAULT, False, False)
    with pytest.raises(ValueError, match="FAULT"):
        arm.servo_cp(HOME_TIP_M)
    with pytest.raises(ValueError, match="watchdog"):
        arm.enable()
    arm.tick()
    np.testing.assert_array_equal(arm.measured_js(), held)
    arm.disable()
    arm.enable()
    with pytest.raises(ValueError, match="not homed"):
        arm.move_cp(HOME_TIP_M)
    arm.home()
    arm.servo_cp(HOME_TIP_M)


# --- servo_cp and refusals ------------------------------------------------------------------

def test_servo_cp_puts_the_measured_tip_there(arm):
    target_m = fk_tip(np.array([0.4, -0.3, 0.2]))
    arm.servo_cp(target_m)
    np.testing.assert_allclose(arm.setpoint_cp()[:3, 3], target_m, atol=1e-12)
    arm.tick()
    np.testing.assert_allclose(arm.measured_cp()[:3, 3], target_m, atol=1e-6)
    np.testing.assert_allclose(arm.measured_cp(), fk(arm.measured_js()), atol=1e-6)
    arm.tick()  # stays there, no overshoot
    np.testing.assert_allclose(arm.measured_cp()[:3, 3], target_m, atol=1e-6)


UNREACHABLE_M = {
    "too close to the RCM": np.array([0.0, 0.0, -0.03]),
    "beyond insertion": np.array([0.0, 0.0, -0.23]),  # L at most 0.2244 m
    "beyond pitch": 0.1 * np.array([0.0, -math.sin(1.0), -math.cos(1.0)]),
    "beyond yaw": 0.1 * np.array([math.sin(1.7), 0.0, -math.cos(1.7)]),
}


@pytest.mark.parametrize("case", sorted(UNREACHABLE_M))
@pytest.mark.parametrize("command", ["servo_cp", "move_cp"])
def test_unreachable_targets_raise_and_leave_the_arm(arm, case, command):
    before_js, before_sp = arm.measured_js(), arm.setpoint_js()
    with pytest.raises(IKError):
        getattr(arm, command)(UNREACHABLE_M[case])
    for _ in range(3):
        arm.tick()
    np.testing.assert_array_equal(arm.measured_js(), before_js)
    np.testing.assert_array_equal(arm.setpoint_js(), before_sp)
    assert not arm.operating_state().is_busy


def test_move_cp_refuses_a_line_through_the_rcm_zone(arm):
    # Both ends are reachable; the straight line between them passes 32 mm from the RCM.
    side_m = 0.06 * np.array([math.sin(1.0), 0.0, -math.cos(1.0)])
    arm.servo_cp(side_m)
    arm.tick()
    ik_tip(side_m * [-1, 1, 1])
    with pytest.raises(IKError, match="RCM"):
        arm.move_cp(side_m * [-1, 1, 1])
    assert not arm.operating_state().is_busy
    np.testing.assert_allclose(arm.measured_cp()[:3, 3], side_m, atol=1e-6)


# --- move_cp and hold -----------------------------------------------------------------------

def run_move(arm, goal_m, max_ticks=500):
    """Tick until the move arrives; returns the measured joints of every tick."""
    qs = [arm.measured_js()]
    arm.move_cp(goal_m)
    assert arm.operating_state().is_busy
    while arm.operating_state().is_busy:
        arm.tick()
        qs.append(arm.measured_js())
        assert len(qs) <= max_ticks
    return np.array(qs)


@pytest.mark.parametrize("goal_m", [fk_tip(np.array([0.9, 0.5, 0.2])),  # mostly yaw
                                    np.array([0.0, 0.0, -0.2]),  # pure insertion
                                    np.array([0.05, 0.04, -0.06])])  # close to the RCM
def test_move_cp_respects_the_speed_limits_and_arrives(arm, goal_m):
    start_m = arm.measured_cp()[:3, 3]
    qs = run_move(arm, goal_m)
    speed = np.abs(np.diff(qs, axis=0)) / 0.01
    assert np.all(speed <= MAX_JOINT_SPEED * (1 + 1e-9))
    assert np.any(speed.max(axis=0) >= 0.95 * MAX_JOINT_SPEED)  # and no slower than need be
    np.testing.assert_allclose(arm.measured_cp()[:3, 3], goal_m, atol=1e-6)
    # The tip went along the straight line.
    tips = np.array([fk_tip(q) for q in qs])
    direction = (goal_m - start_m) / np.linalg.norm(goal_m - start_m)
    off_line = (tips - start_m) - np.outer((tips - start_m) @ direction, direction)
    assert np.linalg.norm(off_line, axis=1).max() < 1e-5


def test_move_cp_with_uneven_ticks_still_respects_the_limits(arm):
    arm.move_cp(np.array([0.0, 0.0, -0.2]))
    q_before, dts = arm.measured_js(), [0.003, 0.017, 0.01, 0.025] * 40
    for dt_s in dts:
        arm.tick(dt_s)
        q = arm.measured_js()
        assert np.all(np.abs(q - q_before) <= MAX_JOINT_SPEED * dt_s * (1 + 1e-9))
        q_before = q
    assert not arm.operating_state().is_busy


def test_hold_during_a_move_stops_within_one_tick(arm):
    arm.move_cp(fk_tip(np.array([0.9, 0.0, 0.12])))
    for _ in range(10):
        arm.tick()
    arm.hold()
    held = arm.measured_js()
    assert not arm.operating_state().is_busy
    np.testing.assert_array_equal(arm.setpoint_js(), held)
    for _ in range(5):
        arm.tick()
    np.testing.assert_array_equal(arm.measured_js(), held)


def test_servo_cp_cancels_a_move(arm):
    arm.move_cp(fk_tip(np.array([0.9, 0.0, 0.12])))
    arm.tick()
    arm.servo_cp(HOME_TIP_M)
    assert not arm.operating_state().is_busy
    arm.tick()
    np.testing.assert_allclose(arm.measured_cp()[:3, 3], HOME_TIP_M, atol=1e-6)


def test_the_arm_holds_if_the_caller_steps_physics(arm, client):
    pybullet.setGravity(0, 0, -9.81, physicsClientId=client)
    target_m = fk_tip(np.array([0.5, 0.4, 0.2]))
    arm.servo_cp(target_m)
    arm.tick()
    for _ in range(10):  # a 10 ms control period at PyBullet's default 240 Hz
        pybullet.stepSimulation(physicsClientId=client)
    np.testing.assert_allclose(arm.measured_cp()[:3, 3], target_m, atol=1e-4)
    arm.tick()
    np.testing.assert_allclose(arm.measured_cp()[:3, 3], target_m, atol=1e-6)


def test_two_arms_in_two_clients_do_not_interfere():
    clients = [pybullet.connect(pybullet.DIRECT) for _ in range(2)]
    try:
        arms = [SimPSM(c, random_rigid(i)) for i, c in enumerate(clients)]
        targets_m = [np.array([0.03, 0.0, -0.12]), np.array([-0.04, 0.05, -0.18])]
        for psm in arms:
            psm.enable()
            psm.home()
        arms[0].servo_cp(targets_m[0])
        arms[0].tick()
        np.testing.assert_allclose(arms[1].measured_cp()[:3, 3], HOME_TIP_M, atol=1e-6)
        arms[1].move_cp(targets_m[1])
        while arms[1].operating_state().is_busy:
            arms[1].tick()
            arms[0].tick()
        for psm, target_m in zip(arms, targets_m, strict=True):
            np.testing.assert_allclose(psm.measured_cp()[:3, 3], target_m, atol=1e-6)
    finally:
        for c in clients:
            pybullet.disconnect(c)


def test_tick_refuses_a_non_positive_period(arm):
    with pytest.raises(ValueError, match="dt_s"):
        arm.tick(0.0)


def test_a_tracking_lag_closes_a_fixed_fraction_of_the_gap_each_tick(client):
    tau_s = 0.05
    psm = SimPSM(client, tracking_time_constant_s=tau_s)
    psm.enable()
    psm.home()
    q0 = psm.measured_js()
    goal_m = HOME_TIP_M + np.array([0.0, 0.0, -0.01])
    psm.servo_cp(goal_m)
    q_goal = ik_tip(goal_m)
    gain = 1.0 - math.exp(-0.01 / tau_s)
    psm.tick(0.01)
    np.testing.assert_allclose(psm.measured_js(), q0 + gain * (q_goal - q0), atol=1e-9)
    for _ in range(100):  # 1 s, 20 time constants
        psm.tick(0.01)
    np.testing.assert_allclose(psm.measured_cp()[:3, 3], goal_m, atol=1e-6)
    np.testing.assert_allclose(psm.setpoint_js(), q_goal)


def test_a_negative_tracking_lag_is_refused(client):
    with pytest.raises(ValueError, match="tracking_time_constant_s"):
        SimPSM(client, tracking_time_constant_s=-0.01)
