"""An in-memory PSM behind the arm port: no physics, no clock of its own."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from core.arm import Arm, ArmState, OperatingState
from core.kinematics import ik_tip

HOME_M = np.array([0.0, 0.0, -0.12])


class FakeArm(Arm):
    """Measured tip = last command (lag 1), a first-order lag (0 < lag < 1), or stuck (0).

    The lag applies once per servo_cp call, i.e. per control period. Every call is recorded.
    Reads carry the time of `clock()` (0.0 without one). `fail_after` servo_cp calls, the
    arm goes to FAULT, as a real arm does when a joint stops following.
    """

    def __init__(self, start_m=HOME_M, lag: float = 1.0, state=OperatingState.ENABLED,
                 clock: Callable[[], float] | None = None, homed: bool = True,
                 fail_after: int | None = None):
        self.position_m = np.array(start_m, float)
        self.lag, self.state, self.homed = lag, state, homed
        self.clock = clock or (lambda: 0.0)
        self.fail_after = fail_after
        self.calls: list[tuple[str, np.ndarray | None]] = []
        self.trace_m = [self.position_m.copy()]
        self.setpoint_m = self.position_m.copy()

    def operating_state(self) -> ArmState:
        return ArmState(self.state, is_homed=self.homed, is_busy=False)

    def enable(self) -> None:
        if self.state is OperatingState.FAULT:
            raise ValueError("arm in FAULT; disable() before enable()")
        self.state = OperatingState.ENABLED

    def disable(self) -> None:
        self.hold()
        self.state, self.homed = OperatingState.DISABLED, False

    def home(self) -> None:
        if self.state is not OperatingState.ENABLED:
            raise ValueError("home() needs the arm ENABLED")
        self.homed = True

    def measured_js(self):
        return ik_tip(self.position_m), self.clock()

    def measured_cp(self):
        pose = np.eye(4)
        pose[:3, 3] = self.position_m
        return pose, self.clock()

    def setpoint_cp(self):
        pose = np.eye(4)
        pose[:3, 3] = self.setpoint_m
        return pose, self.clock()

    def _require_ready(self, command: str) -> None:
        if self.state is not OperatingState.ENABLED or not self.homed:
            raise ValueError(f"{command} refused: the arm is {self.state.value}")

    def servo_cp(self, position_m) -> None:
        self._require_ready("servo_cp")
        ik_tip(position_m)
        if self.fail_after is not None and len(self.servos) >= self.fail_after:
            self.state = OperatingState.FAULT
            raise ValueError("servo_cp refused: the arm went to FAULT (joint tracking error)")
        self.calls.append(("servo_cp", np.array(position_m, float)))
        self.setpoint_m = np.array(position_m, float)
        self.position_m = self.position_m + self.lag * (self.setpoint_m - self.position_m)
        self.trace_m.append(self.position_m.copy())

    def move_cp(self, position_m) -> None:
        self.servo_cp(position_m)

    def hold(self) -> None:
        self.calls.append(("hold", None))
        self.setpoint_m = self.position_m.copy()

    @property
    def servos(self) -> list[np.ndarray]:
        return [p for name, p in self.calls if name == "servo_cp"]

    @property
    def holds(self) -> int:
        return sum(name == "hold" for name, _ in self.calls)
