"""Detection metrics."""

from __future__ import annotations

import numpy as np

__all__ = ["iou"]


def iou(detected: np.ndarray, truth: np.ndarray) -> float:
    """Intersection over union of two masks, eq. (11): |B and G| / |B or G|.

    Args:
        detected: bool (H, W) detected blood region B_t.
        truth: bool (H, W) ground-truth region G_t, same shape.

    Returns:
        IoU in [0, 1]; two empty masks agree perfectly and score 1.

    Example:
        >>> a = np.zeros((4, 4), bool); a[:2] = True
        >>> b = np.zeros((4, 4), bool); b[1:3] = True
        >>> iou(a, b)
        0.3333333333333333
    """
    detected, truth = np.asarray(detected), np.asarray(truth)
    if detected.shape != truth.shape:
        raise ValueError(f"masks differ in shape: detected {detected.shape}, truth {truth.shape}")
    if detected.dtype != bool or truth.dtype != bool:
        raise ValueError(f"masks must be bool, got {detected.dtype} and {truth.dtype}")
    union = np.count_nonzero(detected | truth)
    if union == 0:
        return 1.0
    return np.count_nonzero(detected & truth) / union
