"""Per-pixel hidden Markov filter of blood detections over time (Sec. III-B).

Each pixel p of the working grid, (row, col), carries P(p_t = b | z_1:t), a float in
[0, 1]: the posterior probability that it is blood. `detect` gives the binary detection
z_t = |O_t(p)| > gamma_o (Sec. III-A); `predict` spreads blood with the motion model of
eq. (9), eq. (10) in its exact closed form 1 - prod(1 - P(q_i)); `update` fuses a
detection with the likelihoods of eq. (8); `update_soft` fuses per-pixel likelihoods of
any observation (core.observation), `update` being its special case. Why the closed form,
and the other departures from the paper: docs/algorithm.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import NDArray

__all__ = ["HMMFilter", "HMMParams", "detect", "neighbour_any", "predict", "update",
           "update_soft"]


@dataclass(frozen=True)
class HMMParams:
    """Detection and transition probabilities of the temporal filter, Sec. IV-A defaults."""

    gamma_o: float = 0.45  # detection threshold on |flow|, px/frame at flow resolution, Sec. IV-A
    p_detect_blood: float = 0.95  # P(z = b | p = b), Sec. IV-A
    p_detect_clear: float = 0.2  # P(z = b | p = not b), Sec. IV-A
    p_initial: float = 0.1  # P(p_0 = b), Sec. IV-A
    p_stay: float = 0.98  # P(p_t+1 = b | p_t = b), eq. (3), Sec. IV-A
    p_spread: float = 0.85  # P(p_t+1 = b | p_t = not b, k_t = b), eq. (4), Sec. IV-A
    p_source: float = 0.01  # P(p_t+1 = b | p_t = not b, k_t = not b), eq. (5), Sec. IV-A
    neighbours: int = 4  # |A_p|: 4 (up, down, left, right, Sec. IV-A) or 8

    def __post_init__(self) -> None:
        if not np.isfinite(self.gamma_o) or self.gamma_o < 0:
            raise ValueError(f"gamma_o must be a finite flow magnitude >= 0, got {self.gamma_o}")
        for name in ("p_detect_blood", "p_detect_clear", "p_initial", "p_stay", "p_spread",
                     "p_source"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} is a probability and must lie in [0, 1], got {value}")
        if self.neighbours not in (4, 8):
            raise ValueError(f"neighbours must be 4 or 8, got {self.neighbours}")


def detect(magnitude: np.ndarray, gamma_o: float) -> np.ndarray:
    """Binary blood detections z_t from flow magnitude, Sec. III-A.

    Args:
        magnitude: float (h, w) optical-flow magnitude in px/frame.
        gamma_o: threshold; strictly greater counts as a detection.

    Returns:
        bool (h, w), True where z_t = b.
    """
    magnitude = np.asarray(magnitude)
    if magnitude.ndim != 2:
        raise ValueError(f"flow magnitude must be 2-D (h, w), got shape {magnitude.shape}")
    # NaN compares False: an undefined flow is no detection.
    return magnitude > gamma_o


def neighbour_any(prob: np.ndarray, neighbours: int = 4) -> np.ndarray:
    """P(k_t = b): probability that at least one neighbour is blood, eq. (10) in closed form.

    Pixels outside the image are taken as not blood.

    Args:
        prob: float (h, w) posterior probabilities in [0, 1].
        neighbours: 4 or 8.

    Returns:
        float32 (h, w) in [0, 1].
    """
    clear = np.pad(1.0 - prob.astype(np.float32, copy=False), 1, constant_values=1.0)
    h, w = prob.shape
    offsets: tuple[tuple[int, int], ...] = ((0, 1), (2, 1), (1, 0), (1, 2))
    if neighbours == 8:
        offsets += ((0, 0), (0, 2), (2, 0), (2, 2))
    all_clear = np.ones((h, w), np.float32)
    for dr, dc in offsets:
        all_clear *= clear[dr:dr + h, dc:dc + w]
    return 1.0 - all_clear


def predict(prob: np.ndarray, params: HMMParams) -> np.ndarray:
    """Predict step, eq. (9) with pixel independence: P(p_t+1 = b | z_1:t).

    Args:
        prob: float32 (h, w) posterior P(p_t = b | z_1:t) in [0, 1].
        params: filter parameters.

    Returns:
        float32 (h, w) prior for the next frame, in [0, 1].
    """
    k = neighbour_any(prob, params.neighbours)
    from_clear = params.p_spread * k + params.p_source * (1.0 - k)
    out = params.p_stay * prob + from_clear * (1.0 - prob)
    return cast(NDArray[np.float32],
                np.clip(out, 0.0, 1.0, out=out).astype(np.float32, copy=False))


def update(prior: np.ndarray, z: np.ndarray, params: HMMParams) -> np.ndarray:
    """Update step, eq. (8): Bayes' rule with the detection likelihoods.

    Args:
        prior: float32 (h, w) predicted P(p_t = b | z_1:t-1).
        z: bool (h, w) detections z_t.
        params: filter parameters.

    Returns:
        float32 (h, w) posterior P(p_t = b | z_1:t) in [0, 1].
    """
    like_blood = np.where(z, params.p_detect_blood, 1.0 - params.p_detect_blood)
    like_clear = np.where(z, params.p_detect_clear, 1.0 - params.p_detect_clear)
    return update_soft(prior, like_blood, like_clear)


def update_soft(prior: np.ndarray, like_blood: np.ndarray, like_clear: np.ndarray
                ) -> np.ndarray:
    """Update step with soft evidence: eq. (8) with per-pixel likelihoods.

    With like_blood = P(z | b) and like_clear = P(z | not b) of a binary detection this is
    `update` exactly. Only their ratio matters, so any common factor (e.g. P(o), as in
    core.observation.likelihoods) may be left in.

    Args:
        prior: float32 (h, w) predicted P(p_t = b | o_1:t-1) in [0, 1].
        like_blood: float (h, w) P(o_t | p_t = b), >= 0 (a scalar broadcasts).
        like_clear: float (h, w) P(o_t | p_t = not b), >= 0.

    Returns:
        float32 (h, w) posterior P(p_t = b | o_1:t) in [0, 1].

    Example:
        >>> float(update_soft(np.full((1, 1), 0.5, np.float32), 3.0, 1.0)[0, 0])
        0.75
    """
    num = like_blood * prior
    den = num + like_clear * (1.0 - prior)
    # den == 0 only when both likelihoods of this observation vanish for this
    # prior (a degenerate model, e.g. P(z=b|b) = 1 and a prior of 0 with z = not b):
    # the observation carries no usable information, so the prior stands.
    safe = den > 0
    post = np.where(safe, num / np.where(safe, den, 1.0), prior)
    return np.clip(post, 0.0, 1.0).astype(np.float32)


class HMMFilter:
    """Stateful twin of `predict` and `update`: one probability map over a stream.

    The state is `prob`, the posterior of the last frame (None before the first).
    """

    def __init__(self, params: HMMParams = HMMParams()) -> None:
        self.params = params
        self.prob: np.ndarray | None = None

    def reset(self) -> None:
        self.prob = None

    def step(self, z: np.ndarray, observed: np.ndarray | None = None) -> np.ndarray:
        """Fuse one frame of detections; returns the new float32 (h, w) posterior, the
        filter's own state `prob` (not a copy).

        Args:
            z: bool (h, w) detections.
            observed: optional bool (h, w); where False the pixel was hidden this frame
                (an instrument over it) and keeps its last posterior unchanged. Neither
                a detection nor the spreading model touches it: predicting without
                observing would let the spread model fill a still instrument's
                silhouette with blood within a second.

        Before the first frame the posterior is P_0 = P(p_0 = b) everywhere (Algorithm 1,
        line 1), and every frame, the first included, predicts from the last posterior.
        Raises ValueError when the detections change shape mid-stream.
        """
        z = np.asarray(z, dtype=bool)
        last = self._start(z.shape, "detections")
        return self._fuse(update(predict(last, self.params), z, self.params), observed, last)

    def step_soft(self, like_blood: np.ndarray, like_clear: np.ndarray,
                  observed: np.ndarray | None = None) -> np.ndarray:
        """`step` with soft evidence (`update_soft`): float (h, w) likelihoods
        P(o_t | b) and P(o_t | not b) in place of detections; `observed` as in `step`."""
        like_blood, like_clear = np.asarray(like_blood), np.asarray(like_clear)
        if like_blood.shape != like_clear.shape:
            raise ValueError(f"the two likelihood maps differ in shape: {like_blood.shape} "
                             f"and {like_clear.shape}")
        if not (np.all(like_blood >= 0) and np.all(like_clear >= 0)):
            raise ValueError("likelihoods must be finite and >= 0")
        last = self._start(like_blood.shape, "likelihoods")
        post = update_soft(predict(last, self.params), like_blood, like_clear)
        return self._fuse(post, observed, last)

    def _start(self, shape: tuple[int, ...], what: str) -> np.ndarray:
        if len(shape) != 2:
            raise ValueError(f"{what} must be a 2-D (h, w) map, got shape {shape}")
        if self.prob is None:
            self.prob = np.full(shape, self.params.p_initial, np.float32)
        elif self.prob.shape != shape:
            raise ValueError(f"{what} changed shape from {self.prob.shape} to {shape}; "
                             "call reset() before a stream of another size")
        return self.prob

    def _fuse(self, post: np.ndarray, observed: np.ndarray | None, last: np.ndarray
              ) -> np.ndarray:
        self.prob = post if observed is None else np.where(observed, post, last)
        return self.prob
