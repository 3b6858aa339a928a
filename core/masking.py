"""Masking the moving instrument out of detection (Sec. III-A).

A suction tool moving through the view is motion that is not blood. The paper masks it
with tool segmentation; ClearField, which knows the arm's kinematics and the camera's
calibration, projects the tool's shaft into the image and widens it by a margin, as a
real system would (the renderer's ground-truth tool mask only measures how well this works).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["project_points", "shaft_silhouette"]


def project_points(points_camera: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of (N, 3) camera-frame points (z forward) to (N, 2) (row, col) px."""
    points_camera = np.asarray(points_camera, float).reshape(-1, 3)
    z = points_camera[:, 2]
    if np.any(z <= 0):
        raise ValueError("points behind the camera cannot be projected; clip them first")
    col = K[0, 0] * points_camera[:, 0] / z + K[0, 2]
    row = K[1, 1] * points_camera[:, 1] / z + K[1, 2]
    return np.stack([row, col], axis=1)


def shaft_silhouette(start_camera: np.ndarray, end_camera: np.ndarray, radius: float,
                     K: np.ndarray, shape: tuple[int, int], margin_px: float = 6.0,
                     near: float | None = None) -> np.ndarray:
    """Image mask of a straight cylindrical shaft, widened by a margin.

    Args:
        start_camera, end_camera: (3,) the shaft's ends in the camera frame (any length unit).
        radius: the shaft's radius, same unit.
        K: 3x3 intrinsics.
        shape: (H, W) of the image.
        margin_px: widening on each side, pixels (calibration and tracking error).
        near: the part of the shaft closer than this along z is clipped away (default:
            a tenth of the farther end's depth).

    Returns:
        bool (H, W), True where the shaft may be.
    """
    a, b = np.asarray(start_camera, float), np.asarray(end_camera, float)
    near = 0.1 * max(a[2], b[2]) if near is None else near
    mask = np.zeros(shape, np.uint8)
    if a[2] < near and b[2] < near:
        return mask.astype(bool)
    # Clip the segment to z >= near (the part in front of the camera).
    if a[2] < near or b[2] < near:
        t = (near - a[2]) / (b[2] - a[2])
        cut = a + t * (b - a)
        a, b = (cut, b) if a[2] < near else (a, cut)
    # Draw it in pieces so that the width follows the depth (nearer is wider).
    pieces = 8
    ts = np.linspace(0.0, 1.0, pieces + 1)
    points = a[None, :] + ts[:, None] * (b - a)[None, :]
    pixels = project_points(points, K)
    for k in range(pieces):
        z = 0.5 * (points[k, 2] + points[k + 1, 2])
        half_px = radius * K[0, 0] / z + margin_px
        p0 = np.round(pixels[k, ::-1] * 16).astype(np.int64)
        p1 = np.round(pixels[k + 1, ::-1] * 16).astype(np.int64)
        big = 1 << 28  # keep far-off points within cv2's range; the line is clipped anyway
        p0, p1 = np.clip(p0, -big, big), np.clip(p1, -big, big)
        cv2.line(mask, tuple(int(v) for v in p0), tuple(int(v) for v in p1), 1,
                 max(1, int(round(2 * half_px))), cv2.LINE_8, shift=4)
    return mask.astype(bool)
