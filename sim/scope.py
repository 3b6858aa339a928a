"""Detection scenes in which things move that are not blood: the scope, foreign instruments, haze.

Each motion scene is one of sim.scenes' detection scenes (the blood flows as in
sim.field.SurgicalField) seen by a scope that pans, rolls, zooms, breathes with the
patient or is repositioned, with instruments the system has no kinematics for crossing
the view (a grasper, a second suction tool, an irrigator's water jet), or with smoke and
lens fog over it. The truth is exact: the blood mask is warped with the image, opaque
instruments are taken out of it; translucent water and haze leave it as it is.

How a frame is made (a documented approximation):
    1. `SurgicalField` renders the whole field larger than the output, with vignetting and
       sensor noise off: at the field's aspect ratio and at the moving view's resolution at
       baseline zoom (1026 x 769 for a 640 x 480 output: 1.6 x each side).
    2. The moving scope's view is a 2-D similarity warp of that picture down to the output
       size: a window of the field, magnified `baseline zoom x zoom`, rolled, centred
       where the scope points. This is exact for a scope that turns about its optical
       centre (small angles: keystone neglected), rolls about its axis and zooms
       optically. Parallax is ignored: a scope that translates would see tissue at height
       h move h / (D - h) more than the floor, D = 100 mm; the field is taken as flat
       relative to the camera height (its slopes rise up to ~25 mm at the walls).
       Respiration moves the tissue; it too is drawn as a small similarity.
    3. Instruments and the water jet are drawn in the output image (they are between the
       scope and the tissue), then smoke and fog, then the camera-fixed vignetting
       (sim.render's 1 / (1 + r2 / falloff^2)^2; the exposure is already in the field's
       picture) and fresh sensor noise of the scene's `noise_sigma`.

Output pixel coordinates in this module are OpenCV's (x, y) = (col, row), as the 2x3
matrices cv2.warpAffine takes. Images are uint8 (H, W, 3) BGR, masks bool (H, W). Motion
amplitudes are in mm of field (scope) or in pixels at 640x480 scaled with the image
(instruments, haze), so any size renders the same scene.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import special

from sim.appearance import band_noise, pixel_grid
from sim.field import SurgicalField, record
from sim.scenes import Scene, get_scene

__all__ = ["MOTION_SCENES", "MotionFrame", "MotionScene", "MovingScope", "ScopePose",
           "camera_matrix", "get_motion_scene", "motion_frames", "scope_pose",
           "view_corners_mm"]

VIEW_FRACTION = 0.65  # at baseline zoom the view spans this fraction of the field (limiting side)
_NORMAL_LUT = special.ndtri((np.arange(256) + 0.5) / 256).astype(np.float32)
_METAL_BGR = np.float32([1.0, 0.99, 0.96])  # near-neutral steel
_WATER_BGR = np.float32([1.0, 0.97, 0.92]) * np.float32(0.85)  # clear water, a little blue


@dataclass(frozen=True)
class MotionScene:
    """One motion scene: a detection scene of sim.scenes and what moves in it.

    Attributes:
        scope: the scope's motion, one of "still", "pan", "roll-zoom", "reposition",
            "respiration", "drift".
        instruments: foreign instruments in view: "grasper", "suction", "irrigator".
        haze: "smoke", "fog" or None.
    """

    name: str
    base: str
    description: str
    scope: str = "still"
    instruments: tuple[str, ...] = ()
    haze: str | None = None


_SCENES: dict[str, MotionScene] = {s.name: s for s in (
    MotionScene("pan", "channel", "the scope pans ~24 mm across the stream", scope="pan"),
    MotionScene("roll-zoom", "branching", "the scope rolls +-18 deg and zooms in and out 20 %",
                scope="roll-zoom"),
    MotionScene("reposition", "slope-pool", "a still scope jumps 12 % of the view in 4 frames",
                scope="reposition"),
    MotionScene("respiration", "stains", "the field breathes: 0.2 Hz, 1.5 % scale and shift",
                scope="respiration"),
    MotionScene("grasper", "channel", "a grasper sweeps across a still view",
                instruments=("grasper",)),
    MotionScene("suction-irrigator", "slope-pool", "a second suction tool comes and goes; an "
                "irrigator's water jet runs for a while; the scope drifts slowly",
                scope="drift", instruments=("suction", "irrigator")),
    MotionScene("smoke", "shallow-spread", "drifting cautery smoke over a still view",
                haze="smoke"),
    MotionScene("fog", "branching", "the lens fogs over 1 s, then clears", haze="fog"),
)}

MOTION_SCENES: tuple[str, ...] = tuple(_SCENES)


@dataclass(frozen=True)
class ScopePose:
    """Where the scope looks: the field point at the view's centre (x, y in mm), the zoom
    relative to the baseline (1: the view spans VIEW_FRACTION of the field) and the roll
    (rad; positive turns the picture clockwise on the screen)."""

    centre_mm: tuple[float, float]
    zoom: float = 1.0
    roll_rad: float = 0.0


@dataclass(frozen=True, eq=False)
class MotionFrame:
    """One frame of a motion scene and its truth.

    Attributes:
        index: frame number from 0.
        image: uint8 (H, W, 3) BGR.
        mask: bool (H, W) blood truth: the field's blood where no opaque instrument is.
        instrument_mask: bool (H, W) opaque instruments and the water jet.
        flowing: bool (H, W) the part of `mask` whose blood moves over the tissue (its own
            image motion in the field's render above 0.05 px/frame), the learned
            observation model's label (app.lab.train_observation).
        camera: float64 (2, 3) affine A taking a point's pixel (x, y) = (col, row) in the
            base view, the picture the still scope of sim.field (looking straight down at
            the whole field, principal point at the image centre) takes at the output's
            size, to its pixel in this frame: [x', y'] = A @ [x, y, 1]. It is a similarity
            (zoom, roll, shift); the base view's mask warped by it is `mask` apart from
            instruments.
    """

    index: int
    image: np.ndarray
    mask: np.ndarray
    instrument_mask: np.ndarray
    camera: np.ndarray
    flowing: np.ndarray


def get_motion_scene(name: str) -> MotionScene:
    """The named motion scene; ValueError lists MOTION_SCENES."""
    if name not in _SCENES:
        raise ValueError(f"unknown motion scene {name!r}; choose one of: "
                         f"{', '.join(MOTION_SCENES)}")
    return _SCENES[name]


def _smooth(x: float) -> float:
    """Smoothstep of x clipped to 0..1."""
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _window(t_s: float, t_in: float, t_full: float, t_leave: float, t_out: float) -> float:
    """0 before t_in, easing to 1 at t_full, 1 until t_leave, easing to 0 at t_out."""
    return _smooth((t_s - t_in) / (t_full - t_in)) * (1.0 - _smooth((t_s - t_leave)
                                                                    / (t_out - t_leave)))


def _motion_params(seed: int) -> dict:
    """The seed's choices of direction and timing (deterministic, bounded)."""
    rng = np.random.default_rng([seed, 71])
    return {"sign": rng.choice([-1.0, 1.0], 3), "jump_s": rng.uniform(0.8, 1.05),
            "jump_angle": rng.uniform(0.0, 2.0 * np.pi), "phase": rng.uniform(0.0, 2 * np.pi)}


def scope_pose(kind: str, t_s: float, seed: int = 0,
               centre_mm: tuple[float, float] = (60.0, 45.0)) -> ScopePose:
    """The scope's pose at time t_s for one of MotionScene.scope's motions.

    Amplitudes (mm of field, at a 120 x 90 mm field): pan 12 mm either side of the centre
    along x and 5 mm along y, 0.25 Hz; roll 18 deg at 0.5 Hz and zoom 1.2^cos (+20 %, -17 %)
    a quarter period apart, so the widest view is not the most rolled; reposition a jump of
    9.4 mm (12 % of the view's width) over 4 frames at 30 fps, at 0.8-1.05 s; respiration
    0.2 Hz, 1.5 % scale and 0.9 mm (1.5 % of the view's height) shift; drift 3 mm at 0.1 Hz.
    """
    p = _motion_params(seed)
    cx, cy = centre_mm
    if kind == "still":
        return ScopePose(centre_mm)
    if kind == "pan":
        w = 2.0 * np.pi * 0.25 * t_s
        return ScopePose((cx - p["sign"][0] * 12.0 * np.cos(w),
                          cy + p["sign"][1] * 5.0 * np.sin(w)))
    if kind == "roll-zoom":
        w = 2.0 * np.pi * 0.5 * t_s
        return ScopePose(centre_mm, float(1.2 ** np.cos(w)),
                         float(p["sign"][0] * np.deg2rad(18.0) * np.sin(w)))
    if kind == "reposition":
        a = _smooth((t_s - p["jump_s"]) / (4.0 / 30.0))
        step = 0.12 * VIEW_FRACTION * 120.0 * a
        return ScopePose((cx + step * np.cos(p["jump_angle"]), cy + step * np.sin(p["jump_angle"])))
    if kind == "respiration":
        b = float(np.sin(2.0 * np.pi * 0.2 * t_s + p["phase"]))
        return ScopePose((cx, cy + 0.015 * VIEW_FRACTION * 90.0 * b), 1.0 + 0.015 * b)
    if kind == "drift":
        w = 2.0 * np.pi * 0.1 * t_s + p["phase"]
        return ScopePose((cx + 3.0 * np.cos(w), cy + 2.0 * np.sin(w)))
    raise ValueError(f"unknown scope motion {kind!r}")


def _base_geometry(size_mm: tuple[float, float], width: int, height: int) -> tuple[float, float]:
    """(base-view px per mm on the field floor, baseline magnification of the moving view).

    The base view is sim.render.Endoscope's: the field fills the view at its floor with a
    4 % margin, f = 0.96 min(W / X, H / Y) x camera height.
    """
    px_per_mm = 0.96 * min(width / size_mm[0], height / size_mm[1])
    zoom0 = max(width / (VIEW_FRACTION * size_mm[0]), height / (VIEW_FRACTION * size_mm[1]))
    return px_per_mm, zoom0 / px_per_mm


def _big_size(size_mm: tuple[float, float], width: int, height: int) -> tuple[int, int]:
    """(width, height) of the big render: the field's aspect ratio (sim.render's texture
    layers assume the image's is the field's), as many px per mm as the moving view has at
    baseline zoom (1.6 x a 4:3 output's side), the same 4 % margin."""
    px_per_mm = max(width / (VIEW_FRACTION * size_mm[0]), height / (VIEW_FRACTION * size_mm[1]))
    return round(px_per_mm * size_mm[0] / 0.96), round(px_per_mm * size_mm[1] / 0.96)


def camera_matrix(pose: ScopePose, size_mm: tuple[float, float], width: int,
                  height: int) -> np.ndarray:
    """The 2x3 float64 affine from base-view pixels (x, y) to this pose's output pixels."""
    px_per_mm, zoom0 = _base_geometry(size_mm, width, height)
    c = np.array([(width - 1) / 2, (height - 1) / 2])
    q = c + px_per_mm * (np.asarray(pose.centre_mm) - np.asarray(size_mm) / 2)
    m = zoom0 * pose.zoom
    cos, sin = np.cos(pose.roll_rad), np.sin(pose.roll_rad)
    rotation = m * np.array([[cos, -sin], [sin, cos]])
    return np.hstack([rotation, (c - rotation @ q)[:, None]])


def view_corners_mm(camera: np.ndarray, size_mm: tuple[float, float], width: int,
                    height: int) -> np.ndarray:
    """The field points (x, y mm) at the output's four corners: float64 (4, 2)."""
    px_per_mm, _ = _base_geometry(size_mm, width, height)
    c = np.array([(width - 1) / 2, (height - 1) / 2])
    inverse = cv2.invertAffineTransform(camera)
    corners = np.array([[0, 0, 1], [width - 1, 0, 1], [width - 1, height - 1, 1],
                        [0, height - 1, 1]], float)
    base = corners @ inverse.T
    return (base - c) / px_per_mm + np.asarray(size_mm) / 2


def _segment(shape: tuple[int, int], p0: np.ndarray, p1: np.ndarray, radius_px: float):
    """Pixels within radius_px of the segment p0 -> p1 (x, y px), on the window it covers.

    Returns:
        None when out of view, else (window slices, mask (h, w) bool, u (n,) across the
        segment in -1..1, along (n,) px from p0) for the n masked pixels.
    """
    lo = np.maximum(np.floor(np.minimum(p0, p1) - radius_px - 1), 0).astype(int)
    hi = np.minimum(np.ceil(np.maximum(p0, p1) + radius_px + 2), [shape[1], shape[0]]).astype(int)
    if np.any(hi <= lo):
        return None
    rows, cols = pixel_grid((hi[1] - lo[1], hi[0] - lo[0]))
    d = (p1 - p0).astype(np.float32)
    length2 = max(float(d @ d), 1e-6)
    x, y = cols + np.float32(lo[0] - p0[0]), rows + np.float32(lo[1] - p0[1])
    a = np.clip((x * d[0] + y * d[1]) / length2, 0.0, 1.0)
    ex, ey = x - a * d[0], y - a * d[1]
    dist = np.hypot(ex, ey)
    mask = dist < radius_px
    if not mask.any():
        return None
    u = np.sign(ex * d[1] - ey * d[0] + 1e-6) * dist / radius_px
    window = np.s_[lo[1]:hi[1], lo[0]:hi[0]]
    return window, mask, u[mask], (a * np.sqrt(length2))[mask]


def _paint_metal(image: np.ndarray, instrument: np.ndarray, segment, white: float,
                 brightness: float = 1.0, streak: float = 0.5) -> None:
    """A shaded metal cylinder: grey 0.35-0.65 of white across it, a specular streak."""
    if segment is None:
        return
    window, mask, u, _ = segment
    grey = (brightness * (0.35 + 0.3 * np.sqrt(1.0 - u * u))
            + streak * np.exp(-(((u - 0.35) / 0.12) ** 2)))
    image[window][mask] = (grey * white)[:, None] * _METAL_BGR
    instrument[window] |= mask


def _tool(pivot: np.ndarray, angle_rad: float, depth_px: float) -> tuple[np.ndarray, np.ndarray]:
    """A straight tool through a pivot outside the view: (pivot, tip) in px."""
    return pivot, pivot + depth_px * np.array([np.cos(angle_rad), np.sin(angle_rad)])


class MovingScope:
    """A motion scene, frame by frame.

    Args:
        name: one of MOTION_SCENES, or a MotionScene of one's own (training data).
        seed: seeds the field (terrain, textures, flicker) and the motion's choices.
        width, height: output image size, at least 64 each.
        fps: frame rate; the motions are defined in seconds.
        scene: the field to look at in place of the motion scene's `base` (a Scene of
            sim.scenes with a look of its own, for training data).

    Attributes:
        flowing_px: blood whose own image motion exceeds this many px/frame (at the output
            size) is in MotionFrame.flowing; 0.05 unless a caller (training data) sets it.

    Raises:
        ValueError: for an unknown name (the message lists MOTION_SCENES) or a size < 64.

    Example:
        >>> scope = MovingScope("pan", width=160, height=120)
        >>> scope.next_frame().image.shape
        (120, 160, 3)
    """

    def __init__(self, name: str | MotionScene, seed: int = 0, width: int = 640,
                 height: int = 480, fps: float = 30.0, scene: Scene | None = None) -> None:
        self.spec = name if isinstance(name, MotionScene) else get_motion_scene(name)
        if width < 64 or height < 64:
            raise ValueError(f"image size must be at least 64x64, got {width}x{height}")
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        look = scene if scene is not None else get_scene(self.spec.base)
        scene = dataclasses.replace(look, lighting=dataclasses.replace(
            look.lighting, falloff=1e6, noise_sigma=0.0))
        self.seed, self.width, self.height, self.fps = seed, width, height, fps
        self.flowing_px = 0.05
        self.lighting = look.lighting
        self.big_size = _big_size(scene.size_mm, width, height)
        self.field = SurgicalField(scene, seed=seed, width=self.big_size[0],
                                   height=self.big_size[1], fps=fps)
        self.size_mm = scene.size_mm
        # Big-frame pixels from base-view pixels: both look at the field's centre.
        k = self.field.endoscope.intrinsics.fx / (
            _base_geometry(scene.size_mm, width, height)[0] * scene.camera_height_mm)
        c = np.array([(width - 1) / 2, (height - 1) / 2])
        c_big = np.array([(self.big_size[0] - 1) / 2, (self.big_size[1] - 1) / 2])
        self.big_from_base = np.hstack([k * np.eye(2), (c_big - k * c)[:, None]])
        self.big_per_out = k * VIEW_FRACTION  # big-frame px per output px, about

        self.scale = min(width / 640, height / 480)  # instrument and haze sizes
        rows, cols = pixel_grid((height, width))
        r2 = ((rows - c[1]) ** 2 + (cols - c[0]) ** 2) / (0.25 * (width**2 + height**2))
        vignette = (1.0 / (1.0 + r2 / self.lighting.falloff**2) ** 2).astype(np.float32)
        self._vignette3 = cv2.merge([vignette] * 3)
        self._noise = np.random.default_rng([seed, 73])
        rng = np.random.default_rng([seed, 79])
        self._ripples = 0.5 + 0.5 * np.tanh(band_noise(rng, (16, 512), [1.5, 4.0]))
        low = (max(height // 4, 16), max(width // 4, 16))
        self._smoke = np.stack([band_noise(rng, low, [6.0, 14.0], [0.6, 1.0]),
                                band_noise(rng, low, [4.0, 10.0], [0.6, 1.0])])
        self.frame_index = 0

    def _pose(self, t_s: float) -> ScopePose:
        return scope_pose(self.spec.scope, t_s, self.seed)

    def camera_at(self, index: int) -> np.ndarray:
        """The `camera` matrix of frame `index` (see MotionFrame)."""
        return camera_matrix(self._pose(index / self.fps), self.size_mm, self.width, self.height)

    def next_frame(self) -> MotionFrame:
        """The next frame: the field advances one camera period, the scope takes its view."""
        index = self.frame_index
        self.frame_index += 1
        t_s = index / self.fps
        big = self.field.next_frame()
        camera = self.camera_at(index)
        out_from_big = camera @ np.vstack([cv2.invertAffineTransform(self.big_from_base),
                                           [0.0, 0.0, 1.0]])
        size = (self.width, self.height)
        warped = cv2.warpAffine(big.image, out_from_big, size, flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REFLECT_101)
        # Both masks in one warp: bit 0 blood, bit 1 blood that moves.
        moving = np.hypot(big.flow_px[..., 0], big.flow_px[..., 1]) \
            > self.flowing_px * self.big_per_out
        masks = cv2.warpAffine(big.mask.view(np.uint8) | ((big.mask & moving).view(np.uint8) << 1),
                               out_from_big, size, flags=cv2.INTER_NEAREST, borderValue=0)
        mask, flowing = (masks & 1) > 0, (masks & 2) > 0
        image = warped.astype(np.float32)
        white = 255.0 * self.lighting.exposure * self.field.gain
        opaque = np.zeros(mask.shape, bool)
        jet = np.zeros(mask.shape, bool)
        for name in self.spec.instruments:
            if name == "grasper":
                self._grasper(image, opaque, t_s, white)
            elif name == "suction":
                self._suction(image, opaque, t_s, white)
            elif name == "irrigator":
                self._irrigator(image, opaque, jet, t_s, white)
        if self.spec.haze == "smoke":
            image = self._smoke_over(image, t_s, white)
        elif self.spec.haze == "fog":
            image = self._fog_over(image, t_s, white)
        out = cv2.multiply(image, self._vignette3)
        noise = cv2.LUT(self._noise.integers(0, 256, out.shape, dtype=np.uint8),
                        _NORMAL_LUT * np.float32(self.lighting.noise_sigma))
        return MotionFrame(index, cv2.add(out, noise, dtype=cv2.CV_8U), mask & ~opaque,
                           opaque | jet, camera, flowing & ~opaque)

    # Instruments, in output pixels (sizes at 640x480 times self.scale).

    def _grasper(self, image, opaque, t_s, white) -> None:
        """Through a port at the bottom left: in over 0.15-0.5 s, a sweep of 35 deg up to
        1.6 s, out by 2.0 s; the jaws open and close at 1.5 Hz. Repeats every 2.4 s."""
        w, h, s = self.width, self.height, self.scale
        t = t_s % 2.4
        pivot = np.array([-0.25 * w, 1.2 * h])
        angle = np.deg2rad(-15.0 - 35.0 * _smooth((t - 0.4) / 1.2))
        reach = np.hypot(w, h) * (0.25 + 0.6 * _window(t, 0.15, 0.5, 1.6, 2.0))
        p0, tip = _tool(pivot, angle, reach)
        radius = 15.0 * s
        _paint_metal(image, opaque, _segment(image.shape[:2], p0, tip, radius), white)
        opening = np.deg2rad(12.0 + 14.0 * (0.5 + 0.5 * np.sin(2 * np.pi * 1.5 * t)))
        for side in (-1.0, 1.0):
            a = angle + side * opening
            end = tip + 2.4 * radius * np.array([np.cos(a), np.sin(a)])
            jaw = _segment(image.shape[:2], tip, end, 0.45 * radius)
            _paint_metal(image, opaque, jaw, white, brightness=0.85, streak=0.35)

    def _suction(self, image, opaque, t_s, white) -> None:
        """Through a port at the right: in over 0.1-0.5 s, pauses, out over 1.2-1.6 s; a
        plain shaft with a dark plastic tip. Repeats every 2.4 s. (It does not aspirate.)"""
        w, h, s = self.width, self.height, self.scale
        t = t_s % 2.4
        pivot = np.array([1.3 * w, 0.3 * h])
        angle = np.deg2rad(165.0)
        reach = w * (0.2 + 0.5 * _window(t, 0.1, 0.5, 1.2, 1.6))
        p0, tip = _tool(pivot, angle, reach)
        radius = 11.0 * s
        direction = (tip - p0) / np.linalg.norm(tip - p0)
        neck = tip - 2.5 * radius * direction
        _paint_metal(image, opaque, _segment(image.shape[:2], p0, neck, radius), white)
        _paint_metal(image, opaque, _segment(image.shape[:2], neck, tip, 0.85 * radius), white,
                     brightness=0.3, streak=0.15)

    def _irrigator(self, image, opaque, jet, t_s, white) -> None:
        """A nozzle from the top; its clear jet (8 px wide) runs 0.4-1.5 s, every 2.4 s.

        Under the water the picture brightens and desaturates (0.55 under + 0.45 water) and
        a bright ripple texture runs down the jet at 180 px/s (6 px/frame at 30 fps).
        """
        w, h, s = self.width, self.height, self.scale
        t = t_s % 2.4
        angle = np.deg2rad(68.0)
        pivot = np.array([0.32 * w, -0.25 * h])
        p0, nozzle = _tool(pivot, angle, 0.42 * h)
        _paint_metal(image, opaque, _segment(image.shape[:2], p0, nozzle, 6.0 * s), white)
        speed_px_s = 900.0 * s  # the water's front and tail
        length = 0.55 * np.hypot(w, h)
        head = min(length, max(0.0, t - 0.4) * speed_px_s)
        tail = min(length, max(0.0, t - 1.5) * speed_px_s)
        if head <= tail:
            return
        direction = np.array([np.cos(angle), np.sin(angle)])
        seg = _segment(image.shape[:2], nozzle + tail * direction, nozzle + head * direction,
                       4.0 * s)
        if seg is None:
            return
        window, mask, u, along = seg
        keep = ~opaque[window][mask]  # the nozzle stays in front of its own water
        mask[mask] = keep
        u, along = u[keep], along[keep] + tail
        n_u, n_a = self._ripples.shape
        ripple = self._ripples[((u + 1.0) * 0.5 * (n_u - 1)).astype(int),
                               ((along - 180.0 * s * t) / s).astype(int) % n_a]
        under = image[window][mask]
        water = 0.55 * under + (0.45 * white) * _WATER_BGR
        image[window][mask] = water + (0.35 * white * ripple * np.sqrt(1.0 - u * u))[:, None]
        jet[window] |= mask

    # Haze over the whole picture.

    def _smoke_over(self, image: np.ndarray, t_s: float, white: float) -> np.ndarray:
        """Two layers of low-frequency haze drifting at ~75 and ~45 px/s; alpha up to 0.55 in
        patches, building up over 0.2-0.9 s."""
        amount = _smooth((t_s - 0.2) / 0.7)
        if amount <= 0.0:
            return image
        rows, cols = self._smoke.shape[1:]
        lo_scale = cols / self.width
        layers = []
        for layer, (vx, vy) in zip(self._smoke, ((75.0, -25.0), (-30.0, 35.0)), strict=True):
            shift = np.float64([[1, 0, vx * self.scale * lo_scale * t_s],
                                [0, 1, vy * self.scale * lo_scale * t_s]])
            layers.append(cv2.warpAffine(layer, shift, (cols, rows), flags=cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_WRAP))
        density = np.clip(0.35 + 0.3 * (layers[0] + 0.7 * layers[1]), 0.0, 1.0)
        alpha = cv2.resize(0.55 * amount * density, (self.width, self.height),
                           interpolation=cv2.INTER_LINEAR)
        alpha3 = cv2.merge([alpha] * 3)
        grey = np.float32(0.78 * white)
        return image + alpha3 * (grey - image)

    def _fog_over(self, image: np.ndarray, t_s: float, white: float) -> np.ndarray:
        """Lens fog: contrast loss up to 55 % towards a milky grey and a blur up to 2.5 px,
        growing over 0.4-1.4 s, clearing by 1.9 s; every 2.4 s."""
        f = _window(t_s % 2.4, 0.4, 1.4, 1.4, 1.9)
        if f <= 0.0:
            return image
        blurred = cv2.GaussianBlur(image, (0, 0), 0.3 + 2.5 * self.scale * f)
        mean = np.float32(cv2.mean(blurred)[:3]) * np.float32(0.5) + np.float32(0.4 * white)
        return blurred * np.float32(1.0 - 0.55 * f) + mean * np.float32(0.55 * f)


def motion_frames(name: str, frames: int = 61, seed: int = 0, width: int = 640,
                  height: int = 480) -> tuple[list[np.ndarray], dict[int, np.ndarray]]:
    """(images, {frame index: truth mask}) of a motion scene, like
    app.lab.detect_bench.scene_frames."""
    return record(MovingScope(name, seed=seed, width=width, height=height), frames)
