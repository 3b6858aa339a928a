"""One suction trial, as a steppable loop: the paper's Sec. IV-D experiment in simulation.

A single simulated clock ticks at the controller's 100 Hz. Every tick the arm and its
controller advance, the suction tip drinks from the fluid, the fluid flows; every 1/30 s
the endoscope takes a frame and `core.Pipeline` reads it, with the moving tool masked
out from the arm's measured kinematics. When the pipeline's trajectory is ready it
becomes a proposal, and the execution hook decides: the benchmark approves at once, the
supervision app asks the surgeon. There is one copy of this loop.

Frames: the world is the field's (mm; x columns, y rows, z down along gravity); the arm's
base frame is the dVRK's (m; origin at the RCM; z up, so gravity is -z there).
"""

from __future__ import annotations

import enum
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
import pybullet

from core import Pipeline, PipelineConfig
from core.age import pick_points
from core.control import ControlParams, TrajectoryController
from core.geometry import CameraModel, apply, invert, lift_path, perturb, stereo_depth
from core.masking import shaft_silhouette
from core.planner import plan_path
from core.residual import residual_blood
from sim.field import SurgicalField
from sim.fluid import Sink
from sim.psm import SimPSM

__all__ = ["Decision", "Proposal", "Trial", "TrialConfig", "TrialMetrics", "auto_approve"]

TICK_S = 0.01  # the controller's period, Sec. IV-D: 100 Hz
SHAFT_RADIUS_MM = 2.5  # the suction tool's shaft (5 mm)


class Decision(enum.Enum):
    APPROVE = "approve"
    VETO = "veto"
    WAIT = "wait"


@dataclass(frozen=True, eq=False)
class Proposal:
    """A trajectory offered for execution."""

    id: int
    created_s: float
    trajectory_px: np.ndarray  # (N, 2) (row, col) input pixels, start to end
    waypoints_base_m: np.ndarray  # (M, 3) lifted goals in the arm's base frame
    waypoints_world_mm: np.ndarray  # (M, 3) the same goals in the world frame


ExecutionHook = Callable[[Proposal], Decision]


def auto_approve(proposal: Proposal) -> Decision:
    """The benchmark's hook: every proposal is executed (the simulated arm only)."""
    return Decision.APPROVE


@dataclass(frozen=True)
class TrialConfig:
    """One trial. Defaults follow the paper's Sec. IV-D where it says, and say so."""

    scene: str = "cavity"
    injection: str = "top-left"
    seed: int = 0
    mode: str = "paper"  # "paper": execute one trajectory; "closed-loop": keep going
    injected_ml: float = 50.0  # "roughly 50 mL of liquid is injected"
    injection_rate_ml_s: float = 2.5  # a steady bleed over 20 s (the paper gives no rate)
    width: int = 640
    height: int = 480
    rcm_world_mm: tuple[float, float, float] = (60.0, -10.0, -110.0)  # port above the top edge
    start_world_mm: tuple[float, float, float] = (60.0, 45.0, -45.0)  # tip over the middle
    suction_radius_mm: float = 4.0  # the catchment of a 5 mm suction tip
    suction_rate_ml_s: float = 6.0
    depth: str = "exact"  # "exact" (the simulator's) or "stereo" (OpenCV SGBM)
    calibration_error_deg: float = 0.0  # deliberate error in T_base_camera, for robustness
    calibration_error_mm: float = 0.0
    probe_depth_mm: float | None = None  # None: the paper's 5 mm (paper), none (closed loop)
    clearance_mm: float = 0.5  # closed loop: goals this far above the tissue seen before
    tool_margin_px: float = 8.0  # widening of the projected tool mask
    rest_depth_mm: float = 2.0  # after a trajectory the tip rests this deep at its end
    # Where the tip rests after a trajectory instead (world mm), e.g. over the injection point
    # itself, to measure what the end point's placement costs; None: the trajectory's end.
    rest_world_mm: tuple[float, float, float] | None = None
    # The arm's joints trail the setpoint by this first-order lag (sim.psm); 0: exactly
    # kinematic, the default, since the dVRK publishes no tracking figure to take instead.
    arm_lag_s: float = 0.0
    settle_s: float = 3.0  # after the injection and the arm are done, before the end
    max_duration_s: float = 120.0
    veto_cooldown_s: float = 1.0
    stall_s: float = 15.0  # closed loop: give up after this long without progress
    revisit_after_s: float = 1.0  # closed loop: nothing ready this long, plan on residual blood
    render_always: bool = False  # keep taking frames when nothing reads them (a live view)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)

    def __post_init__(self) -> None:
        if self.mode not in ("paper", "closed-loop"):
            raise ValueError(f"mode must be 'paper' or 'closed-loop', got {self.mode!r}")
        if self.depth not in ("exact", "stereo"):
            raise ValueError(f"depth must be 'exact' or 'stereo', got {self.depth!r}")
        if not self.injected_ml > 0 or not self.injection_rate_ml_s > 0:
            raise ValueError("injected_ml and injection_rate_ml_s must be positive")
        if self.rest_world_mm is not None and len(self.rest_world_mm) != 3:
            raise ValueError(f"rest_world_mm must be (x, y, z) in world mm, got "
                             f"{self.rest_world_mm!r}")


@dataclass
class TrialMetrics:
    """What the paper's Table I reports, and more."""

    injected_ml: float = 0.0
    removed_ml: float = 0.0
    first_blood_s: float | None = None  # first frame with blood visible (ground truth)
    ready_s: float | None = None  # first trajectory ready
    execute_start_s: float | None = None
    execute_end_s: float | None = None
    executions: int = 0
    max_penetration_mm: float = 0.0
    path_length_mm: float = 0.0
    aborted: bool = False
    end_s: float = 0.0

    @property
    def liquid_suctioned_pct(self) -> float:
        return 100.0 * self.removed_ml / self.injected_ml if self.injected_ml else 0.0

    @property
    def time_to_react_s(self) -> float | None:
        """First visible blood to trajectory ready, as the paper defines it."""
        if self.first_blood_s is None or self.ready_s is None:
            return None
        return self.ready_s - self.first_blood_s

    @property
    def time_to_execute_s(self) -> float | None:
        if self.execute_start_s is None or self.execute_end_s is None:
            return None
        return self.execute_end_s - self.execute_start_s

    def as_dict(self) -> dict:
        return {"liquid_suctioned_pct": self.liquid_suctioned_pct,
                "time_to_react_s": self.time_to_react_s,
                "time_to_execute_s": self.time_to_execute_s,
                "max_penetration_mm": self.max_penetration_mm,
                "path_length_mm": self.path_length_mm, "executions": self.executions,
                "injected_ml": self.injected_ml, "removed_ml": self.removed_ml,
                "aborted": self.aborted, "duration_s": self.end_s}


def _T_world_base_m(rcm_world_mm) -> np.ndarray:  # noqa: N802
    """The arm's base (RCM, z up) in the world (z down), metres."""
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[:3, 3] = np.asarray(rcm_world_mm) / 1000.0
    return T


class Trial:
    """A steppable suction trial. `tick()` advances 10 ms; `run()` ticks to the end.

    Args:
        config: the trial.
        hook: decides on each proposal (default: auto_approve, the simulated arm only).
    """

    def __init__(self, config: TrialConfig = TrialConfig(),
                 hook: ExecutionHook = auto_approve) -> None:
        self.config, self.hook = config, hook
        cfg = config
        self.field = SurgicalField(cfg.scene, cfg.injection, seed=cfg.seed, width=cfg.width,
                                   height=cfg.height, injection_ml=cfg.injected_ml,
                                   injection_rate_ml_s=cfg.injection_rate_ml_s)
        self.client = pybullet.connect(pybullet.DIRECT)
        self.T_world_base_m = _T_world_base_m(cfg.rcm_world_mm)
        self.T_base_world_m = invert(self.T_world_base_m)
        self.arm = SimPSM(self.client, self.T_world_base_m,
                          tracking_time_constant_s=cfg.arm_lag_s)
        self.arm.enable()
        self.arm.home()
        # Calibration as the trial believes it: camera pose in the base frame, metres, with
        # the deliberate error if asked (the arm is driven with it; truth stays exact).
        T_world_camera_m = self.field.endoscope.left.camera.T_world_camera.copy()
        T_world_camera_m[:3, 3] /= 1000.0
        T_base_camera = self.T_base_world_m @ T_world_camera_m
        if cfg.calibration_error_deg or cfg.calibration_error_mm:
            rng = np.random.default_rng([cfg.seed, 53])
            T_base_camera = perturb(T_base_camera, cfg.calibration_error_deg,
                                    cfg.calibration_error_mm, rng, length_unit="m")
        self.T_base_camera_m = T_base_camera
        self._T_camera_base_m = invert(T_base_camera)
        self.camera = CameraModel.from_matrix(self.field.endoscope.intrinsics.K, cfg.width,
                                              cfg.height)
        self.pipeline = Pipeline(cfg.pipeline)
        probe = cfg.probe_depth_mm
        probe = (5.0 if cfg.mode == "paper" else 0.0) if probe is None else probe
        workspace_min_m, workspace_max_m = self._workspace()
        self.control_params = ControlParams(
            probe=probe > 0, probe_depth_m=max(probe, 1e-6) / 1000.0,
            workspace_min_m=workspace_min_m, workspace_max_m=workspace_max_m)
        self.controller: TrajectoryController | None = None
        self.metrics = TrialMetrics()
        self.time_s = 0.0
        self.phase = "detecting"
        self.proposal: Proposal | None = None
        self.last_result = None
        self.last_frame = None
        self._ids = itertools.count(1)
        self._next_frame_s = 1.0 / self.field.fps
        self._veto_until = 0.0
        self._idle_since: float | None = None
        self._resting = False
        self._progress_ml, self._progress_s = 0.0, 0.0
        self._move_tip_to(np.asarray(cfg.start_world_mm))
        # The view before the bleeding, for the closed loop's residual blood (core.residual).
        rcm = np.asarray(cfg.rcm_world_mm, float)
        clean = self.field.capture(shafts_mm=[(rcm, self.tip_world_mm(), SHAFT_RADIUS_MM)])
        self._clean_view = clean.image
        # The tool covers part of that view: there it shows no tissue to compare with, and
        # once the tool has moved away the bare tissue would read as changed (residual blood).
        self._clean_hidden = self.tool_ignore_mask()
        # Depth of the bare tissue (the simulator's; a real system: stereo before the bleed).
        self._clean_depth = self.field.endoscope.left.depth_mm
        self._clean_view_small: np.ndarray | None = None

    # -- geometry -------------------------------------------------------------------------
    def _workspace(self) -> tuple[np.ndarray, np.ndarray]:
        """The Cartesian box commands must stay in: the cavity inside its walls (6 mm from
        the border), from 60 mm above the floor to 10 mm below it, base frame (m)."""
        size_x, size_y = self.field.scene.size_mm
        wall = 6.0
        corners = np.array([[x, y, z] for x in (wall, size_x - wall)
                            for y in (wall, size_y - wall) for z in (-60.0, 10.0)]) / 1000.0
        base = apply(self.T_base_world_m, corners)
        return base.min(axis=0), base.max(axis=0)

    def _world_mm_to_base_m(self, points_mm: np.ndarray) -> np.ndarray:
        return apply(self.T_base_world_m, np.asarray(points_mm, float) / 1000.0)

    def _base_m_to_world_mm(self, points_m: np.ndarray) -> np.ndarray:
        return 1000.0 * apply(self.T_world_base_m, np.asarray(points_m, float))

    def _move_tip_to(self, world_mm: np.ndarray) -> None:
        self.arm.servo_cp(self._world_mm_to_base_m(world_mm))
        for _ in range(3):
            self.arm.tick(TICK_S)

    def tip_world_mm(self) -> np.ndarray:
        return self._base_m_to_world_mm(self.arm.measured_cp()[:3, 3])

    def tool_ignore_mask(self) -> np.ndarray:
        """The tool's silhouette from the measured kinematics and the (believed) calibration."""
        rcm_and_tip = np.stack([np.zeros(3), self.arm.measured_cp()[:3, 3]])
        ends = 1000.0 * apply(self._T_camera_base_m, rcm_and_tip)
        return shaft_silhouette(ends[0], ends[1], SHAFT_RADIUS_MM, self.camera.K,
                                (self.config.height, self.config.width),
                                self.config.tool_margin_px)

    # -- the loop -------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self.phase == "done"

    def tick(self) -> None:
        """One 10 ms step of everything."""
        if self.done:
            return
        self.time_s += TICK_S
        if self.controller is not None and self.phase == "executing":
            if not self.controller.tick():
                self._finish_execution()
        elif self.controller is not None and self._resting:
            if not self.controller.tick():
                self._resting = False
        self.arm.tick(TICK_S)
        tip = self.tip_world_mm()
        sinks = self._suction(tip)
        self.field.advance(TICK_S, sinks)
        if self.time_s + 1e-9 >= self._next_frame_s:
            self._next_frame_s += 1.0 / self.field.fps
            self._camera_frame(tip)
        if self.phase == "proposed":
            self._decide()
        self.metrics.injected_ml = self.field.fluid.injected_ml
        self.metrics.removed_ml = self.field.fluid.removed_ml
        if self._should_end():
            self._end()

    def _suction(self, tip_mm: np.ndarray) -> list[Sink]:
        """The tip drinks where it is at or below the blood's surface; below the tissue is
        contact, recorded with its depth."""
        scene = self.field.scene
        row, col = int(tip_mm[1] / scene.cell_mm), int(tip_mm[0] / scene.cell_mm)
        rows, cols = self.field.fluid.shape
        if not (0 <= row < rows and 0 <= col < cols):
            return []
        tip_height = -tip_mm[2]
        terrain = self.field.terrain_mm[row, col]
        surface = terrain + self.field.fluid.depth_at(row, col)
        if tip_height < terrain:
            self.metrics.max_penetration_mm = max(self.metrics.max_penetration_mm,
                                                  terrain - tip_height)
        if tip_height > surface:
            return []
        radius_cells = max(1.0, self.config.suction_radius_mm / scene.cell_mm)
        return [Sink(cell=(row, col), radius_cells=radius_cells,
                     max_rate_ml_s=self.config.suction_rate_ml_s)]

    def _camera_frame(self, tip_mm: np.ndarray) -> None:
        if self.phase == "holding" and not self.config.render_always:
            return  # the paper's trial detects no more once it has executed
        rcm = np.asarray(self.config.rcm_world_mm, float)
        frame = self.field.capture(shafts_mm=[(rcm, tip_mm, SHAFT_RADIUS_MM)])
        self.last_frame = frame
        if self.metrics.first_blood_s is None and frame.mask.any():
            self.metrics.first_blood_s = self.time_s
        if self.phase == "holding":
            return  # the paper's trial detects no more once it has executed
        ignore = self.tool_ignore_mask()
        result = self.pipeline.step(frame.image, ignore=ignore)
        self.last_result = result
        if self.phase != "detecting" or self.time_s < self._veto_until:
            return
        if self.config.mode == "closed-loop" and self.metrics.executions > 0:
            # After its first trajectory the closed loop waits revisit_after_s, then plans
            # over all the blood still lying there (flowing or not), falling back to the
            # flowing region's own trajectory.
            if self.time_s - (self.metrics.execute_end_s or 0.0) < self.config.revisit_after_s:
                return
            self._propose_residual(result, frame, ignore)
        if self.phase == "detecting" and result.ready:
            self._propose(result.trajectory, frame)

    def _propose_residual(self, result, frame, ignore: np.ndarray) -> None:
        """Closed loop, beyond the paper: once nothing flows, plan over the blood that was
        seen flowing and still covers the tissue (core.residual)."""
        h, w = result.age.shape
        small = cv2.resize(frame.image, (w, h), interpolation=cv2.INTER_AREA)
        hidden = cv2.resize((ignore | self._clean_hidden).astype(np.uint8), (w, h),
                            interpolation=cv2.INTER_AREA) > 0
        region = residual_blood(result.age, small, self._clean_small(w, h), hidden)
        if region is None:
            return
        points = pick_points(result.age, region, self.config.pipeline.age)
        if points is None:
            return
        path = plan_path(region, *points, self.config.pipeline.planner)
        if len(path) < 2:
            return
        self._propose(self.pipeline.to_input_pixels(path), frame)

    def _clean_small(self, w: int, h: int) -> np.ndarray:
        if self._clean_view_small is None or self._clean_view_small.shape[:2] != (h, w):
            self._clean_view_small = cv2.resize(self._clean_view, (w, h),
                                                interpolation=cv2.INTER_AREA)
        return self._clean_view_small

    def _propose(self, trajectory_px: np.ndarray, frame) -> None:
        cfg = self.config
        if cfg.depth == "stereo":
            right = self.field.capture(right=True, shafts_mm=[
                (np.asarray(cfg.rcm_world_mm, float), self.tip_world_mm(), SHAFT_RADIUS_MM)])
            depth = stereo_depth(frame.image, right.image, self.camera,
                                 self.field.endoscope.baseline_mm)
        else:
            depth = frame.depth_mm
        if cfg.mode == "closed-loop":
            # Beyond the paper: the scope saw the tissue before blood covered it, so the
            # closed loop sends the tip down through the blood to just above that tissue
            # (clearance_mm), instead of skimming the surface it sees now.
            depth = self._clean_depth - cfg.clearance_mm
        points_mm, _ = lift_path(trajectory_px, depth, self.camera, 20.0, 200.0)
        if len(points_mm) == 0:
            return
        waypoints_base = apply(self.T_base_camera_m, points_mm / 1000.0)
        # Goals outside the workspace box (on the cavity's walls) are dropped like invalid
        # depth, so the rest of the path can still be executed; the controller checks again.
        low, high = self.control_params.workspace_min_m, self.control_params.workspace_max_m
        waypoints_base = waypoints_base[np.all((waypoints_base >= low)
                                               & (waypoints_base <= high), axis=1)]
        if len(waypoints_base) < 2:
            return
        self.proposal = Proposal(next(self._ids), self.time_s, trajectory_px.copy(),
                                 waypoints_base, self._base_m_to_world_mm(waypoints_base))
        if self.metrics.ready_s is None:
            self.metrics.ready_s = self.time_s
        self.phase = "proposed"

    def _decide(self) -> None:
        decision = self.hook(self.proposal)
        if decision is Decision.APPROVE:
            self.controller = TrajectoryController(self.arm, self.control_params)
            try:
                self.controller.start(self.proposal.waypoints_base_m)
            except ValueError:
                self.controller = None  # unreachable goals: nothing moves; detect again
                self.phase = "detecting"
                return
            self.phase = "executing"
            self.metrics.executions += 1
            if self.metrics.execute_start_s is None:
                self.metrics.execute_start_s = self.time_s
        elif decision is Decision.VETO:
            self.proposal = None
            self.phase = "detecting"
            self._veto_until = self.time_s + self.config.veto_cooldown_s

    def _finish_execution(self) -> None:
        self.metrics.path_length_mm += 1000.0 * self.controller.path_length_m
        self.metrics.execute_end_s = self.time_s
        self.phase = "holding" if self.config.mode == "paper" else "detecting"
        if not self.metrics.aborted and self.proposal is not None:
            # The end point is the oldest blood, near the source: the tool rests there,
            # just inside the blood, "to continuously remove any newly released blood"
            # (Sec. III-C). The step law still applies on the way down.
            down = np.asarray(self.control_params.gravity_base)
            end = self.proposal.waypoints_base_m[-1] + down * self.config.rest_depth_mm / 1e3
            if self.config.rest_world_mm is not None:
                end = self._world_mm_to_base_m(np.asarray(self.config.rest_world_mm, float))
            self.controller = TrajectoryController(self.arm, ControlParams(
                **{**self.control_params.__dict__, "probe": False}))
            try:
                self.controller.start(end[None])
                self._resting = True
            except ValueError:
                self.controller = None
        self.proposal = None

    def abort(self) -> None:
        """Stop the arm now (within this tick) and end the execution."""
        if self.controller is not None and self.phase == "executing":
            self.controller.abort()
            self.metrics.aborted = True
            self._finish_execution()
        else:
            self.arm.hold()

    def _should_end(self) -> bool:
        """The experimenter's rule. Closed loop: once the injection is over, stop when the
        cavity holds under 1 % of what was injected (clear), or when the loop has stalled.
        Otherwise: stop `settle_s` after the injection and the arm are both done."""
        cfg = self.config
        if self.time_s >= cfg.max_duration_s:
            return True
        if self.field.fluid.injected_ml < cfg.injected_ml - 1e-9:
            self._idle_since = None
            return False
        if cfg.mode == "closed-loop" and (
                self.field.fluid.present_ml < 0.01 * cfg.injected_ml or self._stalled()):
            return True
        if self.phase in ("executing", "proposed") or self._resting:
            self._idle_since = None
            return False
        if self._idle_since is None:
            self._idle_since = self.time_s
        return self.time_s - self._idle_since >= cfg.settle_s

    def _stalled(self) -> bool:
        """Closed loop: `stall_s` have passed without the suction removing another 0.25 % of
        the injected volume; what is left is out of the detector's or the tool's reach."""
        removed = self.field.fluid.removed_ml
        if removed - self._progress_ml >= 0.0025 * self.config.injected_ml:
            self._progress_ml, self._progress_s = removed, self.time_s
        return self.time_s - self._progress_s > self.config.stall_s

    def _end(self) -> None:
        if self.controller is not None and self.controller.running:
            self.controller.abort()  # the experiment is over: the arm stops where it is
        self.arm.hold()
        self.metrics.end_s = self.time_s
        self.phase = "done"

    def close(self) -> None:
        """Release the PyBullet client (the arm cannot be read afterwards)."""
        if self.client is not None:
            pybullet.disconnect(self.client)
            self.client = None

    def __enter__(self) -> Trial:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self) -> TrialMetrics:
        while not self.done:
            self.tick()
        return self.metrics

