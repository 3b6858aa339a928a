"""How the endoscope sees tissue and blood: appearance layers shared by every renderer.

Procedural mucosa with vessels, dried-blood stains, specular highlights, metal instruments,
auto-exposure flicker, sensor noise, and blood whose colour follows its thickness and whose
surface texture is carried by the flow. Arrays are (row, col); colours are BGR floats in 0..1
before exposure. Used by sim.clips (procedural clips) and sim.render (the simulated field).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import fft, ndimage, special

ABSORB_BGR = np.array([3.4, 3.8, 0.9], np.float32)  # Beer-Lambert absorption per unit thickness
SCATTER_BGR = np.array([0.02, 0.02, 0.17], np.float32)  # light scattered back by thick blood
TISSUE_BGR = np.array([0.40, 0.44, 0.80], np.float32)  # mean mucosa colour, 0..1
CYCLE_FRAMES = 24  # restart period of each of the two cross-faded advected texture layers
# Inverse normal CDF table: fast, seeded standard-normal samples from 16-bit uniform integers.
GAUSS_LUT = special.ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)


def band_noise(rng: np.random.Generator, shape, sigmas_px, weights=None) -> np.ndarray:
    """Periodic band-limited noise: white noise low-passed at each sigma, weighted sum.

    Returns:
        (H, W) float32, zero mean, unit std, periodic (tiles seamlessly with BORDER_WRAP).
    """
    weights = np.ones(len(sigmas_px)) if weights is None else weights
    spec = fft.rfft2(rng.standard_normal(shape, dtype=np.float32))
    f2 = (np.fft.fftfreq(shape[0]) ** 2)[:, None] + (np.fft.rfftfreq(shape[1]) ** 2)[None, :]
    filt = np.zeros(f2.shape)
    for sigma, wt in zip(sigmas_px, weights, strict=True):
        g = np.exp(-2 * np.pi**2 * max(sigma, 0.3) ** 2 * f2)
        filt += wt * g / np.sqrt(np.mean(g**2))
    out = fft.irfft2(spec * filt.astype(np.float32), s=shape)
    return ((out - out.mean()) / (out.std() + 1e-9)).astype(np.float32)


def pixel_grid(shape) -> tuple[np.ndarray, np.ndarray]:
    return np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float32)


def vessel_map(rng, shape, s) -> np.ndarray:
    """Darker branching vessels drawn as random-walk polylines; (H, W) float32 in 0..1."""
    img = np.zeros(shape, np.float32)
    stack = [(rng.uniform(0, 1, 2) * shape, rng.uniform(0, 2 * np.pi), 4 * s, 0) for _ in range(4)]
    while stack:
        pos, ang, width, gen = stack.pop()
        pts = [pos.copy()]
        for _ in range(int(rng.integers(25, 60))):
            ang += rng.normal(0, 0.2)
            pos = pos + 6.0 * s * np.array([np.sin(ang), np.cos(ang)])
            pts.append(pos)
            if gen < 2 and rng.random() < 0.06:
                stack.append((pos.copy(), ang + rng.choice([-1, 1]) * rng.uniform(0.5, 1.1),
                              width * 0.6, gen + 1))
        xy = np.round(np.array(pts)[:, ::-1] * 16).astype(np.int32)
        cv2.polylines(img, [xy], False, 1.0, max(1, round(width)), cv2.LINE_AA, shift=4)
    return cv2.GaussianBlur(img, (0, 0), 1.0 * s + 0.3)


def tissue_colour(rng, tex, shape, s) -> np.ndarray:
    """Static mucosa colour, (H, W, 3) float32 BGR in 0..1."""
    light = band_noise(tex, shape, [70 * s, 22 * s, 6 * s, 2 * s], [1.0, 0.6, 0.3, 0.15])
    tint = band_noise(tex, shape, [90 * s])[..., None]
    col = TISSUE_BGR * (1.0 + 0.11 * light[..., None]) + tint * np.float32([-0.025, 0.02, 0.01])
    return col * (1.0 - vessel_map(rng, shape, s)[..., None] * np.float32([0.30, 0.45, 0.28]))


def specular_spots(rng, shape, s, n=18) -> np.ndarray:
    """Static specular spots of wet tissue (irregular saturating cores with a soft halo), mostly
    near the light axis; (H, W) float32."""
    core = np.zeros(shape, np.float32)
    for _ in range(n):
        rc = np.clip(0.5 + rng.normal(0.0, 0.22, 2), 0.03, 0.97) * shape
        size = rng.uniform(0.7, 2.5)
        for _ in range(int(rng.integers(1, 5))):
            cen = rc + rng.normal(0.0, 2.0 * size * s, 2)
            ax = rng.uniform([1.5, 0.7], [4.0, 1.6]) * size * s + 0.5
            box = ((cen[1], cen[0]), (2 * ax[0], 2 * ax[1]), rng.uniform(0, 180))
            cv2.ellipse(core, box, rng.uniform(0.8, 1.8), -1, cv2.LINE_AA)
    core = cv2.GaussianBlur(core, (0, 0), 0.7 * s + 0.3)
    return core + 0.35 * cv2.GaussianBlur(core, (0, 0), 5.0 * s)


def stain_thickness(rng, tex, shape, s, inside, outside, n_in=3, n_out=6) -> np.ndarray:
    """Static dried-blood stains, n_in centred in `inside`, n_out clear of `outside`'s complement.

    Returns:
        (H, W) float32 stain thickness (same colour model as fresh blood).
    """
    h = np.zeros(shape, np.float32)
    rough = band_noise(tex, shape, [6 * s, 2 * s], [1.0, 0.5])
    far = ndimage.distance_transform_edt(outside)
    for k in range(n_in + n_out):
        r_px = rng.uniform(12, 30) * s
        cand = np.flatnonzero(inside if k < n_in else far > 1.3 * r_px + 4)
        if cand.size == 0:
            continue
        cr, cc = np.unravel_index(cand[int(rng.random() * cand.size)], shape)
        r0, r1 = max(0, int(cr - 1.5 * r_px)), min(shape[0], int(cr + 1.5 * r_px) + 1)
        c0, c1 = max(0, int(cc - 1.5 * r_px)), min(shape[1], int(cc + 1.5 * r_px) + 1)
        yy, xx = np.mgrid[r0:r1, c0:c1]
        val = 1.0 - np.hypot(yy - cr, xx - cc) / r_px + 0.35 * rough[r0:r1, c0:c1]
        blob = rng.uniform(0.4, 1.2) * np.clip(3.0 * val, 0.0, 1.0)
        h[r0:r1, c0:c1] = np.maximum(h[r0:r1, c0:c1], blob)
    return h


def rasterise_tools(shape, tools) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rasterise metal segments as shaded cylinders.

    Args:
        shape: (H, W) of the image.
        tools: (p0, p1, half_width_px) each, the ends (row, col); the half-width a number, or
            (at p0, at p1) for a shaft seen in perspective (a line's inverse depth, and so its
            width, varies linearly along its image).

    Returns:
        mask (H, W) bool; then, for the N masked pixels: base colour (N, 3), lateral coordinate
        u (N,) in -1..1 across the cylinder, tool index (N,).
    """
    rr, cc = pixel_grid(shape)
    best_u, idx = np.full(shape, np.inf, np.float32), np.zeros(shape, np.int32)
    for k, (p0, p1, hw) in enumerate(tools):
        d = p1 - p0
        a = np.clip(((rr - p0[0]) * d[0] + (cc - p0[1]) * d[1]) / (d @ d), 0.0, 1.0)
        dr, dc = rr - (p0[0] + a * d[0]), cc - (p0[1] + a * d[1])
        if np.ndim(hw):
            hw = np.float32(hw[0]) + np.float32(hw[1] - hw[0]) * a
        u = np.sign(dr * d[1] - dc * d[0] + 1e-6) * np.hypot(dr, dc) / hw
        better = np.abs(u) < np.abs(best_u)
        best_u[better], idx[better] = u[better], k
    mask = np.abs(best_u) < 1
    u = best_u[mask]
    n_z = np.sqrt(1.0 - u**2)[:, None]
    base = np.float32([0.50, 0.52, 0.55]) * (0.2 + 0.6 * n_z) + np.float32([0.0, 0.02, 0.09])
    return mask, base, u, idx[mask]


def exposure_gains(rng, frames) -> np.ndarray:
    """Auto-exposure flicker: AR(1) jitter of ~1.5 % plus decaying jumps of 4-8 %; (T,) float."""
    jumps = (rng.random(frames) < 0.05) * rng.choice([-1, 1], frames) * rng.uniform(0.04, 0.08)
    jumps[rng.integers(frames // 4, frames // 2 + 1)] += rng.choice([-1, 1]) * 0.08  # at least one
    g, jitter, jump = np.empty(frames), 0.0, 0.0
    for t in range(frames):
        jitter = 0.7 * jitter + rng.normal(0.0, 0.01)
        jump = 0.7 * jump + jumps[t]
        g[t] = 1.0 + jitter + jump
    return np.clip(g, 0.91, 1.09)


def sample_points(image: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                   border: int = cv2.BORDER_REPLICATE) -> np.ndarray:
    """Bilinear samples of an (H, W[, C]) float32 image at n points: (n[, C]).

    cv2.remap wants 2-D maps under 32767 a side, so the points are laid out in rows of 1024.
    """
    n = rows.size
    width = 1024
    pad = (-n) % width
    shape = ((n + pad) // width, width)
    map_r = np.pad(rows.astype(np.float32), (0, pad)).reshape(shape)
    map_c = np.pad(cols.astype(np.float32), (0, pad)).reshape(shape)
    out = cv2.remap(image, map_c, map_r, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape((-1,) + image.shape[2:])[:n]


def advect_texture(texture, rr, cc, vel, t, feature_px: float | None = None) -> np.ndarray:
    """Periodic (H, W, C) texture carried by the flow vel (h, w, 2) at pixels rr, cc (h, w).

    Two copies are displaced by vel * age, ages half a cycle apart, each restarting while its
    cross-fade weight is zero: the pattern moves at `vel` every frame, shear stays bounded.

    With `feature_px` (the texture's correlation length) both copies start from the same
    place, so that still blood (vel = 0) shows a perfectly still surface, and the blend is
    normalised by its expected contrast given how far apart the copies have drifted.
    Without it (the procedural clips) the copies are offset by half the texture.

    Returns:
        (h, w, C) float32, about unit contrast.
    """
    layers, weights, ages = [], [], []
    for k in range(2):
        age = (t + k * CYCLE_FRAMES / 2) % CYCLE_FRAMES
        off = 0.0 if feature_px else 0.5 * k
        map_c = (cc - vel[..., 1] * np.float32(age) + np.float32(off * texture.shape[1]))
        map_r = (rr - vel[..., 0] * np.float32(age) + np.float32(off * texture.shape[0]))
        if map_c.ndim == 1:  # points, not an image
            layers.append(sample_points(texture, map_r, map_c, cv2.BORDER_WRAP))
        else:
            layers.append(cv2.remap(texture, map_c.astype(np.float32), map_r.astype(np.float32),
                                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP))
        weights.append(float(np.sin(np.pi * age / CYCLE_FRAMES) ** 2))
        ages.append(age)
    (w0, w1), (a, b) = weights, layers
    out = cv2.addWeighted(a, w0, b, w1, 0.0)
    if not feature_px:
        return (out / np.float32(np.hypot(w0, w1))).astype(np.float32)
    # Expected contrast of the blend: the copies are correlated exp(-(drift / feature)^2).
    drift = cv2.magnitude(vel[..., 0].astype(np.float32), vel[..., 1].astype(np.float32))
    drift *= np.float32(abs(ages[0] - ages[1]) / feature_px)
    correlation = np.exp(-(drift * drift))
    inv_norm = 1.0 / np.sqrt(np.float32(w0 * w0 + w1 * w1) + np.float32(2 * w0 * w1) * correlation)
    channels = out.shape[-1]
    return cv2.multiply(out, cv2.merge([inv_norm] * channels) if out.ndim == 3 else
                        np.repeat(inv_norm[:, None], channels, axis=1))


def blood_colour(base, spec, h) -> np.ndarray:
    """Colour of blood of thickness h (...,) over a base colour (..., 3), plus `spec` (..., 1).

    Beer-Lambert: thin blood tints the tissue below, thick blood is opaque dark red.
    """
    hh = h[..., None]
    return base * np.exp(-ABSORB_BGR * hh) + SCATTER_BGR * (1 - np.exp(-2.5 * hh)) + spec
