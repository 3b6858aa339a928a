"""Training data for learned optical flow: triplets of endoscope-like frames with exact flow.

Each `FlowSample` is three grayscale frames at the detector's working resolution (the
paper's l = 3) and the ground-truth flow from the middle frame to the last, for everything
that moves (tissue, the blood's surface, instruments, flying objects).
`FlowDataGenerator` draws them from disjoint random streams (`STREAMS`: train, validation,
test) and never touches the benchmark scenes or their seeds. What the samples show, and
the motion model that makes their flow exact: docs/simulator.md.

Pixels are (row, col) internally; the flow handed out is (dx, dy) px per frame, as OpenCV
writes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sim.appearance import (
    advect_texture,
    band_noise,
    blood_colour,
    pixel_grid,
    specular_spots,
    tissue_colour,
)

__all__ = ["FlowSample", "FlowDataGenerator", "STREAMS"]

STREAMS = {"train": 1, "validation": 2, "test": 3}  # disjoint random streams per seed
_MARGIN = 40  # canvas px beyond the view on each side
_BLOOD_EPS = 0.083  # optical thickness of 0.05 mm of blood (sim.render's BLOOD_EPS_MM)
_GRAY = np.float32([0.114, 0.587, 0.299])  # BGR -> luma, as cv2.COLOR_BGR2GRAY


@dataclass(frozen=True, eq=False)
class FlowSample:
    """One training triplet.

    Attributes:
        frames: uint8 (3, h, w) grayscale frames, oldest first.
        flow: float32 (h, w, 2) (dx, dy) px per frame from frames[1] to frames[2].
        blood: bool (h, w) pixels of frames[1] showing blood (the flow is its surface's).
        tool: bool (h, w) pixels of frames[1] showing an instrument or a flying object.
    """

    frames: np.ndarray
    flow: np.ndarray
    blood: np.ndarray
    tool: np.ndarray


@dataclass
class _Canvas:
    """Static appearance layers over the canvas, reused for several samples."""

    tissue: np.ndarray  # (H, W, 3) BGR 0..1
    spots: np.ndarray  # (H, W) specular highlights
    surface: np.ndarray  # (H, W, 2) periodic blood surface: waves, glints


def _rotation(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


class FlowDataGenerator:
    """Endless random flow triplets; deterministic for a given (seed, stream, shape).

    Args:
        seed: the generator's seed.
        stream: "train", "validation" or "test" (disjoint random streams).
        height, width: frame size in px (the working resolution, e.g. 120x160).
        bank: how many appearance canvases to keep and draw from.
        refresh: probability per sample of replacing one canvas with a fresh one.

    Example:
        >>> gen = FlowDataGenerator(seed=0, height=48, width=64, bank=1)
        >>> gen.sample().frames.shape
        (3, 48, 64)
    """

    def __init__(self, seed: int = 0, stream: str = "train", height: int = 96, width: int = 128,
                 bank: int = 8, refresh: float = 1 / 16) -> None:
        if stream not in STREAMS:
            raise ValueError(f"stream must be one of {sorted(STREAMS)}, got {stream!r}.")
        if height < 32 or width < 32:
            raise ValueError(f"frames must be at least 32x32 px, got {height}x{width}.")
        self.shape = (height, width)
        self.refresh = refresh
        self.rng = np.random.default_rng([seed, STREAMS[stream], 0xF10])
        self.tex = np.random.default_rng([seed, STREAMS[stream], 0x7E8])
        self._canvas_shape = (height + 2 * _MARGIN, width + 2 * _MARGIN)
        self._bank = [self._new_canvas() for _ in range(bank)]

    def _new_canvas(self) -> _Canvas:
        rng, tex, shape = self.rng, self.tex, self._canvas_shape
        s = float(np.exp(rng.uniform(np.log(0.18), np.log(0.7))))  # texture scale (1 = 640x480)
        tissue = tissue_colour(rng, tex, shape, s)
        tissue *= np.float32(np.exp(rng.normal(0.0, 0.15, 3)))  # colour variety
        if rng.random() < 0.6:  # dried-blood stains
            stain = band_noise(tex, shape, [rng.uniform(4, 12)]) - rng.uniform(0.8, 2.0)
            tissue = blood_colour(tissue, 0.0, np.clip(stain, 0, None) * rng.uniform(0.5, 2.0))
        shade = 1.0 + rng.uniform(0.0, 0.25) * band_noise(tex, shape, [rng.uniform(8, 30)])
        spots = specular_spots(rng, shape, s * 2, n=int(rng.integers(0, 30)))
        sigma = rng.uniform(0.5, 1.6)
        waves = np.tanh(0.8 * band_noise(tex, shape, [sigma, 2 * sigma, 5 * sigma],
                                         [0.8, 1.0, 0.5]))
        glints = np.clip(band_noise(tex, shape, [0.8 * sigma]) - rng.uniform(1.8, 2.6), 0, 1)
        return _Canvas((tissue * shade[..., None]).astype(np.float32), spots.astype(np.float32),
                       np.stack([waves, glints], -1).astype(np.float32))

    def sample(self) -> FlowSample:
        """Draw one triplet (see the module docstring for what it contains)."""
        rng = self.rng
        if rng.random() < self.refresh:
            self._bank[int(rng.integers(len(self._bank)))] = self._new_canvas()
        canvas = self._bank[int(rng.integers(len(self._bank)))]
        return _render(rng, canvas, self.shape)


def _tissue_motion(rng: np.random.Generator, shape) -> dict:
    """Random motion of the tissue: per-frame similarity and a smooth deformation."""
    mode = rng.random()
    if mode < 0.3:  # a still scope over still tissue, as in the detection scenes
        return {"d": np.zeros((2, 2)), "theta": 0.0, "k": 0.0, "deform": None}
    if mode < 0.75:  # respiration: a slow heave of a few mm, ~0.1-1 px per frame here
        speed = rng.uniform(0.05, 1.2)
    elif mode < 0.92:  # the scope moving
        speed = rng.uniform(1.0, 5.0)
    else:  # large motion (FlyingChairs-like displacements)
        speed = rng.uniform(4.0, 16.0)
    angle = rng.uniform(0, 2 * np.pi)
    d = speed * np.array([np.sin(angle), np.cos(angle)])
    d_prev = d + rng.normal(0.0, 0.1 * speed + 0.03, 2)  # a little acceleration
    deform = None
    if rng.random() < 0.6:
        sigma = rng.uniform(10, 40)
        amp = rng.uniform(0.1, 1.0) * min(1.0, 0.3 + speed)
        big = (shape[0] + 2 * _MARGIN, shape[1] + 2 * _MARGIN)
        deform = np.stack([band_noise(rng, big, [sigma]), band_noise(rng, big, [sigma])], -1)
        deform = (deform * np.float32(amp)).astype(np.float32)
    return {"d": np.stack([d_prev, d]), "theta": rng.normal(0, 0.006 * (1 + speed)),
            "k": rng.normal(0, 0.006 * (1 + speed)), "deform": deform}


def _forward(motion: dict, p_r, p_c, tau: int, centre) -> tuple[np.ndarray, np.ndarray]:
    """P_tau of canvas points (p_r, p_c) (float32 arrays): where frame tau shows them."""
    if tau == 0:
        return p_r, p_c
    d = motion["d"][1] if tau > 0 else motion["d"][0]
    rot = _rotation(motion["theta"] * tau) * (1.0 + motion["k"] * tau)
    dr, dc = p_r - centre[0], p_c - centre[1]
    q_r = centre[0] + rot[0, 0] * dr + rot[0, 1] * dc + d[0] * tau
    q_c = centre[1] + rot[1, 0] * dr + rot[1, 1] * dc + d[1] * tau
    if motion["deform"] is not None:
        local = cv2.remap(motion["deform"], p_c.astype(np.float32), p_r.astype(np.float32),
                          cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        q_r, q_c = q_r + local[..., 0] * tau, q_c + local[..., 1] * tau
    return q_r.astype(np.float32), q_c.astype(np.float32)


def _inverse(motion: dict, y_r, y_c, tau: int, centre) -> tuple[np.ndarray, np.ndarray]:
    """Canvas points that frame tau shows at (y_r, y_c): P_tau^-1 by fixed-point iteration."""
    if tau == 0:
        return y_r, y_c
    d = motion["d"][1] if tau > 0 else motion["d"][0]
    inv = _rotation(-motion["theta"] * tau) / (1.0 + motion["k"] * tau)
    p_r, p_c = y_r, y_c
    for _ in range(4 if motion["deform"] is not None else 1):
        t_r, t_c = y_r - d[0] * tau - centre[0], y_c - d[1] * tau - centre[1]
        if motion["deform"] is not None:
            local = cv2.remap(motion["deform"], p_c, p_r, cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REFLECT)
            t_r, t_c = t_r - local[..., 0] * tau, t_c - local[..., 1] * tau
        p_r = (centre[0] + inv[0, 0] * t_r + inv[0, 1] * t_c).astype(np.float32)
        p_c = (centre[1] + inv[1, 0] * t_r + inv[1, 1] * t_c).astype(np.float32)
    return p_r, p_c


def _blood(rng: np.random.Generator, big) -> tuple[np.ndarray, np.ndarray]:
    """Blood on the canvas: optical thickness (H, W) and surface velocity (H, W, 2) (row, col)
    in canvas px per frame, from 0-3 streams and pools."""
    thick = np.zeros(big, np.float32)
    vel = np.zeros((*big, 2), np.float32)
    for _ in range(int(rng.choice(4, p=[0.2, 0.4, 0.28, 0.12]))):
        shape_mask = np.zeros(big, np.float32)
        direction = np.zeros((*big, 2), np.float32)
        speed = float(np.exp(rng.uniform(np.log(0.15), np.log(4.0))))
        if rng.random() < 0.65:  # a stream along a random walk
            pos = rng.uniform(0.2, 0.8, 2) * big
            ang = rng.uniform(0, 2 * np.pi)
            width = int(rng.integers(2, 12))
            for _ in range(int(rng.integers(8, 30))):
                ang += rng.normal(0, 0.25)
                step = 4.0 * np.array([np.sin(ang), np.cos(ang)])
                a, b = pos, pos + step
                pa, pb = (int(a[1]), int(a[0])), (int(b[1]), int(b[0]))
                cv2.line(shape_mask, pa, pb, 1.0, width, cv2.LINE_AA)
                cv2.line(direction, pa, pb, (float(np.sin(ang)), float(np.cos(ang))), width + 2)
                pos = b
            profile = cv2.GaussianBlur(shape_mask, (0, 0), max(1.0, width / 3))
            v = direction * (speed * np.clip(profile / (profile.max() + 1e-6), 0.3, 1.0))[..., None]
        else:  # a pool whose surface swirls
            centre = rng.uniform(0.25, 0.75, 2) * big
            axes = rng.uniform(6, 30, 2)
            box = ((float(centre[1]), float(centre[0])), (float(2 * axes[1]), float(2 * axes[0])),
                   float(rng.uniform(0, 180)))
            cv2.ellipse(shape_mask, box, 1.0, -1, cv2.LINE_AA)
            v = np.stack([band_noise(rng, big, [rng.uniform(6, 20)]) for _ in range(2)], -1)
            v *= np.float32(speed * 0.6)
        blob = cv2.GaussianBlur(shape_mask, (0, 0), rng.uniform(0.6, 2.0))
        h = np.clip(1.6 * blob, 0, 1) * rng.uniform(0.4, 2.5)
        top = h > thick
        thick = np.where(top, h, thick)
        vel = np.where(top[..., None], v.astype(np.float32), vel)
    return thick, vel


def _movers(rng: np.random.Generator, shape) -> list[dict]:
    """Rigid movers in view: instruments (metal cylinders) and textured flying objects.

    Each: kind, parameters, and its motion per frame (rotation w about pivot c, shift d).
    """
    out = []
    h, w = shape
    for _ in range(int(rng.choice(3, p=[0.5, 0.35, 0.15]))):  # instruments
        p0 = rng.uniform(-0.2, 1.2, 2) * shape
        p1 = rng.uniform(0.2, 0.8, 2) * shape
        hw = rng.uniform(2.0, 9.0)
        speed = 0.0 if rng.random() < 0.3 else float(np.exp(rng.uniform(np.log(0.2),
                                                                          np.log(8.0))))
        ang = rng.uniform(0, 2 * np.pi)
        out.append({"kind": "tool", "seg": (p0, p1, hw), "c": p1.copy(),
                    "w": rng.normal(0, 0.02), "d": speed * np.array([np.sin(ang), np.cos(ang)]),
                    "streak": rng.uniform(-0.3, 0.3)})
    if rng.random() < 0.3:  # flying objects
        for _ in range(int(rng.integers(1, 4))):
            c = rng.uniform(0.1, 0.9, 2) * shape
            speed = float(np.exp(rng.uniform(np.log(0.3), np.log(14.0))))
            ang = rng.uniform(0, 2 * np.pi)
            size = int(max(h, w))
            tex = band_noise(rng, (size, size), [rng.uniform(0.7, 4), rng.uniform(4, 12)])
            out.append({"kind": "object", "c": c, "axes": rng.uniform(6, 0.3 * min(h, w), 2),
                        "w": rng.normal(0, 0.03), "d": speed * np.array([np.sin(ang),
                                                                          np.cos(ang)]),
                        "tex": tex, "mean": rng.uniform(0.2, 0.9), "contrast": rng.uniform(
                            0.05, 0.3), "tilt": rng.uniform(0, np.pi)})
    return out


def _mover_pose(m: dict, rr, cc, tau: int) -> tuple[np.ndarray, np.ndarray]:
    """Body coordinates (relative to the mover's pivot at tau = 0) of pixels (rr, cc) at tau."""
    rot = _rotation(-m["w"] * tau)
    dr, dc = rr - m["c"][0] - m["d"][0] * tau, cc - m["c"][1] - m["d"][1] * tau
    return rot[0, 0] * dr + rot[0, 1] * dc, rot[1, 0] * dr + rot[1, 1] * dc


def _mover_flow(m: dict, rr, cc) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) motion from tau = 0 to 1 of pixels (rr, cc) on the mover."""
    rot = _rotation(m["w"])
    dr, dc = rr - m["c"][0], cc - m["c"][1]
    return (rot[0, 0] * dr + rot[0, 1] * dc + m["d"][0] - dr,
            rot[1, 0] * dr + rot[1, 1] * dc + m["d"][1] - dc)


def _draw_movers(rng, movers, rr, cc, tau, gain2):
    """Grey values (h, w) and coverage (h, w) bool of the movers at frame tau."""
    grey = np.zeros(rr.shape, np.float32)
    cover = np.zeros(rr.shape, bool)
    for m in movers:
        br, bc = _mover_pose(m, rr, cc, tau)
        if m["kind"] == "tool":
            p0, p1, hw = m["seg"]
            seg = (p0 - m["c"], p1 - m["c"], hw)
            d = seg[1] - seg[0]
            a = np.clip(((br - seg[0][0]) * d[0] + (bc - seg[0][1]) * d[1]) / (d @ d), 0, 1)
            er, ec = br - (seg[0][0] + a * d[0]), bc - (seg[0][1] + a * d[1])
            uu = np.hypot(er, ec) / hw
            mask = uu < 1
            n_z = np.sqrt(np.clip(1 - uu**2, 0, 1))
            twinkle = np.exp(rng.normal(0.0, 0.5)) * gain2
            side = np.sign(er * d[1] - ec * d[0] + 1e-6) * uu
            streak = np.exp(-(((side - m["streak"]) / (0.12 * np.exp(rng.normal(0, 0.3)))) ** 2))
            value = 0.52 * (0.2 + 0.6 * n_z) + 1.3 * twinkle * streak * 0.6
        else:
            ca, sa = np.cos(m["tilt"]), np.sin(m["tilt"])
            er, ec = ca * br + sa * bc, -sa * br + ca * bc
            mask = (er / m["axes"][0]) ** 2 + (ec / m["axes"][1]) ** 2 < 1
            size = m["tex"].shape[0]
            t = cv2.remap(m["tex"], (bc + size / 2).astype(np.float32),
                          (br + size / 2).astype(np.float32), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_WRAP)
            value = m["mean"] + m["contrast"] * t
        grey = np.where(mask, value, grey)
        cover |= mask
    return grey.astype(np.float32), cover


def _render(rng: np.random.Generator, canvas: _Canvas, shape) -> FlowSample:
    h, w = shape
    big = canvas.tissue.shape[:2]
    rr, cc = pixel_grid(shape)
    # A random crop of the canvas, maybe flipped, keeps samples from one canvas apart.
    off = rng.integers(0, 2 * _MARGIN - 2 * 8, 2) + 8 - _MARGIN  # view offset within margins
    motion = _tissue_motion(rng, shape)
    centre = np.array([big[0] / 2, big[1] / 2]) + rng.normal(0, 10, 2)
    thick, vel = _blood(rng, big)
    movers = _movers(rng, shape)
    t_base = rng.uniform(0, 24)
    gains = 1.0 + rng.normal(0, 0.015, 3) + (rng.random(3) < 0.15) * rng.choice(
        [-1, 1], 3) * rng.uniform(0.03, 0.08, 3)
    exposure = rng.uniform(0.35, 1.15)
    light = np.array(shape) * (0.5 + rng.normal(0, 0.1, 2))
    r2 = ((rr - light[0]) ** 2 + (cc - light[1]) ** 2) / (0.25 * (h * h + w * w))
    vignette = (255.0 * exposure / (1.0 + r2 / rng.uniform(0.8, 2.0) ** 2) ** 2)
    noise_sigma = float(np.exp(rng.uniform(np.log(0.3), np.log(4.0))))
    view_r, view_c = (rr + _MARGIN + off[0]).astype(np.float32), \
        (cc + _MARGIN + off[1]).astype(np.float32)
    frames = np.empty((3, h, w), np.uint8)
    for i, tau in enumerate((-1, 0, 1)):
        p_r, p_c = _inverse(motion, view_r, view_c, tau, centre)

        def sample(layer, p_r=p_r, p_c=p_c, border=cv2.BORDER_REFLECT):
            return cv2.remap(layer, p_c, p_r, cv2.INTER_LINEAR, borderMode=border)

        g2 = float(gains[i]) ** 2
        tissue = sample(canvas.tissue)
        spots = sample(canvas.spots)
        hb = sample(thick)
        v = sample(vel)
        surf = advect_texture(canvas.surface, p_r, p_c, v, t_base + tau, feature_px=1.5)
        wave = np.clip(surf[..., 0], -1.0, 1.0)
        present = hb > _BLOOD_EPS
        hh = hb * (1.0 + 0.5 * wave) * present
        spec = (spots * np.exp(-6.0 * hh) * g2)[..., None]
        img = blood_colour(tissue, spec, hh)
        img += (present * (0.16 * np.maximum(wave, 0) ** 2 + 2.5 * surf[..., 1]) * g2)[..., None]
        grey = img @ _GRAY
        mover_grey, cover = _draw_movers(rng, movers, rr, cc, tau, g2)
        grey = np.where(cover, mover_grey, grey)
        out = grey * vignette * gains[i] + rng.normal(0, noise_sigma, shape)
        frames[i] = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    # Ground truth from tau = 0 to tau = 1 at the middle frame's pixels.
    p_r, p_c = view_r, view_c
    hb = cv2.remap(thick, p_c, p_r, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    v = cv2.remap(vel, p_c, p_r, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    blood = hb > _BLOOD_EPS
    s_r = np.where(blood, p_r + v[..., 0], p_r).astype(np.float32)  # the surface's next place
    s_c = np.where(blood, p_c + v[..., 1], p_c).astype(np.float32)
    q_r, q_c = _forward(motion, s_r, s_c, 1, centre)
    fr, fc = q_r - p_r, q_c - p_c
    tool = np.zeros(shape, bool)
    for m in movers:  # drawn in order, so later movers occlude earlier ones
        _, cover = _draw_movers(np.random.default_rng(0), [m], rr, cc, 0, 1.0)
        mr, mc = _mover_flow(m, rr, cc)
        fr, fc = np.where(cover, mr, fr), np.where(cover, mc, fc)
        tool |= cover
    flow = np.stack([fc, fr], -1).astype(np.float32)
    if rng.random() < 0.5:  # mirror: flow's x component changes sign
        frames, flow = frames[:, :, ::-1], flow[:, ::-1] * np.float32([-1, 1])
        blood, tool = blood[:, ::-1], tool[:, ::-1]
    return FlowSample(np.ascontiguousarray(frames), np.ascontiguousarray(flow),
                      np.ascontiguousarray(blood & ~tool), np.ascontiguousarray(tool))
