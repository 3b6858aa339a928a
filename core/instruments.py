"""Instruments ClearField has no kinematics for, found in the image, beyond the paper.

The paper masks out its own instrument from the robot's kinematics (Sec. III-A); an
assistant's grasper, a second suction tool or an irrigator's water jet cross the view too,
and their motion reads as blood. Metal and water are grey where tissue and blood are red:
`foreign_instruments` marks the pixels whose colour is unsaturated (and bright enough for
the saturation to mean something) or that are specular highlights, grown by a margin, since
the flow of a moving edge smears past it. The caller counts them as unobserved, as it does
its own tool. Arrays are (row, col) on the working grid; colours are uint8 BGR.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["InstrumentParams", "foreign_instruments", "moved_margin", "saturation"]


@dataclass(frozen=True)
class InstrumentParams:
    """What an instrument looks like. Beyond the paper."""

    enabled: bool = True
    max_saturation: float = 0.28  # (max - min) / max of BGR: tissue ~0.5, blood ~0.8, metal < 0.2
    min_value: float = 0.10  # darker than this (of 255), saturation is noise: never grey
    specular_value: float = 0.94  # this bright in every channel: a highlight, whatever the hue
    margin_px: int = 2  # working pixels grown around what is found
    # ... and around where an instrument moved since the last frame: the flow smears a
    # moving edge's motion about half its patch (DIS: 8 px) into the tissue beside it.
    moved_margin_px: int = 4
    min_area_px: int = 6  # smaller grey specks (noise, a glint) are left alone

    def __post_init__(self) -> None:
        for name in ("max_saturation", "min_value", "specular_value"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.margin_px < 0 or self.min_area_px < 0 or self.moved_margin_px < 0:
            raise ValueError(f"margin_px and min_area_px must be >= 0, got {self.margin_px}, "
                             f"{self.min_area_px}")


def saturation(colour: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(saturation, value) of a uint8 BGR image, float32 (h, w) in [0, 1] each (HSV's S, V)."""
    top = cv2.max(cv2.max(colour[..., 0], colour[..., 1]), colour[..., 2]).astype(np.float32)
    bottom = cv2.min(cv2.min(colour[..., 0], colour[..., 1]), colour[..., 2]).astype(np.float32)
    return (top - bottom) / np.maximum(top, 1.0), top * np.float32(1.0 / 255.0)


def foreign_instruments(colour: np.ndarray,
                        params: InstrumentParams = InstrumentParams()) -> np.ndarray:
    """Pixels of instruments (and water, and highlights) seen in a frame.

    Args:
        colour: uint8 (h, w, 3) BGR frame at the working resolution.
        params: what counts as an instrument.

    Returns:
        bool (h, w), True on an instrument or its margin; all False when disabled.

    Raises:
        ValueError: if colour is not an (h, w, 3) uint8 image.

    Example:
        >>> frame = np.zeros((20, 20, 3), np.uint8); frame[:] = (60, 70, 160)  # tissue
        >>> frame[5:15, 5:15] = (150, 150, 150)  # metal
        >>> int(foreign_instruments(frame).sum()) > 100
        True
    """
    if not isinstance(colour, np.ndarray) or colour.dtype != np.uint8 or colour.ndim != 3 \
            or colour.shape[2] != 3:
        raise ValueError("colour must be an (h, w, 3) uint8 BGR image, got "
                         f"{getattr(colour, 'dtype', type(colour))} {getattr(colour, 'shape', '')}")
    if not params.enabled:
        return np.zeros(colour.shape[:2], bool)
    sat, value = saturation(colour)
    bottom = cv2.min(cv2.min(colour[..., 0], colour[..., 1]), colour[..., 2])
    found = ((sat < params.max_saturation) & (value > params.min_value)) \
        | (bottom > params.specular_value * 255)
    found = found.view(np.uint8)
    if params.min_area_px > 1:
        count, labels, stats, _ = cv2.connectedComponentsWithStats(found, connectivity=8)
        small = stats[:, cv2.CC_STAT_AREA] < params.min_area_px
        small[0] = True
        found = (~small[labels]).view(np.uint8) if count > 1 else found
    if params.margin_px:
        size = 2 * params.margin_px + 1
        found = cv2.dilate(found, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    return found.view(bool)


def moved_margin(now: np.ndarray, before: np.ndarray,
                 params: InstrumentParams = InstrumentParams()) -> np.ndarray:
    """The band around where instruments moved between two frames, bool (h, w): pixels
    within `moved_margin_px` of one found in one frame and not the other."""
    if now.shape != before.shape:
        raise ValueError(f"the two instrument maps differ in shape: {now.shape}, {before.shape}")
    moved = (now ^ before).view(np.uint8)
    if not params.moved_margin_px or not moved.any():
        return moved.view(bool)
    size = 2 * params.moved_margin_px + 1
    return cv2.dilate(moved, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
                      ).view(bool)
