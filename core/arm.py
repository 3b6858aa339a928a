"""The arm port: a PSM behind a small interface named as the CRTK conventions dVRK users know.

Reads return the value and the time it was measured, as the dVRK's own client does with
`extra=True`: `measured_cp() -> (T, t_s)`. Time belongs to the loop's clock, so the port
has no `tick`. Cartesian positions are tip positions in the arm's base frame (the RCM), in
metres; a straight tool's orientation follows from its position (see core.kinematics), so
`servo_cp` and `move_cp` take positions. `sim.world.SimArm` implements it on the simulated
PSM; `app.ros.crtk.CrtkArm` implements it over CRTK and ROS 1 for a dVRK.
"""

from __future__ import annotations

import abc
import enum
from dataclasses import dataclass

import numpy as np

__all__ = ["Arm", "ArmState", "OperatingState"]


class OperatingState(enum.Enum):
    """CRTK operating states."""

    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


@dataclass(frozen=True)
class ArmState:
    """crtk_msgs/OperatingState: the state and its two flags."""

    state: OperatingState
    is_homed: bool
    is_busy: bool


class Arm(abc.ABC):
    """A PSM as a supervising program sees it (CRTK names).

    Commands are refused (ValueError, or core.kinematics.IKError for unreachable targets)
    unless the arm is ENABLED and homed; nothing is clipped silently.
    """

    @abc.abstractmethod
    def operating_state(self) -> ArmState: ...

    @abc.abstractmethod
    def enable(self) -> None: ...

    @abc.abstractmethod
    def disable(self) -> None: ...

    @abc.abstractmethod
    def home(self) -> None:
        """Move to the home joint positions and mark the arm homed."""

    @abc.abstractmethod
    def measured_js(self) -> tuple[np.ndarray, float]:
        """((3,) measured joints: outer yaw (rad), outer pitch (rad), insertion (m), t_s)."""

    @abc.abstractmethod
    def measured_cp(self) -> tuple[np.ndarray, float]:
        """(4x4 measured tip pose in the base frame (m), the time it was measured (s))."""

    @abc.abstractmethod
    def setpoint_cp(self) -> tuple[np.ndarray, float]:
        """(4x4 pose the low-level controller is aiming at, its time (s))."""

    @abc.abstractmethod
    def servo_cp(self, position_m: np.ndarray) -> None:
        """Immediate tip setpoint (3,) in the base frame, m; the newest replaces the last."""

    @abc.abstractmethod
    def move_cp(self, position_m: np.ndarray) -> None:
        """A planned move of the tip to (3,) in the base frame; `is_busy` until there."""

    @abc.abstractmethod
    def hold(self) -> None:
        """Stop where the arm is: the setpoint becomes the measured position."""
