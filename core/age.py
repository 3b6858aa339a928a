"""Pixel age map and the start and end points of the suction path (Sec. III-C).

C_t = C_t-1 + B_t counts, per pixel, the frames it has been in the blood region.
The oldest blood is near the source (end point), the newest is downstream (start
point). Both are picked from the region eroded once, so that neither lies on the
edge of the stream.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["AgeParams", "accumulate", "pick_points"]

Pixel = tuple[int, int]  # (row, col)
_KERNEL = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class AgeParams:
    """Start/end point selection parameters."""

    erosions: int = 1  # erosions of B_t before picking points ("the blood region is eroded")

    def __post_init__(self) -> None:
        if self.erosions < 0:
            raise ValueError(f"erosions must be >= 0, got {self.erosions}")


def accumulate(counts: np.ndarray, region: np.ndarray) -> np.ndarray:
    """C_t = C_t-1 + B_t. Returns a new int32 (h, w) array."""
    if counts.shape != region.shape:
        raise ValueError(f"age map {counts.shape} and region {region.shape} differ in shape")
    return cast(NDArray[np.int32], counts + region.astype(np.int32))


def pick_points(counts: np.ndarray, region: np.ndarray,
                params: AgeParams = AgeParams()) -> tuple[Pixel, Pixel] | None:
    """Start (newest) and end (oldest) pixels of the eroded region, Algorithm 1 lines 15-16.

    Ties are broken deterministically, in ways that serve the suction path: among
    the oldest pixels the end point is the middle of the source blob, the one
    deepest inside the oldest pixels themselves (then inside the region); among the
    newest the start point is the one deepest inside the region, the middle of the
    stream's front, and among those equally deep the one farthest from the end
    point, so the path sweeps the whole new stream. Remaining ties go to the first
    pixel in raster order.

    The end point is the blob's own middle, not the oldest pixel deepest in the
    region: the first blob seen is often a patch of 200 working pixels at once, and
    the region is widest downstream of it, so that rule put the end on the blob's
    downstream edge, 5.5-6.9 mm from the simulated source in every paper-mode
    trial (issue 23).

    Args:
        counts: int (h, w) age map C_t.
        region: bool (h, w) blood region B_t.
        params: point selection parameters.

    Returns:
        ((start_row, start_col), (end_row, end_col)), or None for an empty region.
        If the erosion empties a thin region, the points are picked from the region
        itself rather than giving up.
    """
    if counts.shape != region.shape:
        raise ValueError(f"age map {counts.shape} and region {region.shape} differ in shape")
    region = region.astype(np.uint8)
    if not region.any():
        return None
    eroded = cv2.erode(region, _KERNEL, iterations=params.erosions) if params.erosions else region
    if not eroded.any():
        eroded = region
    inside = eroded.astype(bool)
    rows, cols = np.nonzero(inside)  # raster order
    ages = counts[rows, cols]

    depth = cv2.distanceTransform(eroded, cv2.DIST_L2, 3)[rows, cols]

    oldest = np.flatnonzero(ages == ages.max())
    blob = np.zeros_like(eroded)
    blob[rows[oldest], cols[oldest]] = 1
    blob_depth = cv2.distanceTransform(blob, cv2.DIST_L2, 3)[rows[oldest], cols[oldest]]
    middle = oldest[blob_depth == blob_depth.max()]
    e = middle[int(np.argmax(depth[middle]))]
    end = (int(rows[e]), int(cols[e]))

    newest = np.flatnonzero(ages == ages.min())
    deepest = newest[depth[newest] == depth[newest].max()]
    dist2 = (rows[deepest] - end[0]) ** 2 + (cols[deepest] - end[1]) ** 2
    s = deepest[int(np.argmax(dist2))]
    start = (int(rows[s]), int(cols[s]))
    return start, end
