"""In-memory ports for the autonomy loop: a scripted camera, flat depth, a valve, a clock."""

from __future__ import annotations

import cv2
import numpy as np

from core.ports import Calibration, Clock, DepthSource, Frame, FrameSource, SuctionValve, ValveError

H, W = 240, 320
F_PX = 256.0
BAND = slice(100, 160)  # rows of the stream


def texture(shape, seed, sigma=2.0):
    noise = np.random.default_rng(seed).uniform(0, 255, shape).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), sigma)


TISSUE_BGR = (0.45, 0.5, 1.0)  # pink: the pipeline takes grey for an instrument
BLOOD_BGR = (0.3, 0.3, 1.0)


def tint(grey, bgr=TISSUE_BGR):
    """A float (h, w) grey image coloured as tissue (or blood): uint8 (h, w, 3) BGR."""
    return np.clip(grey[..., None] * np.array(bgr, np.float32), 0, 255).astype(np.uint8)


def growing_stream(frames=30, speed_px=4, front_px_per_frame=10):
    """A still textured pink background with a band of red texture flowing rightwards whose
    front advances from the left edge: (BGR frames, the band's masks)."""
    background = texture((H, W), 0)
    flowing = texture((H, W + speed_px * frames), 1)
    out, masks = [], []
    for t in range(frames):
        mask = np.zeros((H, W), bool)
        mask[BAND, : min(W, 20 + front_px_per_frame * t)] = True
        shifted = flowing[:, speed_px * (frames - t): speed_px * (frames - t) + W]
        blood = tint(1.5 * (shifted - 128) + 150, BLOOD_BGR)
        out.append(np.where(mask[..., None], blood, tint(background)))
        masks.append(mask)
    return out, masks


class ManualClock(Clock):
    """Time that moves when told; `realtime` as a test needs it."""

    def __init__(self, realtime: bool = False) -> None:
        self.t_s, self.realtime = 0.0, realtime

    def now_s(self) -> float:
        return self.t_s


class ScriptedCamera(FrameSource):
    """Frames at `fps` on the clock, from a list; it stalls (returns nothing) from frame
    `stall_at` on, and ends after the last."""

    def __init__(self, clock: Clock, images, fps: float = 30.0, stall_at: int | None = None):
        self.clock, self.images, self._fps, self.stall_at = clock, list(images), fps, stall_at
        self.index = 0

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def ended(self) -> bool:
        return self.index >= len(self.images)

    def read(self) -> Frame | None:
        if self.ended or (self.stall_at is not None and self.index >= self.stall_at):
            return None
        if self.clock.now_s() + 1e-9 < self.index / self._fps:
            return None
        frame = Frame(self.images[self.index], self.clock.now_s(), self.index)
        self.index += 1
        return frame


class FlatDepth(DepthSource):
    """Tissue everywhere at one depth (mm), or nowhere (NaN)."""

    name = "flat"

    def __init__(self, depth_mm: float = 100.0) -> None:
        self.value = depth_mm

    def depth_mm(self, frame: Frame) -> np.ndarray:
        return np.full(frame.shape, self.value, np.float32)


class FakeValve(SuctionValve):
    """`fail`: no command takes; `fail_close`: it opens, then will not close."""

    def __init__(self, fail: bool = False, fail_close: bool = False) -> None:
        self.fail, self.fail_close, self._open, self.commands = fail, fail_close, False, []

    def set_open(self, is_open: bool) -> None:
        self.commands.append(is_open)
        if self.fail or (self.fail_close and not is_open):
            raise ValveError("no answer from the valve's I/O")
        self._open = is_open

    @property
    def is_open(self) -> bool:
        return self._open


def calibration() -> Calibration:
    """A camera 20 mm below the RCM looking straight down (base z up), 320x240."""
    K = np.array([[F_PX, 0.0, (W - 1) / 2], [0.0, F_PX, (H - 1) / 2], [0.0, 0.0, 1.0]])
    T_base_camera = np.diag([1.0, -1.0, -1.0, 1.0])
    T_base_camera[:3, 3] = (0.0, 0.0, -0.02)
    return Calibration(K, W, H, T_base_camera, baseline_mm=5.0)
