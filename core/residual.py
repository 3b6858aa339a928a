"""Blood that has stopped flowing: what the closed loop still has to clear (beyond the paper).

The paper's detector sees flowing blood; a pool that has come to rest fades from its
probability map, because nothing moves there any more. The closed loop (after the first
trajectory) needs to know where blood still lies. ClearField remembers where the filter
once confirmed blood (the age map C_t > 0: still stains never flowed, so they are not
in it) and asks, pixel by pixel, whether the view there still differs from the view
before the bleeding began: blood absorbs, so covered tissue is darker and redder.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.region import largest_component

__all__ = ["ResidualParams", "covered_blood", "residual_blood"]


@dataclass(frozen=True)
class ResidualParams:
    """How different from the clean view a remembered pixel must look to count as blood."""

    colour_distance: float = 18.0  # CIE Lab distance (0..~100 per axis, OpenCV's 8-bit scale)
    min_pixels: int = 20  # like gamma_B: smaller leftovers are not worth a trajectory


def covered_blood(age: np.ndarray, frame_bgr: np.ndarray, clean_bgr: np.ndarray,
                  hidden: np.ndarray | None = None,
                  params: ResidualParams = ResidualParams()) -> np.ndarray:
    """Every pixel of remembered blood that still looks covered, in however many pieces.

    Args:
        age: int (h, w) age map C_t (frames each pixel was in the blood region).
        frame_bgr: uint8 (h, w, 3) the current view at the age map's resolution.
        clean_bgr: uint8 (h, w, 3) the view before any blood, same resolution.
        hidden: optional bool (h, w) pixels to leave out (the instrument).
        params: thresholds.

    Returns:
        bool (h, w), specks under 3x3 pixels opened away.
    """
    if frame_bgr.shape != clean_bgr.shape or frame_bgr.shape[:2] != age.shape:
        raise ValueError(f"age {age.shape}, frame {frame_bgr.shape} and clean view "
                         f"{clean_bgr.shape} must share (h, w)")
    lab_now = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2LAB).astype(np.float32)
    lab_clean = cv2.cvtColor(clean_bgr, cv2.COLOR_BGR2LAB).astype(np.float32)
    changed = np.linalg.norm(lab_now - lab_clean, axis=2) > params.colour_distance
    candidate = changed & (age > 0)
    if hidden is not None:
        candidate &= ~hidden
    return cv2.morphologyEx(candidate.astype(np.uint8), cv2.MORPH_OPEN,
                            np.ones((3, 3), np.uint8)).astype(bool)


def residual_blood(age: np.ndarray, frame_bgr: np.ndarray, clean_bgr: np.ndarray,
                   hidden: np.ndarray | None = None,
                   params: ResidualParams = ResidualParams(),
                   covered: np.ndarray | None = None) -> np.ndarray | None:
    """The largest region of remembered blood that still looks covered.

    Args:
        age, frame_bgr, clean_bgr, hidden, params: as covered_blood.
        covered: covered_blood's answer for these, when the caller already has it.

    Returns:
        bool (h, w) region, or None when no region reaches `min_pixels`.
    """
    if covered is None:
        covered = covered_blood(age, frame_bgr, clean_bgr, hidden, params)
    region = largest_component(covered)
    return region if region.sum() >= params.min_pixels else None
