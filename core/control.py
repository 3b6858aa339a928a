"""Following the suction path: the bounded step law of Sec. IV-D, probing, limits, faults.

Every control period (100 Hz) the tip's setpoint moves at most gamma_s = 0.75 mm along the
straight line to the current goal (eqs. 12-13); a goal counts as reached once the tip is
within 2 mm of it. At every waypoint the tool probes 5 mm along gravity and back. Every
goal is checked against the joint limits and the workspace box before anything moves; a tip
that comes no closer to its goal for 5 s is a stuck arm, and holds.

Positions are tip positions in the arm's base frame, in metres; the goals arrive already
in that frame. Where this departs from eq. 13: docs/algorithm.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import NDArray

from core.arm import Arm, OperatingState
from core.kinematics import IKError, ik_tip

__all__ = ["TICK_S", "ControlParams", "TrajectoryController", "expand_goals", "step_towards"]

_BOX_TOL_M = 1e-6  # rounding slack on the workspace box's faces


@dataclass(frozen=True)
class ControlParams:
    """Trajectory following parameters, Sec. IV-D defaults.

    The default workspace is a box under the RCM that `ik_tip` reaches everywhere
    (tip 60 to 214 mm from the RCM, outer pitch at most 0.86 rad); set it to the scene's.
    """

    step_m: float = 0.75e-3  # gamma_s, maximum step per control period, Sec. IV-D
    rate_hz: float = 100.0  # control rate, Sec. IV-D
    reach_m: float = 2e-3  # a goal is reached once ||d_t|| <= 2 mm, Sec. IV-D
    probe: bool = True  # probe in and out along gravity at every waypoint, Sec. IV-D
    probe_depth_m: float = 5e-3  # the probe's extra travel along gravity, Sec. IV-D
    workspace_min_m: tuple[float, float, float] = (-0.07, -0.07, -0.19)  # base frame
    workspace_max_m: tuple[float, float, float] = (0.07, 0.07, -0.06)  # base frame
    gravity_base: tuple[float, float, float] = (0.0, 0.0, -1.0)  # unit vector, base frame
    # Not in the paper: how long the tip may go without coming progress_m closer to its goal
    # (waypoint or probe goal) before the arm counts as stuck. Progress, not the goal's whole
    # time: an arm that trails its setpoints (a PID, a stale measured_cp over ROS) covers the
    # default box's longest move (~0.2 m, 2.7 s at 0.75 mm per 10 ms) several times slower.
    timeout_s: float = 5.0
    progress_m: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("step_m", "rate_hz", "reach_m", "timeout_s", "progress_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if not (math.isfinite(self.probe_depth_m) and self.probe_depth_m >= 0):
            raise ValueError(f"probe_depth_m must be finite and >= 0, got {self.probe_depth_m}")
        low = np.asarray(self.workspace_min_m, float)
        high = np.asarray(self.workspace_max_m, float)
        if low.shape != (3,) or high.shape != (3,) or not np.all(np.isfinite([low, high])):
            raise ValueError("workspace_min_m and workspace_max_m must be finite (x, y, z) in m")
        if not np.all(low < high):
            raise ValueError(f"workspace_min_m {low} must lie below workspace_max_m {high}")
        gravity = np.asarray(self.gravity_base, float)
        if gravity.shape != (3,) or not abs(float(np.linalg.norm(gravity)) - 1.0) < 1e-6:
            raise ValueError(f"gravity_base must be a (3,) unit vector, got {gravity}")
        for name in ("workspace_min_m", "workspace_max_m", "gravity_base"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))

    @property
    def period_s(self) -> float:
        """One control period, s."""
        return 1.0 / self.rate_hz

    @property
    def timeout_ticks(self) -> int:
        """timeout_s in control periods (rounded up)."""
        return math.ceil(self.timeout_s * self.rate_hz - 1e-9)

    def in_workspace(self, position_m: np.ndarray) -> bool:
        """Whether a (3,) base-frame position (m) lies in the workspace box (1 um slack)."""
        p = np.asarray(position_m, float)
        return bool(np.all(p >= np.subtract(self.workspace_min_m, _BOX_TOL_M))
                    and np.all(p <= np.add(self.workspace_max_m, _BOX_TOL_M)))


def step_towards(current: np.ndarray, goal: np.ndarray, step_m: float) -> np.ndarray:
    """Eqs. (12)-(13): the next setpoint, at most `step_m` along the line to the goal.

    Args:
        current: (3,) current position b_t (m).
        goal: (3,) goal position b^g in the same frame (m).
        step_m: maximum step gamma_s (m), > 0.

    Returns:
        float64 (3,): `goal` itself when ||goal - current|| <= step_m (exact arrival),
        otherwise current + step_m * d / ||d||.
    """
    current, goal = np.asarray(current, float), np.asarray(goal, float)
    if current.shape != (3,) or goal.shape != (3,):
        raise ValueError(f"current and goal must be (3,), got {current.shape}, {goal.shape}")
    if not step_m > 0:
        raise ValueError(f"step_m must be > 0, got {step_m}")
    d = goal - current
    distance = float(np.linalg.norm(d))
    if distance <= step_m:
        return goal.copy()
    return cast(NDArray[np.float64], current + (step_m / distance) * d)


def expand_goals(waypoints_base: np.ndarray, params: ControlParams = ControlParams()
                 ) -> np.ndarray:
    """The goal sequence for a path: with probing, [w, w + probe_depth * g, w] per waypoint.

    Args:
        waypoints_base: (N, 3) waypoints in the base frame (m), N >= 1.
        params: the probe switch, depth (m) and gravity direction.

    Returns:
        float64 (3N, 3) goals if probing, else a (N, 3) copy.
    """
    w = np.asarray(waypoints_base, float)
    if w.ndim != 2 or w.shape[1] != 3 or len(w) == 0 or not np.all(np.isfinite(w)):
        raise ValueError(f"waypoints must be a finite (N, 3) array with N >= 1, got {w.shape}")
    if not params.probe:
        return w.copy()
    down = w + params.probe_depth_m * np.asarray(params.gravity_base)
    return np.stack([w, down, w], axis=1).reshape(-1, 3)


# One control period at the paper's 100 Hz (Sec. IV-D): every clock that steps the loop,
# simulated or on the wall, ticks by this.
TICK_S = 1.0 / ControlParams.rate_hz


class TrajectoryController:
    """Drives an arm through the goals of a path, one `tick()` per control period.

    The stateful twin of `step_towards`: each tick steps from the arm's *measured* tip
    position (b_t in eq. 12, from `arm.measured_cp()`), so a setpoint is never more than step_m
    from where the tip really is, even if the arm lags or is blocked. A goal is reached when
    the measured tip is within reach_m of it. The controller's clock counts ticks: the
    caller calls `tick()` every 1 / rate_hz seconds (no sleeping here).

    After `done` the last setpoint stays in force. On `abort()` or a fault the arm is sent
    `hold()` and no further command follows; `fault` says why.
    """

    def __init__(self, arm: Arm, params: ControlParams = ControlParams()) -> None:
        self.arm, self.params = arm, params
        self._goals = np.zeros((0, 3))
        self._index = 0
        self._ticks = 0
        self._ticks_on_goal = 0
        self._closest_m = math.inf  # the tip's closest approach to the goal since progress
        self._length_m = 0.0
        self._last_m: np.ndarray | None = None
        self._running = self._done = self._aborted = False
        self._fault: str | None = None

    def _describe(self, k: int) -> str:
        if not self.params.probe:
            return f"waypoint {k}"
        kind = ("waypoint", "probe goal of waypoint", "return to waypoint")[k % 3]
        return f"{kind} {k // 3}"

    def start(self, waypoints_base_m: np.ndarray) -> None:
        """Check the whole path, then begin following it; nothing is sent here.

        Args:
            waypoints_base_m: (N, 3) waypoints, tip positions in the base frame (m).

        Raises:
            ValueError: a goal outside the workspace box (the message names the first, by
                waypoint index), the arm not ENABLED and homed, or its tip outside the box.
            IKError: a goal `ik_tip` cannot reach (the first one, by waypoint index).
            RuntimeError: if a path is already running.
        """
        if self._running:
            raise RuntimeError("a path is already running; abort() it first")
        goals = expand_goals(waypoints_base_m, self.params)
        for k, goal in enumerate(goals):
            where = f"{self._describe(k)} at {np.round(1e3 * goal, 2).tolist()} mm"
            if not self.params.in_workspace(goal):
                raise ValueError(f"{where} lies outside the workspace box "
                                 f"{self.params.workspace_min_m}..{self.params.workspace_max_m} m")
            try:
                ik_tip(goal)
            except IKError as error:
                raise IKError(f"{where} is unreachable: {error}") from error
        state = self.arm.operating_state()
        if state.state is not OperatingState.ENABLED or not state.is_homed:
            raise ValueError(f"the arm must be ENABLED and homed, it is {state.state.value} "
                             f"(homed: {state.is_homed})")
        tip_m = self._measured()
        if not self.params.in_workspace(tip_m):
            raise ValueError(f"the tip at {np.round(1e3 * tip_m, 2).tolist()} mm is outside "
                             "the workspace box; bring it inside first")
        self._goals, self._index = goals, 0
        self._ticks = self._ticks_on_goal = 0
        self._closest_m = math.inf
        self._length_m, self._last_m = 0.0, tip_m
        self._running, self._done, self._aborted, self._fault = True, False, False, None

    def _measured(self) -> np.ndarray:
        return np.asarray(self.arm.measured_cp()[0], float)[:3, 3].copy()

    def tick(self) -> bool:
        """One control period: step towards the current goal and send it with `servo_cp`.

        Returns:
            True if a setpoint was sent (the path is still running); False once it is done,
            aborted or faulted, or before `start()`.
        """
        if not self._running:
            return False
        p = self.params
        state = self.arm.operating_state()
        if state.state is not OperatingState.ENABLED:
            return self._stop(f"the arm left ENABLED (now {state.state.value})")
        tip_m = self._measured()
        self._length_m += float(np.linalg.norm(tip_m - self._last_m))
        self._last_m = tip_m
        while np.linalg.norm(self._goals[self._index] - tip_m) <= p.reach_m:
            self._index += 1
            self._ticks_on_goal, self._closest_m = 0, math.inf
            if self._index == len(self._goals):
                self._running, self._done = False, True
                return False
        goal = self._goals[self._index]
        distance_m = float(np.linalg.norm(goal - tip_m))
        if distance_m <= self._closest_m - p.progress_m:  # progress: the clock starts again
            self._ticks_on_goal, self._closest_m = 0, distance_m
        if self._ticks_on_goal >= p.timeout_ticks:
            return self._stop(f"{self._describe(self._index)} not reached within {p.timeout_s} s "
                              f"of the tip's last {1e3 * p.progress_m:g} mm towards it (tip "
                              f"{1e3 * distance_m:.1f} mm away)")
        setpoint = step_towards(tip_m, goal, p.step_m)
        if not p.in_workspace(setpoint):
            return self._stop(f"setpoint {np.round(1e3 * setpoint, 2).tolist()} mm would "
                              "leave the workspace box")
        try:
            ik_tip(setpoint)
            self.arm.servo_cp(setpoint)
        except ValueError as error:  # IKError included: joint limits, or the arm refused
            return self._stop(f"setpoint {np.round(1e3 * setpoint, 2).tolist()} mm "
                              f"refused: {error}")
        self._ticks += 1
        self._ticks_on_goal += 1
        return True

    def _stop(self, reason: str | None) -> bool:
        self._running = False
        self._fault = reason
        try:
            self.arm.hold()
        except ValueError as error:  # the arm may refuse even that; say so, do not hide it
            self._fault = f"{reason or 'aborted'}; hold() refused: {error}"
        return False

    def abort(self) -> None:
        """Hold the arm where it is now and stop; no further command is sent."""
        self._aborted = True
        self._stop(self._fault)

    @property
    def running(self) -> bool:
        return self._running

    @property
    def done(self) -> bool:
        """Every goal reached."""
        return self._done

    @property
    def aborted(self) -> bool:
        return self._aborted

    @property
    def fault(self) -> str | None:
        """Why the controller stopped itself (timeout, limit, arm refusal), else None."""
        return self._fault

    @property
    def goals(self) -> np.ndarray:
        """(M, 3) the goal sequence being followed (base frame, m), probe goals included."""
        return self._goals.copy()

    @property
    def goal_index(self) -> int:
        """Index into `goals` of the current goal (len(goals) once done)."""
        return self._index

    @property
    def progress(self) -> float:
        """Fraction of goals reached, 0..1."""
        return self._index / len(self._goals) if len(self._goals) else 0.0

    @property
    def path_length_m(self) -> float:
        """Distance the measured tip travelled since `start()`, m (sum of tick-to-tick moves)."""
        return self._length_m

    @property
    def elapsed_s(self) -> float:
        """Control periods that sent a setpoint, times the period, s."""
        return self._ticks * self.params.period_s
