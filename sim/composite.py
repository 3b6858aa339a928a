"""Simulated flowing blood composited onto real endoscope footage, with exact truth.

A real clip supplies the tissue, the light, its highlights, smoke, instruments and the scope's
motion; sim.fluid supplies a bleed: a source on a smooth random heightfield laid over the first
frame (a tilt, so the front runs downhill across the view, and bumps), its blood drawn with the
renderer's colour model (sim.appearance: Beer-Lambert, darker where deeper, a surface texture
carried by the flow, wet sheen and glints). The blood is fixed to the tissue: the clip's own
frame-to-frame motion (a similarity from tracked corners, RANSAC, accumulated) carries the
blood layer from the first frame's pixels into every later frame; where a step's motion
cannot be measured (a cut, or sampled stills too far apart), nothing says where the tissue
went, and the composite ends there (`CompositeConfig.end_at_cut`). The scope's black border,
very dark pixels and grey instruments (cheaply found: large unsaturated regions) are never
blood; they hide it. The truth is exact for the picture made: blood deeper than
sim.render.BLOOD_EPS_MM where nothing hides it, as in sim.render and sim.scope.

Pixels are (row, col); images uint8 (H, W, 3) BGR. The fluid works in mm on a grid of 1 mm
cells laid over the first frame, whose width spans `view_width_mm`. How it is made and what it
leaves out: docs/simulator.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from sim.appearance import advect_texture, band_noise, blood_colour
from sim.fluid import FluidParams, FluidSim, Source
from sim.render import BLOOD_EPS_MM, OPAQUE_MM

__all__ = ["Composite", "CompositeConfig", "border_mask", "composite_bleed", "estimate_motion",
           "instrument_mask", "measure_motion"]


@dataclass(frozen=True)
class CompositeConfig:
    """How a bleed is laid over a real clip.

    Attributes:
        start_fraction: the bleed starts this far into the clip (earlier frames hold no blood).
        view_width_mm: the first frame's width on the tissue (the fluid grid's scale).
        margin: the fluid grid reaches this fraction of the view beyond each side of the first
            frame, for blood the moving scope brings into view.
        slope_range: the tilt (mm per mm) drawn for the heightfield, downhill in a random
            direction; ~20 mm/s fronts at 0.02, ~60 mm/s at 0.15 (docs/simulator.md).
        bump_mm: amplitude of the heightfield's smooth bumps (its roughness, ~15 mm across).
        rate_ml_s, total_ml: the source's rate and volume (the paper's syringe is 2.5 mL/s).
        source_radius_mm: the source's disc.
        dark_level: pixels whose brightest channel stays below this are the scope's border
            (over the first frames) or too dark to show blood (in any frame).
        instruments: hide blood under large unsaturated (grey, metal) regions of each frame.
        noise_sigma: sensor noise (grey levels) added where blood is drawn.
        flowing_px: blood whose own image motion exceeds this (px/frame, in the clip's
            frames) is `Composite.flowing`; sim.scope's MovingScope.flowing_px.
        end_at_cut: with the view's motion estimated (no `camera` given), end the composite
            before the first frame whose step from the one before cannot be measured
            (`measure_motion`): blood fixed to the tissue cannot be carried into a view that
            nothing connects to the last (at least 2 frames are kept). False carries it on
            as if the view had not moved, which pastes a stream onto unrelated tissue (the
            shipped observation weights were trained so, `app.lab.train_observation`).
    """

    start_fraction: float = 0.1
    view_width_mm: float = 160.0
    margin: float = 0.25
    slope_range: tuple[float, float] = (0.03, 0.07)
    bump_mm: float = 1.5
    rate_ml_s: float = 2.0
    total_ml: float = 14.0
    source_radius_mm: float = 2.0
    dark_level: int = 24
    instruments: bool = True
    noise_sigma: float = 1.5
    flowing_px: float = 0.05
    end_at_cut: bool = True

    def __post_init__(self) -> None:
        if not 0.0 <= self.start_fraction < 1.0:
            raise ValueError(f"start_fraction must be in [0, 1), got {self.start_fraction}")
        if not (self.view_width_mm > 0 and self.margin >= 0 and self.rate_ml_s > 0
                and self.total_ml > 0 and self.source_radius_mm >= 0 and self.bump_mm >= 0):
            raise ValueError("view_width_mm, rate_ml_s and total_ml must be > 0; margin, "
                             "bump_mm and source_radius_mm >= 0")
        lo, hi = self.slope_range
        if not 0.0 <= lo <= hi:
            raise ValueError(f"slope_range must be (low, high) with 0 <= low <= high, got "
                             f"{self.slope_range}")


@dataclass(frozen=True, eq=False)
class Composite:
    """A real clip with a simulated bleed on it.

    Attributes:
        frames: uint8 (T, H, W, 3) BGR, the real frames with the blood drawn in.
        masks: bool (T, H, W) truth: blood deeper than BLOOD_EPS_MM that nothing hides.
        flowing: bool (T, H, W) the part of `masks` whose blood moves over the tissue (its own
            motion above 0.05 px/frame, sim.scope's `flowing`).
        hidden: bool (T, H, W) where blood is never drawn: the border, dark pixels, instruments.
        camera: float64 (T, 2, 3) affine taking a first-frame pixel (x, y) = (col, row) to its
            pixel in frame t: [x', y'] = A @ [x, y, 1] (estimated, or as given).
        start_frame: the first frame of the bleed.
        source_rc: (row, col) of the source in the first frame's pixels.
        slope: the heightfield's tilt (mm per mm) and downhill direction (row, col), unit.
        cut_at: the clip's frame at which the composite ended, since the step to it could
            not be measured (`CompositeConfig.end_at_cut`); None: every frame given is in it.
        clip_frames: how many frames were given (T where nothing was cut).
    """

    frames: np.ndarray
    masks: np.ndarray
    flowing: np.ndarray
    hidden: np.ndarray
    camera: np.ndarray
    start_frame: int
    source_rc: tuple[float, float]
    slope: tuple[float, tuple[float, float]]
    cut_at: int | None = None
    clip_frames: int = 0


def _check_frames(frames: Sequence[np.ndarray]) -> tuple[int, int]:
    if len(frames) < 2:
        raise ValueError(f"a composite needs at least 2 frames, got {len(frames)}")
    shape = frames[0].shape
    if len(shape) != 3 or shape[2] != 3 or shape[0] < 32 or shape[1] < 32:
        raise ValueError(f"frames must be (H, W, 3) BGR with H, W >= 32, got {shape}")
    for k, f in enumerate(frames):
        if f.shape != shape or f.dtype != np.uint8:
            raise ValueError(f"frame {k} is {f.shape} {f.dtype}; every frame must be "
                             f"{shape} uint8 like the first")
    return shape[0], shape[1]


def border_mask(frames: Sequence[np.ndarray], dark_level: int = 24,
                first: int = 10) -> np.ndarray:
    """The scope's black border: (H, W) bool, the dark region (brightest channel below
    `dark_level` in the median of the first frames) touching the image's edge, grown 2 px."""
    h, w = frames[0].shape[:2]
    median = np.median(np.stack([f.max(axis=2) for f in frames[:first]]), axis=0)
    dark = (median < dark_level).astype(np.uint8)
    count, labels = cv2.connectedComponents(dark, connectivity=4)
    edge = np.unique(np.r_[labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    border = np.isin(labels, edge[edge > 0])
    # Letters printed on the border (a watermark) are bright but enclosed by it: fill holes
    # that are small and touch the border region only.
    grow = max(2, round(2 * min(h, w) / 480))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1))
    closed = cv2.morphologyEx(border.view(np.uint8), cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    return cv2.dilate(closed, kernel).view(bool)


def instrument_mask(frame: np.ndarray, dark_level: int = 24) -> np.ndarray:
    """Grey instruments, cheaply: (H, W) bool, large unsaturated regions (HSV saturation
    below 0.2, value above 0.25) opened to drop highlights, each over 0.3 % of the frame."""
    h, w = frame.shape[:2]
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    grey = ((hsv[..., 1] < 51) & (hsv[..., 2] > 64)).astype(np.uint8)
    r = max(1, round(3 * min(h, w) / 480))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    grey = cv2.morphologyEx(grey, cv2.MORPH_OPEN, kernel)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(grey, connectivity=8)
    big = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] > 0.003 * h * w)
    keep = np.isin(labels, big[big > 0]).view(np.uint8)
    return cv2.dilate(keep, kernel).view(bool)


def _hidden(frame: np.ndarray, border: np.ndarray, config: CompositeConfig) -> np.ndarray:
    hidden = border | (frame.max(axis=2) < config.dark_level)
    if config.instruments:
        hidden |= instrument_mask(frame, config.dark_level)
    return hidden


def estimate_motion(frames: Sequence[np.ndarray], hidden: Sequence[np.ndarray] | None = None,
                    ) -> np.ndarray:
    """The view's motion: (T, 2, 3) affines from the first frame's pixels (x, y) to frame t's
    (`measure_motion`'s, a step it could not measure taken as no motion)."""
    return measure_motion(frames, hidden)[0]


def measure_motion(frames: Sequence[np.ndarray], hidden: Sequence[np.ndarray] | None = None,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The view's motion and where it was measured: ((T, 2, 3) affines from the first frame's
    pixels (x, y) to frame t's, (T,) bool: whether the step from frame t-1 to t was measured,
    True for frame 0).

    Frame to frame, corners of frame t-1 (outside `hidden`, eroded) are tracked into frame t
    (pyramidal Lucas-Kanade, checked backwards) and a similarity fitted with RANSAC; the steps
    are chained. A step with under 12 inliers is not measured and counts as no motion.
    """
    h, w = frames[0].shape[:2]
    side = min(h, w)
    out = np.zeros((len(frames), 2, 3))
    out[0] = np.eye(2, 3)
    measured = np.zeros(len(frames), bool)
    measured[0] = True
    total = np.eye(3)
    grey_prev = cv2.cvtColor(frames[0], cv2.COLOR_BGR2GRAY)
    kernel = np.ones((9, 9), np.uint8)
    for t in range(1, len(frames)):
        grey = cv2.cvtColor(frames[t], cv2.COLOR_BGR2GRAY)
        allowed = np.full((h, w), 255, np.uint8)
        if hidden is not None:
            allowed = cv2.erode((~hidden[t - 1]).view(np.uint8) * 255, kernel)
        step = np.eye(3)
        corners = cv2.goodFeaturesToTrack(grey_prev, 400, 0.005, max(4, side // 40),
                                          mask=allowed, blockSize=7)
        if corners is not None and len(corners) >= 12:
            lk = {"winSize": (21, 21), "maxLevel": 4,
                  "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}
            ahead, ok, _ = cv2.calcOpticalFlowPyrLK(grey_prev, grey, corners, None, **lk)
            back, ok_back, _ = cv2.calcOpticalFlowPyrLK(grey, grey_prev, ahead, None, **lk)
            good = (ok[:, 0] == 1) & (ok_back[:, 0] == 1) & (
                np.linalg.norm((back - corners)[:, 0], axis=1) < 1.0)
            if good.sum() >= 12:
                m, inliers = cv2.estimateAffinePartial2D(
                    corners[good], ahead[good], method=cv2.RANSAC,
                    ransacReprojThreshold=max(1.0, side / 240), maxIters=2000, confidence=0.995)
                if m is not None and inliers is not None and inliers.sum() >= 12:
                    step = np.vstack([m, [0.0, 0.0, 1.0]])
                    measured[t] = True
        total = step @ total
        out[t] = total[:2]
        grey_prev = grey
    return out, measured


def _terrain(rng: np.random.Generator, shape: tuple[int, int], config: CompositeConfig,
             ) -> tuple[np.ndarray, float, np.ndarray]:
    """(terrain mm (rows, cols), slope, downhill (row, col) unit) on 1 mm cells."""
    slope = float(rng.uniform(*config.slope_range))
    angle = rng.uniform(0.0, 2.0 * np.pi)
    downhill = np.array([np.sin(angle), np.cos(angle)])
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    tilt = -slope * (downhill[0] * rows + downhill[1] * cols)
    bumps = band_noise(rng, shape, [15.0]).astype(np.float64) * config.bump_mm
    terrain = tilt + bumps
    return terrain - terrain.min(), slope, downhill


def _source_cell(rng: np.random.Generator, terrain: np.ndarray, allowed: np.ndarray,
                 to_grid: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """An uphill point of the first frame where blood may be shown, well inside it:
    ((row, col) px, (row, col) cell). Falls back to the frame's centre."""
    h, w = allowed.shape
    framed = allowed.astype(np.uint8)
    framed[[0, -1]] = framed[:, [0, -1]] = 0  # the image's edge erodes too
    inner = cv2.erode(framed, np.ones((3, 3), np.uint8),
                      iterations=max(1, round(0.12 * min(h, w)))).view(bool)
    rows, cols = np.nonzero(inner[::4, ::4])
    if rows.size == 0:
        px = np.array([(h - 1) / 2, (w - 1) / 2])
    else:
        px_all = np.stack([rows, cols], 1) * 4.0
        cells = np.round(px_all * to_grid[0] + to_grid[1]).astype(int)
        height = terrain[cells[:, 0], cells[:, 1]]
        top = np.flatnonzero(height >= np.quantile(height, 0.75))
        px = px_all[top[int(rng.integers(top.size))]]
    cell = np.round(px * to_grid[0] + to_grid[1]).astype(int)
    return px, (int(cell[0]), int(cell[1]))


def composite_bleed(frames: Sequence[np.ndarray], seed: int = 0, fps: float = 30.0,
                    config: CompositeConfig | None = None,
                    camera: np.ndarray | None = None) -> Composite:
    """Lay a simulated bleed over real frames.

    Args:
        frames: uint8 (H, W, 3) BGR real frames of one clip, in time order (at least 2).
        seed: draws the heightfield, the source and the blood's surface texture.
        fps: the clip's frame rate; the blood advances 1/fps a frame.
        config: how the bleed is laid (CompositeConfig()).
        camera: (T, 2, 3) the view's motion as `Composite.camera` means it; None measures it
            from the frames (measure_motion), and with `config.end_at_cut` the composite ends
            before the first step it could not measure.

    Returns:
        The Composite: frames, truth, flowing, hidden, camera.

    Raises:
        ValueError: frames of the wrong shape or type, or a camera of the wrong shape.
    """
    config = config or CompositeConfig()
    h, w = _check_frames(frames)
    n = len(frames)
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    rng = np.random.default_rng([seed, 61])
    border = border_mask(frames, config.dark_level)
    hidden = np.stack([_hidden(f, border, config) for f in frames])
    given, cut_at = n, None
    if camera is None:
        camera, measured = measure_motion(frames, hidden)
        if config.end_at_cut and not measured.all():
            cut_at = int(np.argmin(measured))  # the first step not measured
            n = max(2, cut_at)
            frames, hidden, camera = frames[:n], hidden[:n], camera[:n]
    camera = np.asarray(camera, np.float64)
    if camera.shape != (n, 2, 3):
        raise ValueError(f"camera must be ({n}, 2, 3), got {camera.shape}")
    # The fluid grid: 1 mm cells over the first frame, `margin` of the view beyond each side.
    mm_per_px = config.view_width_mm / w
    pad_mm = config.margin * config.view_width_mm
    grid = (round(h * mm_per_px + 2 * pad_mm), round(w * mm_per_px + 2 * pad_mm))
    to_grid = (mm_per_px, pad_mm - 0.5)  # cell = px * scale + offset, per axis
    terrain, slope, downhill = _terrain(rng, grid, config)
    source_px, cell = _source_cell(rng, terrain, ~hidden[0], np.array(to_grid))
    start = min(n - 1, max(1, round(config.start_fraction * n)))
    dt_s = 1.0 / fps
    fluid = FluidSim(terrain, FluidParams(cell_mm=1.0), [Source(
        cell, config.rate_ml_s, config.total_ml, config.source_radius_mm,
        start_s=(start - 0.5) * dt_s)])
    # The blood's surface (ripples, glints) on the first frame's pixels, periodic, at half
    # the image's resolution as sim.render draws it.
    s = w / 640
    tex_shape = (max(32, h // 2), max(32, w // 2))
    waves = np.tanh(0.8 * band_noise(rng, tex_shape, [1.0, 2.0 * s, 5 * s], [0.8, 1.0, 0.5]))
    glints = np.clip(band_noise(rng, tex_shape, [0.8]) - 2.4, 0.0, 1.0)
    surface_tex = np.stack([waves, glints], -1).astype(np.float32)
    tex_per_px = tex_shape[1] / w
    noise_rng = np.random.default_rng([seed, 67])
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
    out_frames = np.empty((n, h, w, 3), np.uint8)
    masks = np.zeros((n, h, w), bool)
    flowing = np.zeros((n, h, w), bool)
    for t in range(n):
        frame = frames[t]
        if t > 0:
            fluid.step(dt_s)
        if t < start or fluid.present_ml <= 0:
            out_frames[t] = frame
            continue
        # Each pixel of frame t in the first frame's pixels, then in grid cells.
        inverse = cv2.invertAffineTransform(camera[t])
        base_x = (inverse[0, 0] * cols + inverse[0, 1] * rows + inverse[0, 2]).astype(np.float32)
        base_y = (inverse[1, 0] * cols + inverse[1, 1] * rows + inverse[1, 2]).astype(np.float32)
        gc = base_x * np.float32(to_grid[0]) + np.float32(to_grid[1])
        gr = base_y * np.float32(to_grid[0]) + np.float32(to_grid[1])
        blood = fluid.depth_mm.astype(np.float32)
        depth = cv2.remap(blood, gc, gr, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0.0)
        present = (depth > BLOOD_EPS_MM) & ~hidden[t]
        if not present.any():
            out_frames[t] = frame
            continue
        # Momentum, not velocity, is interpolated (sim.render): at a wet front a nearly dry
        # cell's velocity means nothing.
        momentum = cv2.remap(blood[..., None] * fluid.velocity_mm_s().astype(np.float32),
                             gc, gr, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        # mm/s -> first-frame px/frame (the texture lives there) -> texture px/frame.
        vel_rc = momentum / np.maximum(depth, BLOOD_EPS_MM)[..., None] * np.float32(
            dt_s / mm_per_px)
        zoom = float(np.sqrt(abs(np.linalg.det(camera[t][:, :2]))))
        moving = present & (np.hypot(vel_rc[..., 0], vel_rc[..., 1]) * zoom > config.flowing_px)
        surface = advect_texture(surface_tex, base_y * np.float32(tex_per_px),
                                 base_x * np.float32(tex_per_px),
                                 vel_rc * np.float32(tex_per_px), t, feature_px=1.5)
        wave = np.clip(surface[..., 0], -1.0, 1.0)
        hh = np.where(present, depth * (1.0 + 0.5 * wave) / OPAQUE_MM, 0.0).astype(np.float32)
        out_frames[t] = _draw(frame, hh, wave, surface[..., 1], present, config, noise_rng)
        masks[t], flowing[t] = present, moving
    return Composite(out_frames, masks, flowing, hidden, camera, start,
                     (float(source_px[0]), float(source_px[1])),
                     (slope, (float(downhill[0]), float(downhill[1]))), cut_at, given)


def _draw(frame: np.ndarray, h: np.ndarray, wave: np.ndarray, glint: np.ndarray,
          present: np.ndarray, config: CompositeConfig,
          noise_rng: np.random.Generator) -> np.ndarray:
    """Blood of optical thickness h over the real frame, inside `present` only, under the
    frame's haze.

    The frame is split into light (a wide blur of its brightest channel, the white that lit
    tissue of the renderer's mean colour would give), a white highlight part (what the
    dimmest channel holds above 60 % of it) and the rest, the diffuse tissue seen through the
    blood (sim.appearance.blood_colour). Highlights stay, dimmed a little by thick blood: the
    scope's light glints off a wet blood surface where it glints off wet tissue.
    """
    rows, cols = np.nonzero(present)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    box = np.s_[r0:r1, c0:c1]
    real = frame.astype(np.float32) / 255.0
    side = max(frame.shape[:2])
    light = cv2.GaussianBlur(real.max(axis=2), (0, 0), side / 12)[box] / 0.8
    light = np.clip(light, 0.08, 1.25)[..., None]
    # Haze (smoke, fog) lies between the scope and the blood: a veil of the airlight's
    # colour, as much as the dark channel (the dimmest channel's local minimum) says.
    dark = cv2.erode(real.min(axis=2), np.ones((15, 15), np.uint8))
    haze = np.clip((cv2.GaussianBlur(dark, (0, 0), side / 40) - 0.3) / 0.6, 0.0, 0.7)
    top = dark >= np.quantile(dark, 0.99)
    airlight = real[top].mean(axis=0)
    a = haze[box][..., None]
    part = (real[box] - a * airlight) / (1.0 - a)
    white = np.clip(part.min(axis=2, keepdims=True) - 0.6 * light, 0.0, None)
    diffuse = (part - white) / light
    hb = h[box]
    sheen = (0.16 * np.maximum(wave[box], 0.0) ** 2 + 2.5 * glint[box])[..., None]
    colour = blood_colour(diffuse, sheen, hb) * light + white * (
        0.55 + 0.45 * np.exp(-6.0 * hb))[..., None]
    colour = colour * (1.0 - a) + a * airlight
    colour = 255.0 * colour + noise_rng.standard_normal(colour.shape, np.float32) * np.float32(
        config.noise_sigma)
    out = frame.copy()
    inside = present[box]
    out[box][inside] = np.clip(colour[inside] + 0.5, 0, 255).astype(np.uint8)
    return out
