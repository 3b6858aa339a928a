"""The scope's own frame: the black border around the picture, beyond the paper.

A laparoscope's picture is a lit disc or a letterboxed rectangle; around it the sensor sees
black that never moves, whatever the view does. Where the view moves, the tissue beside
that still edge moves against it, and the flow's patches straddling the edge carry the
edge's stillness into the tissue: relative to the tissue's fitted motion that reads as
motion, and the dark, red tissue at the lit field's rim reads as flowing blood (issue 19:
on the 2 Hz da Vinci suturing stills, two thirds of what was flagged lay within 6 working
px of the border). And the filter's state, carried with the tissue, carries blood into the
black, where nothing is ever observed to clear it.

`scope_border` finds the border: pixels darker than `max_value` in every channel, in pieces
that touch the image's edge and are large enough not to be a dark crevice. While the view
moves, the pipeline (core.pipeline) leaves the tissue within `margin_px` of it unobserved
and puts the border's own posterior back at the prior. In a still view the edge's
stillness is the tissue's and nothing changes: the simulator's dim-clamp scene, whose
vignette falls to near black in its corners with blood in them, is a still view. Arrays
are (row, col) on the working grid; colours are uint8 BGR.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["BorderParams", "border_margin", "scope_border"]


@dataclass(frozen=True)
class BorderParams:
    """What counts as the scope's frame. Beyond the paper.

    Attributes:
        enabled: False: nothing is the border (the paper).
        max_value: brightest channel at most this (grey levels): black. The borders of the
            real clips in ../shared/data/real/ lie at 0-18 (13 flat on the da Vinci stills,
            0-18 with MPEG noise on the GI scope's disc); tissue lit enough to be seen keeps
            its red channel above that.
        min_area: a dark piece touching the image's edge counts if it covers at least this
            share of the working grid; a dark crevice or a shadow reaching the edge is smaller.
        margin_px: working px grown around it, a DIS patch (8 px) at the working grid: the
            patches whose flow the still edge pulls towards zero.
    """

    enabled: bool = True
    max_value: int = 24
    min_area: float = 0.01
    margin_px: int = 8

    def __post_init__(self) -> None:
        if not (isinstance(self.max_value, int) and 0 <= self.max_value <= 255):
            raise ValueError(f"max_value must be a grey level 0-255, got {self.max_value!r}")
        if not 0.0 <= self.min_area <= 1.0:
            raise ValueError(f"min_area must lie in [0, 1], got {self.min_area}")
        if not (isinstance(self.margin_px, int) and self.margin_px >= 0):
            raise ValueError(f"margin_px must be a whole number of working pixels >= 0, got "
                             f"{self.margin_px!r}")


def scope_border(colour: np.ndarray, params: BorderParams = BorderParams()) -> np.ndarray:
    """The black frame around the scope's picture.

    Args:
        colour: uint8 (h, w, 3) BGR frame at the working resolution.
        params: what counts as the border.

    Returns:
        bool (h, w), True on the border; all False when disabled or where no dark piece
        large enough touches the image's edge.

    Raises:
        ValueError: if colour is not an (h, w, 3) uint8 image.

    Example:
        >>> frame = np.full((40, 60, 3), (60, 70, 160), np.uint8)  # tissue
        >>> frame[:, :10] = 8  # a letterbox bar on the left
        >>> border = scope_border(frame)
        >>> bool(border[:, :10].all()), bool(border[:, 10:].any())
        (True, False)
    """
    if not isinstance(colour, np.ndarray) or colour.dtype != np.uint8 or colour.ndim != 3 \
            or colour.shape[2] != 3:
        raise ValueError("colour must be an (h, w, 3) uint8 BGR image, got "
                         f"{getattr(colour, 'dtype', type(colour))} {getattr(colour, 'shape', '')}")
    h, w = colour.shape[:2]
    if not params.enabled:
        return np.zeros((h, w), bool)
    brightest = cv2.max(cv2.max(colour[..., 0], colour[..., 1]), colour[..., 2])
    dark = (brightest <= params.max_value).view(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
    if count < 2:
        return np.zeros((h, w), bool)
    at_edge = np.zeros(count, bool)
    for side in (labels[0], labels[-1], labels[:, 0], labels[:, -1]):
        at_edge[np.unique(side)] = True
    keep = at_edge & (stats[:, cv2.CC_STAT_AREA] >= params.min_area * h * w)
    keep[0] = False  # the label of what is not dark
    return cast(NDArray[np.bool_], keep[cast(NDArray[np.int32], labels)])


def border_margin(border: np.ndarray, params: BorderParams = BorderParams()) -> np.ndarray:
    """The tissue within `margin_px` of the border, bool (h, w) (the border itself not).

    Example:
        >>> border = np.zeros((20, 20), bool); border[:, :5] = True
        >>> margin = border_margin(border, BorderParams(margin_px=3))
        >>> bool(margin[:, 5:8].all()), bool(margin[:, :5].any() or margin[:, 8:].any())
        (True, False)
    """
    if not params.margin_px or not border.any():
        return np.zeros(border.shape, bool)
    size = 2 * params.margin_px + 1
    grown: NDArray[np.bool_] = cv2.dilate(
        border.view(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    ).view(bool)
    return cast(NDArray[np.bool_], grown & ~border)
