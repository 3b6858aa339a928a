"""The one interface every optical-flow backend implements (core.flow names them and
makes them; core.flow_cnn is the learned one). Kept apart so that the backends import it
and core.flow imports the backends, one way."""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import ClassVar

import numpy as np

__all__ = ["MIN_SIDE_PX", "FlowEstimator", "FlowField"]

FlowField = np.ndarray  # float32 (h, w, 2): (dx, dy) px per frame, frames[-2] -> frames[-1]

MIN_SIDE_PX = 8  # smallest image side (px) any backend accepts


class FlowEstimator(abc.ABC):
    """Estimates dense optical flow from the last ``num_frames`` frames.

    Attributes:
        name: Backend name as accepted by :func:`make_flow`.
        num_frames: How many consecutive frames :meth:`estimate` reads (``l`` in
            the paper); the flow is always that from ``frames[-2]`` to ``frames[-1]``.
    """

    name: ClassVar[str]
    num_frames: ClassVar[int] = 2

    @abc.abstractmethod
    def estimate(self, frames: Sequence[np.ndarray]) -> np.ndarray:
        """Estimate the flow from ``frames[-2]`` to ``frames[-1]``.

        Args:
            frames: Exactly ``num_frames`` grayscale ``uint8`` images of one shape
                ``(h, w)``, oldest first, each side at least 8 px.

        Returns:
            C-contiguous ``float32`` array ``(h, w, 2)``: (dx, dy) in pixels per frame.

        Raises:
            ValueError: If the frames do not meet the above.
        """

    def _check(self, frames: Sequence[np.ndarray], min_side: int = MIN_SIDE_PX) -> list[np.ndarray]:
        """Validate ``frames``; return them as C-contiguous arrays (no copy if already so)."""
        n = self.num_frames
        if isinstance(frames, np.ndarray) and frames.ndim < 3:
            raise ValueError(f"{self.name}: pass a sequence of {n} frames, not one array.")
        if len(frames) != n:
            raise ValueError(f"{self.name}: expected exactly {n} frames, got {len(frames)}; "
                             f"pass the last {n} frames, oldest first.")
        for i, f in enumerate(frames):
            if not isinstance(f, np.ndarray):
                problem = f"is a {type(f).__name__}, not a numpy array"
            elif f.ndim != 2:
                problem = (f"has shape {f.shape}, not (h, w); convert colour frames with "
                           "cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)")
            elif f.dtype != np.uint8:
                problem = (f"has dtype {f.dtype}, not uint8; convert it with "
                           "np.clip(frame, 0, 255).astype(np.uint8)")
            elif f.shape != frames[0].shape:
                problem = f"has shape {f.shape} but frame 0 has {frames[0].shape}"
            elif min(f.shape) < min_side:
                problem = f"of shape {f.shape} is too small: sides must be at least {min_side} px"
            else:
                continue
            raise ValueError(f"{self.name}: frame {i} {problem}.")
        return [np.ascontiguousarray(f) for f in frames]
