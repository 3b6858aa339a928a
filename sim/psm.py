"""A simulated da Vinci PSM with ClearField's straight suction tool, on PyBullet.

`SimPSM` is the simulated hardware on the URDF in `sim/psm.urdf`, with the dVRK's operating
states and CRTK command names; `sim.world.SimArm` puts it behind the loop's arm port
(`core.arm.Arm`, timestamped reads). `tick(dt_s)` drives the joints kinematically, exactly
to the setpoint by default or as a first-order lag (`tracking_time_constant_s`), and never
steps the physics. How it is driven, and why: docs/simulator.md.

Units: metres and radians; Cartesian positions are tip positions in the arm's base (RCM)
frame unless a name says `world`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pybullet

from core.arm import ArmState, OperatingState
from core.kinematics import fk, fk_tip, ik_tip, within_limits

__all__ = ["CONTROL_PERIOD_S", "MAX_JOINT_SPEED", "URDF_PATH", "SimPSM"]

URDF_PATH = Path(__file__).with_name("psm.urdf")
JOINT_NAMES = ("outer_yaw", "outer_pitch", "outer_insertion")
TIP_LINK_NAME = "tool_tip"
CONTROL_PERIOD_S = 0.01  # the dVRK's PSM control loop runs at 1 kHz; ClearField's at 100 Hz
# The dVRK's trajectory limits (mtsIntuitiveResearchKitPSM): 90 deg/s on yaw and pitch,
# 0.2 m/s on insertion. Its acceleration limits are not modelled.
MAX_JOINT_SPEED = np.array([math.radians(90.0), math.radians(90.0), 0.2])  # rad/s, rad/s, m/s
_SAMPLE_STEP_M = 0.0005  # a move's line is checked and interpolated every 0.5 mm
_HOLD_FORCE = (50.0, 50.0, 100.0)  # N m, N m, N: motors that hold if the caller steps physics


def _quaternion_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    """PyBullet's (x, y, z, w) quaternion of a 3x3 rotation matrix (Shepperd's method)."""
    t = np.trace(R)
    k = int(np.argmax([R[0, 0], R[1, 1], R[2, 2], t]))
    if k == 3:
        s = 2.0 * math.sqrt(1.0 + t)
        return ((R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s,
                s / 4.0)
    i, j, m = k, (k + 1) % 3, (k + 2) % 3
    s = 2.0 * math.sqrt(1.0 + R[i, i] - R[j, j] - R[m, m])
    q = np.empty(4)
    q[i], q[j], q[m] = s / 4.0, (R[j, i] + R[i, j]) / s, (R[m, i] + R[i, m]) / s
    q[3] = (R[m, j] - R[j, m]) / s
    return tuple(float(v) for v in q)


class _Move:
    """A straight-line tip move as joint samples along the line, timed at the speed limits.

    Every sample is checked with `ik_tip`; between samples the joints are interpolated
    linearly (a box in joint space is convex, so they stay within limits), which keeps the
    tip within micrometres of the line and each joint's speed at or under its limit for any
    tick length.
    """

    def __init__(self, q_start: np.ndarray, goal_m: np.ndarray):
        start_m = fk_tip(q_start)
        n = max(2, math.ceil(np.linalg.norm(goal_m - start_m) / _SAMPLE_STEP_M))
        s = np.linspace(0.0, 1.0, n + 1)
        # IKError propagates from any point of the line: nothing is changed or clipped.
        q = [q_start] + [ik_tip(start_m + si * (goal_m - start_m)) for si in s[1:]]
        self.q = np.array(q)
        step = np.abs(np.diff(self.q, axis=0)).max(axis=0)  # largest step of each joint
        self.duration_s = float(n * np.max(step / MAX_JOINT_SPEED))
        self.elapsed_s = 0.0

    def advance(self, dt_s: float) -> tuple[np.ndarray, bool]:
        """Joint setpoint after dt_s more, and whether the move has arrived."""
        self.elapsed_s += dt_s
        if self.elapsed_s >= self.duration_s:
            return self.q[-1].copy(), True
        x = self.elapsed_s / self.duration_s * (len(self.q) - 1)
        k = min(int(x), len(self.q) - 2)
        return self.q[k] + (x - k) * (self.q[k + 1] - self.q[k]), False


class SimPSM:
    """A PSM in a PyBullet client, driven kinematically at the control rate.

    States: DISABLED -> `enable()` -> ENABLED -> `home()` (immediate) -> homed. `servo_cp`
    and `move_cp` need ENABLED and homed; `disable()` and `fault()` hold and clear the homed
    flag, so the arm must be homed again; from FAULT, `enable()` is refused until `disable()`.
    A refused command (ValueError, or IKError for an unreachable target) changes nothing,
    not even a move in progress. The arm starts at `home_q`, DISABLED and not homed.

    Args:
        client: a PyBullet physics client id (e.g. from `pybullet.connect(pybullet.DIRECT)`).
        T_world_base: 4x4 rigid transform of the base (RCM) frame in the world, m;
            identity if None.
        home_q: joint positions `home()` goes to (rad, rad, m); within the joint limits.
        urdf_path: the arm's URDF.
        tracking_time_constant_s: the joints' first-order lag behind the setpoint, s
            (each tick closes 1 - exp(-dt / tau) of the gap); 0: exact at every tick.

    Raises:
        ValueError: for a malformed `T_world_base`, a `home_q` outside the limits or too
            close to the RCM, or a URDF without the PSM's joints.
    """

    def __init__(self, client: int, T_world_base: np.ndarray | None = None,
                 home_q: tuple[float, float, float] = (0.0, 0.0, 0.12),
                 urdf_path: str | Path = URDF_PATH, tracking_time_constant_s: float = 0.0):
        if not (math.isfinite(tracking_time_constant_s) and tracking_time_constant_s >= 0):
            raise ValueError("tracking_time_constant_s must be a finite number of seconds >= 0, "
                             f"got {tracking_time_constant_s}")
        self.tracking_time_constant_s = float(tracking_time_constant_s)
        T = np.eye(4) if T_world_base is None else np.array(T_world_base, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_base must be a finite 4x4 transform, got shape {T.shape}")
        R = T[:3, :3]
        if (not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0
                or not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0])):
            raise ValueError("T_world_base must be a rigid transform: an orthonormal rotation "
                             "with det +1 and a last row of [0, 0, 0, 1]")
        self.home_q = np.array(home_q, dtype=float)
        if self.home_q.shape != (3,) or not within_limits(self.home_q):
            raise ValueError(f"home_q {home_q} must be 3 joint positions within the limits")
        ik_tip(fk_tip(self.home_q))  # IKError (a ValueError) if home is too close to the RCM
        self.client = client
        self.T_world_base = T
        self._T_base_world = np.linalg.inv(T)
        self.body_id = pybullet.loadURDF(
            str(urdf_path), basePosition=T[:3, 3].tolist(), baseOrientation=_quaternion_xyzw(R),
            useFixedBase=True,
            flags=pybullet.URDF_USE_INERTIA_FROM_FILE | pybullet.URDF_USE_IMPLICIT_CYLINDER,
            physicsClientId=client)
        joints, links = {}, {}
        for j in range(pybullet.getNumJoints(self.body_id, physicsClientId=client)):
            info = pybullet.getJointInfo(self.body_id, j, physicsClientId=client)
            joints[info[1].decode()] = j
            links[info[12].decode()] = j
        missing = [n for n in JOINT_NAMES if n not in joints] + (
            [] if TIP_LINK_NAME in links else [TIP_LINK_NAME])
        if missing:
            raise ValueError(f"{urdf_path} lacks the PSM's {missing}")
        self._joints = [joints[n] for n in JOINT_NAMES]
        self._tip_link = links[TIP_LINK_NAME]
        self._state = OperatingState.DISABLED
        self._is_homed = False
        self._move: _Move | None = None
        self.fault_reason: str | None = None
        self._q_setpoint = self.home_q.copy()
        self._apply()

    # --- operating state -------------------------------------------------------------------

    def operating_state(self) -> ArmState:
        return ArmState(self._state, self._is_homed, self._move is not None)

    def enable(self) -> None:
        """Power the arm: DISABLED -> ENABLED (no-op if ENABLED).

        Raises:
            ValueError: in FAULT; `disable()` first.
        """
        if self._state is OperatingState.FAULT:
            raise ValueError(f"arm in FAULT ({self.fault_reason}); disable() before enable()")
        self._state = OperatingState.ENABLED

    def disable(self) -> None:
        """Hold where it is and go DISABLED; the arm must be homed again after enabling."""
        self.hold()
        self._state = OperatingState.DISABLED
        self._is_homed = False

    def fault(self, reason: str) -> None:
        """Hold and go to FAULT; commands are refused until disable(), enable(), home()."""
        self.hold()
        self._state = OperatingState.FAULT
        self._is_homed = False
        self.fault_reason = reason

    def home(self) -> None:
        """Put the joints at `home_q` at once (kinematically) and mark the arm homed.

        Raises:
            ValueError: unless ENABLED.
        """
        if self._state is not OperatingState.ENABLED:
            raise ValueError(f"home() needs the arm ENABLED, it is {self._state.value}")
        self._move = None
        self._q_setpoint = self.home_q.copy()
        self._apply()
        self._is_homed = True

    # --- measurements ----------------------------------------------------------------------

    def measured_js(self) -> np.ndarray:
        states = pybullet.getJointStates(self.body_id, self._joints, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def setpoint_js(self) -> np.ndarray:
        """(3,) joint setpoint the controller is aiming at (rad, rad, m)."""
        return self._q_setpoint.copy()

    def measured_cp(self) -> np.ndarray:
        """4x4 pose of the URDF's `tool_tip` link in the base frame (m), read from PyBullet."""
        return self._T_base_world @ self._tip_world()

    def setpoint_cp(self) -> np.ndarray:
        return fk(self._q_setpoint)

    def tip_world_m(self) -> np.ndarray:
        """(3,) measured tip position in the world frame, m."""
        return self._tip_world()[:3, 3]

    def shaft_world_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(rcm_world_m, tip_world_m): the two (3,) ends of the shaft's visible part, m."""
        return self.T_world_base[:3, 3].copy(), self.tip_world_m()

    # --- commands --------------------------------------------------------------------------

    def servo_cp(self, position_m: np.ndarray) -> None:
        """Immediate tip setpoint (3,) in the base frame, m; reached at the next `tick`.

        Cancels a move in progress. Raises ValueError unless ENABLED and homed, IKError if
        unreachable.
        """
        self._require_ready("servo_cp")
        q = ik_tip(position_m)
        self._move = None
        self._q_setpoint = q

    def move_cp(self, position_m: np.ndarray) -> None:
        """A straight-line tip move to (3,) in the base frame, m, at the dVRK's speed limits.

        Starts from the current setpoint and replaces a move in progress; `tick` advances it
        and `is_busy` holds until it arrives. Raises ValueError unless ENABLED and homed,
        IKError if any point of the line is unreachable (checked every 0.5 mm).
        """
        self._require_ready("move_cp")
        goal_m = np.asarray(position_m, dtype=float)
        ik_tip(goal_m)  # the goal's own error message first
        self._move = _Move(self._q_setpoint, goal_m)

    def hold(self) -> None:
        """Stop where the arm is: cancel any move; the setpoint becomes the measured joints."""
        self._move = None
        self._q_setpoint = self.measured_js()

    def tick(self, dt_s: float = CONTROL_PERIOD_S) -> None:
        """Advance the arm by one control period: a move's next setpoint, then the joints.

        Does not step the PyBullet physics.

        Raises:
            ValueError: if dt_s is not positive.
        """
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be a positive period in seconds, got {dt_s}")
        if self._move is not None:
            self._q_setpoint, arrived = self._move.advance(dt_s)
            if arrived:
                self._move = None
        if self.tracking_time_constant_s > 0.0:
            q = self.measured_js()
            gain = 1.0 - math.exp(-dt_s / self.tracking_time_constant_s)
            self._apply(q + gain * (self._q_setpoint - q))
        else:
            self._apply()

    # --- internals -------------------------------------------------------------------------

    def _require_ready(self, command: str) -> None:
        if self._state is not OperatingState.ENABLED or not self._is_homed:
            raise ValueError(f"{command} refused: the arm is {self._state.value} and "
                             f"{'homed' if self._is_homed else 'not homed'}; it must be "
                             "ENABLED and homed")

    def _apply(self, q_now: np.ndarray | None = None) -> None:
        """Write the joints into PyBullet (`q_now`, default the setpoint), motors to hold them.

        A point between two joint positions within the (convex) limits is within them too.
        """
        q_now = self._q_setpoint if q_now is None else q_now
        for j, q in zip(self._joints, q_now, strict=True):
            pybullet.resetJointState(self.body_id, j, float(q), 0.0, physicsClientId=self.client)
        pybullet.setJointMotorControlArray(
            self.body_id, self._joints, pybullet.POSITION_CONTROL,
            targetPositions=np.asarray(q_now).tolist(), forces=_HOLD_FORCE,
            physicsClientId=self.client)

    def _tip_world(self) -> np.ndarray:
        state = pybullet.getLinkState(self.body_id, self._tip_link, computeForwardKinematics=True,
                                      physicsClientId=self.client)
        T = np.eye(4)
        T[:3, :3] = np.reshape(pybullet.getMatrixFromQuaternion(state[5]), (3, 3))
        T[:3, 3] = state[4]
        return T
