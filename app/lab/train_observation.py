"""`clearfield train observation`: fit core.observation's perceptron on simulated sequences.

The sequences are never the benchmark's: the `cavity` scene (none of the detection scenes),
each at one of its four injection points, with a look drawn from its seed so the model
cannot learn the simulator's one blood and one light: exposure, vignetting, sensor noise,
white balance, the blood's tone from dark venous to bright arterial, many or few stains,
sometimes a static clamp. Seen through sim.scope's moving scope: still, panning, rolling
and zooming, breathing, drifting or repositioned, sometimes with a grasper, a second
suction tool or an irrigator's jet crossing it, sometimes through smoke or lens fog.
Seeds 5000 + 100 * seed + i. One sequence in three starts with a still pool left from
before (the cavity filled to a random low level and settled), and half of those do not
bleed at all. Each frame runs through the default Pipeline with the paper's threshold
evidence (so the data do not depend on the weights being replaced: its flow, the tissue's
motion taken out, instruments found), whose `FrameResult.flow` and the frame give
core.observation.features exactly as Pipeline.step computes them; pixels the pipeline
does not observe (instruments) are left out. The label is *flowing* blood: the truth
where the blood's own image motion exceeds 0.05 px/frame (sim.scope's `flowing`), at the
working resolution. Blood that lies still, as a colour segmenter would find it, is not the
paper's target (Sec. III-A), and the planner's age map assumes it is not detected.
Every blood pixel and a quarter of the others are kept, then at most `max_samples` of
them drawn uniformly (the blood fraction is unchanged). The last sequence of the run is
held out for validation. Full-batch Adam on the cross-entropy in numpy (deterministic for
a seed), then the weights and a JSON record of how they were made. With `colour=False`
the colour features (COLOUR_FEATURES) are not used: their weights are held at zero.
"""

from __future__ import annotations

import dataclasses
import time
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np

from app.io.progress import Progress
from core import Pipeline, PipelineConfig
from core.flow import texture_strength
from core.observation import FEATURE_NAMES, ObservationModel, features, save_model

__all__ = ["COLOUR_FEATURES", "collect", "fit", "train_observation"]

COLOUR_FEATURES = ("red_ratio", "saturation", "brightness")
_SCOPES = ("still", "still", "pan", "roll-zoom", "respiration", "drift", "reposition")
_INJECTIONS = ("top-left", "top-right", "bottom-left", "bottom-right")


def _scene(rng: np.random.Generator):
    """The cavity with a look of its own."""
    from sim.scenes import Instrument, Lighting, get_scene

    lighting = Lighting(exposure=float(rng.uniform(0.45, 1.1)),
                        falloff=float(rng.uniform(0.8, 1.6)),
                        noise_sigma=float(rng.uniform(1.5, 4.0)),
                        white_balance=tuple(float(g) for g in np.exp(rng.normal(0, 0.1, 3))))
    stains = (8, 14) if rng.random() < 0.5 else (3, 6)
    instruments = ()
    if rng.random() < 0.4:
        x0, y0 = rng.uniform(20, 100), rng.uniform(15, 75)
        x1, y1 = x0 + rng.uniform(-40, 40), y0 + rng.uniform(-30, 30)
        instruments = (Instrument(((x0, y0, x1, y1, float(rng.uniform(2.0, 5.0))),)),)
    return dataclasses.replace(get_scene("cavity"), lighting=lighting, stains=stains,
                               instruments=instruments,
                               blood_tone=float(rng.uniform(-1.0, 1.0)))


def _motion(rng: np.random.Generator):
    """What moves: the scope, foreign instruments, haze."""
    from sim.scope import MotionScene

    instruments = tuple(n for n in ("grasper", "suction", "irrigator") if rng.random() < 0.25)
    haze = (None, None, None, "smoke", "fog")[int(rng.integers(5))]
    return MotionScene("training", "cavity", "randomised training sequence",
                       scope=_SCOPES[int(rng.integers(len(_SCOPES)))],
                       instruments=instruments, haze=haze)


MOVING_PX = 0.05  # blood image motion, px/frame at the input size, that counts as flowing


def _still_pool(field, rng: np.random.Generator) -> None:
    """Replace the field's fluid by a settled pool at a low level, bleeding anew into it
    (from when the pool has settled) or, half the time, not at all."""
    from sim.fluid import FluidSim

    terrain = field.terrain_mm
    still = FluidSim(terrain, field.fluid.params)
    level = np.percentile(terrain, rng.uniform(8.0, 20.0))
    still.add_depth(np.clip(level - terrain, 0.0, None))
    still.step(3.0)
    if rng.random() < 0.5:
        for source in field.fluid.sources:
            still.add_source(dataclasses.replace(source, start_s=still.time_s))
    field.fluid = still


def _sequence(seq_seed: int, width: int, height: int, still_pool: bool):
    """The moving scope of one training sequence, and what moves in it."""
    from sim.scope import MovingScope

    rng = np.random.default_rng([seq_seed, 3])
    scene = _scene(rng)
    injection = _INJECTIONS[int(rng.integers(4))]
    scene = dataclasses.replace(scene, injections={injection: scene.injection(injection)})
    motion = _motion(rng)
    scope = MovingScope(motion, seed=seq_seed, width=width, height=height, scene=scene)
    if still_pool:
        _still_pool(scope.field, rng)
    return scope, motion


def collect(seed: int, sequences: int, frames: int, width: int = 640, height: int = 480,
            on_frame=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """(features (n, F), labels bool (n,)) per sequence, as the module docstring says."""
    config = dataclasses.replace(PipelineConfig(), observation="threshold")
    h, w = config.working_shape((height, width))
    out = []
    for i in range(sequences):
        seq_seed = 5000 + 100 * seed + i
        rng = np.random.default_rng([seq_seed, 5])
        scope, _ = _sequence(seq_seed, width, height, still_pool=i % 3 == 1)
        pipeline = Pipeline(config)
        grey_before, xs, ys = None, [], []
        for t in range(frames):
            frame = scope.next_frame()
            result = pipeline.step(frame.image)
            # As Pipeline.step: the colour down to the working size, then grey.
            colour = cv2.resize(frame.image, (w, h), interpolation=cv2.INTER_AREA)
            grey = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
            if result.flow is not None and grey_before is not None:
                feats = features(result.flow, grey, grey_before, colour, texture_strength(grey))
                label = cv2.resize(frame.flowing.astype(np.float32), (w, h),
                                   interpolation=cv2.INTER_AREA) > 0.5
                keep = ~result.hidden & (label | (rng.random(label.shape) < 0.25))
                xs.append(feats[keep])
                ys.append(label[keep])
            grey_before = grey
            if on_frame:
                on_frame(t)
        out.append((np.concatenate(xs), np.concatenate(ys)))
    return out


def _loss(model_arrays, x, y):
    w1, b1, w2, b2 = model_arrays
    hidden = np.tanh(x @ w1 + b1)
    logit = hidden @ w2 + b2
    q = 0.5 * (1.0 + np.tanh(0.5 * logit))
    eps = 1e-7
    loss = -np.mean(y * np.log(q + eps) + (1 - y) * np.log(1 - q + eps))
    return loss, hidden, q


def fit(x: np.ndarray, y: np.ndarray, seed: int, hidden: int = 16, iterations: int = 1500,
        lr: float = 0.02, on_step=None, unused: tuple[str, ...] = ()
        ) -> tuple[ObservationModel, float]:
    """Full-batch Adam on the mean cross-entropy; returns (model, final training loss).
    The features named in `unused` get first-layer weights of zero, held there."""
    x = x.astype(np.float64)
    y = y.astype(np.float64)
    mean, std = x.mean(axis=0), x.std(axis=0) + 1e-6
    xs = (x - mean) / std
    rng = np.random.default_rng([seed, 11])
    f = x.shape[1]
    arrays = [rng.normal(0, 1 / np.sqrt(f), (f, hidden)), np.zeros(hidden),
              rng.normal(0, 1 / np.sqrt(hidden), hidden), np.zeros(())]
    off = [FEATURE_NAMES.index(name) for name in unused]
    arrays[0][off] = 0.0
    pi = float(y.mean())
    arrays[3] = np.array(np.log(pi / (1 - pi)))
    m = [np.zeros_like(a) for a in arrays]
    v = [np.zeros_like(a) for a in arrays]
    loss = np.nan
    for step in range(1, iterations + 1):
        loss, h, q = _loss(arrays, xs, y)
        g_logit = (q - y) / len(y)
        g_w2 = h.T @ g_logit
        g_b2 = g_logit.sum()
        g_h = np.outer(g_logit, arrays[2]) * (1 - h ** 2)
        grads = [xs.T @ g_h, g_h.sum(axis=0), g_w2, np.array(g_b2)]
        grads[0][off] = 0.0
        for k, g in enumerate(grads):
            m[k] = 0.9 * m[k] + 0.1 * g
            v[k] = 0.999 * v[k] + 0.001 * g ** 2
            mh, vh = m[k] / (1 - 0.9 ** step), v[k] / (1 - 0.999 ** step)
            arrays[k] = arrays[k] - lr * mh / (np.sqrt(vh) + 1e-8)
        if on_step:
            on_step(step, float(loss))
    w1, b1, w2, b2 = arrays
    model = ObservationModel(mean=mean.astype(np.float32), std=std.astype(np.float32),
                             w1=w1.astype(np.float32), b1=b1.astype(np.float32),
                             w2=w2.astype(np.float32), b2=float(b2), class_prior=pi)
    return model, float(loss)


def _metrics(model: ObservationModel, x: np.ndarray, y: np.ndarray) -> dict:
    from core.observation import blood_probability

    q = blood_probability(x.astype(np.float32), model).astype(np.float64)
    eps = 1e-7
    loss = -np.mean(y * np.log(q + eps) + (1 - y) * np.log(1 - q + eps))
    pred = q > 0.5
    inter, union = np.sum(pred & y), np.sum(pred | y)
    return {"cross_entropy": round(float(loss), 4),
            "accuracy": round(float(np.mean(pred == y)), 4),
            "iou_q_above_half": round(float(inter / max(union, 1)), 4)}


def train_observation(out: Path, seed: int = 0, sequences: int = 24, frames: int = 45,
                      iterations: int = 1500, hidden: int = 16, width: int = 640,
                      height: int = 480, max_samples: int = 300_000, command: str = "",
                      commit: str = "unknown", colour: bool = True,
                      stream=None) -> dict:
    """Collect the data, fit, write ``out`` (.npz) and its .json; returns the metadata."""
    if sequences < 2:
        raise ValueError(f"--sequences must be at least 2 (one is held out), got {sequences}.")
    if frames < 3:
        raise ValueError(f"--frames must be at least 3, got {frames}.")
    tic = time.perf_counter()
    with Progress("simulate", sequences * frames, stream=stream) as bar:
        data = collect(seed, sequences, frames, width, height, lambda _: bar.advance())
    x = np.concatenate([d[0] for d in data[:-1]])
    y = np.concatenate([d[1] for d in data[:-1]])
    if len(y) > max_samples:
        pick = np.sort(np.random.default_rng([seed, 13]).choice(len(y), max_samples,
                                                                replace=False))
        x, y = x[pick], y[pick]
    sim_s = time.perf_counter() - tic
    with Progress("train observation", iterations, stream=stream, unit="steps") as bar:
        def on_step(step: int, loss: float) -> None:
            bar.label = f"train observation cross-entropy {loss:.4f}"
            bar.advance()

        model, loss = fit(x, y, seed, hidden=hidden, iterations=iterations, on_step=on_step,
                          unused=() if colour else COLOUR_FEATURES)
    meta = {"command": command, "seed": seed, "commit": commit,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "seconds": round(time.perf_counter() - tic, 1), "simulation_seconds": round(sim_s, 1),
            "features": list(FEATURE_NAMES),
            "unused_features": [] if colour else list(COLOUR_FEATURES),
            "hidden": hidden, "iterations": iterations,
            "class_prior": round(model.class_prior, 4), "training_samples": int(len(y)),
            "training_cross_entropy": round(loss, 4),
            "validation": _metrics(model, *data[-1]),
            "data": f"sim cavity scene, randomised look (light, white balance, blood tone, "
                    f"stains, clamp) through sim.scope's moving scope (motion, foreign "
                    f"instruments, smoke, fog), seeds 5000 + 100 * {seed} + "
                    f"0..{sequences - 1} (the last held out), {frames} frames at "
                    f"{width}x{height}, features as the default Pipeline reads them"}
    save_model(model, out, meta)
    return meta
