"""What the supervision app supervises: one autonomy loop over a world, as a session.

`SimSession` is a suction trial in the simulated cavity (`sim.trial.Trial`, with its
simulated PSM); `VideoSession` is a user's own video or camera with no arm (advisory: the
loop detects and proposes, nothing can be executed). The Supervisor ticks either the same
way, one control period at a time, and reads them through the same few methods.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np

from app.io.video import InputError, VideoSource
from app.supervision.field import FieldLayout, FieldSnapshot, trial_field, trial_layout
from app.supervision.ports import Session
from core import PipelineConfig
from core.autonomy import MODES, AutonomyLoop, LoopConfig, Mode, Phase, wait
from core.control import TICK_S
from core.ports import Calibration, Clock, FrameSource, SteppingClock, StereoDepth, WallClock
from sim.scenes import get_scene
from sim.trial import Trial, TrialConfig

__all__ = ["ARMS", "MODES", "TRIAL_SCENES", "SimSession", "SourceSpec", "TrialRequest",
           "TrialRequestError", "VideoSession", "make_session"]

# The scenes built for suction trials: ClearField's bowl, and the paper's phantom from its
# text (sim.scenes).
TRIAL_SCENES = ("cavity", "paper-phantom")
ArmName = Literal["sim", "ros", "none"]
ARMS: tuple[str, ...] = get_args(ArmName)


class TrialRequestError(ValueError):
    """A trial request names something that does not exist; the message lists the options."""


@dataclass(frozen=True)
class TrialRequest:
    """A trial as the API asks for it: the fields of `TrialConfig` a user may choose, plus
    how the app runs it. Everything else is TrialConfig's own default."""

    scene: str = TrialConfig.scene
    injection: str = TrialConfig.injection
    seed: int = TrialConfig.seed
    mode: Mode = "closed-loop"
    auto_approve: bool = False  # the simulated arm only
    realtime: bool = True  # pace the loop to the wall clock
    width: int = 320  # the simulated endoscope's image, px
    height: int = 240

    def validate(self) -> None:
        if self.scene not in TRIAL_SCENES:
            raise TrialRequestError(f"unknown scene {self.scene!r}; valid scenes: "
                                    f"{', '.join(TRIAL_SCENES)}")
        injections = get_scene(self.scene).injections
        if self.injection not in injections:
            raise TrialRequestError(f"unknown injection {self.injection!r} for scene "
                                    f"{self.scene!r}; valid injections: {', '.join(injections)}")
        if self.mode not in MODES:
            raise TrialRequestError(f"unknown mode {self.mode!r}; valid modes: "
                                    f"{', '.join(MODES)}")

    def trial_config(self, veto_cooldown_s: float) -> TrialConfig:
        return TrialConfig(scene=self.scene, injection=self.injection, seed=self.seed,
                           width=self.width, height=self.height, render_always=True,
                           loop=LoopConfig(mode=self.mode, veto_cooldown_s=veto_cooldown_s),
                           # A surgeon takes time to decide: the trial waits longer for
                           # progress than the benchmark's automatic approvals need.
                           stall_s=60.0, max_duration_s=900.0,
                           # A hold waits for the surgeon (who may resume it once its
                           # cause has cleared); a benchmark's trial ends on it.
                           end_on_resumable_fault=False,
                           pipeline=PipelineConfig())


@dataclass(frozen=True)
class SourceSpec:
    """What `clearfield serve` supervises (its --source, --right, --arm, --loop, --calibration).

    Attributes:
        source: "sim" (the simulated cavity), a video file or folder of frames, or a camera
            index (digits).
        right: the right eye of a stereo pair (a video or a camera index), or None.
        arm: "sim" (the simulated PSM; only with the simulated source) or "none" (advisory).
        loop: replay a video file at its end.
        calibration: a calibration JSON file (core.ports.Calibration), or None.
        arm_namespace, camera_namespace: on ROS (source "ros"), where the PSM and the
            stereo endoscope are.
        ecm_namespace: on ROS, the endoscope's arm, whose measured_cp tells the scope's
            moves (None: not read; the moves are found from the tool seen).
        ros_version: on ROS, which: 1 (rospy, the master of $ROS_MASTER_URI) or 2 (DDS, as
            an rclpy node on Cyclone DDS: $ROS_DOMAIN_ID, $CYCLONEDDS_URI).
    """

    source: str = "sim"
    right: str | None = None
    arm: ArmName = "sim"
    loop: bool = False
    calibration: str | None = None
    arm_namespace: str = "PSM1"
    camera_namespace: str = "endoscope"
    ecm_namespace: str | None = None
    ros_version: int = 1

    @property
    def simulated(self) -> bool:
        return self.source == "sim"

    @property
    def ros(self) -> bool:
        return self.source == "ros"

    def check(self) -> None:
        """Raises InputError naming what cannot be used (without opening the sources:
        `probe` does)."""
        if self.arm not in ARMS:
            raise InputError(f"--arm must be one of {', '.join(ARMS)}, got {self.arm!r}")
        if self.ros_version not in (1, 2):
            raise InputError(f"--ros is 1 or 2, got {self.ros_version!r}")
        if self.ros_version == 2 and not self.ros:
            raise InputError(f"--ros 2 is for --source ros (the endoscope and the arm on "
                             f"ROS 2); --source {self.source} has no ROS")
        if self.ecm_namespace is not None and self.arm != "ros":
            raise InputError("--ecm-namespace moves the registration with the scope: use it "
                             "with --source ros --arm ros")
        if self.simulated:
            if self.arm != "sim":
                raise InputError("the simulated field comes with its simulated arm: use "
                                 "--arm sim with --source sim")
            if self.calibration is not None:
                raise InputError(f"--calibration {self.calibration}: the simulated cavity "
                                 "has its own exact calibration, so a file is not used with "
                                 "--source sim; leave it out (clearfield bench suction "
                                 "--calibration-error runs trials with a wrong one)")
            return
        if self.arm == "sim":
            raise InputError(f"--source {self.source} has no simulated arm to drive: use "
                             "--arm none (advisory)" + (" or --arm ros" if self.ros else ""))
        if self.arm == "ros" and not self.ros:
            raise InputError("--arm ros drives a PSM over ROS: use it with --source ros")
        if self.ros:
            if self.arm == "ros" and self.calibration is None:
                raise InputError("--arm ros needs the camera-to-arm registration: "
                                 "--calibration FILE (clearfield sim ros "
                                 "--registration-out writes the simulator's)")
            if self.right is not None:
                raise InputError("--right is for a video or camera; on ROS the right eye "
                                 "is /<camera>/right/image_raw")
            from app.ros.ral import RosUnavailable, ensure_ros
            from app.ros.ral2 import ensure_ros2
            try:
                (ensure_ros2 if self.ros_version == 2 else ensure_ros)()
            except RosUnavailable as error:
                raise InputError(str(error)) from None

        for name in (() if self.ros else (self.source, self.right)):
            if name is not None and not name.isdigit() and not Path(name).exists():
                raise InputError(f"{name}: no such video file or folder")
        if self.right is not None and not self.ros \
                and self.right.isdigit() != self.source.isdigit():
            raise InputError(f"--right {self.right}: the two eyes are two cameras or two "
                             f"videos, and --source is {self.source}")
        if self.calibration is not None:
            _load_calibration(self.calibration)

    def probe(self) -> Calibration | None:
        """Open the video or camera (and the right eye), read a first frame and fit the
        calibration to its size, as the session will: what cannot be used fails here, in
        one line, before anything starts. The sources are closed again.

        Returns:
            The calibration the session will use (None: the simulator's own, or on ROS
            where the frames' size comes with the topics).

        Raises:
            InputError: naming the option, the input and what is wrong with it.
        """
        if self.simulated or self.ros:
            return None
        from app.io.probe import probe

        height, width = probe(self.source, "--source")
        if self.right is not None:
            right = probe(self.right, "--right")
            if right != (height, width):
                raise InputError(f"--right {self.right}: the right eye is {right[1]}x{right[0]}"
                                 f", the left (--source {self.source}) {width}x{height}")
        try:
            return _calibration(self.calibration, width, height)
        except ValueError as error:
            raise InputError(f"--calibration {error}") from None


class SimSession:
    """A suction trial in the simulated cavity, with the simulated PSM."""

    kind = "sim"

    def __init__(self, request: TrialRequest, veto_cooldown_s: float) -> None:
        self.request = request
        self.trial = Trial(request.trial_config(veto_cooldown_s), hook=wait)
        self.loop = self.trial.loop
        self._layout: FieldLayout | None = None

    @property
    def time_s(self) -> float:
        return self.trial.time_s

    @property
    def done(self) -> bool:
        return self.trial.done

    def tick(self) -> None:
        self.trial.tick()

    def image(self) -> tuple[np.ndarray, float] | None:
        frame = self.trial.last_frame
        return None if frame is None else (frame.image, frame.time_s)

    def describe(self) -> dict[str, Any]:
        r = self.request
        return {"kind": self.kind, "source": f"simulated endoscope ({r.scene}, {r.injection}, "
                f"seed {r.seed})", "arm": "simulated PSM", "advisory": False}

    def to_world_mm(self, points_base_m: np.ndarray) -> np.ndarray:
        return self.trial.world.base_m_to_world_mm(points_base_m)

    def figures(self) -> dict[str, Any]:
        result, fluid, m = self.loop.last_result, self.trial.field.fluid, self.trial.metrics
        return {"time_s": self.time_s,
                "blood_area_pct": float(result.region.mean() * 100.0) if result else 0.0,
                "path_ready": bool(result.ready) if result else False,
                "liquid_injected_ml": fluid.injected_ml,
                "liquid_remaining_ml": fluid.present_ml,
                "liquid_suctioned_pct": m.liquid_suctioned_pct,
                "time_to_react_s": m.time_to_react_s,
                "max_penetration_mm": m.max_penetration_mm,
                "executions": m.executions}

    def metrics(self) -> dict[str, Any]:
        return self.trial.metrics.as_dict()

    def arm(self) -> dict[str, Any]:
        trial = self.trial
        state = trial.psm.operating_state()
        return {"state": state.state.name, "is_homed": state.is_homed, "is_busy": state.is_busy,
                "holding": not self.loop.moving,
                "tip_world_mm": np.round(trial.tip_world_mm(), 2).tolist(),
                "joints": np.round(trial.psm.measured_js(), 5).tolist()}

    def end_reason(self) -> str | None:
        return self.trial.metrics.end_reason or None

    def field(self) -> FieldSnapshot:
        """The field for the 3D view: the layout made once, the state now."""
        if self._layout is None:
            self._layout = trial_layout(self.trial)
        return trial_field(self.trial, self._layout)

    def close(self) -> None:
        self.trial.close()


class VideoSession:
    """A user's own video (or camera) with no arm: the loop advises, nothing moves."""

    kind = "video"

    def __init__(self, request: TrialRequest, spec: SourceSpec, veto_cooldown_s: float) -> None:
        from app.devices.camera import CameraSource
        from app.io.sources import VideoFileSource

        self.request, self.spec = request, spec
        device = spec.source.isdigit()
        self.clock: Clock = WallClock() if device else SteppingClock()
        self.frames: FrameSource
        if device:
            self.frames = CameraSource(int(spec.source), self.clock,
                                       None if spec.right is None else int(spec.right))
            height, width = self.frames.shape
        else:
            self.frames = VideoFileSource(spec.source, self.clock, right=spec.right,
                                          loop=spec.loop)
            height, width = next(iter(VideoSource(Path(spec.source)))).shape[:2]
        self.calibration = _calibration(spec.calibration, width, height)
        depth = None
        if spec.right is not None and self.calibration.baseline_mm:
            depth = StereoDepth(self.calibration.camera, self.calibration.baseline_mm)
        config = LoopConfig(mode=request.mode, veto_cooldown_s=veto_cooldown_s)
        self.loop = AutonomyLoop(self.frames, self.calibration, self.clock, depth=depth,
                                 config=config, pipeline=PipelineConfig(), hook=wait)
        self._end_reason: str | None = None

    @property
    def time_s(self) -> float:
        return self.clock.now_s()

    @property
    def done(self) -> bool:
        return self.loop.phase is Phase.DONE

    def tick(self) -> None:
        if isinstance(self.clock, SteppingClock):
            self.clock.advance(TICK_S)
        self.loop.step()
        if self.frames.ended and not self.done:
            self._end_reason = "the video ended"
            self.loop.stop(self._end_reason)

    def image(self) -> tuple[np.ndarray, float] | None:
        frame = self.loop.last_frame
        return None if frame is None else (frame.image, frame.time_s)

    def describe(self) -> dict[str, Any]:
        what = (f"camera {self.spec.source}" if self.spec.source.isdigit()
                else f"video {Path(self.spec.source).name}")
        if self.spec.right is not None:
            what += " (stereo)"
        return {"kind": self.kind, "source": what, "arm": "none (advisory: nothing moves)",
                "advisory": True}

    def to_world_mm(self, points_base_m: np.ndarray) -> np.ndarray:
        return 1000.0 * np.asarray(points_base_m, dtype=np.float64)

    def figures(self) -> dict[str, Any]:
        result = self.loop.last_result
        frame = self.loop.last_frame
        return {"time_s": self.time_s,
                "blood_area_pct": float(result.region.mean() * 100.0) if result else 0.0,
                "path_ready": bool(result.ready) if result else False,
                "frame": None if frame is None else frame.index,
                "frames_dropped": getattr(self.frames, "dropped", 0),
                "proposals": self.loop.metrics.proposals}

    def metrics(self) -> dict[str, Any]:
        m = self.loop.metrics
        return {"ready_s": m.ready_s, "proposals": m.proposals,
                "end_reason": self._end_reason, "duration_s": self.time_s}

    def arm(self) -> None:
        return None

    def end_reason(self) -> str | None:
        return self._end_reason

    def field(self) -> None:
        return None  # a user's video: no field to show in 3D

    def close(self) -> None:
        self.frames.close()


def _load_calibration(path: str) -> Calibration:
    """The calibration file, read and checked; InputError "--calibration FILE: why"."""
    try:
        return Calibration.load(path)
    except ValueError as error:
        raise InputError(f"--calibration {error}") from None


def _calibration(path: str | None, width: int, height: int) -> Calibration:
    """The file's calibration for this image size, or a plain guess (no registration)."""
    if path is not None:
        calibration = Calibration.load(path)
        if (calibration.width_px, calibration.height_px) != (width, height):
            calibration = calibration.scaled(width, height)
        return calibration
    return Calibration.nominal(width, height)


# Makes a trial's session: (request, what is supervised, the veto cool-down s) -> session.
SessionFactory = Callable[["TrialRequest", "SourceSpec", float], Session]


def make_session(request: TrialRequest, spec: SourceSpec, veto_cooldown_s: float) -> Session:
    """The session for a request on what the server supervises."""
    if spec.simulated:
        request.validate()
        return SimSession(request, veto_cooldown_s)
    if request.mode not in MODES:
        raise TrialRequestError(f"unknown mode {request.mode!r}; valid modes: "
                                f"{', '.join(MODES)}")
    if spec.ros:
        from app.ros.session import RosSession
        return RosSession(request, spec, veto_cooldown_s, ros=spec.ros_version)
    return VideoSession(request, spec, veto_cooldown_s)
