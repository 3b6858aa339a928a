"""One suction trial: the paper's Sec. IV-D experiment, in the simulated cavity.

The trial keeps only the experiment: the scene, the injection, the ground-truth metrics
and the end rule. The loop that detects, proposes, waits for a decision and executes is
`core.autonomy.AutonomyLoop`, which sees the simulator only through its ports
(`sim.world`); `clearfield bench suction` and `clearfield serve` run this same object.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from core import PipelineConfig
from core.autonomy import (
    RESUMABLE,
    AutonomyLoop,
    Decision,
    ExecutionHook,
    LoopConfig,
    Phase,
    Proposal,
    auto_approve,
)
from core.geometry import invert
from core.registration import correction
from sim.field import SurgicalField, source_error
from sim.world import DEPTH_SOURCES, TICK_S, DepthName, SimWorld

__all__ = ["Decision", "Proposal", "Trial", "TrialConfig", "TrialMetrics", "auto_approve"]

REGISTRATION_WITHIN_MM = 1.5  # issue 20: the estimate this close within 10 s of executing


@dataclass(frozen=True)
class TrialConfig:
    """One trial: the one specification the benchmark, the app and the CLI share.

    Defaults follow the paper's Sec. IV-D where it says, and say so.
    """

    scene: str = "cavity"
    injection: str = "top-left"
    seed: int = 0
    injected_ml: float = 50.0  # "roughly 50 mL of liquid is injected"
    injection_rate_ml_s: float = 2.5  # a steady bleed over 20 s (the paper gives no rate)
    width: int = 640
    height: int = 480
    rcm_world_mm: tuple[float, float, float] = (60.0, -10.0, -110.0)  # port above the top edge
    start_world_mm: tuple[float, float, float] = (60.0, 45.0, -45.0)  # tip over the middle
    suction_radius_mm: float = 4.0  # the catchment of a 5 mm suction tip
    suction_rate_ml_s: float = 6.0
    depth: DepthName = "stereo"  # "stereo" (SGBM on the simulated pair) or "exact" (oracle)
    # Stereo matched at this (width, height), the pair resized to it (the paper: PSMNet at
    # 640x480 on its 1920x1080 pairs, Sec. V-B); None: at the camera's size.
    depth_size: tuple[int, int] | None = None
    calibration_error_deg: float = 0.0  # deliberate error in T_base_camera, for robustness
    calibration_error_mm: float = 0.0
    # The scope moved mid-trial (a lab moves the ECM): by scope_move_mm (dx, dy, dz, world
    # mm) at scope_move_s; the calibration the loop was given does not know.
    scope_move_s: float | None = None
    scope_move_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # True: the loop is told the move as it happens, as the ECM's measured_cp tells it over
    # ROS (`serve --ecm-namespace ECM`); False: it must find the move from the tool it sees.
    scope_move_known: bool = False
    # Where the tip rests after a trajectory instead (world mm), e.g. over the injection point
    # itself, to measure what the end point's placement costs; None: the trajectory's end.
    # The trial gives it to the loop as loop.rest_base_m (which must then be left None).
    rest_world_mm: tuple[float, float, float] | None = None
    # The arm's joints trail the setpoint by this first-order lag (sim.psm); 0: exactly
    # kinematic, the default, since the dVRK publishes no tracking figure to take instead.
    arm_lag_s: float = 0.0
    settle_s: float = 3.0  # after the injection and the arm are done, before the end
    max_duration_s: float = 120.0
    # Closed loop: the cavity counts as clear below this fraction of what was injected (the
    # end rule, stricter than the benchmark's 99 % goal, so it does not define the result).
    clear_fraction: float = 0.005
    stall_s: float = 15.0  # closed loop: give up after this long without progress
    render_always: bool = False  # keep taking frames when nothing reads them (a live view)
    # A fault ends the trial (the benchmark); False: a hold a surgeon may resume waits
    # (the supervised app), and only one that needs a person at the rig ends it.
    end_on_resumable_fault: bool = True
    # The loop's own settings, its defaults the loop's (core.autonomy.LoopConfig, which
    # checks them): loop.mode "paper" executes one trajectory, "closed-loop" keeps going;
    # loop.registration "online" estimates T_base_camera from the tool seen in the image
    # (the calibration its prior, the paper's Sec. V-B), "fixed" takes the calibration as it
    # is. A sweep varies them as trial.loop.*.
    loop: LoopConfig = field(default_factory=LoopConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.loop, LoopConfig):
            raise TypeError(f"loop must be a core.autonomy.LoopConfig, got {self.loop!r}")
        if self.depth not in DEPTH_SOURCES:
            raise ValueError(f"depth must be one of {', '.join(DEPTH_SOURCES)}, got "
                             f"{self.depth!r}")
        if not self.injected_ml > 0 or not self.injection_rate_ml_s > 0:
            raise ValueError("injected_ml and injection_rate_ml_s must be positive")
        if self.rest_world_mm is not None and len(self.rest_world_mm) != 3:
            raise ValueError(f"rest_world_mm must be (x, y, z) in world mm, got "
                             f"{self.rest_world_mm!r}")
        if self.rest_world_mm is not None and self.loop.rest_base_m is not None:
            raise ValueError(f"give the rest as rest_world_mm ({self.rest_world_mm!r}, world "
                             f"mm) or as loop.rest_base_m ({self.loop.rest_base_m!r}, base m), "
                             f"not both")
        if len(self.scope_move_mm) != 3 or not all(np.isfinite(self.scope_move_mm)):
            raise ValueError(f"scope_move_mm must be (dx, dy, dz) in mm, got "
                             f"{self.scope_move_mm!r}")
        if self.depth_size is not None and (len(self.depth_size) != 2 or not all(
                isinstance(v, int) and 16 <= v for v in self.depth_size)):
            raise ValueError(f"depth_size must be (width, height) in px, at least 16 each, got "
                             f"{self.depth_size!r}")
        if self.depth_size is not None:  # a sweep's spec gives it as a list
            object.__setattr__(self, "depth_size", tuple(self.depth_size))
        if not 0 < self.clear_fraction < 1:
            raise ValueError(f"clear_fraction must lie in (0, 1), got {self.clear_fraction}")


@dataclass
class TrialMetrics:
    """What the paper's Table I reports, and more."""

    injected_ml: float = 0.0
    removed_ml: float = 0.0
    remaining_ml: float = 0.0  # liquid still in the cavity when the trial ended
    first_blood_s: float | None = None  # first frame with blood visible (ground truth)
    ready_s: float | None = None  # first trajectory ready
    execute_start_s: float | None = None
    execute_end_s: float | None = None
    executions: int = 0
    max_penetration_mm: float = 0.0
    path_length_mm: float = 0.0
    aborted: bool = False
    fault: str | None = None
    end_reason: str = ""
    end_s: float = 0.0
    # The registration the loop lifts with against the simulator's truth, at the tool's tip:
    # at the end, and how long after the first execution began it first came within 1.5 mm.
    registration_error_mm: float = 0.0
    registration_error_deg: float = 0.0
    registration_within_s: float | None = None
    registration_holds: int = 0
    # Issue 23: the first proposed trajectory's end point (the planner's estimate of where
    # the blood comes from) against the true injection point: in the trial's image (px) and
    # at the tissue (mm, the end point lifted with the simulator's exact depth). None until
    # a trajectory is proposed.
    source_error_px: float | None = None
    source_error_mm: float | None = None
    # that end point, (row, col); not in as_dict, whose values are numbers (the REST API's)
    source_end_px: tuple[float, float] | None = None

    @property
    def liquid_suctioned_pct(self) -> float:
        return 100.0 * self.removed_ml / self.injected_ml if self.injected_ml else 0.0

    @property
    def liquid_remaining_pct(self) -> float:
        return 100.0 * self.remaining_ml / self.injected_ml if self.injected_ml else 0.0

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
                "liquid_remaining_pct": self.liquid_remaining_pct,
                "time_to_react_s": self.time_to_react_s,
                "time_to_execute_s": self.time_to_execute_s,
                "max_penetration_mm": self.max_penetration_mm,
                "path_length_mm": self.path_length_mm, "executions": self.executions,
                "injected_ml": self.injected_ml, "removed_ml": self.removed_ml,
                "remaining_ml": self.remaining_ml, "aborted": self.aborted,
                "fault": self.fault, "end_reason": self.end_reason, "duration_s": self.end_s,
                "registration_error_mm": self.registration_error_mm,
                "registration_error_deg": self.registration_error_deg,
                "registration_within_s": self.registration_within_s,
                "registration_holds": self.registration_holds,
                "source_error_px": self.source_error_px,
                "source_error_mm": self.source_error_mm}


class Trial:
    """A steppable suction trial. `tick()` advances 10 ms; `run()` ticks to the end.

    Args:
        config: the trial.
        hook: decides on each proposal (default: auto_approve, the simulated arm only).
    """

    def __init__(self, config: TrialConfig = TrialConfig(),
                 hook: ExecutionHook = auto_approve) -> None:
        self.config = cfg = config
        self.field = SurgicalField(cfg.scene, cfg.injection, seed=cfg.seed, width=cfg.width,
                                   height=cfg.height, injection_ml=cfg.injected_ml,
                                   injection_rate_ml_s=cfg.injection_rate_ml_s)
        self.world = SimWorld(self.field, cfg.rcm_world_mm, depth=cfg.depth,
                              calibration_error_deg=cfg.calibration_error_deg,
                              calibration_error_mm=cfg.calibration_error_mm,
                              calibration_seed=cfg.seed,
                              suction_radius_mm=cfg.suction_radius_mm,
                              suction_rate_ml_s=cfg.suction_rate_ml_s, arm_lag_s=cfg.arm_lag_s,
                              depth_size=cfg.depth_size)
        self.world.place_tip(cfg.start_world_mm)
        loop_config = cfg.loop
        if cfg.rest_world_mm is not None:  # world mm, known to the world: the loop's base m
            loop_config = replace(loop_config, rest_base_m=tuple(
                self.world.world_mm_to_base_m(cfg.rest_world_mm)))
        w = self.world
        self.loop = AutonomyLoop(w.camera, w.calibration, w.clock, arm=w.arm, depth=w.depth,
                                 valve=w.valve, config=loop_config, pipeline=cfg.pipeline,
                                 hook=hook)
        self.metrics = TrialMetrics()
        self._idle_since: float | None = None
        self._scope_moved = False
        self._progress_ml, self._progress_s = 0.0, 0.0
        # The first frame is taken before any blood has flowed: the closed loop's reference.
        w.expose_if_due()
        self._observe()
        self.loop.step()

    # -- what the app and the benchmark read ----------------------------------------------
    @property
    def hook(self) -> ExecutionHook:
        return self.loop.hook

    @hook.setter
    def hook(self, hook: ExecutionHook) -> None:
        self.loop.hook = hook

    @property
    def psm(self):
        return self.world.psm

    @property
    def phase(self) -> Phase:
        return self.loop.phase

    @property
    def proposal(self) -> Proposal | None:
        return self.loop.proposal

    @property
    def last_result(self):
        return self.loop.last_result

    @property
    def last_frame(self):
        """The newest frame with its ground truth (sim.field.FieldFrame)."""
        return self.world.camera.last

    @property
    def time_s(self) -> float:
        return self.world.clock.now_s()

    @property
    def control_params(self):
        return self.loop.control_params

    @property
    def done(self) -> bool:
        return self.loop.phase is Phase.DONE

    def tip_world_mm(self) -> np.ndarray:
        return self.world.tip_world_mm()

    def tool_ignore_mask(self) -> np.ndarray:
        return self.loop.tool_ignore_mask()

    # -- the experiment -------------------------------------------------------------------
    def tick(self) -> None:
        """One 10 ms step: the world's physics and camera, then the loop."""
        if self.done:
            return
        cfg = self.config
        if cfg.scope_move_s is not None and not self._scope_moved \
                and self.time_s >= cfg.scope_move_s - 1e-9:
            self._scope_moved = True
            before = self.world.T_base_camera_true
            self.field.endoscope.move(cfg.scope_move_mm)
            if cfg.scope_move_known:
                self.loop.camera_moved(invert(before) @ self.world.T_base_camera_true)
        # The paper's trial detects no more once it has executed: no frames to take then.
        self.world.advance(TICK_S, expose=self.config.render_always
                           or self.phase is not Phase.HOLDING)
        self.loop.step()
        self._observe()
        reason = self._end_reason()
        if reason:
            self._end(reason)

    def _observe(self) -> None:
        frame = self.world.camera.last
        m = self.metrics
        if m.first_blood_s is None and frame is not None and frame.mask.any():
            m.first_blood_s = frame.time_s
        fluid = self.field.fluid
        m.injected_ml, m.removed_ml, m.remaining_ml = (fluid.injected_ml, fluid.removed_ml,
                                                       fluid.present_ml)
        m.max_penetration_mm = self.world.max_penetration_mm
        lm = self.loop.metrics
        m.ready_s, m.execute_start_s, m.execute_end_s = (lm.ready_s, lm.execute_start_s,
                                                         lm.execute_end_s)
        m.executions, m.path_length_mm, m.aborted = lm.executions, lm.path_length_mm, lm.aborted
        m.fault = self.loop.fault
        if self.loop.T_base_camera is not None:
            tip = self.world.psm.measured_cp()[:3, 3][None]
            m.registration_error_mm, m.registration_error_deg = correction(
                self.world.T_base_camera_true, self.loop.T_base_camera, tip)
            if (m.registration_within_s is None and lm.execute_start_s is not None
                    and m.registration_error_mm < REGISTRATION_WITHIN_MM):
                m.registration_within_s = max(0.0, self.time_s - lm.execute_start_s)
        m.registration_holds = lm.registration_holds
        if m.source_error_px is None and lm.proposals:
            # The first proposal: still the loop's (waiting, executing), or declined in the
            # step that made it, its path then the frame result it was planned from.
            proposal, result = self.loop.proposal, self.loop.last_result
            path = None
            if proposal is not None and proposal.id == 1:
                path = proposal.trajectory_px
            elif proposal is None and lm.proposals == 1 and result is not None:
                path = result.trajectory
            if path is not None and len(path):
                end = np.asarray(path, float)[-1]
                m.source_end_px = (float(end[0]), float(end[1]))
                m.source_error_px, m.source_error_mm = source_error(self.field, end)

    def abort(self) -> bool:
        """Stop the arm now (within this tick) and end the execution."""
        executing = self.loop.abort("aborted")
        self._observe()
        return executing

    def _end_reason(self) -> str | None:
        """The experimenter's rule. Closed loop: once the injection is over, stop when the
        cavity holds under clear_fraction of what was injected, or when the loop has
        stalled. Otherwise: stop `settle_s` after the injection and the arm are both done."""
        cfg, fluid, now = self.config, self.field.fluid, self.time_s
        if now >= cfg.max_duration_s - 1e-9:
            return f"the trial's {cfg.max_duration_s:g} s are over"
        if self.loop.fault is not None and (cfg.end_on_resumable_fault
                                            or self.loop.fault_cause not in RESUMABLE):
            return f"fault: {self.loop.fault}"
        if fluid.injected_ml < cfg.injected_ml - 1e-9:
            self._idle_since = None
            return None
        if cfg.loop.mode == "closed-loop":
            # The closed loop does not settle while the cavity holds blood: it ends clear, or
            # stalled (no progress for stall_s while nothing waits for a decision).
            if fluid.present_ml < cfg.clear_fraction * cfg.injected_ml:
                return f"clear: under {100 * cfg.clear_fraction:g} % of the liquid is left"
            if self._stalled():
                return f"stalled: no progress for {cfg.stall_s:g} s"
            return None
        if self.phase in (Phase.EXECUTING, Phase.PROPOSED) or self.loop.resting:
            self._idle_since = None
            return None
        if self._idle_since is None:
            self._idle_since = now
        if now - self._idle_since >= cfg.settle_s:
            return "settled"
        return None

    def _stalled(self) -> bool:
        """Closed loop: `stall_s` have passed without the suction removing another 0.25 % of
        the injected volume; what is left is out of the detector's or the tool's reach."""
        removed = self.field.fluid.removed_ml
        if (removed - self._progress_ml >= 0.0025 * self.config.injected_ml
                or self.phase is Phase.PROPOSED):  # a surgeon deciding is not a stall
            self._progress_ml, self._progress_s = removed, self.time_s
        return self.time_s - self._progress_s > self.config.stall_s

    def _end(self, reason: str) -> None:
        self.loop.stop(reason)  # the experiment is over: the arm stops where it is
        self._observe()
        self.metrics.end_s = self.time_s
        self.metrics.end_reason = reason

    def close(self) -> None:
        """Release the PyBullet client (the arm cannot be read afterwards)."""
        self.world.close()

    def __enter__(self) -> Trial:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self) -> TrialMetrics:
        while not self.done:
            self.tick()
        return self.metrics

