"""The autonomy loop: detect, propose, decide, execute, rest or re-plan; the world behind ports.

One `AutonomyLoop.step()` is one control period (100 Hz, Sec. IV-D). Each step it follows
the approved trajectory, reads the newest camera frame through `core.Pipeline`, turns a
ready trajectory into a `Proposal` lifted into the arm's base frame, and asks the execution
hook what to do with it: the benchmark approves at once (simulated arm only), the
supervision app asks the surgeon. The simulator, a video file and a dVRK run this one loop.

Holds the loop decides by itself (a fault: the arm refused or left ENABLED, a stale pose,
a camera that stalls, a late tick on the wall clock, a valve that fails) act on the arm
first and are recorded after, as `LoopEvent`s.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import enum
import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar, get_args

import cv2
import numpy as np
from numpy.typing import NDArray

from core.age import pick_points
from core.control import ControlParams, TrajectoryController
from core.geometry import CameraModel, apply, invert, lift_path
from core.masking import shaft_silhouette
from core.perception import Perception
from core.pipeline import FrameResult, Pipeline, PipelineConfig
from core.planner import plan_path
from core.ports import (
    Arm,
    Calibration,
    Clock,
    DepthSource,
    Frame,
    FrameSource,
    NoValve,
    SuctionValve,
    ValveError,
    smooth_depth,
)
from core.registration import OnlineRegistration, RegistrationParams, correction
from core.residual import covered_blood, residual_blood
from core.tooltrack import ToolObservation, ToolTrackParams, locate_tool

__all__ = ["MODES", "REGISTRATIONS", "RESUMABLE", "AutonomyLoop", "Decision", "ExecutionHook",
           "FaultCause", "LoopConfig", "LoopEvent", "LoopEventKind", "LoopMetrics", "Mode",
           "Phase", "Proposal", "Registration", "auto_approve", "wait"]

MAX_EVENTS = 10_000  # the loop's own history of events; a long session drops the oldest
RECORD_CORRECTION_MM = 0.25  # a registration update moving the working points this much
MOVE_REWARP_S = 10.0  # after a scope move is found, its view is warped anew with each estimate
_OCCLUSION_KERNEL = np.ones((9, 41), np.uint8)  # 20 px each side along the stereo baseline
Mode = Literal["paper", "closed-loop"]
MODES: tuple[str, ...] = get_args(Mode)
# "fixed": T_base_camera as the calibration file has it; "online": estimated from the tool
# seen in the image (core.registration), the file its prior (the paper's Sec. V-B).
Registration = Literal["fixed", "online"]
REGISTRATIONS: tuple[str, ...] = get_args(Registration)

_T = TypeVar("_T")


def _present(value: _T | None, missing: str) -> _T:
    """`value`, which the loop's phase guarantees is set; where it is not, an invariant is
    broken (a bug, not the world's doing) and a RuntimeError says what is `missing`."""
    if value is None:
        raise RuntimeError(missing)
    return value


class Phase(enum.StrEnum):
    """Where the loop is; the workflow, the app and the 3D view all read this one enum."""

    DETECTING = "DETECTING"  # watching for flowing blood
    PROPOSED = "PROPOSED"  # a trajectory waits for the execution hook's decision
    EXECUTING = "EXECUTING"  # the arm follows the approved trajectory
    HOLDING = "HOLDING"  # no more proposals: the paper's single execution is done, or a fault
    DONE = "DONE"  # stopped


class FaultCause(enum.StrEnum):
    """Why the loop held the arm by itself; the text of each fault says more."""

    TICK_GAP = "tick gap"  # the wall clock left too long between control ticks
    CAMERA_STALL = "camera stall"  # no frame for frame_stall_s while executing
    STALE_POSE = "stale pose"  # measured_cp too old to servo on
    ARM = "arm"  # the arm raised (a CRTK timeout, a lost connection) or would not hold
    # The controller stopped: a setpoint outside the workspace or the IK's reach, one the
    # arm refused (in FAULT, or no longer ENABLED), or a goal not reached in time.
    CONTROL = "control"
    VALVE = "valve"  # the suction valve did not open, or would not close
    CAMERA_SIZE = "camera size"  # frames of another size than the calibration's


# Holds a surgeon may resume once the cause has cleared; the others need a person at the rig.
RESUMABLE = (FaultCause.TICK_GAP, FaultCause.CAMERA_STALL, FaultCause.STALE_POSE,
             FaultCause.ARM, FaultCause.CONTROL)


class Decision(enum.Enum):
    APPROVE = "approve"
    VETO = "veto"
    WAIT = "wait"


@dataclass(frozen=True, eq=False)
class Proposal:
    """A trajectory offered for execution.

    Attributes:
        id: 1, 2, ... within one loop.
        created_s: the loop's clock when it was made.
        trajectory_px: (N, 2) (row, col) input pixels, start to end.
        waypoints_base_m: (M, 3) the lifted goals in the arm's base frame, m; (0, 3) when
            the world has no arm or no depth (advisory).
    """

    id: int
    created_s: float
    trajectory_px: np.ndarray
    waypoints_base_m: np.ndarray

    @property
    def executable(self) -> bool:
        return len(self.waypoints_base_m) >= 2


ExecutionHook = Callable[[Proposal], Decision]


def auto_approve(proposal: Proposal) -> Decision:
    """The benchmark's hook: every proposal is executed (the simulated arm only)."""
    return Decision.APPROVE


def wait(proposal: Proposal) -> Decision:
    """The hook until a surgeon's is in place: nothing is approved."""
    return Decision.WAIT


class LoopEventKind(enum.StrEnum):
    """What a LoopEvent records; each value is its kind's name in the records (the app
    stores them as `loop_<kind>`)."""

    ABORT = "abort"  # the arm held on an abort (an execution's or a rest move's)
    DECLINED = "declined"  # an approved proposal the loop could not start (the reason says why)
    EXECUTE = "execute"  # an approved proposal began to execute
    EXECUTED = "executed"  # a trajectory was followed to its end
    FAULT = "fault"  # the loop held the arm by itself (the reason and its FaultCause)
    PAUSED = "paused"  # a late tick paused the servo stream; the execution went on
    PROPOSAL = "proposal"  # a trajectory was offered for a decision
    REFERENCE = "reference"  # the closed loop's view before the bleed was taken
    REGISTRATION = "registration"  # an online solve that moved the estimate in use, or confirmed it
    REGISTRATION_HOLD = "registration_hold"  # an execution stopped: the estimate moved its goals
    RESTED = "rested"  # the tool reached its rest at the path's end (or could not go there)
    RESUME = "resume"  # a surgeon left a hold whose cause had cleared
    SCOPE_MOVED = "scope_moved"  # the scope moved (told by its arm, or found from the tool)
    SKIPPED = "skipped"  # a frame's trajectory was not offered (the reason says why)
    STOP = "stop"  # the loop ended
    VALVE = "valve"  # the suction valve was commanded (and whether it took)


@dataclass(frozen=True)
class LoopEvent:
    """Something the loop did, for the record: what, when (loop clock) and the details.

    `kind` is a LoopEventKind (a str: comparing it with "fault" works).
    """

    kind: LoopEventKind
    time_s: float
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class LoopConfig:
    """The loop's parameters; the paper's values where it gives them (Sec. III-C, IV-D)."""

    mode: Mode = "paper"  # "paper": one trajectory, then rest; "closed-loop": keep going
    probe_depth_mm: float | None = None  # None: the paper's 5 mm (paper), no probing (closed)
    # Closed loop (beyond the paper): goals this far above the tissue seen before the bleed,
    # and lowered by descent_step_mm (up to max_descent_mm) wherever blood is still seen
    # where the tool has already passed: stereo depth errs by a millimetre or two.
    clearance_mm: float = 1.0
    descent_step_mm: float = 0.25
    max_descent_mm: float = 1.5
    rest_depth_mm: float = 2.0  # after a trajectory the tip rests this deep at its end
    rest_base_m: tuple[float, float, float] | None = None  # rest here instead (diagnostics)
    shaft_radius_mm: float = 2.5  # the suction tool's shaft (5 mm)
    tool_margin_px: float = 8.0  # widening of the projected tool mask
    veto_cooldown_s: float = 1.0  # after a veto, no proposal for this long
    # Beyond the paper (whose Algorithm 1 acts on the first frame a trajectory is ready): a
    # bleed keeps flowing, so a trajectory is proposed once it has been ready in this many
    # detected frames in a row. On EndoNeRF's real footage without blood (issue 19) the one
    # proposal left came from a strip along a moving shaft's shadow ready in frames 17-18
    # and 23; in the simulator it costs two frames (67 ms at 30 frames/s) of the time to
    # react. 1 = the paper's.
    confirm_frames: int = 3
    revisit_after_s: float = 1.0  # closed loop: after an execution, plan on residual blood
    min_depth_mm: float = 20.0  # depth outside this range is invalid when lifting
    max_depth_mm: float = 200.0
    frame_stall_s: float = 0.2  # executing with no new frame this long: hold
    max_pose_age_s: float = 0.1  # executing on a measured_cp older than this: hold
    # Wall clock: a control tick this late pauses the servo stream (the arm stays at its last
    # setpoint; the step-limited controller goes on from where the tip is, so nothing jumps)
    # and the execution goes on, recorded; one later than hold_tick_gap_s holds. 0.2 s is
    # frame_stall_s: a longer pause would plan on a view the loop treats as stalled.
    max_tick_gap_s: float = 0.05
    hold_tick_gap_s: float = 0.2
    # Detect on a thread beside the control ticks (core.perception); None: on a real-time
    # clock, so that the 100 Hz servo stream never waits on a frame, and inline on a
    # stepped one, so that a simulated trial replays exactly.
    detect_on_thread: bool | None = None
    control: ControlParams = ControlParams()  # the step law; the workspace comes from the
    # calibration
    registration: Registration = "online"
    # Online: until the tool seen has confirmed or corrected the calibration, paths are
    # followed this much higher. Unchecked, a lab's 10 mm / 5 deg pressed the tool 3.9-6.5 mm
    # into the tissue on the first path in 3 of 10 seeds (top-left); 5 mm kept it to 1.5 mm
    # there, and 10 mm cost 1.7 points removed in one trial (the first seconds sucked nothing).
    unconfirmed_clearance_mm: float = 5.0
    # Online: the first proposal waits this long at most (from the first trajectory ready)
    # for the resting tool to check the calibration (10 sightings, about 1 s): a lab's 10 mm
    # / 5 deg put the first path 15 mm off at the tool, 10 mm more than the raise above
    # covers, and it pressed 3.7 mm into the tissue (bottom-right, seed 5). Checked at one
    # point the turn is still the calibration's: until the sightings also pin it down where
    # the path goes (1-sigma under max_sigma_mm there), the path is followed higher by twice
    # that 1-sigma, at most unconfirmed_clearance_mm.
    registration_wait_s: float = 1.5
    track_every_s: float = 0.1  # the tool looked for in the stereo pair at most this often
    max_pair_skew_s: float = 0.02  # a frame and a measured_cp further apart are not paired
    min_track_confidence: float = 0.5
    registration_params: RegistrationParams = RegistrationParams()
    tool: ToolTrackParams = ToolTrackParams()

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.registration not in REGISTRATIONS:
            raise ValueError(f"registration must be one of {', '.join(REGISTRATIONS)}, got "
                             f"{self.registration!r}")
        if self.hold_tick_gap_s < self.max_tick_gap_s:
            raise ValueError(f"hold_tick_gap_s ({self.hold_tick_gap_s}) must be at least "
                             f"max_tick_gap_s ({self.max_tick_gap_s})")
        for name in ("frame_stall_s", "max_pose_age_s", "max_tick_gap_s", "veto_cooldown_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0 s, got {getattr(self, name)}")
        if not (isinstance(self.confirm_frames, int) and self.confirm_frames >= 1):
            raise ValueError(f"confirm_frames must be a whole number of frames >= 1, got "
                             f"{self.confirm_frames!r}")
        if not self.registration_wait_s >= 0:
            raise ValueError(f"registration_wait_s must be >= 0 s, got "
                             f"{self.registration_wait_s}")
        if not self.unconfirmed_clearance_mm >= 0:
            raise ValueError(f"unconfirmed_clearance_mm must be >= 0 mm, got "
                             f"{self.unconfirmed_clearance_mm}")
        if self.rest_base_m is not None and len(self.rest_base_m) != 3:
            raise ValueError(f"rest_base_m must be (x, y, z) in m, got {self.rest_base_m!r}")

    @property
    def probe_mm(self) -> float:
        if self.probe_depth_mm is not None:
            return self.probe_depth_mm
        return 5.0 if self.mode == "paper" else 0.0


@dataclass
class LoopMetrics:
    """What the loop itself knows of a run (loop clock, s)."""

    ready_s: float | None = None  # first trajectory ready
    execute_start_s: float | None = None
    execute_end_s: float | None = None
    proposals: int = 0
    executions: int = 0
    path_length_mm: float = 0.0
    aborted: bool = False
    faults: int = 0
    registration_holds: int = 0  # executions stopped because the registration moved


@dataclass
class _Reference:
    """The view before the bleed, for the closed loop (image, tool pixels, tissue depth)."""

    image: np.ndarray
    hidden: np.ndarray
    depth_mm: np.ndarray | None
    small: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)  # resized, by (h, w)

    def moved(self, camera: CameraModel, T_new_old: np.ndarray) -> _Reference:
        """The same tissue seen from a scope that has moved (`T_new_old` maps the old
        camera's frame into the new one's, m): each pixel with a depth carried to where the
        new camera sees it, nearest first; what the old view did not see is unknown (NaN
        depth) and hidden."""
        if self.depth_mm is None:
            return _Reference(self.image, self.hidden, None)
        h, w = self.depth_mm.shape
        rows, cols = np.nonzero(np.isfinite(self.depth_mm))
        z = self.depth_mm[rows, cols].astype(np.float64)
        K = camera.K
        points = np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], 1)
        moved = apply(T_new_old, points / 1000.0) * 1000.0
        ok = moved[:, 2] > 1.0
        u = np.round(K[0, 0] * moved[ok, 0] / moved[ok, 2] + K[0, 2]).astype(int)
        v = np.round(K[1, 1] * moved[ok, 1] / moved[ok, 2] + K[1, 2]).astype(int)
        zs, src_r, src_c = moved[ok, 2], rows[ok], cols[ok]
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        order = np.argsort(-zs[inside])  # far first, so that the nearest is written last
        u, v = u[inside][order], v[inside][order]
        depth = np.full((h, w), np.nan, np.float32)
        depth[v, u] = zs[inside][order]
        image = np.zeros_like(self.image)
        image[v, u] = self.image[src_r[inside][order], src_c[inside][order]]
        hidden = np.ones((h, w), bool)
        hidden[v, u] = self.hidden[src_r[inside][order], src_c[inside][order]]
        # Forward warping leaves pinholes where the new view is denser: closed from around.
        holes = ~np.isfinite(depth)
        if holes.any():
            filled = cv2.dilate(np.nan_to_num(depth, nan=0.0), np.ones((3, 3), np.uint8))
            depth = np.where(holes & (filled > 0), filled, depth)
        return _Reference(image, hidden, depth)


class AutonomyLoop:
    """The one loop, over ports.

    Args:
        frames: where frames come from.
        calibration: intrinsics (of the frames' size), T_base_camera and the workspace.
        clock: the loop's time (the simulator's stepping clock or the wall clock).
        arm: the PSM, or None (advisory: proposals are shown, never executed).
        depth: the depth source, or None (no 3D goals: advisory).
        valve: the suction valve (default: none to command).
        config: the loop's parameters.
        pipeline: the detector's configuration.
        hook: decides on each proposal (default: `wait`, which approves nothing).
        on_event: called with each LoopEvent after the loop has acted on it.
    """

    def __init__(self, frames: FrameSource, calibration: Calibration, clock: Clock, *,
                 arm: Arm | None = None, depth: DepthSource | None = None,
                 valve: SuctionValve | None = None, config: LoopConfig = LoopConfig(),
                 pipeline: PipelineConfig | None = None, hook: ExecutionHook = wait,
                 on_event: Callable[[LoopEvent], None] | None = None) -> None:
        self.frames, self.calibration, self.clock = frames, calibration, clock
        self.arm, self.depth, self.valve = arm, depth, valve or NoValve()
        self.config, self.hook, self.on_event = config, hook, on_event
        self.camera = calibration.camera
        self.pipeline_config = pipeline = pipeline or PipelineConfig()
        self.pipeline = Pipeline(pipeline)
        # On the wall clock the detector runs beside the control ticks, never inside one.
        threaded = config.detect_on_thread
        self.perception = Perception(self.pipeline, clock.realtime if threaded is None
                                     else threaded)
        probe_mm = config.probe_mm
        self.control_params = dataclasses.replace(
            config.control, probe=probe_mm > 0, probe_depth_m=max(probe_mm, 1e-6) / 1000.0,
            workspace_min_m=calibration.workspace_min_m,
            workspace_max_m=calibration.workspace_max_m)
        self._registered = arm is not None and calibration.T_base_camera is not None
        self._T_camera_base = calibration.T_camera_base if self._registered else None
        # Online: the tool seen in the image refines the file's transform (core.registration).
        self.registration: OnlineRegistration | None = None
        if (self._registered and calibration.T_base_camera is not None
                and config.registration == "online" and calibration.baseline_mm is not None):
            self.registration = OnlineRegistration(calibration.T_base_camera,
                                                   config.registration_params)
        self._last_track_s = -np.inf
        self._moved_from: np.ndarray | None = None  # the registration before a scope move
        self._reference_frame: Frame | None = None
        self._moved_reference: _Reference | None = None  # the view before a scope move
        self._moved_found_s: float | None = None
        # (future, frame time s, tip base m): a search on its thread
        self._tracking: tuple[concurrent.futures.Future[ToolObservation], float,
                              np.ndarray] | None = None
        self._tracking_pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._reference_tip_base: np.ndarray | None = None
        # The newest sighting of the tool: (frame time s, tip in the base frame m, confidence).
        self.sighting: tuple[float, np.ndarray, float] | None = None
        self.phase = Phase.DETECTING
        self.proposal: Proposal | None = None
        self.controller: TrajectoryController | None = None
        self.resting = False
        self.last_frame: Frame | None = None
        self.last_result: FrameResult | None = None
        self.metrics = LoopMetrics()
        # The newest events (the app records every one through on_event as it comes).
        self.events: collections.deque[LoopEvent] = collections.deque(maxlen=MAX_EVENTS)
        self.fault: str | None = None
        self.fault_cause: FaultCause | None = None
        self.interrupted: str | None = None  # why the last execution was stopped, not a fault
        self._valve_stuck: str | None = None  # the valve would not close: held for good
        self._last_gap_s = 0.0
        self.reference: _Reference | None = None
        self._ids = itertools.count(1)
        self._veto_until_s = -np.inf
        self._ready_run = 0  # detected frames in a row with a trajectory ready
        self._offer_closed_s = -np.inf  # when the last proposal was executed, vetoed or dropped
        self._last_step_s: float | None = None
        self._last_frame_s: float | None = None
        self._last_see_s = 0.0  # how long the last step spent on its frame (wall clock)
        self._last_skip: str | None = None
        self._descent_mm: np.ndarray | None = None  # closed loop, per input pixel
        self._passed: np.ndarray | None = None  # pixels executed paths swept, not yet judged
        self._check_from_s: float | None = None  # the first trajectory waited from here

    # -- reading the world ----------------------------------------------------------------
    @property
    def moving(self) -> bool:
        """The arm is being driven: an approved execution, or the move to rest after one."""
        return self.phase is Phase.EXECUTING or (
            self.resting and self.controller is not None and self.controller.running)

    @property
    def advisory(self) -> bool:
        """True when nothing can be executed: no arm, no registration or no depth."""
        return not self._registered or self.depth is None

    @property
    def T_base_camera(self) -> np.ndarray | None:
        """The registration the loop lifts with now: the calibration's, or the online
        estimate once it is well conditioned."""
        if self.registration is not None:
            return self.registration.T_base_camera
        return self.calibration.T_base_camera

    @property
    def _T_base_camera_registered(self) -> np.ndarray:
        """T_base_camera where the loop is registered (an arm and a camera pose): set."""
        return _present(self.T_base_camera, "no T_base_camera on a registered loop")

    def tip_base_m(self) -> np.ndarray | None:
        """The measured tip in the base frame (m), or None without an arm."""
        return None if self.arm is None else np.asarray(self.arm.measured_cp()[0])[:3, 3]

    def tool_ignore_mask(self, tip_base_m: np.ndarray | None = None) -> np.ndarray | None:
        """The tool's silhouette from the measured kinematics (or a given tip) and the
        registration in use, or None."""
        if not self._registered:
            return None
        tip = self.tip_base_m() if tip_base_m is None else tip_base_m
        rcm_and_tip = np.stack([np.zeros(3), _present(tip, "no arm on a registered loop")])
        T_camera_base = _present(self._T_camera_base, "no T_camera_base on a registered loop")
        ends = 1000.0 * apply(T_camera_base, rcm_and_tip)
        return shaft_silhouette(ends[0], ends[1], self.config.shaft_radius_mm, self.camera.K,
                                self.camera.shape, self.config.tool_margin_px)

    # -- the loop -------------------------------------------------------------------------
    def step(self) -> None:
        """One control period: follow the path, read the newest frame, decide."""
        if self.phase is Phase.DONE:
            return
        now = self.clock.now_s()
        late = self._last_step_s is not None and now - self._last_step_s
        self._last_step_s = now
        self._last_gap_s = late or 0.0
        if self.phase is Phase.EXECUTING:
            c = self.config
            if self.clock.realtime and late and late > c.hold_tick_gap_s:
                self._fault(f"control tick {1000 * late:.0f} ms after the last (limit "
                            f"{1000 * c.hold_tick_gap_s:.0f} ms; that tick spent "
                            f"{1000 * self._last_see_s:.0f} ms on its frame)", now,
                            FaultCause.TICK_GAP)
            elif self._last_frame_s is not None and now - self._last_frame_s > c.frame_stall_s:
                # Before this tick's setpoint, not after it: the arm must not take a step
                # on a view older than the limit (the supervisor's state machine found a
                # step sent in the very tick that then held for the stall).
                self._fault(f"no camera frame for {1000 * (now - self._last_frame_s):.0f} ms "
                            f"(limit {1000 * c.frame_stall_s:.0f} ms)", now,
                            FaultCause.CAMERA_STALL)
            else:
                if self.clock.realtime and late and late > c.max_tick_gap_s:
                    # A short gap: the stream paused, the arm stood at its last setpoint;
                    # the same approved execution goes on from where the tip is.
                    self._emit(LoopEventKind.PAUSED, now, gap_ms=round(1000 * late, 1),
                               limit_ms=1000 * c.hold_tick_gap_s)
                self._control(now)
        elif self.resting:
            self._rest(now)
        began = time.perf_counter()
        frame = self.frames.read()
        if frame is not None:
            self._last_frame_s = now
            self._see(frame, now)
        seen = self.perception.poll()
        if seen is not None:
            self._seen(*seen, now)
        if self._tracking is not None:
            self._poll_tracking(now)
        self._last_see_s = time.perf_counter() - began
        if self.phase is Phase.PROPOSED:
            self._decide(now)

    def abort(self, reason: str = "aborted") -> bool:
        """Stop the arm now. Returns True if an execution was running (it ends, aborted)."""
        now = self.clock.now_s()
        executing = self.phase is Phase.EXECUTING and self.controller is not None
        refused = self._hold_arm()  # first: the arm stops before anything is recorded
        self.resting = False
        if executing:
            self.metrics.aborted = True
            self._end_execution(now)
        self._set_valve(False, now)
        self._emit(LoopEventKind.ABORT, now, reason=reason, was_executing=executing)
        if refused is not None and self.phase is not Phase.DONE:
            # The arm would not hold: nothing more is proposed until a person has looked.
            self.phase = Phase.HOLDING
            self.proposal = None
            self.fault, self.fault_cause = f"{reason}, and {refused}", FaultCause.ARM
            self._emit(LoopEventKind.FAULT, now, reason=self.fault, cause=str(FaultCause.ARM))
        return executing

    def camera_moved(self, T_old_new: np.ndarray, source: str = "ecm") -> None:
        """The scope moved by a known motion (the ECM's `measured_cp` before and after):
        `T_old_new` is the new camera's pose in the old camera's frame, m.

        The registration in use follows at once (online, its pairs and its prior too, and
        the tool seen since refines it as before); the closed loop's view before the bleed
        is carried to the new view. An execution goes on: its goals are in the base frame.
        """
        if not self._registered:
            return
        T_old_new = np.asarray(T_old_new, float)
        if T_old_new.shape != (4, 4) or not np.all(np.isfinite(T_old_new)):
            raise ValueError(f"a camera move is a finite 4x4 transform, got {T_old_new!r}")
        now = self.clock.now_s()
        before = self._T_base_camera_registered.copy()
        if self.registration is not None:
            self.registration.camera_moved(T_old_new)
        else:
            self.calibration = dataclasses.replace(self.calibration,
                                                   T_base_camera=before @ T_old_new)
        after = self._T_base_camera_registered
        self._T_camera_base = invert(after)
        if self._moved_from is None and self.reference is not None:
            # (While a move the tool found is being placed, the view is carried from where
            # the scope was then to the estimate in use, which now holds this move too.)
            self.reference = self.reference.moved(self.camera, invert(T_old_new))
        self._reference_frame = None  # seen from where the scope no longer is
        moved_mm, turned_deg = correction(before, after)
        self._emit(LoopEventKind.SCOPE_MOVED, now, source=source, moved_mm=round(moved_mm, 2),
                   turned_deg=round(turned_deg, 2))

    def stop(self, reason: str) -> None:
        """End the loop: the arm holds where it is, the valve closes."""
        now = self.clock.now_s()
        self._halt(now)
        self.phase = Phase.DONE
        self.perception.close()
        if self._tracking_pool is not None:
            self._tracking_pool.shutdown(wait=False, cancel_futures=True)
        self._emit(LoopEventKind.STOP, now, reason=reason)

    def resume_refusal(self) -> str | None:
        """Why a hold cannot be resumed now, or None when it can: the loop holds on a fault
        whose cause has cleared (ticks on time, frames arriving, a fresh pose, the arm
        ENABLED)."""
        if self.phase is not Phase.HOLDING or self.fault is None:
            return "the loop is not holding on a fault: nothing to resume"
        if self._valve_stuck is not None:
            return f"a {FaultCause.VALVE} hold needs a person at the rig: {self._valve_stuck}"
        cause, c, now = self.fault_cause, self.config, self.clock.now_s()
        if cause not in RESUMABLE:
            return f"a {cause} hold needs a person at the rig: {self.fault}"
        if cause is FaultCause.TICK_GAP and self._last_gap_s > c.max_tick_gap_s:
            return (f"control ticks are still late ({1000 * self._last_gap_s:.0f} ms, limit "
                    f"{1000 * c.max_tick_gap_s:.0f} ms)")
        if cause is FaultCause.CAMERA_STALL and (
                self._last_frame_s is None or now - self._last_frame_s > c.frame_stall_s):
            return "the camera still sends no frames"
        if self.arm is not None and cause in (FaultCause.STALE_POSE, FaultCause.ARM,
                                              FaultCause.CONTROL):
            try:
                _, measured_s = self.arm.measured_cp()
                state = self.arm.operating_state()
            except Exception as error:  # noqa: BLE001 - an arm that raises is not resumed
                return f"the arm does not answer: {type(error).__name__}: {error}"
            if now - measured_s > c.max_pose_age_s:
                return (f"measured_cp is still {1000 * (now - measured_s):.0f} ms old (limit "
                        f"{1000 * c.max_pose_age_s:.0f} ms)")
            if str(getattr(state.state, "value", state.state)) != "ENABLED":
                return f"the arm is {getattr(state.state, 'value', state.state)}, not ENABLED"
        return None

    def resume(self, by: str) -> str | None:
        """Leave a hold whose cause has cleared: the loop detects again, and the next
        trajectory is proposed anew (nothing moves without its approval). Returns why not,
        or None when it resumed."""
        refusal = self.resume_refusal()
        if refusal is not None:
            return refusal
        now = self.clock.now_s()
        cause, fault = self.fault_cause, self.fault
        self.fault = self.fault_cause = None
        self.phase = Phase.DETECTING
        self._veto_until_s = now + self.config.veto_cooldown_s
        self._emit(LoopEventKind.RESUME, now, by=by, cause=str(cause), fault=fault)
        return None

    # -- internals: control ---------------------------------------------------------------
    def _control(self, now: float) -> None:
        try:
            _, measured_s = _present(self.arm, "no arm while executing").measured_cp()
            age_s = now - measured_s
            if age_s > self.config.max_pose_age_s:
                self._fault(f"measured_cp is {1000 * age_s:.0f} ms old (limit "
                            f"{1000 * self.config.max_pose_age_s:.0f} ms)", now,
                            FaultCause.STALE_POSE)
                return
            controller = _present(self.controller, "no controller while executing")
            running = controller.tick()
        except Exception as error:  # noqa: BLE001 - an arm that raises is a fault, held
            self._fault(f"the arm failed: {type(error).__name__}: {error}", now, FaultCause.ARM)
            return
        if not running:
            if controller.fault is not None:
                self._fault(controller.fault, now, FaultCause.CONTROL)
            else:
                self._finish_execution(now)

    def _rest(self, now: float) -> None:
        try:
            controller = _present(self.controller, "no controller while resting")
            running = controller.tick()
        except Exception as error:  # noqa: BLE001
            self._fault(f"the arm failed while resting: {type(error).__name__}: {error}", now,
                        FaultCause.ARM)
            return
        if not running:
            self.resting = False
            if controller.fault is not None:
                self._fault(controller.fault, now, FaultCause.CONTROL)
            else:
                self._emit(LoopEventKind.RESTED, now)

    def _hold_arm(self) -> str | None:
        """Hold the arm (every controller stops); the arm's refusal, if any."""
        if self.controller is not None and self.controller.running:
            self.controller.abort()
            return None
        if self.arm is None:
            return None
        try:
            self.arm.hold()
        except Exception as error:  # noqa: BLE001 - reported with the hold's reason
            return f"hold() refused: {error}"
        return None

    def _halt(self, now: float) -> str | None:
        """Hold the arm (first), end any execution, close the valve, drop the proposal;
        the arm's refusal to hold, if any."""
        refused = self._hold_arm()
        self.resting = False
        if self.phase is Phase.EXECUTING:
            self._end_execution(now)
        self._set_valve(False, now)
        self.proposal = None
        return refused

    def _fault(self, reason: str, now: float, cause: FaultCause) -> None:
        refused = self._halt(now)  # first: the arm stops
        self.phase = Phase.HOLDING
        self.fault = reason if refused is None else f"{reason}; {refused}"
        self.fault_cause = cause
        if self._valve_stuck is not None and self._valve_stuck not in self.fault:
            self.fault, self.fault_cause = f"{self.fault}; {self._valve_stuck}", FaultCause.VALVE
        self.metrics.faults += 1
        self._emit(LoopEventKind.FAULT, now, reason=self.fault, cause=str(cause))

    def _set_valve(self, is_open: bool, now: float) -> bool:
        """Open or close the valve; False if it would not open. One that will not close
        holds the loop for good (VALVE: a person must see to it): the arm, held before any
        close, stays held, and nothing is executed again."""
        if self.valve.is_open == is_open:
            return True
        try:
            self.valve.set_open(is_open)
        except ValveError as error:
            self._emit(LoopEventKind.VALVE, now, open=is_open, ok=False, error=str(error))
            if is_open:
                return False
            self._valve_stuck = f"the suction valve did not close: {error}"
            if self.phase is not Phase.DONE:
                self.phase = Phase.HOLDING
            self.fault, self.fault_cause = self._valve_stuck, FaultCause.VALVE
            self._emit(LoopEventKind.FAULT, now, reason=self.fault, cause=str(FaultCause.VALVE))
            return True
        self._emit(LoopEventKind.VALVE, now, open=is_open, ok=True)
        return True

    def _end_execution(self, now: float) -> None:
        controller = _present(self.controller, "no controller while executing")
        self.metrics.path_length_mm += 1000.0 * controller.path_length_m
        self.metrics.execute_end_s = self._offer_closed_s = now
        self.phase = Phase.HOLDING if self.config.mode == "paper" else Phase.DETECTING
        self.proposal = None

    def _finish_execution(self, now: float) -> None:
        proposal = _present(self.proposal, "no proposal while executing")
        last = proposal.waypoints_base_m[-1]
        swept = self._swept(proposal.trajectory_px)
        self._passed = swept if self._passed is None else self._passed | swept
        self._end_execution(now)
        self._emit(LoopEventKind.EXECUTED, now, path_length_mm=self.metrics.path_length_mm)
        # The end point is the oldest blood, near the source: the tool rests there, just
        # inside the blood, "to continuously remove any newly released blood" (Sec. III-C).
        down = np.asarray(self.control_params.gravity_base)
        end = last + down * self.config.rest_depth_mm / 1e3
        if self.config.rest_base_m is not None:
            end = np.asarray(self.config.rest_base_m, float)
        self.controller = TrajectoryController(
            _present(self.arm, "no arm while executing"),
            dataclasses.replace(self.control_params, probe=False))
        try:
            self.controller.start(end[None])
            self.resting = True
        except ValueError as error:
            self._emit(LoopEventKind.RESTED, now, skipped=str(error))

    def _decide(self, now: float) -> None:
        proposal = _present(self.proposal, "no proposal while one is proposed")
        decision = self.hook(proposal)
        if decision is Decision.APPROVE:
            if not proposal.executable or self.arm is None:
                self._decline("no arm is connected" if self.arm is None
                              else "the proposal has no 3D goals", now)
                return
            controller = TrajectoryController(self.arm, self.control_params)
            try:
                controller.start(proposal.waypoints_base_m)
            except ValueError as error:  # IKError included: nothing moves; detect again
                self._decline(str(error), now)
                return
            except Exception as error:  # noqa: BLE001 - the arm's own (a CRTK timeout)
                # Nothing was sent (start only checks), but the arm did not answer as it
                # should: held, to be sure, and the proposal declined with why.
                refused = self._hold_arm()
                self._decline(f"the arm did not answer: {type(error).__name__}: {error}"
                              + (f"; {refused}" if refused else ""), now)
                return
            if not self._set_valve(True, now):
                self._fault("the suction valve did not open", now, FaultCause.VALVE)
                return
            if self.resting and self.controller is not None:
                self.controller.abort()
            self.resting = False
            self.controller = controller
            self.phase = Phase.EXECUTING
            self.interrupted = None
            self.metrics.executions += 1
            if self.metrics.execute_start_s is None:
                self.metrics.execute_start_s = now
            self._emit(LoopEventKind.EXECUTE, now, proposal_id=proposal.id)
        elif decision is Decision.VETO:
            self.proposal = None
            self.phase = Phase.DETECTING
            self._veto_until_s = now + self.config.veto_cooldown_s
            self._offer_closed_s = now

    def _decline(self, reason: str, now: float) -> None:
        proposal = _present(self.proposal, "no proposal to decline")
        self._emit(LoopEventKind.DECLINED, now, proposal_id=proposal.id, reason=reason)
        self.proposal = None
        self.phase = Phase.DETECTING
        self._offer_closed_s = now

    # -- internals: perception ------------------------------------------------------------
    def _see(self, frame: Frame, now: float) -> None:
        if frame.shape != self.camera.shape:
            self._fault(f"the camera's frames are {frame.shape[1]}x{frame.shape[0]}, the "
                        f"calibration's {self.camera.width}x{self.camera.height}", now,
                        FaultCause.CAMERA_SIZE)
            return
        self.last_frame = frame
        if (self.registration is not None and frame.has_right
                and now - self._last_track_s >= self.config.track_every_s):
            self._last_track_s = now
            self._track(frame, now)
        ignore = self.tool_ignore_mask()
        if self.config.mode == "closed-loop" and self.reference is None:
            self._take_reference(frame, ignore, now)
        if self.phase in (Phase.HOLDING, Phase.DONE):
            return  # the paper's trial detects no more once it has executed
        self.perception.submit(frame, ignore)

    def _track(self, frame: Frame, now: float) -> None:
        """The tool in the stereo pair, paired with measured_cp, and the registration updated:
        the loop lifts with a new estimate once it is well conditioned; one that moves an
        executing trajectory's goals by more than the limit stops it (the arm first)."""
        try:
            pose, pose_s = _present(self.arm, "no arm while tracking the tool").measured_cp()
        except Exception:  # noqa: BLE001 - the control tick reports an arm that fails
            return
        if abs(pose_s - frame.time_s) > self.config.max_pair_skew_s:
            return
        tip_base = np.asarray(pose)[:3, 3]
        T_camera_base = _present(self._T_camera_base, "no T_camera_base while tracking the tool")
        tip_mm = 1000.0 * apply(T_camera_base, tip_base)
        rcm_mm = 1000.0 * apply(T_camera_base, np.zeros(3))
        up_mm = tip_mm + 20.0 * (rcm_mm - tip_mm) / max(np.linalg.norm(rcm_mm - tip_mm), 1e-6)
        baseline_mm = _present(self.calibration.baseline_mm, "no baseline while tracking the tool")
        args = (frame.image, frame.right, self.camera, baseline_mm, tip_mm, up_mm,
                self.config.tool)
        if self.perception.threaded:
            # On the wall clock the search (~10 ms at 640x480) runs beside the control ticks,
            # as detection does; its sighting is taken up at a later tick.
            if self._tracking is None or self._tracking[0].done():
                if self._tracking_pool is None:
                    self._tracking_pool = concurrent.futures.ThreadPoolExecutor(
                        1, thread_name_prefix="clearfield-tool")
                self._tracking = (self._tracking_pool.submit(locate_tool, *args), frame.time_s,
                                  tip_base)
            return
        self._take_sighting(locate_tool(*args), frame.time_s, tip_base, now)

    def _poll_tracking(self, now: float) -> None:
        """A sighting searched for on the tracking thread, once it is ready."""
        if self._tracking is None or not self._tracking[0].done():
            return
        future, frame_s, tip_base = self._tracking
        self._tracking = None
        try:
            seen = future.result()
        except Exception as error:  # noqa: BLE001 - a search that fails is no sighting
            self._skip(f"the tool search failed: {type(error).__name__}: {error}", now)
            return
        self._take_sighting(seen, frame_s, tip_base, now)

    def _take_sighting(self, seen: ToolObservation, frame_s: float, tip_base: np.ndarray,
                       now: float) -> None:
        """A sighting paired with the tip then, and the registration updated."""
        tip_camera_mm = seen.tip_camera_mm
        if tip_camera_mm is None:  # the tool was not found (seen.found)
            return
        # The tool where the camera sees it, in the base frame (as the loop registers now).
        self.sighting = (frame_s, apply(self._T_base_camera_registered, tip_camera_mm / 1000.0),
                         seen.confidence)
        if seen.occluded or seen.confidence < self.config.min_track_confidence:
            return
        registration = _present(self.registration, "no online registration while tracking")
        registration.add(tip_camera_mm / 1000.0, tip_base, frame_s, seen.confidence)
        goals = None
        if self.proposal is not None and self.proposal.executable:
            goals = self.proposal.waypoints_base_m
        before = registration.T_base_camera.copy()
        first = not registration.confirmed
        update = registration.update(now)
        if update is None:
            return
        # An update that moves the transform in use (by at least RECORD_CORRECTION_MM where
        # the tool works), the first well-conditioned estimate (taken, or agreeing with the
        # calibration), and a scope found moved are events; the many solves that change
        # nothing a surgeon would notice are not (the state shows them).
        if update.scope_moved or (first and registration.confirmed) or (
                update.accepted and update.correction_mm >= RECORD_CORRECTION_MM):
            self._emit(LoopEventKind.REGISTRATION, now, **update.as_dict())
        if update.scope_moved and self._moved_from is None:
            # The scope moved: where it was, and the view before the bleed as seen from there,
            # kept until the new pose is found well (its turn too, not only where the tool is).
            self._moved_from, self._moved_found_s = before, None
            self._moved_reference = self.reference
            self._reference_frame = None  # seen from where the scope no longer is
        if not update.accepted:
            return
        self._T_camera_base = invert(registration.T_base_camera)
        if update.correction_mm > 1.0 and self._moved_from is None:
            # Where the tool "passed" was reckoned with the old transform: the extra descent
            # learnt there (blood still seen where it passed) is learnt again. And the view
            # before the bleed hid the tool where the old transform put it: taken again with
            # the tool hidden where it was.
            self._descent_mm, self._passed = None, None
            if self._reference_frame is not None and self._reference_tip_base is not None:
                hidden = _present(self.tool_ignore_mask(self._reference_tip_base),
                                  "no tool mask on a registered loop")
                depth = self._depth(self._reference_frame, hidden, now)
                if depth is not None:
                    reference = _present(self.reference, "no reference view beside its frame")
                    self.reference = _Reference(reference.image, hidden, depth)
        if self._moved_from is not None:
            # The closed loop's view before the bleed, carried from the old view to where the
            # scope is now, again with each estimate for MOVE_REWARP_S after it was found (a
            # few pairs place the tool well and the scope's turn less well: a view warped by
            # a wrong turn puts the tissue millimetres off). No proposal until it is found.
            T_new_old = self._T_camera_base @ self._moved_from
            if self._moved_reference is not None:
                self.reference = self._moved_reference.moved(self.camera, T_new_old)
            if self._moved_found_s is None:
                self._moved_found_s = now
                moved_mm, turned_deg = correction(self._moved_from,
                                                  registration.T_base_camera)
                self._emit(LoopEventKind.SCOPE_MOVED, now, moved_mm=round(moved_mm, 2),
                           turned_deg=round(turned_deg, 2),
                           rotation_sigma_deg=round(update.rotation_sigma_deg, 2))
            elif now - self._moved_found_s > MOVE_REWARP_S:
                self._moved_from = self._moved_reference = self._moved_found_s = None
        if goals is None:
            return
        moved_mm, turned_deg = correction(before, registration.T_base_camera, goals)
        limit = registration.params.hold_correction_mm
        if moved_mm <= limit:
            return
        reason = (f"the registration moved the trajectory's goals by {moved_mm:.1f} mm and "
                  f"{turned_deg:.1f} deg (limit {limit:g} mm)")
        if self.phase is Phase.EXECUTING:
            self._halt(now)  # first: the arm stops where it is
            if self._valve_stuck is None:
                self.phase = Phase.DETECTING
            self.interrupted = reason
            self.metrics.registration_holds += 1
            self._emit(LoopEventKind.REGISTRATION_HOLD, now, reason=reason, correction_mm=moved_mm,
                       correction_deg=turned_deg)
        elif self.phase is Phase.PROPOSED:
            self._decline(reason, now)

    def _seen(self, frame: Frame, ignore: np.ndarray | None, result: FrameResult,
              now: float) -> None:
        """A frame's detection, done (inline, or on the detector's thread since)."""
        self.last_result = result
        self._ready_run = self._ready_run + 1 if result.ready else 0
        if self.phase is not Phase.DETECTING or now < self._veto_until_s:
            return
        if self.config.mode == "closed-loop" and self.metrics.proposals > 0:
            # Once blood has been seen flowing and a trajectory offered (executed, vetoed or
            # left to expire), the closed loop waits revisit_after_s after it, then plans
            # over all the blood still lying there, flowing or not: blood that has stopped
            # is still the surgeon's target. It falls back to the flowing region's own.
            if now - self._offer_closed_s < self.config.revisit_after_s:
                return
            self._propose_residual(result, frame, ignore, now)
        if self.phase is Phase.DETECTING and self._ready_run >= self.config.confirm_frames:
            self._propose(result.trajectory, frame, ignore, now)

    def _take_reference(self, frame: Frame, ignore: np.ndarray | None, now: float) -> None:
        """The view before the bleed (beyond the paper): the closed loop's tissue."""
        hidden = np.zeros(frame.shape, bool) if ignore is None else ignore
        depth = None
        if self.depth is not None and self._registered:
            depth = self._depth(frame, hidden, now)
        self.reference = _Reference(frame.image.copy(), hidden, depth)
        # Kept to take the reference again should the registration move the tool's
        # silhouette in it (its depth there is the tool's, not the tissue's).
        self._reference_frame = frame if depth is not None else None
        self._reference_tip_base = None if self.arm is None else self.tip_base_m()
        valid = None if depth is None else float(np.isfinite(depth).mean())
        self._emit(LoopEventKind.REFERENCE, now, frame_index=frame.index, depth_valid=valid)

    def _depth(self, frame: Frame, hidden: np.ndarray | None, now: float) -> np.ndarray | None:
        """The frame's depth, mm, with the tool's pixels filled from the tissue around them."""
        source = _present(self.depth, "no depth source where depth is taken")
        try:
            depth = np.array(source.depth_mm(frame), np.float32)
        except ValueError as error:
            self._skip(f"no depth: {error}", now)
            return None
        c = self.config
        depth[~((depth >= c.min_depth_mm) & (depth <= c.max_depth_mm))] = np.nan
        if hidden is not None and hidden.any():
            # Beside an instrument lies tissue the other eye cannot see (as wide as the
            # instrument's disparity over the tissue's), where stereo matches the instrument:
            # that band is unknown too.
            hidden = cv2.dilate(hidden.astype(np.uint8), _OCCLUSION_KERNEL) > 0
            depth[hidden] = np.nan
        return smooth_depth(depth, source.smooth_px, fill=hidden)

    def _propose_residual(self, result: FrameResult, frame: Frame, ignore: np.ndarray | None,
                          now: float) -> None:
        """Closed loop, beyond the paper: once nothing flows, plan over the blood that was
        seen flowing and still covers the tissue (core.residual)."""
        reference = _present(self.reference, "no reference view in the closed loop")
        h, w = result.age.shape
        small = cv2.resize(frame.image, (w, h), interpolation=cv2.INTER_AREA)
        hidden = reference.hidden if ignore is None else ignore | reference.hidden
        hidden = cv2.resize(hidden.astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA) > 0
        clean = reference.small.get((h, w))
        if clean is None:
            clean = reference.small[(h, w)] = cv2.resize(
                reference.image, (w, h), interpolation=cv2.INTER_AREA)
        covered = covered_blood(result.age, small, clean, hidden)
        # Learnt before the region is chosen, over every piece still covered: the largest
        # piece can alternate between two pools, each path passing the one the next does
        # not plan over, and a descent learnt on the largest alone then never grows (a
        # bottom-left trial sucked nothing in its last 20 s that way, 2.2 mm above 1.3 mm
        # of blood).
        self._descend(covered, hidden)
        region = residual_blood(result.age, small, clean, hidden, covered=covered)
        if region is None:
            return
        points = pick_points(result.age, region, self.pipeline_config.age)
        if points is None:
            return
        path = plan_path(region, *points, self.pipeline_config.planner)
        if len(path) < 2:
            return
        self._propose(self.pipeline.to_input_pixels(path), frame, ignore, now)

    def _swept(self, trajectory_px: np.ndarray) -> np.ndarray:
        """The input pixels within the suction tip's reach of a path (its radius, ~4 mm)."""
        swept = np.zeros(self.camera.shape, np.uint8)
        points = np.round(np.asarray(trajectory_px)[:, ::-1]).astype(np.int32)  # (x, y)
        radius_px = max(2, int(round(self.camera.K[0, 0] * 4.0 / 100.0)))
        cv2.polylines(swept, [points.reshape(-1, 1, 2)], False, 1, thickness=2 * radius_px)
        return swept > 0

    def _descend(self, covered_small: np.ndarray, hidden_small: np.ndarray) -> None:
        """Blood still lies where the tool already passed: go lower there next time.

        Only the passed pixels seen now are judged; those the instrument hides (it rests at
        its path's end, its shaft often over the path) wait for a view of their own."""
        if self._passed is None or self.reference is None:
            return
        if self._descent_mm is None:
            self._descent_mm = np.zeros(self.camera.shape, np.float32)
        size = self.camera.shape[::-1]
        covered = cv2.resize(covered_small.astype(np.uint8), size,
                             interpolation=cv2.INTER_NEAREST) > 0
        hidden = cv2.resize(hidden_small.astype(np.uint8), size,
                            interpolation=cv2.INTER_NEAREST) > 0
        judged = self._passed & ~hidden
        still = covered & judged
        c = self.config
        self._descent_mm[still] = np.minimum(self._descent_mm[still] + c.descent_step_mm,
                                             c.max_descent_mm)
        self._passed = self._passed & ~judged
        if not self._passed.any():
            self._passed = None

    def _propose(self, trajectory_px: np.ndarray, frame: Frame, ignore: np.ndarray | None,
                 now: float) -> None:
        if self._moved_from is not None and self._moved_found_s is None:
            self._skip("the scope moved: finding where it is before planning", now)
            return
        waypoints: np.ndarray = np.zeros((0, 3))
        if not self.advisory:
            if self._checking_registration(now):
                self._skip("the resting tool is checking the calibration", now)
                return
            lifted = self._lift(trajectory_px, frame, ignore, now)
            if lifted is None:
                return
            waypoints = lifted
        self.proposal = Proposal(next(self._ids), now, np.asarray(trajectory_px).copy(),
                                 waypoints)
        self._last_skip = None
        self.metrics.proposals += 1
        if self.metrics.ready_s is None:
            self.metrics.ready_s = now
        self.phase = Phase.PROPOSED
        self._emit(LoopEventKind.PROPOSAL, now, proposal_id=self.proposal.id,
                   waypoints=len(waypoints))

    def _lift(self, trajectory_px: np.ndarray, frame: Frame, ignore: np.ndarray | None,
              now: float) -> np.ndarray | None:
        c = self.config
        if c.mode == "closed-loop":
            reference = _present(self.reference, "no reference view in the closed loop")
            if reference.depth_mm is None:
                self._skip("no depth of the tissue before the bleed", now)
                return None
            # Beyond the paper: the scope saw the tissue before blood covered it, so the
            # closed loop sends the tip down through the blood to just above that tissue
            # (clearance_mm), instead of skimming the surface it sees now.
            depth = reference.depth_mm - c.clearance_mm
            if self._descent_mm is not None:
                depth = depth + self._descent_mm
        else:
            depth = self._depth(frame, ignore, now)
            if depth is None:
                return None
        points_mm, _ = lift_path(trajectory_px, depth, self.camera, c.min_depth_mm,
                                 c.max_depth_mm)
        if len(points_mm) == 0:
            self._skip("no valid depth along the path", now)
            return None
        waypoints: NDArray[np.float64] = apply(self._T_base_camera_registered,
                                               points_mm / 1000.0)
        raise_mm = self._uncertainty_raise_mm(waypoints)
        if raise_mm > 0:
            # Lifted with a registration the tool has not yet confirmed where this path goes
            # (a lab's is 5-10 mm off): the path is followed that much higher, so that a
            # wrong one cannot press the tool into the tissue; the tool seen along it
            # confirms or corrects it, and the next path goes down (a correction mid-path
            # holds this one).
            up = -np.asarray(self.control_params.gravity_base, float)
            waypoints = waypoints + up * (raise_mm / 1000.0)
        # Goals outside the workspace box (on the cavity's walls) are dropped like invalid
        # depth, so the rest of the path can still be executed; the controller checks again.
        low = np.asarray(self.control_params.workspace_min_m)
        high = np.asarray(self.control_params.workspace_max_m)
        waypoints = waypoints[np.all((waypoints >= low) & (waypoints <= high), axis=1)]
        if len(waypoints) < 2:
            self._skip("fewer than 2 goals inside the workspace", now)
            return None
        return waypoints

    def _checking_registration(self, now: float) -> bool:
        """Online, before the first proposal: True while the resting tool has not yet
        confirmed or corrected the calibration, for registration_wait_s at most."""
        if self.registration is None or self.registration.confirmed or self.metrics.proposals:
            return False
        if self._check_from_s is None:
            self._check_from_s = now
        return now - self._check_from_s < self.config.registration_wait_s

    def _uncertainty_raise_mm(self, waypoints_base_m: np.ndarray) -> float:
        """How much higher a path lifted now is followed, mm: unconfirmed_clearance_mm until
        the tool confirms the registration, then twice its 1-sigma at these goals where that
        is over max_sigma_mm (capped the same; LoopConfig.registration_wait_s says why)."""
        registration, cap = self.registration, self.config.unconfirmed_clearance_mm
        if registration is None:
            return 0.0
        if not registration.confirmed or registration.fit is None:
            return cap
        sigma_mm = registration.fit.sigma_mm(waypoints_base_m)
        if sigma_mm <= registration.params.max_sigma_mm:
            return 0.0
        return min(cap, 2.0 * sigma_mm)

    def _skip(self, reason: str, now: float) -> None:
        """A ready trajectory that could not be proposed; recorded when the reason changes."""
        if reason != self._last_skip:
            self._last_skip = reason
            self._emit(LoopEventKind.SKIPPED, now, reason=reason)

    def _emit(self, kind: LoopEventKind, now: float, **detail: Any) -> None:
        event = LoopEvent(kind, now, detail)
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)
