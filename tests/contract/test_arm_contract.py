"""The arm port's contract (core.arm.Arm), held by the in-process arms: the simulated PSM
behind `sim.world.SimArm` and the in-memory fake. (The CRTK adapter's refusals arrive later,
as FAULT, not as exceptions: tests/ros/ holds it to CRTK's own semantics.)"""

import numpy as np
import pybullet
import pytest

from core.arm import Arm, ArmState, OperatingState
from core.kinematics import IKError
from core.ports import SteppingClock
from sim.psm import SimPSM
from sim.world import SimArm
from tests.mocks.arm import HOME_M, FakeArm


class SimHarness:
    def __init__(self):
        self.clock = SteppingClock()
        self.client = pybullet.connect(pybullet.DIRECT)
        self.psm = SimPSM(self.client)
        self.arm = SimArm(self.psm, self.clock)

    def settle(self):
        """One control period passes."""
        self.clock.advance(0.01)
        self.psm.tick(0.01)

    def close(self):
        pybullet.disconnect(self.client)


class FakeHarness:
    def __init__(self):
        self.clock = SteppingClock()
        self.arm = FakeArm(start_m=HOME_M, clock=self.clock.now_s,
                           state=OperatingState.DISABLED, homed=False)

    def settle(self):
        self.clock.advance(0.01)

    def close(self):
        pass


@pytest.fixture(params=["sim", "fake"])
def harness(request):
    h = SimHarness() if request.param == "sim" else FakeHarness()
    yield h
    h.close()


def ready(h):
    h.arm.enable()
    h.arm.home()
    h.settle()
    return h.arm


def test_it_is_an_arm_with_crtk_operating_states(harness):
    assert isinstance(harness.arm, Arm)
    state = harness.arm.operating_state()
    assert isinstance(state, ArmState) and state.state is OperatingState.DISABLED
    arm = ready(harness)
    state = arm.operating_state()
    assert state.state is OperatingState.ENABLED and state.is_homed


def test_reads_are_stamped_with_the_clock(harness):
    arm = ready(harness)
    harness.settle()
    for read, shape in ((arm.measured_cp, (4, 4)), (arm.setpoint_cp, (4, 4)),
                        (arm.measured_js, (3,))):
        value, t_s = read()
        assert np.asarray(value).shape == shape
        assert t_s == pytest.approx(harness.clock.now_s())


def test_commands_are_refused_until_enabled_and_homed(harness):
    with pytest.raises(ValueError):
        harness.arm.servo_cp(HOME_M + [0.0, 0.0, -0.01])


def test_servo_cp_is_followed_and_hold_stops_there(harness):
    arm = ready(harness)
    start = arm.measured_cp()[0][:3, 3]
    goal = start + np.array([0.0005, 0.0, -0.0005])
    arm.servo_cp(goal)
    harness.settle()
    np.testing.assert_allclose(arm.measured_cp()[0][:3, 3], goal, atol=1e-6)
    arm.hold()
    harness.settle()
    np.testing.assert_allclose(arm.setpoint_cp()[0][:3, 3], arm.measured_cp()[0][:3, 3],
                               atol=1e-6)


def test_an_unreachable_goal_is_refused_and_changes_nothing(harness):
    arm = ready(harness)
    before = arm.measured_cp()[0].copy()
    with pytest.raises(IKError):
        arm.servo_cp(np.array([0.0, 0.0, -0.001]))  # at the RCM
    harness.settle()
    np.testing.assert_allclose(arm.measured_cp()[0], before, atol=1e-9)


def test_disable_refuses_further_commands(harness):
    arm = ready(harness)
    arm.disable()
    assert arm.operating_state().state is OperatingState.DISABLED
    with pytest.raises(ValueError):
        arm.servo_cp(arm.measured_cp()[0][:3, 3])
