"""IoU of the detector against ground truth over a stream (the paper's Sec. IV-C protocol)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import cv2
import numpy as np

from core import FrameResult, Pipeline, PipelineConfig, iou
from core.flow import flow_magnitude
from core.hmm import HMMParams, detect

__all__ = ["ALL_METHODS", "METHODS", "detected_mask", "score_stream"]

# What a detection is scored as: "pipeline", ClearField's region B_t (the HMM over time, the
# largest region); "threshold", the paper's baseline, every pixel whose flow magnitude
# exceeds gamma_o, unfiltered (on the flow the pipeline reads: the tissue's own motion taken
# out where motion compensation is on); "evidence", the per-frame evidence the HMM is fed
# (with the learned evidence, q > 0.5; with the threshold evidence, the baseline's gated by
# texture and instruments). The benchmarks score the first two.
METHODS = ("pipeline", "threshold")
ALL_METHODS = METHODS + ("evidence",)


def _at_input(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    return cv2.resize(mask.view(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).view(bool)


def detected_mask(result: FrameResult, method: str,
                  gamma_o: float = HMMParams().gamma_o) -> np.ndarray:
    """The (H, W) bool region a method reports (see METHODS)."""
    if method == "pipeline":
        return result.mask
    if method == "threshold":
        if result.flow is None:  # before the flow has two frames
            return np.zeros_like(result.mask)
        return _at_input(detect(flow_magnitude(result.flow), gamma_o), result.mask.shape)
    if method == "evidence":
        return _at_input(result.detections, result.mask.shape)
    raise ValueError(f"unknown method {method!r}; choose one of {ALL_METHODS}")


def score_stream(frames: Iterable[np.ndarray], truth: Mapping[int, np.ndarray],
                 config: PipelineConfig, methods: Iterable[str] = METHODS,
                 on_frame=None, on_result=None) -> dict[str, dict[int, float]]:
    """Run one pipeline over the frames and score every annotated frame.

    Args:
        frames: uint8 (H, W, 3) BGR frames in time order.
        truth: frame index -> bool (H, W) ground-truth blood mask.
        config: the pipeline configuration.
        methods: which of ALL_METHODS to score (one pipeline run serves them all).
        on_frame: optional callback(index) after each frame, for progress bars.
        on_result: optional callback(index, FrameResult) after each frame, for what else a
            benchmark reads of it (the path's end point).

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
                scores[method][index] = iou(
                    detected_mask(result, method, config.hmm.gamma_o), mask)
        if on_result:
            on_result(index, result)
        if on_frame:
            on_frame(index)
    return scores
