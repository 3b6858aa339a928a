"""From image to 3D: pinhole camera, rigid transforms, lifting a suction path, stereo depth.

Conventions:
    Pixels are (row, col) with integer coordinates at pixel centres (col = u, row = v in
    OpenCV's terms). The camera frame is OpenCV's: x right, y down, z forward, and depth
    is the distance along the optical axis (the point's z), not along the ray.
    A transform `T_a_b` is a 4x4 float array that maps coordinates in frame b into frame a.
    Length units are the caller's and are carried through unchanged: lifted points are in
    the depth map's unit (mm in the simulator), stereo depth in the baseline's unit. The
    arm works in metres, so convert (e.g. `1e-3 * points_mm`) before applying a
    `T_base_camera` that is in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["CameraModel", "apply", "invert", "lift_path", "lift_pixels", "make_transform",
           "perturb", "project", "stereo_depth"]

_ORTHO_TOL = 1e-6  # how far R^T R may be from I for R to count as a rotation


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Pinhole intrinsics of an undistorted (or rectified) image.

    Attributes:
        K: float64 (3, 3) read-only intrinsics in pixels, [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
        width: image width in pixels (columns).
        height: image height in pixels (rows).
    """

    K: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K must be a finite 3x3 intrinsics matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"focal lengths fx, fy must be > 0 px, got {K[0, 0]}, {K[1, 1]}")
        if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise ValueError("K must be upper triangular with K[2, 2] = 1 (normalise it)")
        if int(self.width) != self.width or int(self.height) != self.height \
                or self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive integers, got "
                             f"{self.width}x{self.height}")
        K.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> CameraModel:
        """A camera from a 3x3 intrinsics matrix (px) and the image size (px)."""
        return cls(np.asarray(K, dtype=np.float64), width, height)

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width): the shape of an image or depth map from this camera."""
        return self.height, self.width

    def resized(self, width: int, height: int) -> CameraModel:
        """This camera's image resized to width x height (cv2.resize's pixel centres: a
        pixel's centre c maps to (c + 0.5) * scale - 0.5)."""
        sx, sy = width / self.width, height / self.height
        K = np.array(self.K, float)
        K[0, 0], K[0, 1], K[1, 1] = K[0, 0] * sx, K[0, 1] * sx, K[1, 1] * sy
        K[0, 2], K[1, 2] = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
        return CameraModel(K, width, height)


def _check_transform(T: np.ndarray) -> NDArray[np.float64]:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"a transform must be a finite 4x4 array, got shape {T.shape}")
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0)):
        raise ValueError(f"a rigid transform's last row must be [0, 0, 0, 1], got {T[3]}")
    return T


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4x4 rigid transform [[R, t], [0, 1]].

    Args:
        R: (3, 3) rotation matrix (orthonormal, det +1).
        t: (3,) translation, in whatever length unit the frames use.

    Returns:
        float64 (4, 4) transform `T_a_b` with x_a = R x_b + t.

    Raises:
        ValueError: if R is not a rotation or t not a finite 3-vector.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R))
                                                     and np.all(np.isfinite(t))):
        raise ValueError(f"R must be finite (3, 3) and t finite (3,), got {R.shape}, {t.shape}")
    if not np.allclose(R.T @ R, np.eye(3), atol=_ORTHO_TOL) or np.linalg.det(R) < 0:
        raise ValueError("R is not a rotation (R^T R != I or det R < 0)")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: `invert(T_a_b)` is `T_b_a` ([[R^T, -R^T t], [0, 1]])."""
    T = _check_transform(T)
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map points from frame b into frame a with `T_a_b`.

    Args:
        T: (4, 4) rigid transform `T_a_b`.
        points: (N, 3) (or a single (3,)) points in frame b, in the transform's length unit.

    Returns:
        float64 array of the same shape, in frame a.
    """
    T = _check_transform(T)
    p = np.asarray(points, dtype=np.float64)
    if p.shape == (3,):
        return T[:3, :3] @ p + T[:3, 3]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3) or (3,), got shape {p.shape}")
    return p @ T[:3, :3].T + T[:3, 3]


def _rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(axis, np.float64).reshape(3, 1) * angle_rad)
    return R


def _unit(v: np.ndarray | None, rng: np.random.Generator | None, name: str) -> np.ndarray:
    if v is None:
        if rng is None:
            raise ValueError(f"give {name} or an rng to draw it from")
        v = rng.normal(size=3)
    v = np.asarray(v, dtype=np.float64)
    norm = float(np.linalg.norm(v)) if v.shape == (3,) else 0.0
    if not math.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"{name} must be a non-zero finite (3,) vector, got {v}")
    return cast(NDArray[np.float64], v / norm)


def perturb(T: np.ndarray, rotation_deg: float, translation_mm: float,
            rng: np.random.Generator | int | None = None, *, axis: np.ndarray | None = None,
            direction: np.ndarray | None = None, length_unit: str = "mm") -> np.ndarray:
    """A calibration with a deliberate error of exactly the given size, for robustness trials.

    Returns `T @ E` where E turns by `rotation_deg` about `axis` and shifts by
    `translation_mm` along `direction` (both in frame b). So frame b's origin moves by
    exactly `translation_mm` in frame a and its axes turn by exactly `rotation_deg`:
    `|t' - t| = translation_mm` and the angle of `R' R^T` is `rotation_deg`.

    Args:
        T: (4, 4) rigid transform `T_a_b` to spoil.
        rotation_deg: rotation error in degrees, in [0, 180].
        translation_mm: translation error in millimetres, >= 0.
        rng: a Generator or seed to draw `axis` and `direction` (uniform on the sphere)
            when they are not given (not needed for a zero error).
        axis: (3,) rotation axis in frame b (normalised here).
        direction: (3,) translation direction in frame b (normalised here).
        length_unit: the unit of T's translation, "mm" or "m" (an arm-side transform);
            `translation_mm` is converted to it.

    Returns:
        float64 (4, 4) perturbed transform.

    Raises:
        ValueError: for negative magnitudes, an unknown unit, or a missing axis/direction
            with no rng.
    """
    if not (0 <= rotation_deg <= 180 and 0 <= translation_mm < math.inf):
        raise ValueError(f"need 0 <= rotation_deg <= 180 and finite translation_mm >= 0, got "
                         f"{rotation_deg}, {translation_mm}")
    scale = {"mm": 1.0, "m": 1e-3}.get(length_unit)
    if scale is None:
        raise ValueError(f"length_unit must be 'mm' or 'm', got {length_unit!r}")
    T = _check_transform(T)
    gen = None if rng is None else np.random.default_rng(rng)
    R = np.eye(3) if rotation_deg == 0 else _rotation(_unit(axis, gen, "axis"),
                                                        math.radians(rotation_deg))
    t = np.zeros(3) if translation_mm == 0 else \
        scale * translation_mm * _unit(direction, gen, "direction")
    return cast(NDArray[np.float64], T @ make_transform(R, t))


def project(points: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Project camera-frame points to pixel coordinates (row, col), floats.

    Args:
        points: (N, 3) points in the camera frame (any length unit).
        camera: the intrinsics.

    Returns:
        float64 (N, 2) (row, col); NaN for points not in front of the camera (z <= 0).
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {p.shape}")
    z = np.where(p[:, 2] > 0, p[:, 2], np.nan)
    uvw = p @ camera.K.T
    return np.stack([uvw[:, 1] / z, uvw[:, 0] / z], axis=1)


def _check_pixels(pixels_rc: np.ndarray, depth: np.ndarray, camera: CameraModel) -> np.ndarray:
    px = np.asarray(pixels_rc)
    if px.ndim != 2 or px.shape[1] != 2:
        raise ValueError(f"pixels_rc must be (N, 2) (row, col), got shape {px.shape}")
    if not np.issubdtype(px.dtype, np.integer):
        if not (np.all(np.isfinite(px)) and np.all(px == np.round(px))):
            raise ValueError("pixels_rc must hold whole pixel indices (row, col)")
        px = px.astype(np.int64)
    if depth.shape != camera.shape:
        raise ValueError(f"depth is {depth.shape} but the camera's image is {camera.shape}")
    outside = (px[:, 0] < 0) | (px[:, 0] >= camera.height) | (px[:, 1] < 0) \
        | (px[:, 1] >= camera.width)
    if np.any(outside):
        first = int(np.argmax(outside))
        raise ValueError(f"pixel {px[first].tolist()} (entry {first}) lies outside the "
                         f"{camera.height}x{camera.width} image")
    return px.astype(np.int64)


def _back_project(px: np.ndarray, z: np.ndarray, camera: CameraModel) -> np.ndarray:
    K = camera.K
    y = (px[:, 0] - K[1, 2]) / K[1, 1]
    x = (px[:, 1] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x * z, y * z, z], axis=1)  # the ray (x, y, 1) scaled to depth z


def _valid(z: np.ndarray, min_depth: float, max_depth: float) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return cast(NDArray[np.bool_],
                    np.isfinite(z) & (z > 0) & (z >= min_depth) & (z <= max_depth))


def lift_pixels(pixels_rc: np.ndarray, depth: np.ndarray, camera: CameraModel, *,
                min_depth: float = 0.0, max_depth: float = math.inf
                ) -> tuple[np.ndarray, np.ndarray]:
    """Back-project pixel centres to camera-frame points with their depth.

    Args:
        pixels_rc: int (N, 2) pixels (row, col), inside the image.
        depth: float (H, W) depth along the optical axis (NaN where unknown), matching the
            camera's image size.
        camera: the intrinsics.
        min_depth, max_depth: depths outside [min_depth, max_depth] (in the depth map's
            unit) count as invalid, as do NaN, inf and values <= 0.

    Returns:
        points: float64 (M, 3) camera-frame points of the valid pixels, in order, in the
            depth map's length unit.
        kept: bool (N,), True for the entries that gave a point (M = kept.sum()).

    Raises:
        ValueError: for bad shapes or pixels outside the image.
    """
    return lift_path(pixels_rc, depth, camera, min_depth, max_depth, interpolate=False)


def lift_path(pixels_rc: np.ndarray, depth: np.ndarray, camera: CameraModel,
              min_depth: float = 0.0, max_depth: float = math.inf, interpolate: bool = True
              ) -> tuple[np.ndarray, np.ndarray]:
    """Lift an ordered image path to 3D, filling depth holes along it.

    An entry whose depth is invalid (see `lift_pixels`) takes, if `interpolate`, the depth
    linearly interpolated by path index between the nearest valid entries before and after
    it, and is back-projected along its own pixel ray. Nothing is extrapolated: invalid
    entries before the first or after the last valid one are dropped.

    Args:
        pixels_rc: int (N, 2) path pixels (row, col) in order, e.g. `core.planner.plan_path`.
        depth: float (H, W) depth along the optical axis.
        camera: the intrinsics.
        min_depth, max_depth: the valid depth range, in the depth map's unit.
        interpolate: fill interior holes (True) or drop every invalid entry (False).

    Returns:
        points: float64 (M, 3) camera-frame points, in path order, in the depth unit;
            (0, 3) if no entry has a valid depth.
        kept: bool (N,) which path entries survived.
    """
    depth = np.asarray(depth)
    px = _check_pixels(pixels_rc, depth, camera)
    z = depth[px[:, 0], px[:, 1]].astype(np.float64)
    valid = _valid(z, min_depth, max_depth)
    if not np.any(valid):
        return np.zeros((0, 3)), np.zeros(len(px), bool)
    kept = valid
    if interpolate:
        index = np.arange(len(px))
        good = np.flatnonzero(valid)
        inside = (index >= good[0]) & (index <= good[-1])
        z = np.where(valid, z, np.interp(index, good, z[good]))
        kept = inside
    return _back_project(px[kept], z[kept], camera), kept


def stereo_depth(left_bgr: np.ndarray, right_bgr: np.ndarray, camera: CameraModel,
                 baseline: float, num_disparities: int = 64, block_size: int = 5,
                 min_disparity: int = 0, full_dp: bool = False) -> np.ndarray:
    """Depth from a rectified stereo pair with OpenCV's semi-global block matching.

    The right camera sits `baseline` along the left camera's +x axis with the same
    intrinsics and orientation, so a point at depth Z appears f * baseline / Z pixels
    further left in the right image. The paper uses PSMNet (max. disparity 192); SGBM
    is the classical stand-in, with no learned weights.

    Args:
        left_bgr, right_bgr: uint8 (H, W, 3) BGR (or (H, W) grey) rectified images of the
            camera's size.
        camera: the left camera's intrinsics (fx is used).
        baseline: distance between the optical centres, > 0; sets depth's unit.
        num_disparities: disparity search range in pixels, a positive multiple of 16;
            depths below fx * baseline / (min_disparity + num_disparities) cannot be seen.
        block_size: odd matching window size in pixels (>= 1).
        min_disparity: smallest disparity searched, px.
        full_dp: aggregate along all 8 directions (SGBM's HH mode: slower, smoother) rather
            than OpenCV's 3-way approximation.

    Returns:
        float32 (H, W) depth of each left-image pixel, in the unit of `baseline`; NaN where
        unmatched or the disparity is <= 0 (including the left margin of num_disparities
        columns, which the right image cannot see).
    """
    if not baseline > 0 or not math.isfinite(baseline):
        raise ValueError(f"baseline must be a finite length > 0, got {baseline}")
    if num_disparities < 16 or num_disparities % 16:
        raise ValueError(f"num_disparities must be a positive multiple of 16, "
                         f"got {num_disparities}")
    if block_size < 1 or block_size % 2 == 0:
        raise ValueError(f"block_size must be odd and >= 1, got {block_size}")
    images = []
    for name, image in (("left_bgr", left_bgr), ("right_bgr", right_bgr)):
        image = np.asarray(image)
        if image.shape[:2] != camera.shape or image.ndim not in (2, 3) or image.dtype != np.uint8:
            raise ValueError(f"{name} must be uint8 {camera.shape} (x3), got {image.dtype} "
                             f"{image.shape}")
        images.append(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image)
    channels = 1
    # The stubs lack the legacy factory StereoSGBM_create (cv2.StereoSGBM.create's alias).
    matcher: cv2.StereoSGBM = cv2.StereoSGBM_create(  # type: ignore[attr-defined]
        minDisparity=min_disparity, numDisparities=num_disparities, blockSize=block_size,
        P1=8 * channels * block_size**2, P2=32 * channels * block_size**2,
        disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_HH if full_dp else cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disparity_px = matcher.compute(images[0], images[1]).astype(np.float32) / 16.0
    with np.errstate(divide="ignore"):
        depth = np.float32(camera.K[0, 0] * baseline) / disparity_px
    # SGBM marks unmatched pixels with min_disparity - 1.
    depth[~((disparity_px > 0) & (disparity_px >= min_disparity))] = np.nan
    return depth
