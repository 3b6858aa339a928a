"""Procedural endoscope-like clips of flowing blood with exact per-frame ground truth.

Each clip is a static camera view of wet, textured tissue with old blood stains, specular
highlights, vignetting, auto-exposure flicker, sensor noise and (in some scenes) a reflective
static instrument. Fresh blood leaves a source, spreads along the scene's topology and carries an
advected surface texture (streaks, glints) -- the moving pattern that optical flow measures.

All geometry and speeds are given at 640x480 and scaled with the image size. Pixel coordinates
are (row, col); velocities are (row, col) in px/frame. Blood thickness ``h`` is dimensionless
(1 = opaque dark red); the ground-truth mask of a frame is exactly ``h > _EPS`` in that frame.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage
from scipy.interpolate import CubicSpline

from sim.appearance import (
    GAUSS_LUT,
    advect_texture,
    band_noise,
    blood_colour,
    exposure_gains,
    pixel_grid,
    rasterise_tools,
    specular_spots,
    stain_thickness,
    tissue_colour,
)

CLIP_NAMES: tuple[str, ...] = ("channel", "pool", "branching", "dim-clamp")

_EPS = 0.02  # blood thickness above which a pixel counts as blood
_GROW_FRAMES = 10.0  # frames for freshly arrived blood to reach full thickness


@dataclass(frozen=True)
class ClipSpec:
    """What to render: scene name, length, size, seed and frame rate."""

    name: str
    frames: int = 61
    height: int = 480
    width: int = 640
    seed: int = 0
    fps: float = 30.0

    def __post_init__(self) -> None:
        if self.name not in CLIP_NAMES:
            raise ValueError(f"unknown clip {self.name!r}; expected one of {CLIP_NAMES}")
        sizes = (self.frames, self.height, self.width)
        if not all(isinstance(v, int | np.integer) for v in sizes) or self.frames < 2:
            raise ValueError(f"frames must be an integer >= 2, got {self.frames}")
        if self.height < 64 or self.width < 64:
            raise ValueError(f"size must be integers >= 64x64, got {self.height}x{self.width}")
        if not np.isfinite(self.fps) or self.fps <= 0:
            raise ValueError(f"fps must be positive, got {self.fps}")


@dataclass(frozen=True, eq=False)
class Clip:
    """A rendered clip.

    Attributes:
        spec: The spec it was rendered from.
        frames: (T, H, W, 3) uint8 BGR images.
        masks: (T, H, W) bool, True where blood is drawn in that frame.
    """

    spec: ClipSpec
    frames: np.ndarray
    masks: np.ndarray


@dataclass
class _Scene:
    flow: dict  # "arrive" (H, W) frame of arrival (inf: never), "h" (H, W), "vel" (H, W, 2)
    shade: np.ndarray  # (H, W) static terrain shading factor
    tools: list  # [(p0_rc_px, p1_rc_px, half_width_px)] static metal instrument segments
    exposure: float = 1.0
    falloff: float = 1.4  # vignetting focal length in half-diagonals (smaller = stronger)
    noise_sigma: float = 2.5  # sensor noise, grey levels



def _path(ctrl_frac, shape, rng: np.random.Generator, jitter=0.025) -> np.ndarray:
    """Dense smooth centreline through control points (fractions of H, W); the first is exact.

    Returns:
        (N, 2) float (row, col) px, about 0.5 px apart.
    """
    ctrl = np.asarray(ctrl_frac, float) * shape
    ctrl[1:] += rng.normal(0.0, jitter * min(shape), ctrl[1:].shape)
    knots = np.r_[0.0, np.cumsum(np.hypot(*np.diff(ctrl, axis=0).T))]
    return CubicSpline(knots, ctrl)(np.linspace(0.0, knots[-1], int(knots[-1] * 2) + 2))



def _rough(rng: np.random.Generator, n=128, sigma=3.0) -> np.ndarray:
    """Smooth periodic 1-D unit noise, (n,) float; the same for any image size."""
    x = ndimage.gaussian_filter1d(rng.standard_normal(n), sigma, mode="wrap")
    return (x - x.mean()) / x.std()


def _stream(shape, pts, t0, front_px_per_frame, half_w_px, v_px_per_frame, rng) -> dict:
    """Blood running along a centreline from its first point (the source).

    Args:
        pts: (N, 2) centreline (row, col) px; blood starts at pts[0] at frame t0.
        half_w_px: (start, end) half width, linear along the path.
        rng: draws the roughness of the two banks (a function of arc length only, so every
            cross-section is one interval and the wet region never has islands).

    Returns:
        dict of (H, W) "arrive", "h", "q" (distance / local half width) and (H, W, 2) "vel".
    """
    s_pts = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
    tan = np.gradient(pts, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    ij = np.round(pts).astype(int)
    ok = np.all((ij >= 0) & (ij < shape), axis=1)
    at = tuple(ij[ok].T)
    seeds, s_img = np.ones(shape, bool), np.zeros(shape, np.float32)
    tan_img = np.zeros((*shape, 2), np.float32)
    seeds[at], s_img[at], tan_img[at] = False, s_pts[ok], tan[ok]
    dist, (ir, ic) = ndimage.distance_transform_edt(seeds, return_indices=True)
    s, tangent = s_img[ir, ic], tan_img[ir, ic]
    rr, cc = pixel_grid(shape)
    side = (rr - ir) * tangent[..., 1] - (cc - ic) * tangent[..., 0] > 0
    knots = np.linspace(0.0, s_pts[-1], 128)
    bank = np.where(side, np.interp(s, knots, _rough(rng)), np.interp(s, knots, _rough(rng)))
    hw = np.interp(s, [0.0, s_pts[-1]], half_w_px) * (1.0 + 0.22 * bank)
    q = (dist / hw).astype(np.float32)
    lateral_px_per_frame = front_px_per_frame
    arrive = np.where(q < 1, t0 + s / front_px_per_frame + q * hw / lateral_px_per_frame, np.inf)
    speed = v_px_per_frame * np.clip(1.0 - 0.8 * q**2, 0.2, 1.0)
    h = np.clip(1.0 - 0.7 * q**2, 0.3, 1.0)
    return {"arrive": arrive, "h": h, "vel": speed[..., None] * tangent, "q": q}


def _pool(shape, centre, axes_px, t_fill, front_px_per_frame, fill_frames, swirl_px_per_frame,
          rng) -> dict:
    """A pool filling a rough elliptical dip from its lowest point, its surface swirling.

    The wet area grows linearly in time (radius ~ sqrt(time)) once inflow reaches `centre` at
    frame t_fill, the front never faster than front_px_per_frame; full after fill_frames.

    Returns:
        Same dict as `_stream`; "q" is the normalised elliptical radius.
    """
    rr, cc = pixel_grid(shape)
    dr, dc = rr - centre[0], cc - centre[1]
    angle = np.arctan2(dr, dc)  # rim roughness depends on angle only: star-shaped, no islands
    rim = np.interp(angle, np.linspace(-np.pi, np.pi, 129), np.r_[(r := _rough(rng)), r[0]])
    rho = np.hypot(dr / axes_px[0], dc / axes_px[1]) / (1.0 + 0.12 * rim)
    grow = np.maximum(rho * max(axes_px) / front_px_per_frame, fill_frames * rho**2)
    arrive = np.where(rho < 1, t_fill + grow, np.inf)
    dist = np.hypot(dr, dc) + 1e-3
    ramp = np.minimum(1.0, dist / (0.15 * min(axes_px))) * (0.4 + 0.6 * np.minimum(rho, 1.0))
    vel = swirl_px_per_frame * np.stack([(dc * ramp + 0.3 * dr) / dist,
                                         (-dr * ramp + 0.3 * dc) / dist], axis=-1)
    h = np.clip(0.4 + 0.8 * (1.0 - rho**2), 0.4, 1.2)
    return {"arrive": arrive, "h": h, "vel": vel.astype(np.float32), "q": rho.astype(np.float32)}


def _merge(fields: list[dict]) -> dict:
    """Per pixel, keep the field that brings blood first."""
    k = np.argmin(np.stack([f["arrive"] for f in fields]), axis=0)[None]
    out = {key: np.take_along_axis(np.stack([f[key] for f in fields]), k, 0)[0]
           for key in ("arrive", "h", "q")}
    out["vel"] = np.take_along_axis(np.stack([f["vel"] for f in fields]), k[..., None], 0)[0]
    return out


def _groove(q) -> np.ndarray:
    """Shading of a groove around normalised distance q: dark floor, lit banks."""
    return 1.0 - 0.2 * np.exp(-((q / 1.6) ** 2)) + 0.07 * np.exp(-(((q - 1.9) / 0.5) ** 2))


def _scene_channel(rng, shape, s) -> _Scene:
    pts = _path([(0.12, 0.32), (0.35, 0.45), (0.62, 0.36), (0.86, 0.55), (1.12, 0.62)], shape, rng)
    f = _stream(shape, pts, rng.uniform(0, 3), 4.0 * s, (42 * s, 56 * s), 3.6 * s, rng)
    return _Scene(f, _groove(f["q"]), [])


def _scene_pool(rng, shape, s) -> _Scene:
    t0, front = rng.uniform(0, 3), 4.0 * s
    pts = _path([(0.18, 0.60), (0.29, 0.55), (0.40, 0.50)], shape, rng)
    slope = _stream(shape, pts, t0, front, (26 * s, 30 * s), 3.5 * s, rng)
    t_fill = t0 + np.hypot(*np.diff(pts, axis=0).T).sum() / front
    axes_px = (0.24 * shape[0], 0.30 * shape[1])
    pool = _pool(shape, pts[-1], axes_px, t_fill, front, 45.0, 1.0 * s, rng)
    shade = _groove(slope["q"]) * (1.0 - 0.15 * np.exp(-(pool["q"] ** 2)))
    tools = [(np.array([0.70, 1.06]) * shape, np.array([0.62, 0.84]) * shape, 14 * s)]
    return _Scene(_merge([slope, pool]), shade, tools)


def _scene_branching(rng, shape, s) -> _Scene:
    t0, front = rng.uniform(0, 3), 4.0 * s
    trunk = _path([(0.07, 0.46), (0.13, 0.50), (0.20, 0.48)], shape, rng)
    fields = [_stream(shape, trunk, t0, front, (32 * s, 36 * s), 3.8 * s, rng)]
    t_split = t0 + np.hypot(*np.diff(trunk, axis=0).T).sum() / front
    ends = [0.18, 0.50, 0.84] if rng.random() < 0.5 else [0.22, 0.78]
    for end in ends:
        mid = 0.48 + 0.5 * (end - 0.48)
        pts = _path([trunk[-1] / shape, (0.55, mid), (1.1, end)], shape, rng)
        fields.append(_stream(shape, pts, t_split, 4.0 * s, (26 * s, 32 * s), 3.4 * s, rng))
    flow = _merge(fields)
    tools = [(np.array([-0.05, 0.95]) * shape, np.array([0.14, 0.80]) * shape, 12 * s)]
    return _Scene(flow, _groove(flow["q"]), tools)


def _scene_dim_clamp(rng, shape, s) -> _Scene:
    pts = _path([(0.30, 0.62), (0.52, 0.68), (0.76, 0.62), (1.12, 0.76)], shape, rng)
    f = _stream(shape, pts, rng.uniform(0, 3), 4.0 * s, (40 * s, 56 * s), 3.6 * s, rng)
    pivot = np.array([0.60, 0.40]) * shape
    tools = [(np.array([1.25, -0.12]) * shape, pivot, 34 * s),
             (pivot, np.array([0.30, 0.50]) * shape, 14 * s),
             (pivot, np.array([0.37, 0.57]) * shape, 14 * s)]
    return _Scene(f, _groove(f["q"]), tools, exposure=0.55, falloff=0.9, noise_sigma=3.0)


_SCENES = {"channel": _scene_channel, "pool": _scene_pool, "branching": _scene_branching,
           "dim-clamp": _scene_dim_clamp}



def make_clip(spec: ClipSpec) -> Clip:
    """Render a clip; deterministic for a given spec.

    Returns:
        Clip with frames (T, H, W, 3) uint8 BGR and masks (T, H, W) bool.
    """
    # Geometry, timing, flicker and twinkle come from `rng` and do not depend on the image size;
    # textures and sensor noise come from `tex`.
    key = [spec.seed, zlib.crc32(spec.name.encode())]
    rng, tex = np.random.default_rng([*key, 1]), np.random.default_rng([*key, 2])
    shape, T = (spec.height, spec.width), spec.frames
    s = min(spec.height / 480, spec.width / 640)
    scene = _SCENES[spec.name](rng, shape, s)
    tool_mask, tool_base, tool_u, tool_k = rasterise_tools(shape, scene.tools)
    arrive = np.where(tool_mask, np.inf, scene.flow["arrive"]).astype(np.float32)  # tools occlude
    # Static layers: tissue, terrain shading, stains, speculars, vignetting.
    inside = np.isfinite(arrive) & (arrive < 0.7 * T)
    stain_h = stain_thickness(rng, tex, shape, s, inside, ~(np.isfinite(arrive) | tool_mask))
    tissue = tissue_colour(rng, tex, shape, s) * scene.shade[..., None]
    tissue = blood_colour(tissue, 0.0, stain_h).astype(np.float32)
    spots = specular_spots(rng, shape, s)
    rr, cc = pixel_grid(shape)
    light_rc = np.array(shape) * (0.5 + rng.normal(0, 0.04, 2))
    r2 = ((rr - light_rc[0]) ** 2 + (cc - light_rc[1]) ** 2) / (0.25 * np.hypot(*shape) ** 2)
    vignette = (255.0 * scene.exposure / (1.0 + r2 / scene.falloff**2) ** 2).astype(np.float32)
    # Moving blood: per frame, work only inside the bounding box of the blood present.
    row_first, col_first = arrive.min(axis=1), arrive.min(axis=0)
    h_full, vel = scene.flow["h"].astype(np.float32), scene.flow["vel"].astype(np.float32)
    # Blood surface: thickness waves (-1..1) and sparse glints (0..1), periodic for BORDER_WRAP.
    waves = np.tanh(0.8 * band_noise(tex, shape, [1.2 * s + 0.3, 3 * s, 8 * s], [0.8, 1.0, 0.5]))
    glints = np.clip(band_noise(tex, shape, [1.0 * s + 0.4]) - 2.4, 0.0, 1.0)
    texture = np.stack([waves, glints], axis=-1)
    tool_streak = rng.uniform(-0.3, 0.3, len(scene.tools))
    gains = exposure_gains(rng, T).astype(np.float32)
    frames, masks = np.empty((T, *shape, 3), np.uint8), np.zeros((T, *shape), bool)
    for t in range(T):
        g = gains[t]
        img = tissue + (spots * g**2)[..., None]
        rows, cols = np.flatnonzero(row_first <= t), np.flatnonzero(col_first <= t)
        if rows.size:
            box = np.s_[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
            a = arrive[box]
            h = np.where(a <= t, h_full[box], 0.0) * (
                0.35 + 0.65 * np.clip((t - a) / _GROW_FRAMES, 0.0, 1.0))
            surf = advect_texture(texture, rr[box], cc[box], vel[box], t)
            wave = np.clip(surf[..., 0], -1.0, 1.0)
            h *= 1.0 + 0.65 * wave  # thickness waves carried by the flow
            blood = h > _EPS
            img[box] = blood_colour(tissue[box], (spots[box] * g**2 * np.exp(-6 * h))[..., None], h)
            sheen = blood * (0.16 * np.maximum(wave, 0.0) ** 2 + 2.5 * surf[..., 1]) * g**2
            img[box] += sheen[..., None]  # wet sheen on wave crests, glints
            masks[t][box] = blood
        if tool_mask.any():
            twinkle = np.exp(rng.normal(0.0, 0.5, len(scene.tools)))[tool_k] * g**2
            width = 0.12 * np.exp(rng.normal(0.0, 0.3, len(scene.tools)))[tool_k]
            streak = np.exp(-(((tool_u - tool_streak[tool_k]) / width) ** 2))
            img[tool_mask] = tool_base + (1.3 * twinkle * streak).astype(np.float32)[:, None]
        out = img * (vignette * g)[..., None]
        out += GAUSS_LUT[tex.integers(0, 65536, out.shape, dtype=np.uint16)] * scene.noise_sigma
        frames[t] = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    return Clip(spec, frames, masks)


def write_clip(clip: Clip, out_dir: Path) -> None:
    """Write frames/NNNNNN.png, truth.npz (masks (K, H, W) bool, frames (K,) int64) and preview.mp4.

    Raises:
        ValueError: If out_dir/frames already holds files.
        OSError: If an image or the video cannot be written.
    """
    out_dir = Path(out_dir)
    frame_dir = out_dir / "frames"
    if frame_dir.is_dir() and any(frame_dir.iterdir()):
        raise ValueError(f"{frame_dir} is not empty")
    frame_dir.mkdir(parents=True, exist_ok=True)
    for t, frame in enumerate(clip.frames):
        if not cv2.imwrite(str(frame_dir / f"{t:06d}.png"), frame):
            raise OSError(f"could not write frame {t} to {frame_dir}")
    np.savez_compressed(out_dir / "truth.npz", masks=clip.masks.astype(bool),
                        frames=np.arange(len(clip.masks), dtype=np.int64))
    height, width = clip.frames.shape[1:3]
    writer = cv2.VideoWriter(str(out_dir / "preview.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                             float(clip.spec.fps), (width, height))
    if not writer.isOpened():
        raise OSError(f"could not open {out_dir / 'preview.mp4'} for writing")
    for frame in clip.frames:
        writer.write(frame)
    writer.release()
