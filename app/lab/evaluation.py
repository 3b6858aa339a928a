"""IoU of the detector against ground truth over a stream (the paper's Sec. IV-C protocol)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import cv2
import numpy as np

from core import FrameResult, Pipeline, PipelineConfig, iou

__all__ = ["METHODS", "detected_mask", "score_stream"]

METHODS = ("pipeline", "threshold")


def detected_mask(result: FrameResult, method: str) -> np.ndarray:
    """The (H, W) bool region a method reports: the pipeline's B_t, or for the paper's
    baseline every pixel whose flow magnitude exceeds gamma_o, unfiltered."""
    if method == "pipeline":
        return result.mask
    if method == "threshold":
        h, w = result.mask.shape
        return cv2.resize(result.detections.view(np.uint8), (w, h),
                          interpolation=cv2.INTER_NEAREST).view(bool)
    raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")


def score_stream(frames: Iterable[np.ndarray], truth: Mapping[int, np.ndarray],
                 config: PipelineConfig, methods: Iterable[str] = METHODS,
                 on_frame=None) -> dict[str, dict[int, float]]:
    """Run one pipeline over the frames and score every annotated frame.

    Args:
        frames: uint8 (H, W, 3) BGR frames in time order.
        truth: frame index -> bool (H, W) ground-truth blood mask.
        config: the pipeline configuration.
        methods: which of METHODS to score (one pipeline run serves both).
        on_frame: optional callback(index) after each frame, for progress bars.

    Returns:
        method -> {frame index: IoU}. Raises ValueError if a truth mask's shape differs
        from the frames'.
    """
    methods = tuple(methods)
    pipeline = Pipeline(config)
    scores: dict[str, dict[int, float]] = {m: {} for m in methods}
    for index, frame in enumerate(frames):
        result = pipeline.step(frame)
        if index in truth:
            mask = truth[index]
            if mask.shape != frame.shape[:2]:
                raise ValueError(f"truth for frame {index} is {mask.shape[1]}x{mask.shape[0]} "
                                 f"but the frames are {frame.shape[1]}x{frame.shape[0]}")
            for method in methods:
                scores[method][index] = iou(detected_mask(result, method), mask)
        if on_frame:
            on_frame(index)
    return scores
