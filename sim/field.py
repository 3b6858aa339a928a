"""The simulated surgical field: a scene's tissue, the blood on it, and the scope that sees it.

One object owns the fluid (sim.fluid), the endoscope (sim.render) and the clock. The
caller advances time (`advance`, with the suction tip as a sink when the arm is in) and
takes pictures (`capture`); `next_frame` does one camera period of both.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim.fluid import FluidParams, FluidSim, Sink, Source
from sim.render import Endoscope, View
from sim.scenes import Scene, build_terrain, get_scene

__all__ = ["FieldFrame", "FluidSnapshot", "SurgicalField", "project_world_mm", "record",
           "source_error", "source_world_mm", "tissue_world_mm"]


@dataclass(frozen=True, eq=False)
class FieldFrame:
    """One camera frame and its ground truth (see Endoscope.render for the arrays)."""

    index: int
    time_s: float
    image: np.ndarray
    mask: np.ndarray
    thickness_mm: np.ndarray
    flow_px: np.ndarray
    tool_mask: np.ndarray
    depth_mm: np.ndarray


class FluidSnapshot(NamedTuple):
    """The blood at one instant: depth (H, W) mm, velocity (H, W, 2) mm/s, time s."""

    depth_mm: np.ndarray
    velocity_mm_s: np.ndarray
    time_s: float


class _Flicker:
    """Auto-exposure gain, frame by frame: AR(1) jitter of ~1.5 % and decaying jumps of 4-8 %."""

    def __init__(self, rng: np.random.Generator, scale: float) -> None:
        self.rng, self.scale, self.jitter, self.jump = rng, scale, 0.0, 0.0

    def next(self) -> float:
        rng = self.rng
        self.jitter = 0.7 * self.jitter + rng.normal(0.0, 0.01)
        kick = rng.choice([-1, 1]) * rng.uniform(0.04, 0.08) if rng.random() < 0.05 else 0.0
        self.jump = 0.7 * self.jump + kick
        return float(np.clip(1.0 + self.scale * (self.jitter + self.jump), 0.91, 1.09))


class SurgicalField:
    """A scene with blood injected at one of its injection points, seen by the endoscope.

    Args:
        scene: a scene name from sim.scenes.SCENES, or a Scene.
        injection: the injection point's name (None: the scene's first).
        seed: seeds the terrain's roughness, the textures, flicker and sensor noise.
        width, height: image size.
        fps: camera frame rate.
        fluid_params: the fluid's constants (default: the scene's liquid); the scene's cell
            size is always used.
        injection_ml, injection_rate_ml_s: override the injection point's volume and rate.
    """

    def __init__(self, scene: str | Scene, injection: str | None = None, seed: int = 0,
                 width: int = 640, height: int = 480, fps: float = 30.0,
                 fluid_params: FluidParams | None = None, injection_ml: float | None = None,
                 injection_rate_ml_s: float | None = None) -> None:
        self.scene = get_scene(scene) if isinstance(scene, str) else scene
        self.injection_name = injection or next(iter(self.scene.injections))
        inj = self.scene.injection(self.injection_name)
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.fps = fps
        self.terrain_mm = build_terrain(self.scene, seed)
        cell = self.scene.cell_mm
        params = fluid_params or self.scene.liquid or FluidParams()
        params = dataclasses.replace(params, cell_mm=cell)
        source = Source(cell=(int(inj.xy_mm[1] / cell), int(inj.xy_mm[0] / cell)),
                        rate_ml_s=inj.rate_ml_s if injection_rate_ml_s is None
                        else injection_rate_ml_s,
                        total_ml=inj.total_ml if injection_ml is None else injection_ml,
                        radius_cells=max(1.0, inj.radius_mm / cell))
        self.fluid = FluidSim(self.terrain_mm, params, [source])
        self.endoscope = Endoscope(self.scene, self.terrain_mm, seed, width, height)
        rng = np.random.default_rng([seed, 41])
        self._flicker = _Flicker(rng, self.scene.lighting.flicker)
        self._twinkle = np.random.default_rng([seed, 43])
        self._noise = np.random.default_rng([seed, 47])
        self.frame_index = 0
        self.gain = 1.0

    @property
    def time_s(self) -> float:
        return self.fluid.time_s

    def advance(self, dt_s: float, sinks: Sequence[Sink] = ()) -> None:
        """Let dt_s of simulated time pass (the fluid sub-steps as it must)."""
        self.fluid.step(dt_s, sinks)

    def snapshot(self) -> FluidSnapshot:
        """The blood as it is now, copied: what a capture on another thread renders while
        the fluid goes on."""
        return FluidSnapshot(self.fluid.depth_mm, self.fluid.velocity_mm_s(), self.time_s)

    def capture(self, right: bool = False,
                shafts_mm: Sequence[tuple[np.ndarray, np.ndarray, float]] = (),
                blood: FluidSnapshot | None = None) -> FieldFrame:
        """The camera's picture of the field now (the right camera of the pair if asked).

        A left capture starts a new frame (new exposure gain, texture phase); a right
        capture reuses the last left frame's gain so the pair is one exposure. `shafts_mm`
        are instruments in view ((start, end, radius) in world mm), e.g. the arm's tool.
        `blood` renders a `snapshot()` instead of the fluid now: captures may then run on
        one thread while the fluid steps on another.
        """
        if blood is None:
            blood = self.snapshot()
        if not right:
            self.gain = self._flicker.next()
            self.frame_index += 1
        out = self.endoscope.render(blood.depth_mm, blood.velocity_mm_s, self.frame_index,
                                    self.gain, self._twinkle, self._noise, self.fps,
                                    right=right, shafts_mm=shafts_mm)
        return FieldFrame(self.frame_index - 1, blood.time_s, **out)

    def next_frame(self, sinks: Sequence[Sink] = ()) -> FieldFrame:
        """One camera period: the fluid advances 1/fps, then the camera takes its picture."""
        self.advance(1.0 / self.fps, sinks)
        return self.capture()


def record(source, frames: int) -> tuple[list[np.ndarray], dict[int, np.ndarray]]:
    """`frames` frames of anything with `next_frame()` (a SurgicalField, a sim.scope
    MovingScope): (images, {frame index: truth mask})."""
    images, truth = [], {}
    for t in range(frames):
        frame = source.next_frame()
        images.append(frame.image)
        truth[t] = frame.mask
    return images, truth


# -- the true bleeding source, against the planner's estimate (issue 23) -------------------
def _bilinear(grid: np.ndarray, rows: ArrayLike, cols: ArrayLike) -> NDArray[np.float64]:
    """`grid` at fractional (rows, cols), bilinear, its border replicated (as sim.render's
    cv2.remap samples the terrain and the depth)."""
    h, w = grid.shape  # at least 2 x 2: a terrain, an image
    r = np.clip(np.asarray(rows, float), 0.0, h - 1.0)
    c = np.clip(np.asarray(cols, float), 0.0, w - 1.0)
    r0 = np.clip(np.floor(r).astype(int), 0, h - 2)
    c0 = np.clip(np.floor(c).astype(int), 0, w - 2)
    r1, c1 = r0 + 1, c0 + 1
    fr, fc = r - r0, c - c0
    top = grid[r0, c0] * (1 - fc) + grid[r0, c1] * fc
    bottom = grid[r1, c0] * (1 - fc) + grid[r1, c1] * fc
    return np.asarray(top * (1 - fr) + bottom * fr, float)


def source_world_mm(field: SurgicalField) -> NDArray[np.float64]:
    """The field's injection point on the tissue: float64 (3,) world mm, its (x, y) the
    scene's `Injection.xy_mm` and z = -(the terrain's height there) (world z points down)."""
    x, y = field.scene.injection(field.injection_name).xy_mm
    cell = field.scene.cell_mm
    height = _bilinear(field.terrain_mm, np.array(y / cell - 0.5), np.array(x / cell - 0.5))
    return np.array([x, y, -float(height)], float)


def project_world_mm(view: View, points_mm: ArrayLike) -> NDArray[np.float64]:
    """World points (N, 3) or (3,), mm, as the view's pinhole camera sees them: float64
    (N, 2) or (2,) (row, col) image pixels (pixel centres at integers, as the renderer's)."""
    points = np.asarray(points_mm, float)
    k, centre = view.camera.intrinsics, np.asarray(view.camera.position_mm, float)
    rel = points.reshape(-1, 3) - centre  # the scope looks straight down: no rotation
    out = np.stack([k.cy + k.fy * rel[:, 1] / rel[:, 2], k.cx + k.fx * rel[:, 0] / rel[:, 2]],
                   axis=-1)
    return np.asarray(out.reshape(points.shape[:-1] + (2,)), np.float64)


def tissue_world_mm(view: View, pixels_rc: ArrayLike) -> NDArray[np.float64]:
    """Where the rays of image pixels (N, 2) or (2,) (row, col), fractional allowed, meet
    the tissue: float64 (N, 3) or (3,) world mm, lifted with the simulator's exact depth
    (the view's ray cast of the terrain; blood on it is not counted)."""
    pixels = np.asarray(pixels_rc, float)
    rc = pixels.reshape(-1, 2)
    k, centre = view.camera.intrinsics, np.asarray(view.camera.position_mm, float)
    depth = _bilinear(view.depth_mm, rc[:, 0], rc[:, 1])
    rays = np.stack([(rc[:, 1] - k.cx) / k.fx, (rc[:, 0] - k.cy) / k.fy, np.ones(len(rc))],
                    axis=-1)
    return np.asarray((centre + depth[:, None] * rays).reshape(pixels.shape[:-1] + (3,)),
                      np.float64)


def source_error(field: SurgicalField, end_rc: ArrayLike, view: View | None = None
                 ) -> tuple[float, float]:
    """How far an image point (row, col px; a path's end point) lies from the field's true
    bleeding source: (px in the image, mm at the tissue), the point lifted with the exact
    depth against the injection point on the terrain. `view`: the camera that took the
    image (default: the field's scope as it is now)."""
    view = field.endoscope.left if view is None else view
    end = np.asarray(end_rc, float).reshape(2)
    source = source_world_mm(field)
    px = float(np.linalg.norm(end - project_world_mm(view, source)))
    mm = float(np.linalg.norm(tissue_world_mm(view, end) - source))
    return px, mm
