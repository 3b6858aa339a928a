"""Algorithm 1: blood-flow detection and suction trajectory generation, frame by frame.

flow -> detection -> HMM filter -> largest region -> age map -> start/end -> path.
The probability map, detections, age map and region live at the flow's working
resolution (Sec. IV-A); masks and pixels handed out are in input pixels.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np

from core.age import AgeParams, accumulate, pick_points
from core.flow import (
    DISParams,
    FlowEstimator,
    FlowParams,
    check_flow_params,
    flow_magnitude,
    make_flow,
    texture_strength,
)
from core.hmm import HMMFilter, HMMParams, detect
from core.observation import (
    ObservationParams,
    blood_probability,
    features,
    likelihoods,
    load_model,
)
from core.planner import PlannerParams, plan_path, trajectory_ready
from core.region import RegionParams, blood_region

__all__ = ["OBSERVATIONS", "FrameResult", "Pipeline", "PipelineConfig"]

OBSERVATIONS = ("threshold", "learned")  # what the HMM observes, PipelineConfig.observation

Pixel = tuple[int, int]  # (row, col)


def _default_flow_params() -> DISParams:
    return DISParams(preset="ultrafast", finest_scale=0, patch_size=8, patch_stride=4)


def _default_hmm() -> HMMParams:
    return HMMParams(gamma_o=0.2)


@dataclass(frozen=True)
class PipelineConfig:
    """Everything Algorithm 1 needs.

    `PipelineConfig.paper()` is the paper's Sec. IV-A setup. The defaults depart from
    it in three places, each measured on the procedural clips (`python -m bench ablation`:
    sim.clips seed 5, mean IoU over 4 scenes x 61 frames at 640x480, DIS at 1/4):
        paper settings (gamma_o 0.45, DIS preset, no texture gate) ........ 0.041
        + DIS at the working resolution itself (finest_scale 0, stride 4) . 0.262
        + gamma_o 0.2 (px/frame at 1/4 resolution) ........................ 0.365
        + texture gate min_texture 4e-4 ................................... 0.582
    The working resolution stays the paper's 1/4: at 1/2 the planner alone costs more
    than the 10 ms a frame that 100 frames/s allows, for no better IoU.
    """

    flow: str = "dis"  # flow backend, one of core.flow.FLOW_BACKENDS
    # DIS's ultrafast preset stops at 1/4 of the image it is given (finest_scale 2),
    # so at 160x120 it sees 40x30: too coarse for a stream 5 px wide. None: backend's own.
    flow_params: FlowParams | None = field(default_factory=_default_flow_params)
    flow_scale: float = 0.25  # working resolution / input resolution, Sec. IV-A: 1/4
    # Beyond the paper: pixels whose texture cannot constrain flow (structure-tensor min
    # eigenvalue below this, core.flow.texture_strength) count as unobserved this frame;
    # dark, noisy tissue otherwise reads as motion. 0 = off (the paper). With learned
    # evidence only if ObservationParams.texture_gate: the model reads texture itself.
    min_texture: float = 4e-4
    hmm: HMMParams = field(default_factory=_default_hmm)  # gamma_o 0.2, Sec. IV-A: 0.45
    # The HMM's evidence: "threshold", the paper's z = |flow| > gamma_o with eq. (8)'s two
    # likelihoods; or "learned", beyond the paper, core.observation's per-pixel
    # P(blood | flow, colour, texture) as soft evidence (its detections are q > 0.5).
    observation: str = "threshold"
    observation_params: ObservationParams = field(default_factory=ObservationParams)
    region: RegionParams = field(default_factory=RegionParams)
    age: AgeParams = field(default_factory=AgeParams)
    planner: PlannerParams = field(default_factory=PlannerParams)

    def __post_init__(self) -> None:
        check_flow_params(self.flow, self.flow_params)
        if not 0.0 < self.flow_scale <= 1.0:
            raise ValueError(f"flow_scale must lie in (0, 1], got {self.flow_scale}")
        if not self.min_texture >= 0.0:
            raise ValueError(f"min_texture must be >= 0, got {self.min_texture}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got "
                             f"{self.observation!r}")

    def with_flow(self, flow: str, params: FlowParams | None = None) -> PipelineConfig:
        """This configuration with another flow backend: `params`, else this one's own
        parameters if the backend is unchanged, else that backend's defaults."""
        if params is None and flow == self.flow:
            params = self.flow_params
        return dataclasses.replace(self, flow=flow, flow_params=params)

    @classmethod
    def paper(cls, flow: str = "dis") -> PipelineConfig:
        """The paper's exact parameters (Sec. IV-A): 1/4 working resolution, gamma_o 0.45,
        the HMM, region and planner defaults. Its CNN flow (Teney & Hebert) is not
        available offline; `flow` picks the backend that stands in for it."""
        return cls(flow=flow, flow_params=None, flow_scale=0.25, min_texture=0.0,
                   hmm=HMMParams(), region=RegionParams(), age=AgeParams(),
                   planner=PlannerParams())


@dataclass(frozen=True)
class FrameResult:
    """What one frame of Algorithm 1 produced.

    Attributes:
        probability: float32 (h, w) posterior P(p_t = b) at flow resolution, in [0, 1].
        detections: bool (h, w) z_t at flow resolution (the threshold-only baseline); with
            learned evidence, q > 0.5.
        region: bool (h, w) blood region B_t at flow resolution (all False when rejected).
        mask: bool (H, W) B_t at input resolution.
        age: int32 (h, w) age map C_t at flow resolution.
        start: (row, col) input pixel of the start point s_t, or None.
        end: (row, col) input pixel of the end point e_t, or None.
        trajectory: int64 (N, 2) (row, col) input pixels from start to end; (0, 2) if none.
        ready: whether the trajectory is long enough to execute (> gamma_T moves).
        timings_ms: wall time of each stage of this step, milliseconds.
    """

    probability: np.ndarray
    detections: np.ndarray
    region: np.ndarray
    mask: np.ndarray
    age: np.ndarray
    start: Pixel | None
    end: Pixel | None
    trajectory: np.ndarray
    ready: bool
    timings_ms: dict[str, float]


class Pipeline:
    """Algorithm 1 over a stream of frames; `step` once per frame, `reset` to start over.

    The pipeline keeps running after a trajectory is ready and keeps proposing:
    Algorithm 1's `break` belongs to the caller.

    Example:
        >>> pipeline = Pipeline()
        >>> result = pipeline.step(np.zeros((480, 640, 3), np.uint8))
        >>> result.mask.shape, result.ready
        ((480, 640), False)
    """

    def __init__(self, config: PipelineConfig = PipelineConfig()) -> None:
        self.config = config
        self._flow: FlowEstimator = make_flow(config.flow, config.flow_params)
        self._filter = HMMFilter(config.hmm)
        self._observer = load_model(config.observation_params.weights) \
            if config.observation == "learned" else None
        self.reset()

    def reset(self) -> None:
        """Forget the stream: frames, probability map and age map."""
        self._frames: deque[np.ndarray] = deque(maxlen=self._flow.num_frames)
        self._filter.reset()
        self._age: np.ndarray | None = None
        self._input_shape: tuple[int, int] | None = None
        self._work_shape: tuple[int, int] | None = None

    @property
    def working_shape(self) -> tuple[int, int] | None:
        """(h, w) of the flow resolution, once the first frame has set it."""
        return self._work_shape

    def _check_frame(self, frame: np.ndarray, ignore: np.ndarray | None) -> None:
        if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 \
                or frame.shape[2] != 3:
            desc = f"{frame.dtype} {frame.shape}" if isinstance(frame, np.ndarray) else type(frame)
            raise ValueError(f"frame must be an (H, W, 3) uint8 BGR image, got {desc}")
        shape = frame.shape[:2]
        if self._input_shape is not None and shape != self._input_shape:
            raise ValueError(f"frame size changed from {self._input_shape} to {shape} mid-stream; "
                             "call reset() before a stream of another size")
        work = (round(shape[0] * self.config.flow_scale), round(shape[1] * self.config.flow_scale))
        if min(work) < 8:
            raise ValueError(f"a {shape} frame at flow_scale {self.config.flow_scale} gives a "
                             f"{work} working image; it needs at least 8 px a side")
        if ignore is not None and (ignore.shape != shape or ignore.dtype != bool):
            raise ValueError(f"ignore must be a bool {shape} mask like the frame, got "
                             f"{ignore.dtype} {ignore.shape}")
        self._input_shape, self._work_shape = shape, work

    def step(self, frame: np.ndarray, ignore: np.ndarray | None = None) -> FrameResult:
        """Process one frame.

        Args:
            frame: uint8 (H, W, 3) BGR image; every frame of a stream the same size.
            ignore: optional bool (H, W) pixels to ignore this frame (a moving instrument,
                Sec. III-A). They get no detection: the filter treats them as unobserved
                and they keep their last probability, neither confirming nor clearing
                blood there.

        Returns:
            The frame's FrameResult. Until the flow backend has its l frames, the
            probability map is the prior and nothing is detected.
        """
        self._check_frame(frame, ignore)
        cfg, timings = self.config, {}
        tic = time.perf_counter()
        h, w = self._work_shape
        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        small = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA) if (h, w) != gray.shape \
            else gray
        self._frames.append(small)
        tic = _lap(timings, "resize", tic)

        if self._age is None:
            self._age = np.zeros((h, w), np.int32)
        if len(self._frames) < self._flow.num_frames:
            prob = np.full((h, w), cfg.hmm.p_initial, np.float32)
            return self._result(prob, np.zeros((h, w), bool), None, None, timings)

        flow = self._flow.estimate(list(self._frames))
        tic = _lap(timings, "flow", tic)
        texture = None
        if cfg.min_texture > 0 or self._observer is not None:
            texture = texture_strength(self._frames[-1])
        if self._observer is None:
            z = detect(flow_magnitude(flow), cfg.hmm.gamma_o)
        else:
            colour = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA) \
                if (h, w) != gray.shape else frame
            feats = features(flow, self._frames[-1], self._frames[-2], colour, texture)
            q = blood_probability(feats, self._observer)
            evidence = likelihoods(q, self._observer, cfg.observation_params)
            z = q > 0.5
            tic = _lap(timings, "observation", tic)
        observed = None
        if cfg.min_texture > 0 and (self._observer is None
                                    or cfg.observation_params.texture_gate):
            observed = texture >= cfg.min_texture
        if ignore is not None and ignore.any():
            # A working pixel is hidden if any of the input pixels it covers is.
            hidden = cv2.resize(ignore.astype(np.uint8) * 255, (w, h),
                                interpolation=cv2.INTER_AREA) > 0
            observed = ~hidden if observed is None else observed & ~hidden
        if observed is not None:
            z &= observed
        if self._observer is None:
            prob = self._filter.step(z, observed)
        else:
            prob = self._filter.step_soft(*evidence, observed)
        tic = _lap(timings, "hmm", tic)
        region = blood_region(prob, cfg.region)
        tic = _lap(timings, "region", tic)
        if region is None:
            return self._result(prob, z, None, None, timings)
        self._age = accumulate(self._age, region)
        points = pick_points(self._age, region, cfg.age)
        tic = _lap(timings, "age", tic)
        path = plan_path(region, *points, cfg.planner) if points else np.zeros((0, 2), np.int64)
        _lap(timings, "plan", tic)
        return self._result(prob, z, region, path, timings)

    def _result(self, prob: np.ndarray, z: np.ndarray, region: np.ndarray | None,
                path: np.ndarray | None, timings: dict[str, float]) -> FrameResult:
        (h, w), (big_h, big_w) = self._work_shape, self._input_shape
        if region is None:
            region = np.zeros((h, w), bool)
            mask = np.zeros((big_h, big_w), bool)
        else:
            mask = cv2.resize(region.view(np.uint8), (big_w, big_h),
                              interpolation=cv2.INTER_NEAREST).view(bool)
        if path is None:
            path = np.zeros((0, 2), np.int64)
        trajectory = self.to_input_pixels(path)
        ready = trajectory_ready(path, self.config.planner)
        start = tuple(int(v) for v in trajectory[0]) if len(trajectory) else None
        end = tuple(int(v) for v in trajectory[-1]) if len(trajectory) else None
        return FrameResult(probability=prob, detections=z, region=region, mask=mask,
                           age=self._age.copy(), start=start, end=end, trajectory=trajectory,
                           ready=ready, timings_ms=timings)

    def to_input_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """(N, 2) working-resolution (row, col) pixels to the input pixels at their centres
        (int64, clipped to the frame); for paths planned on this pipeline's grid elsewhere."""
        if self._work_shape is None:
            raise ValueError("no frame yet: the working resolution is set by the first frame")
        (h, w), (big_h, big_w) = self._work_shape, self._input_shape
        scale = np.array([big_h / h, big_w / w])
        limit = np.array([big_h - 1, big_w - 1])
        out = np.floor((pixels + 0.5) * scale).astype(np.int64)
        return np.clip(out, 0, limit).reshape(-1, 2)


def _lap(timings: dict[str, float], stage: str, tic: float) -> float:
    toc = time.perf_counter()
    timings[stage] = (toc - tic) * 1e3
    return toc
