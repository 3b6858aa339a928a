"""The simulator as a world for the autonomy loop: its ports on SurgicalField and SimPSM.

`SimWorld` owns the field, the PyBullet client and the PSM, and steps them with a
`SteppingClock`: `advance()` is one control period of physics (the arm, the suction tip,
the fluid) and, every 1/30 s, one endoscope frame. The loop reads and drives it only
through the ports below, as it would a real set-up.

Frames: the world is the field's (mm; x columns, y rows, z down along gravity); the arm's
base frame is the dVRK's (m; origin at the RCM; z up, so gravity is -z there).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, get_args

import numpy as np

from core.arm import Arm, ArmState
from core.control import TICK_S
from core.geometry import apply, invert, perturb
from core.ports import (
    Calibration,
    DepthSource,
    Frame,
    FrameSource,
    SteppingClock,
    StereoDepth,
    SuctionValve,
)
from sim.field import FieldFrame, SurgicalField
from sim.fluid import Sink

if TYPE_CHECKING:  # PyBullet loads (and prints its banner) only when a world is built
    from sim.psm import SimPSM

__all__ = ["DEPTH_SOURCES", "DepthName", "ExactDepth", "SimArm", "SimCamera", "SimValve",
           "SimWorld"]

DepthName = Literal["stereo", "exact"]
DEPTH_SOURCES: tuple[str, ...] = get_args(DepthName)
SHAFT_RADIUS_MM = 2.5  # the suction tool's shaft (5 mm)


def T_world_base_m(rcm_world_mm) -> np.ndarray:
    """The arm's base (RCM, z up) in the world (z down), metres."""
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[:3, 3] = np.asarray(rcm_world_mm) / 1000.0
    return T


class SimArm(Arm):
    """The simulated PSM behind the arm port: reads stamped with the simulation's clock."""

    def __init__(self, psm: SimPSM, clock: SteppingClock) -> None:
        self.psm, self.clock = psm, clock

    def operating_state(self) -> ArmState:
        return self.psm.operating_state()

    def enable(self) -> None:
        self.psm.enable()

    def disable(self) -> None:
        self.psm.disable()

    def home(self) -> None:
        self.psm.home()

    def measured_js(self):
        return self.psm.measured_js(), self.clock.now_s()

    def measured_cp(self):
        return self.psm.measured_cp(), self.clock.now_s()

    def setpoint_cp(self):
        return self.psm.setpoint_cp(), self.clock.now_s()

    def servo_cp(self, position_m) -> None:
        self.psm.servo_cp(position_m)

    def move_cp(self, position_m) -> None:
        self.psm.move_cp(position_m)

    def hold(self) -> None:
        self.psm.hold()


class SimValve(SuctionValve):
    """The suction tool's valve: the simulated tip drinks only while it is open."""

    def __init__(self, clock: SteppingClock) -> None:
        self.clock = clock
        self._open = False
        self.log: list[tuple[float, bool]] = []  # (time s, open) for every command

    def set_open(self, is_open: bool) -> None:
        self._open = bool(is_open)
        self.log.append((self.clock.now_s(), self._open))

    @property
    def is_open(self) -> bool:
        return self._open


class SimCamera(FrameSource):
    """The endoscope: a frame every 1/fps s of simulated time, its right eye on demand."""

    def __init__(self, world: SimWorld) -> None:
        self.world = world
        self._pending: Frame | None = None
        self.last: FieldFrame | None = None  # the newest frame with its ground truth

    @property
    def fps(self) -> float:
        return self.world.field.fps

    def capture(self) -> None:
        """Expose a frame now (the tool drawn where the arm is)."""
        shafts = self.world.shafts_mm()
        field = self.world.field
        self.last = field.capture(shafts_mm=shafts)

        def right() -> np.ndarray:  # the same instant, rendered when depth is asked for
            return field.capture(right=True, shafts_mm=shafts).image

        self._pending = Frame(self.last.image, self.world.clock.now_s(), self.last.index,
                              right=right)

    def read(self) -> Frame | None:
        frame, self._pending = self._pending, None
        return frame


class ExactDepth(DepthSource):
    """The simulator's exact depth of the tissue (an oracle, for ablation)."""

    name = "exact"

    def __init__(self, camera: SimCamera) -> None:
        self.camera = camera

    def depth_mm(self, frame: Frame) -> np.ndarray:
        last = self.camera.last
        if last is None or last.index != frame.index:
            raise ValueError(f"exact depth is known only for the newest frame "
                             f"({None if last is None else last.index}), not {frame.index}")
        return last.depth_mm


class SimWorld:
    """The simulated cavity, endoscope, PSM, valve and clock.

    Args:
        field: the surgical field (scene, fluid, endoscope).
        rcm_world_mm: where the arm's remote centre of motion is, world mm.
        depth: "stereo" (SGBM on the simulated pair) or "exact" (the simulator's own).
        calibration_error_deg, calibration_error_mm: a deliberate error in the believed
            T_base_camera (the arm is driven with it; the truth stays exact).
        calibration_seed: seeds the error's direction.
        suction_radius_mm, suction_rate_ml_s: the suction tip's catchment and rate.
        arm_lag_s: the joints' first-order lag behind the setpoint (sim.psm).
        depth_size: (width, height) stereo is matched at (core.ports.StereoDepth's
            work_size); None: the camera's.
    """

    def __init__(self, field: SurgicalField, rcm_world_mm=(60.0, -10.0, -110.0), *,
                 depth: DepthName = "stereo", calibration_error_deg: float = 0.0,
                 calibration_error_mm: float = 0.0, calibration_seed: int = 0,
                 suction_radius_mm: float = 4.0, suction_rate_ml_s: float = 6.0,
                 arm_lag_s: float = 0.0, depth_size: tuple[int, int] | None = None) -> None:
        if depth not in DEPTH_SOURCES:
            raise ValueError(f"depth must be one of {', '.join(DEPTH_SOURCES)}, got {depth!r}")
        self.field = field
        self.rcm_world_mm = np.asarray(rcm_world_mm, float)
        self.suction_radius_mm, self.suction_rate_ml_s = suction_radius_mm, suction_rate_ml_s
        import pybullet

        from sim.psm import SimPSM

        self.clock = SteppingClock()
        self.client = pybullet.connect(pybullet.DIRECT)
        self.T_world_base_m = T_world_base_m(rcm_world_mm)
        self.T_base_world_m = invert(self.T_world_base_m)
        self.psm = SimPSM(self.client, self.T_world_base_m, tracking_time_constant_s=arm_lag_s)
        self.psm.enable()
        self.psm.home()
        self.arm = SimArm(self.psm, self.clock)
        self.valve = SimValve(self.clock)
        self.max_penetration_mm = 0.0
        self.camera = SimCamera(self)
        self.calibration = self._calibration(calibration_error_deg, calibration_error_mm,
                                             calibration_seed)
        # The stereo matcher's range is the set-up's working distance: the tissue lies 10 mm
        # nearer or farther than the terrain's extremes at most.
        camera_height_mm = field.scene.camera_height_mm
        near_mm = camera_height_mm - float(field.terrain_mm.max()) - 10.0
        far_mm = camera_height_mm - float(field.terrain_mm.min()) + 10.0
        self.depth = (ExactDepth(self.camera) if depth == "exact" else
                      StereoDepth(self.calibration.camera, field.endoscope.baseline_mm,
                                  near_mm, far_mm, work_size=depth_size))
        self._next_frame_s = 0.0

    # -- set-up ---------------------------------------------------------------------------
    def _calibration(self, error_deg: float, error_mm: float, seed: int) -> Calibration:
        """Camera pose in the base frame (m) as the loop believes it, and the workspace: the
        cavity inside its walls (6 mm from the border), from 60 mm above the floor to
        10 mm below it."""
        T_base_camera = self.T_base_camera_true
        if error_deg or error_mm:
            rng = np.random.default_rng([seed, 53])
            T_base_camera = perturb(T_base_camera, error_deg, error_mm, rng, length_unit="m")
        size_x, size_y = self.field.scene.size_mm
        wall = 6.0
        corners = np.array([[x, y, z] for x in (wall, size_x - wall)
                            for y in (wall, size_y - wall) for z in (-60.0, 10.0)]) / 1000.0
        base = apply(self.T_base_world_m, corners)
        endoscope = self.field.endoscope
        return Calibration(endoscope.intrinsics.K, endoscope.intrinsics.width,
                           endoscope.intrinsics.height, T_base_camera,
                           tuple(base.min(axis=0)), tuple(base.max(axis=0)),
                           endoscope.baseline_mm)

    @property
    def T_base_camera_true(self) -> np.ndarray:
        """The camera's true pose in the base frame, m (the loop's may be off: benchmarks)."""
        T_world_camera_m = self.field.endoscope.left.camera.T_world_camera.copy()
        T_world_camera_m[:3, 3] /= 1000.0
        return self.T_base_world_m @ T_world_camera_m

    def place_tip(self, world_mm) -> None:
        """Put the tip at a world point before the trial starts (the set-up, not the loop)."""
        self.psm.servo_cp(self.world_mm_to_base_m(world_mm))
        for _ in range(3):
            self.psm.tick(TICK_S)

    # -- frames ---------------------------------------------------------------------------
    def world_mm_to_base_m(self, points_mm) -> np.ndarray:
        return apply(self.T_base_world_m, np.asarray(points_mm, float) / 1000.0)

    def base_m_to_world_mm(self, points_m) -> np.ndarray:
        return 1000.0 * apply(self.T_world_base_m, np.asarray(points_m, float))

    def tip_world_mm(self) -> np.ndarray:
        return self.base_m_to_world_mm(self.psm.measured_cp()[:3, 3])

    def shafts_mm(self) -> list[tuple[np.ndarray, np.ndarray, float]]:
        return [(self.rcm_world_mm, self.tip_world_mm(), SHAFT_RADIUS_MM)]

    # -- time -----------------------------------------------------------------------------
    def advance(self, dt_s: float = TICK_S, expose: bool = True) -> None:
        """One control period of physics, then a camera frame if one is due (and `expose`)."""
        self.clock.advance(dt_s)
        self.psm.tick(dt_s)
        self.field.advance(dt_s, self._suction(self.tip_world_mm()))
        self.expose_if_due(expose)

    def expose_if_due(self, expose: bool = True) -> None:
        if self.clock.now_s() + 1e-9 >= self._next_frame_s:
            self._next_frame_s += 1.0 / self.field.fps
            if expose:
                self.camera.capture()

    def _suction(self, tip_mm: np.ndarray) -> list[Sink]:
        """Contact is recorded with its depth; with the valve open, the tip drinks where it
        is at or below the blood's surface."""
        scene = self.field.scene
        row, col = int(tip_mm[1] / scene.cell_mm), int(tip_mm[0] / scene.cell_mm)
        rows, cols = self.field.fluid.shape
        if not (0 <= row < rows and 0 <= col < cols):
            return []
        tip_height = -tip_mm[2]
        terrain = self.field.terrain_mm[row, col]
        if tip_height < terrain:
            self.max_penetration_mm = max(self.max_penetration_mm, terrain - tip_height)
        if not self.valve.is_open or tip_height > terrain + self.field.fluid.depth_at(row, col):
            return []
        radius_cells = max(1.0, self.suction_radius_mm / scene.cell_mm)
        return [Sink(cell=(row, col), radius_cells=radius_cells,
                     max_rate_ml_s=self.suction_rate_ml_s)]

    def close(self) -> None:
        """Release the PyBullet client (the arm cannot be read afterwards)."""
        if self.client is not None:
            import pybullet

            pybullet.disconnect(self.client)
            self.client = None

