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
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

from core.age import AgeParams, accumulate, pick_points
from core.border import BorderParams, border_margin, scope_border
from core.egomotion import (
    IDENTITY,
    Background,
    MotionParams,
    compose,
    corner_shift,
    fit_background,
    local_residual,
    motion_support,
    residual_flow,
    warp_map,
)
from core.flow import (
    DISParams,
    FlowParams,
    check_flow_params,
    flow_magnitude,
    make_flow,
    texture_strength,
)
from core.flow_base import FlowEstimator
from core.hmm import HMMFilter, HMMParams, detect
from core.instruments import InstrumentParams, foreign_instruments, moved_margin, smear_band
from core.observation import (
    ObservationParams,
    blood_probability,
    features,
    likelihoods,
    load_model,
)
from core.planner import PlannerParams, plan_path, trajectory_ready
from core.region import RegionParams, blood_region, largest_component

__all__ = ["OBSERVATIONS", "FrameResult", "Pipeline", "PipelineConfig"]

OBSERVATIONS = ("threshold", "learned")  # what the HMM observes, PipelineConfig.observation

Pixel = tuple[int, int]  # (row, col)


def _default_flow_params() -> DISParams:
    return DISParams(preset="ultrafast", finest_scale=0, patch_size=8, patch_stride=4)


def _default_hmm() -> HMMParams:
    return HMMParams(gamma_o=0.2)


PRESETS: tuple[str, ...] = ("default", "paper")  # PipelineConfig.preset


@dataclass(frozen=True)
class PipelineConfig:
    """Everything Algorithm 1 needs.

    `PipelineConfig.paper()` is the paper's Sec. IV-A setup. Where the defaults depart from
    it, and what each departure is worth, measured: `python -m bench ablation` and
    docs/algorithm.md. In short: DIS at the working resolution itself, gamma_o 0.2, a
    texture gate, a working grid of a fixed width in pixels (not a fraction of the input),
    the tissue's own motion removed from the flow (core.egomotion), instruments found in
    the image (core.instruments) counted as unobserved, the HMM's evidence from a
    learned observation model (core.observation) in place of the threshold, and, while
    the view moves, the scope's black frame kept from reading as flow (core.border).
    """

    flow: str = "dis"  # flow backend, one of core.flow.FLOW_BACKENDS
    # DIS's ultrafast preset stops at 1/4 of the image it is given (finest_scale 2),
    # so at 160x120 it sees 40x30: too coarse for a stream 5 px wide. None: backend's own.
    flow_params: FlowParams | None = field(default_factory=_default_flow_params)
    # The working grid: `work_width` px wide, the height following the input's aspect, so
    # a 1080p scope and a 640x480 one see the same field on the same grid (and cost the
    # same). With work_width None, `flow_scale` of the input instead (Sec. IV-A: 1/4).
    work_width: int | None = 160
    flow_scale: float | None = None
    # Beyond the paper: pixels whose texture cannot constrain flow (structure-tensor min
    # eigenvalue below this, core.flow.texture_strength) count as unobserved this frame;
    # dark, noisy tissue otherwise reads as motion. 0 = off (the paper). With learned
    # evidence only if ObservationParams.texture_gate: the model reads texture itself.
    min_texture: float = 4e-4
    hmm: HMMParams = field(default_factory=_default_hmm)  # gamma_o 0.2, Sec. IV-A: 0.45
    # The HMM's evidence: "learned", beyond the paper, core.observation's per-pixel
    # P(blood | flow, colour, texture) as soft evidence (its detections are q > 0.5); or
    # "threshold", the paper's z = |flow| > gamma_o with eq. (8)'s two likelihoods.
    observation: str = "learned"
    observation_params: ObservationParams = field(default_factory=ObservationParams)
    motion: MotionParams = field(default_factory=MotionParams)  # beyond the paper
    instruments: InstrumentParams = field(default_factory=InstrumentParams)  # beyond the paper
    border: BorderParams = field(default_factory=BorderParams)  # beyond the paper
    region: RegionParams = field(default_factory=RegionParams)
    age: AgeParams = field(default_factory=AgeParams)
    planner: PlannerParams = field(default_factory=PlannerParams)

    def __post_init__(self) -> None:
        check_flow_params(self.flow, self.flow_params)
        if (self.work_width is None) == (self.flow_scale is None):
            raise ValueError("set exactly one of work_width (px) and flow_scale (a fraction "
                             f"of the input), got {self.work_width} and {self.flow_scale}")
        if self.work_width is not None and not (isinstance(self.work_width, int)
                                                and self.work_width >= 8):
            raise ValueError(f"work_width must be an integer >= 8 px, got {self.work_width!r}")
        if self.flow_scale is not None and not 0.0 < self.flow_scale <= 1.0:
            raise ValueError(f"flow_scale must lie in (0, 1], got {self.flow_scale}")
        if not self.min_texture >= 0.0:
            raise ValueError(f"min_texture must be >= 0, got {self.min_texture}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got "
                             f"{self.observation!r}")

    def working_shape(self, input_shape: tuple[int, int]) -> tuple[int, int]:
        """(h, w) of the working grid for an (H, W) input: work_width wide (never wider
        than the input), or flow_scale of it."""
        big_h, big_w = input_shape
        if self.work_width is not None:
            w = min(self.work_width, big_w)
            return max(1, round(big_h * w / big_w)), w
        scale = self.flow_scale
        if scale is None:
            raise RuntimeError("PipelineConfig sets exactly one of work_width and flow_scale")
        return round(big_h * scale), round(big_w * scale)

    def describe_grid(self) -> str:
        """The working grid in words: "160 px wide" or "x0.25"."""
        return f"{self.work_width} px wide" if self.work_width is not None \
            else f"x{self.flow_scale:g}"

    def with_flow(self, flow: str, params: FlowParams | None = None) -> PipelineConfig:
        """This configuration with another flow backend: `params`, else this one's own
        parameters if the backend is unchanged, else that backend's defaults."""
        if params is None and flow == self.flow:
            params = self.flow_params
        return dataclasses.replace(self, flow=flow, flow_params=params)

    @classmethod
    def paper(cls, flow: str = "dis") -> PipelineConfig:
        """The paper's exact parameters (Sec. IV-A): 1/4 working resolution, gamma_o 0.45,
        the HMM, region and planner defaults, a still scope, no instrument but its own.
        Its CNN flow (Teney & Hebert) is not available offline; `flow` picks the backend
        that stands in for it."""
        return cls(flow=flow, flow_params=None, work_width=None, flow_scale=0.25,
                   min_texture=0.0, hmm=HMMParams(), observation="threshold",
                   motion=MotionParams(enabled=False),
                   instruments=InstrumentParams(enabled=False),
                   border=BorderParams(enabled=False), region=RegionParams(),
                   age=AgeParams(), planner=PlannerParams())

    @classmethod
    def preset(cls, name: str) -> PipelineConfig:
        """A configuration by its name: "default" (ClearField's) or "paper" (Sec. IV-A)."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
        return cls.paper() if name == "paper" else cls()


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
        background: the tissue's motion since the last frame (core.egomotion), or None
            before the flow has two frames.
        hidden: bool (h, w) working pixels unobserved this frame: instruments found in the
            image and the caller's `ignore`, at flow resolution.
        flow: float32 (h, w, 2) the flow the evidence read, relative to the tissue and on
            this frame's grid, or None before the flow has two frames.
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
    background: Background | None = None
    hidden: np.ndarray | None = None
    flow: np.ndarray | None = None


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
        self._hidden_before: np.ndarray | None = None
        self._pending = IDENTITY.copy()  # tissue motion the state has not been carried by
        self._jumped = 0  # unreliable motion fits in a row (MotionParams.forget_after)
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
        work = self.config.working_shape(shape)
        if min(work) < 8:
            raise ValueError(f"a {shape} frame on a working grid {self.config.describe_grid()} "
                             f"gives a {work} working image; it needs at least 8 px a side")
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
                blood there. Instruments found in the image are added to them.

        Returns:
            The frame's FrameResult. Until the flow backend has its l frames, the
            probability map is the prior and nothing is detected.
        """
        self._check_frame(frame, ignore)
        cfg = self.config
        timings: dict[str, float] = {}
        tic = time.perf_counter()
        if self._work_shape is None:
            raise RuntimeError("_check_frame sets the working shape")
        h, w = self._work_shape
        # Down to the working grid first, in colour, then grey: the grey of an area mean
        # is the area mean of the grey, and at 1080p this costs a fifth of the other order.
        colour = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA) \
            if (h, w) != frame.shape[:2] else frame
        self._frames.append(cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY))
        tic = _lap(timings, "resize", tic)

        if self._age is None:
            self._age = np.zeros((h, w), np.int32)
        hidden = foreign_instruments(colour, cfg.instruments)
        if ignore is not None and ignore.any():
            # A working pixel is hidden if any of the input pixels it covers is.
            hidden |= cv2.resize(ignore.view(np.uint8), (w, h), interpolation=cv2.INTER_AREA) > 0
        # The flow spans two frames: an instrument that moved corrupts it at both places,
        # and the flow smears its motion further (core.instruments.moved_margin).
        hidden_now, hidden_before = hidden, self._hidden_before
        self._hidden_before = hidden_now
        if hidden_before is not None:
            hidden = hidden | hidden_before | moved_margin(hidden, hidden_before,
                                                           cfg.instruments)
        tic = _lap(timings, "instruments", tic)
        if len(self._frames) < self._flow.num_frames:
            prob = np.full((h, w), cfg.hmm.p_initial, np.float32)
            return self._result(prob, np.zeros((h, w), bool), None, None, timings,
                                hidden=hidden)

        raw_flow = self._flow.estimate(list(self._frames))
        tic = _lap(timings, "flow", tic)
        texture = None
        if cfg.min_texture > 0 or self._observer is not None:
            texture = texture_strength(self._frames[-1])
        flow, background, observed = self._compensate(raw_flow, texture, hidden)
        border = None
        if background.moving and cfg.border.enabled:
            # The scope's frame stays put as the view moves: beside it the flow is its
            # stillness, which against the tissue's motion reads as flow; the tissue there
            # is unobserved, and the frame itself holds no blood (core.border).
            border = scope_border(colour, cfg.border)
            observed &= ~(border | border_margin(border, cfg.border))
        smeared = self._smeared(raw_flow, background, hidden) if observed.any() else None
        tic = _lap(timings, "motion", tic)
        if self._observer is None:
            z = detect(flow_magnitude(flow), cfg.hmm.gamma_o)
        else:
            if texture is None:
                raise RuntimeError("the texture is computed whenever there is an observer")
            feats = features(flow, self._frames[-1], self._frames[-2], colour, texture)
            q = blood_probability(feats, self._observer)
            still = cfg.observation_params.still_px > 0.0
            evidence = likelihoods(q, self._observer, cfg.observation_params,
                                   flow_magnitude(flow) if still else None, smeared)
            z = q > 0.5
            tic = _lap(timings, "observation", tic)
        if cfg.min_texture > 0 and (self._observer is None
                                    or cfg.observation_params.texture_gate):
            if texture is None:
                raise RuntimeError("the texture is computed whenever min_texture > 0")
            observed &= texture >= cfg.min_texture
        z &= observed
        if smeared is not None:
            z &= ~smeared
        if self._observer is None:
            prob = self._filter.step(z, observed)
        else:
            prob = self._filter.step_soft(*evidence, observed)
        if border is not None and border.any():
            # prob is the filter's state itself (HMMFilter.prob, as step returns it), so the
            # prior carries to the next frame.
            prob[border] = cfg.hmm.p_initial
        tic = _lap(timings, "hmm", tic)
        region = blood_region(prob, cfg.region, hidden)
        tic = _lap(timings, "region", tic)
        if region is None:
            return self._result(prob, z, None, None, timings, background, hidden, flow)
        self._age = accumulate(self._age, region)
        # An instrument across the stream may leave the region in pieces: the path stays
        # in the largest one, off the instrument.
        reachable = largest_component(region & ~hidden, cfg.region.connectivity) \
            if hidden.any() else region
        points = pick_points(self._age, reachable, cfg.age)
        tic = _lap(timings, "age", tic)
        path = plan_path(reachable, *points, cfg.planner) if points \
            else np.zeros((0, 2), np.int64)
        _lap(timings, "plan", tic)
        return self._result(prob, z, region, path, timings, background, hidden, flow)

    def _compensate(self, flow: np.ndarray, texture: np.ndarray | None, hidden: np.ndarray
                    ) -> tuple[np.ndarray, Background, np.ndarray]:
        """The tissue's motion out of the flow, the filter's state carried with the tissue.

        Returns the flow relative to the tissue on this frame's grid, the background, and
        the pixels observed this frame. The flow is defined on last frame's pixels; the
        fit uses those believed clear, textured and not hidden. A fit that is not reliable
        (the view jumped) leaves the state where it was and observes nothing this frame.
        """
        cfg = self.config
        usable = ~hidden
        if self._filter.prob is not None:
            usable &= self._filter.prob < 0.5
        if texture is not None and cfg.min_texture > 0:
            usable &= texture >= cfg.min_texture
        background = fit_background(flow, usable, cfg.motion)
        if not background.reliable:
            self._jumped += 1
            if cfg.motion.forget_after and self._jumped >= cfg.motion.forget_after \
                    and self._filter.prob is not None:
                self._filter.prob[...] = cfg.hmm.p_initial
                if self._age is None:
                    raise RuntimeError("step makes the age map before it compensates")
                self._age[...] = 0
                self._pending = IDENTITY.copy()
            return np.zeros_like(flow), background, np.zeros(hidden.shape, bool)
        self._jumped = 0
        observed = ~hidden
        if not background.moving:
            self._pending = IDENTITY.copy()
            return flow, background, observed
        flow = residual_flow(flow, background)
        if cfg.motion.local_px:
            flow = local_residual(flow, usable, cfg.motion.local_px)
        # The state lags the tissue by the motion not yet carried (under carry_px).
        self._pending = compose(background.M, self._pending)
        if corner_shift(self._pending, hidden.shape) > cfg.motion.carry_px:
            M, self._pending = self._pending, IDENTITY.copy()
            flow = warp_map(flow, background.M, 0.0)
            observed &= warp_map(np.ones(hidden.shape, np.float32), M, 0.0) > 0.999
            if self._filter.prob is not None:
                self._filter.prob = warp_map(self._filter.prob, M, cfg.hmm.p_initial)
            if self._age is None:
                raise RuntimeError("step makes the age map before it compensates")
            self._age = warp_map(self._age, M, 0, nearest=True)
        return flow, background, observed

    def _smeared(self, raw_flow: np.ndarray, background: Background, hidden: np.ndarray
                 ) -> np.ndarray | None:
        """The pixels beside a moving instrument whose flow the picture does not bear out
        (InstrumentParams.smear_px), bool (h, w) on last frame's grid (within carry_px of
        this one's), or None where there are none."""
        params = self.config.instruments
        if not (params.enabled and params.smear_px) or not hidden.any():
            return None
        band = smear_band(hidden, flow_magnitude(residual_flow(raw_flow, background)), params)
        if not band.any():
            return None
        support = motion_support(self._frames[-2], self._frames[-1], raw_flow, background,
                                 hidden)
        smeared = band & (support < params.smear_support)
        return smeared if smeared.any() else None

    def _result(self, prob: np.ndarray, z: np.ndarray, region: np.ndarray | None,
                path: np.ndarray | None, timings: dict[str, float],
                background: Background | None = None, hidden: np.ndarray | None = None,
                flow: np.ndarray | None = None) -> FrameResult:
        if self._work_shape is None or self._input_shape is None or self._age is None:
            raise RuntimeError("step sets the shapes and the age map before a result")
        (h, w), (big_h, big_w) = self._work_shape, self._input_shape
        tic = time.perf_counter()
        if region is None:
            region = np.zeros((h, w), bool)
            mask = np.zeros((big_h, big_w), bool)
        else:
            mask = cv2.resize(region.view(np.uint8), (big_w, big_h),
                              interpolation=cv2.INTER_NEAREST).view(bool)
        _lap(timings, "mask", tic)
        if path is None:
            path = np.zeros((0, 2), np.int64)
        trajectory = self.to_input_pixels(path)
        ready = trajectory_ready(path, self.config.planner)
        start = cast(Pixel, tuple(int(v) for v in trajectory[0])) if len(trajectory) else None
        end = cast(Pixel, tuple(int(v) for v in trajectory[-1])) if len(trajectory) else None
        return FrameResult(probability=prob, detections=z, region=region, mask=mask,
                           age=self._age.copy(), start=start, end=end, trajectory=trajectory,
                           ready=ready, timings_ms=timings, background=background,
                           hidden=hidden, flow=flow)

    def to_input_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """(N, 2) working-resolution (row, col) pixels to the input pixels at their centres
        (int64, clipped to the frame); for paths planned on this pipeline's grid elsewhere."""
        if self._work_shape is None or self._input_shape is None:  # both set by a frame
            raise ValueError("no frame yet: the working resolution is set by the first frame")
        (h, w), (big_h, big_w) = self._work_shape, self._input_shape
        scale = np.array([big_h / h, big_w / w])
        limit = np.array([big_h - 1, big_w - 1])
        out = np.floor((pixels + 0.5) * scale).astype(np.int64)
        return cast(NDArray[np.int64], np.clip(out, 0, limit).reshape(-1, 2))


def _lap(timings: dict[str, float], stage: str, tic: float) -> float:
    toc = time.perf_counter()
    timings[stage] = (toc - tic) * 1e3
    return toc
