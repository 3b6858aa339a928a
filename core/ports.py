"""The world behind small interfaces: what the autonomy loop (core.autonomy) reads and drives.

A world is a frame source, a depth source, an arm, a suction valve, a clock and a
calibration. The simulator (`sim.world`) is one world; a video file or a camera with no arm
is another (advisory); a dVRK over ROS is a third. Nothing here does I/O: implementations
live outside `core`, except the two that are pure (`StereoDepth`, the clocks).

Frames: `T_base_camera` maps camera coordinates (x right, y down, z forward along the
optical axis) into the arm's base frame (the RCM); the arm's frame is in metres, image
depth in millimetres along the optical axis.
"""

from __future__ import annotations

import abc
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from core.arm import Arm as Arm
from core.arm import ArmState as ArmState
from core.arm import OperatingState as OperatingState
from core.geometry import CameraModel, apply, invert, stereo_depth

__all__ = ["Arm", "ArmState", "Calibration", "Clock", "DepthSource", "Frame", "FrameSource",
           "NoValve", "OperatingState", "SteppingClock", "StereoDepth", "SuctionValve",
           "ValveError", "WallClock", "smooth_depth"]


# -- frames ---------------------------------------------------------------------------------
class Frame:
    """One timestamped picture from the (left) camera, optionally with its stereo partner.

    Args:
        image: uint8 (H, W, 3) BGR, the left eye of a rectified pair (or the only camera).
        time_s: when it was exposed, on the loop's clock.
        index: its number in the source, from 0.
        right: uint8 (H, W, 3) BGR right eye, or a function that returns it (a simulator
            renders the right eye only when something asks for depth), or None (mono).
    """

    __slots__ = ("image", "time_s", "index", "_right")

    def __init__(self, image: np.ndarray, time_s: float, index: int,
                 right: np.ndarray | Callable[[], np.ndarray] | None = None) -> None:
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"a frame is uint8 (H, W, 3) BGR, got {image.dtype} {image.shape}")
        self.image, self.time_s, self.index, self._right = image, float(time_s), int(index), right

    @property
    def has_right(self) -> bool:
        return self._right is not None

    @property
    def right(self) -> np.ndarray | None:
        """The right eye (rendered on first use where the source renders it), or None."""
        if callable(self._right):
            self._right = np.asarray(self._right())
        return self._right

    @property
    def right_if_rendered(self) -> np.ndarray | None:
        """The right eye if it is at hand (given, or rendered already), without rendering
        it: for a recording, which must not add a render to the loop's tick."""
        return None if callable(self._right) else self._right

    @property
    def shape(self) -> tuple[int, int]:
        return self.image.shape[:2]


class FrameSource(abc.ABC):
    """Timestamped frames: a camera, a video file, the simulator's endoscope."""

    @abc.abstractmethod
    def read(self) -> Frame | None:
        """The newest frame not yet returned, or None when none is new (not yet time, or
        the source stalled). Never blocks."""

    @property
    def ended(self) -> bool:
        """True once a finite source (a file) has delivered its last frame."""
        return False

    @property
    def fps(self) -> float | None:
        """The nominal frame rate, when the source knows it."""
        return None

    def close(self) -> None:  # noqa: B027 - optional
        """Release the device or file."""


# -- depth ----------------------------------------------------------------------------------
class DepthSource(abc.ABC):
    """Depth of a frame's pixels, for lifting image paths into 3D.

    Attributes:
        name: what the records call it.
        smooth_px: the scale on which its depth is noisy, px: the loop smooths on it
            (`smooth_depth`) after masking out the instruments (0: exact).
    """

    name: str = "depth"
    smooth_px: float = 0.0

    @abc.abstractmethod
    def depth_mm(self, frame: Frame) -> np.ndarray:
        """float32 (H, W) depth along the optical axis, mm; NaN where unknown.

        Raises:
            ValueError: when the frame lacks what this source needs (a right eye).
        """


def smooth_depth(depth_mm: np.ndarray, sigma_px: float = 4.0,
                 fill: np.ndarray | None = None) -> np.ndarray:
    """Smooth a depth map (in inverse depth, as disparity is) and fill chosen holes.

    Unknown pixels stay unknown unless `fill` marks them: those are filled from the known
    pixels around them (e.g. where an instrument hid the tissue). Smoothing is a
    normalised Gaussian over the known pixels, so holes do not bleed into their borders.

    Args:
        depth_mm: float (H, W) depth, NaN (or <= 0) where unknown.
        sigma_px: the Gaussian's standard deviation, px (0: fill only).
        fill: optional bool (H, W) holes to fill.

    Returns:
        float32 (H, W) depth, NaN where unknown and not filled.
    """
    depth_mm = np.asarray(depth_mm, np.float32)
    valid = np.isfinite(depth_mm) & (depth_mm > 0)
    if not valid.any():
        return np.full(depth_mm.shape, np.nan, np.float32)
    inverse = np.where(valid, 1.0 / np.where(valid, depth_mm, 1.0), 0.0).astype(np.float32)
    known = valid.copy()
    if fill is not None:
        holes = np.asarray(fill, bool) & ~valid
        weight = valid.astype(np.float32)
        sigma = 2.0
        while holes.any() and sigma <= 2 * max(depth_mm.shape):  # wider until all filled
            support = cv2.GaussianBlur(weight, (0, 0), sigma)
            reach = holes & (support > 1e-3)
            estimate = cv2.GaussianBlur(inverse * weight, (0, 0), sigma)
            inverse[reach] = estimate[reach] / support[reach]
            known |= reach
            holes &= ~reach
            sigma *= 2.0
    if sigma_px > 0:
        weight = known.astype(np.float32)
        support = cv2.GaussianBlur(weight, (0, 0), sigma_px)
        blurred = cv2.GaussianBlur(inverse * weight, (0, 0), sigma_px)
        inverse = np.where(known, blurred / np.maximum(support, 1e-12), 0.0)
    with np.errstate(divide="ignore"):
        out = np.where(known, 1.0 / inverse, np.nan)
    return out.astype(np.float32)


class StereoDepth(DepthSource):
    """Depth from the frame's rectified stereo pair (OpenCV SGBM, core.geometry.stereo_depth).

    The disparity search is set from the depth range the workspace can hold, so SGBM's
    blind left margin is as narrow as it can be.

    Args:
        camera: the left camera's intrinsics.
        baseline_mm: distance between the optical centres, mm.
        min_depth_mm, max_depth_mm: the depths the scene can have, mm.
        block_size: SGBM's matching window, px (odd).
        smooth_px: the scale on which the loop smooths it (SGBM's depth is noisy).
        work_size: (width, height) to match at, the pair resized to it first and the depth
            map resized back (the paper's PSMNet matched 1920x1080 pairs at 640x480, Sec.
            V-B); None: the camera's own size.

    Returns raw SGBM depth: NaN where unmatched, and in the left margin that the right
    camera cannot see.
    """

    name = "stereo"

    def __init__(self, camera: CameraModel, baseline_mm: float, min_depth_mm: float = 20.0,
                 max_depth_mm: float = 200.0, block_size: int = 9,
                 smooth_px: float = 8.0, work_size: tuple[int, int] | None = None) -> None:
        if not (math.isfinite(baseline_mm) and baseline_mm > 0):
            raise ValueError(f"baseline_mm must be a finite length > 0, got {baseline_mm}")
        if not 0 < min_depth_mm < max_depth_mm:
            raise ValueError(f"need 0 < min_depth_mm < max_depth_mm, got {min_depth_mm}, "
                             f"{max_depth_mm}")
        self.camera, self.baseline_mm, self.block_size = camera, baseline_mm, block_size
        self.min_depth_mm, self.max_depth_mm, self.smooth_px = min_depth_mm, max_depth_mm, smooth_px
        self.matcher_camera = camera
        if work_size is not None and tuple(work_size) != (camera.width, camera.height):
            width, height = (int(v) for v in work_size)
            if width < 16 or height < 16 or width > camera.width or height > camera.height:
                raise ValueError(f"work_size must be at least 16x16 px and at most the "
                                 f"camera's {camera.width}x{camera.height}, got {work_size}")
            self.matcher_camera = camera.resized(width, height)
        fb = self.matcher_camera.K[0, 0] * baseline_mm
        self.min_disparity = max(0, int(math.floor(fb / max_depth_mm)) - 1)
        span = math.ceil(fb / min_depth_mm) + 1 - self.min_disparity
        self.num_disparities = max(16, 16 * math.ceil(span / 16))

    def depth_mm(self, frame: Frame) -> np.ndarray:
        right = frame.right
        if right is None:
            raise ValueError("stereo depth needs the right eye: this frame source is mono "
                             "(give a right camera or video, or use another depth source)")
        left, work = frame.image, self.matcher_camera
        if work is not self.camera:
            size = (work.width, work.height)
            left = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
            right = cv2.resize(right, size, interpolation=cv2.INTER_AREA)
        depth = stereo_depth(left, right, work, self.baseline_mm,
                             num_disparities=self.num_disparities, block_size=self.block_size,
                             min_disparity=self.min_disparity, full_dp=True)
        if work is not self.camera:  # nearest: no depth between a surface and a NaN
            depth = cv2.resize(depth, (self.camera.width, self.camera.height),
                               interpolation=cv2.INTER_NEAREST)
        depth[~((depth >= self.min_depth_mm) & (depth <= self.max_depth_mm))] = np.nan
        return depth


# -- suction --------------------------------------------------------------------------------
class ValveError(RuntimeError):
    """The suction valve did not take the command."""


class SuctionValve(abc.ABC):
    """The suction tool's valve: suction only flows while it is open."""

    @abc.abstractmethod
    def set_open(self, is_open: bool) -> None:
        """Command the valve. Raises ValveError if the command did not take."""

    @property
    @abc.abstractmethod
    def is_open(self) -> bool: ...


class NoValve(SuctionValve):
    """A world without a valve to command (advisory, or a tool whose suction is manual)."""

    def __init__(self) -> None:
        self._open = False

    def set_open(self, is_open: bool) -> None:
        self._open = bool(is_open)

    @property
    def is_open(self) -> bool:
        return self._open


# -- time -----------------------------------------------------------------------------------
class Clock(abc.ABC):
    """The loop's time. `realtime` clocks run on their own; a late tick is then a fault."""

    realtime: bool = False

    @abc.abstractmethod
    def now_s(self) -> float: ...


class WallClock(Clock):
    """Monotonic wall time, s since the clock was made."""

    realtime = True

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now_s(self) -> float:
        return time.monotonic() - self._t0


class SteppingClock(Clock):
    """Simulated time that moves only when stepped."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_s = float(start_s)

    def now_s(self) -> float:
        return self._now_s

    def advance(self, dt_s: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be a positive period in seconds, got {dt_s}")
        self._now_s += dt_s


# -- calibration ----------------------------------------------------------------------------
# Plausibility bounds of a calibration (`Calibration` refuses what lies outside, saying why):
# they catch a file written in the wrong unit, which would otherwise be taken as it is.
MAX_IMAGE_PX = 16384  # an image side, px
MAX_WORKSPACE_SIDE_M = 1.0  # a side of the workspace box: an abdomen is well under 1 m
MAX_REACH_M = 3.0  # the camera, and the box's corners, from the arm's base (the RCM)
BASELINE_RANGE_MM = (1.0, 20.0)  # stereo endoscopes; the da Vinci's is about 4-5.5 mm


@dataclass(frozen=True, eq=False)
class Calibration:
    """What ties the camera to the arm: intrinsics, the camera's pose, the workspace.

    Attributes:
        K: (3, 3) intrinsics of the (left) camera, px.
        width_px, height_px: the image size K belongs to, 1..MAX_IMAGE_PX px.
        T_base_camera: (4, 4) camera pose in the arm's base frame, metres (the camera
            within MAX_REACH_M of the base); None when no arm is registered (advisory use).
        workspace_min_m, workspace_max_m: the box commands must stay in, base frame, m
            (each side at most MAX_WORKSPACE_SIDE_M, its corners within MAX_REACH_M).
        baseline_mm: the stereo baseline, mm, within BASELINE_RANGE_MM (None: mono).

    Raises:
        ValueError: naming the field, its value and why it cannot be right (a length
            1000 times too large "looks like millimetres").
    """

    K: np.ndarray
    width_px: int
    height_px: int
    T_base_camera: np.ndarray | None = None
    workspace_min_m: tuple[float, float, float] = (-0.07, -0.07, -0.19)
    workspace_max_m: tuple[float, float, float] = (0.07, 0.07, -0.06)
    baseline_mm: float | None = None

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            object.__setattr__(self, name, _image_side(name, getattr(self, name)))
        K = _finite_array("K", self.K, (3, 3))
        if not K[0, 0] > 0 or not K[1, 1] > 0:
            raise ValueError(f"K must be a finite (3, 3) intrinsics matrix with positive "
                             f"focal lengths, got {K.tolist()}")
        object.__setattr__(self, "K", K)
        if self.T_base_camera is not None:
            T = _finite_array("T_base_camera_m", self.T_base_camera, (4, 4))
            invert(T)  # checks it is a rigid transform
            reach = float(np.linalg.norm(T[:3, 3]))
            if reach > MAX_REACH_M:
                raise ValueError(f"T_base_camera_m puts the camera {reach:g} m from the arm's "
                                 f"base, more than {MAX_REACH_M:g} m"
                                 + _unit_hint(reach / 1000.0 <= MAX_REACH_M, "millimetres"))
            object.__setattr__(self, "T_base_camera", T)
        low = _finite_array("workspace_min_m", self.workspace_min_m, (3,))
        high = _finite_array("workspace_max_m", self.workspace_max_m, (3,))
        if not np.all(low < high):
            raise ValueError(f"workspace_min_m {low.tolist()} must lie below workspace_max_m "
                             f"{high.tolist()}")
        side = float((high - low).max())
        if side > MAX_WORKSPACE_SIDE_M:
            raise ValueError(f"the workspace box (workspace_min_m..workspace_max_m) "
                             f"{low.tolist()}..{high.tolist()} has a side of "
                             f"{side:g} m, more than {MAX_WORKSPACE_SIDE_M:g} m"
                             + _unit_hint(side / 1000.0 <= MAX_WORKSPACE_SIDE_M, "millimetres"))
        far = float(np.abs(np.concatenate([low, high])).max())
        if far > MAX_REACH_M:
            raise ValueError(f"the workspace box (workspace_min_m..workspace_max_m) "
                             f"{low.tolist()}..{high.tolist()} reaches "
                             f"{far:g} m from the arm's base, more than {MAX_REACH_M:g} m"
                             + _unit_hint(far / 1000.0 <= MAX_REACH_M, "millimetres"))
        object.__setattr__(self, "workspace_min_m", tuple(map(float, low)))
        object.__setattr__(self, "workspace_max_m", tuple(map(float, high)))
        if self.baseline_mm is not None:
            baseline = float(_finite_array("baseline_mm", self.baseline_mm, ()))
            lo, hi = BASELINE_RANGE_MM
            if not lo <= baseline <= hi:
                raise ValueError(
                    f"baseline_mm {self.baseline_mm!r} is not a stereo endoscope's baseline "
                    f"({lo:g}-{hi:g} mm; the da Vinci's is about 4-5.5 mm)"
                    + _unit_hint(lo <= baseline * 1000.0 <= hi, "metres"))
            object.__setattr__(self, "baseline_mm", baseline)

    @property
    def camera(self) -> CameraModel:
        return CameraModel.from_matrix(self.K, self.width_px, self.height_px)

    @property
    def T_camera_base(self) -> np.ndarray:
        if self.T_base_camera is None:
            raise ValueError("no camera-to-arm registration (T_base_camera) in this calibration")
        return invert(self.T_base_camera)

    def depth_range_mm(self) -> tuple[float, float]:
        """The nearest and farthest depth of the workspace box's corners from the camera, mm
        (a stereo matcher's search range)."""
        corners = np.array([[x, y, z] for x in (self.workspace_min_m[0], self.workspace_max_m[0])
                            for y in (self.workspace_min_m[1], self.workspace_max_m[1])
                            for z in (self.workspace_min_m[2], self.workspace_max_m[2])])
        z_mm = 1000.0 * apply(self.T_camera_base, corners)[:, 2]
        return max(1.0, float(z_mm.min())), float(z_mm.max())

    def scaled(self, width_px: int, height_px: int) -> Calibration:
        """The same calibration for the image resized to width_px x height_px."""
        sx, sy = width_px / self.width_px, height_px / self.height_px
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        return Calibration(K, width_px, height_px, self.T_base_camera, self.workspace_min_m,
                           self.workspace_max_m, self.baseline_mm)

    @classmethod
    def nominal(cls, width_px: int, height_px: int) -> Calibration:
        """A plain guess for a camera nobody calibrated: a ~53 deg horizontal field of view,
        centred, no registration (enough to draw and to advise; nothing is lifted to 3D)."""
        f = float(width_px)
        K = np.array([[f, 0.0, (width_px - 1) / 2], [0.0, f, (height_px - 1) / 2],
                      [0.0, 0.0, 1.0]])
        return cls(K, width_px, height_px)

    def to_dict(self) -> dict[str, Any]:
        return {"K": self.K.tolist(), "width_px": self.width_px, "height_px": self.height_px,
                "T_base_camera_m": None if self.T_base_camera is None
                else self.T_base_camera.tolist(),
                "workspace_min_m": list(self.workspace_min_m),
                "workspace_max_m": list(self.workspace_max_m), "baseline_mm": self.baseline_mm}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Calibration:
        known = {"K", "width_px", "height_px", "T_base_camera_m", "workspace_min_m",
                 "workspace_max_m", "baseline_mm"}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown calibration fields {sorted(unknown)}; known: "
                             f"{sorted(known)}")
        missing = {"K", "width_px", "height_px"} - set(data)
        if missing:
            raise ValueError(f"the calibration lacks {sorted(missing)}")
        defaults = cls.__dataclass_fields__
        return cls(K=data["K"], width_px=data["width_px"], height_px=data["height_px"],
                   T_base_camera=data.get("T_base_camera_m"),
                   workspace_min_m=data.get("workspace_min_m",
                                            defaults["workspace_min_m"].default),
                   workspace_max_m=data.get("workspace_max_m",
                                            defaults["workspace_max_m"].default),
                   baseline_mm=data.get("baseline_mm"))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a calibration JSON file (see `to_dict` for its fields, units in their names).

        Raises:
            ValueError: naming the file, when it is missing, not JSON or not a calibration.
        """
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ValueError(f"{path}: no such calibration file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise ValueError(f"{path}: not a readable JSON calibration ({error})") from None
        except RecursionError:
            raise ValueError(f"{path}: not a calibration (JSON nested too deeply)") from None
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a calibration is a JSON object")
        try:
            return cls.from_dict(data)
        except (TypeError, ValueError, ArithmeticError) as error:
            raise ValueError(f"{path}: {error}") from None


def _image_side(name: str, value: object) -> int:
    """An image side in px: a positive integer up to MAX_IMAGE_PX (640.0 counts as 640)."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        side = int(value)
    elif isinstance(value, (float, np.floating)) and math.isfinite(value) \
            and float(value).is_integer():
        side = int(value)
    else:
        raise ValueError(f"{name} must be a whole number of pixels, got {value!r}")
    if not 1 <= side <= MAX_IMAGE_PX:
        raise ValueError(f"{name} {value!r} is not an image size: it must be 1..{MAX_IMAGE_PX} px")
    return side


def _finite_array(name: str, value: object, shape: tuple[int, ...]) -> NDArray[np.float64]:
    """value as a float64 array of this shape, every number finite."""
    try:
        if isinstance(value, (bool, str)):
            raise TypeError
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        what = "a number" if shape == () else "numbers"
        raise ValueError(f"{name} must be {what}, got {value!r}") from None
    if array.shape != shape:
        what = "a number" if shape == () else f"a {shape} array of numbers"
        raise ValueError(f"{name} must be {what}, got {value!r}")
    if not np.all(np.isfinite(array)):
        what = "a finite number" if shape == () else "finite numbers"
        raise ValueError(f"{name} must be {what}, got {array.tolist()}")
    return array


def _unit_hint(fits: bool, unit: str) -> str:
    """': it looks like <unit>' when the value, read in that unit, would be plausible."""
    if not fits:
        return ""
    meant = "millimetres" if unit == "metres" else "metres"
    return f": it looks like {unit} (the name says {meant})"
