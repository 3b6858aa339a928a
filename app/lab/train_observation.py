"""`clearfield train observation`: fit core.observation's perceptron on simulated sequences
and, with --real, on real footage.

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
held out for validation. Real clips (`real`, `collect_real`) add a simulated bleed
composited on each with its exact truth and, for those without flowing blood, every pixel of
their frames as a negative, a fixed number of pixels a clip. Full-batch Adam on the
cross-entropy (torch on the CPU, deterministic for a seed on one machine), then the weights
and a JSON record of how they were made. With `colour=False` the colour features
(COLOUR_FEATURES) are not used: their weights are held at zero.
"""

from __future__ import annotations

import dataclasses
import time
import zlib
from collections.abc import Iterable, Sequence
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np

from app.io.progress import Progress
from core import Pipeline, PipelineConfig
from core.flow import texture_strength
from core.observation import FEATURE_NAMES, ObservationModel, features, save_model

__all__ = ["COLOUR_FEATURES", "collect", "collect_real", "fit", "train_observation"]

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


REAL_VARIANTS = (11, 12)  # the composites' bleeds for training: clip_seed + 100 x variant
REAL_SAMPLES = 12_000  # pixels drawn per real clip (a sixth of the simulated ones in all)
NEGATIVE_FRAMES = 400  # frames read of a clip without flowing blood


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


def _pipeline_features(frames: Iterable[tuple[np.ndarray, np.ndarray | None]],
                       rng: np.random.Generator, keep_negative: float,
                       on_frame=None) -> tuple[np.ndarray, np.ndarray]:
    """(features (n, F), labels bool (n,)) of a sequence of (BGR frame, flowing mask or None
    for no blood at all), through the default Pipeline with the threshold evidence, as the
    module docstring says; every blood pixel and `keep_negative` of the others kept."""
    config = dataclasses.replace(PipelineConfig(), observation="threshold")
    pipeline, grey_before, xs, ys = None, None, [], []
    for t, (image, flowing) in enumerate(frames):
        if pipeline is None:
            pipeline = Pipeline(config)
            h, w = config.working_shape(image.shape[:2])
        result = pipeline.step(image)
        # As Pipeline.step: the colour down to the working size, then grey.
        colour = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        grey = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
        if result.flow is not None and grey_before is not None:
            feats = features(result.flow, grey, grey_before, colour, texture_strength(grey))
            label = np.zeros((h, w), bool) if flowing is None else cv2.resize(
                flowing.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.5
            keep = ~result.hidden & (label | (rng.random(label.shape) < keep_negative))
            xs.append(feats[keep])
            ys.append(label[keep])
        grey_before = grey
        if on_frame:
            on_frame(t)
    if not xs:
        return np.zeros((0, len(FEATURE_NAMES)), np.float32), np.zeros(0, bool)
    return np.concatenate(xs), np.concatenate(ys)


def collect(seed: int, sequences: int, frames: int, width: int = 640, height: int = 480,
            on_frame=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """(features (n, F), labels bool (n,)) per sequence, as the module docstring says."""
    out = []
    for i in range(sequences):
        seq_seed = 5000 + 100 * seed + i
        rng = np.random.default_rng([seq_seed, 5])
        scope, _ = _sequence(seq_seed, width, height, still_pool=i % 3 == 1)

        def shown(scope=scope):
            for _ in range(frames):
                frame = scope.next_frame()
                yield frame.image, frame.flowing

        out.append(_pipeline_features(shown(), rng, 0.25, on_frame))
    return out


def collect_real(clips: Sequence[Path], negatives: Sequence[Path] = (), seed: int = 0,
                 samples: int = REAL_SAMPLES, on_clip=None
                 ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{clip file name: (features (n, F), labels bool (n,))} from real footage.

    Each clip gives its composites (app.lab.composite_bench) at the bleeds
    clip_seed + 100 x REAL_VARIANTS, never the benchmark's (variant 0), labelled with their
    exact `flowing` truth; a clip in `negatives` (footage without flowing blood) also gives
    its first NEGATIVE_FRAMES frames, where every pixel is a true negative. Every blood pixel
    and a quarter of the others (a tenth in the negative clips) are kept, then `samples`
    drawn uniformly per clip, so that no clip outweighs the others.
    """
    from app.lab.composite_bench import clip_seed, composite_clip, read_frames
    from sim.composite import CompositeConfig

    negative_names = {Path(n).name for n in negatives}
    out = {}
    for path in clips:
        path = Path(path)
        rng = np.random.default_rng([seed, zlib.crc32(path.name.encode())])
        parts = []
        for variant in REAL_VARIANTS:
            # Carried across cuts as the shipped weights were made (CompositeConfig's
            # end_at_cut); the benchmark's composites end at a cut.
            composite, _ = composite_clip(path, clip_seed(path) + 100 * variant,
                                          config=CompositeConfig(end_at_cut=False))
            parts.append(_pipeline_features(zip(composite.frames, composite.flowing,
                                                strict=True), rng, 0.25))
        if path.name in negative_names:
            frames, _ = read_frames(path, NEGATIVE_FRAMES)
            parts.append(_pipeline_features(((f, None) for f in frames), rng, 0.1))
        x = np.concatenate([p[0] for p in parts])
        y = np.concatenate([p[1] for p in parts])
        if len(y) > samples:
            pick = np.sort(rng.choice(len(y), samples, replace=False))
            x, y = x[pick], y[pick]
        out[path.name] = (x, y)
        if on_clip:
            on_clip(path.name)
    return out


def fit(x: np.ndarray, y: np.ndarray, seed: int, hidden: int = 16, iterations: int = 1500,
        lr: float = 0.02, on_step=None, unused: tuple[str, ...] = ()
        ) -> tuple[ObservationModel, float]:
    """Full-batch Adam on the mean cross-entropy (torch, float32, on the CPU); returns
    (model, final training loss). The features named in `unused` get first-layer weights of
    zero, held there. The same data and seed give the same weights on one machine."""
    import torch

    mean, std = x.mean(axis=0), x.std(axis=0) + 1e-6
    rng = np.random.default_rng([seed, 11])
    f = x.shape[1]
    w1 = rng.normal(0, 1 / np.sqrt(f), (f, hidden))
    off = [FEATURE_NAMES.index(name) for name in unused]
    w1[off] = 0.0
    w2 = rng.normal(0, 1 / np.sqrt(hidden), hidden)
    pi = float(np.mean(y))
    params = [torch.tensor(a, dtype=torch.float32, requires_grad=True)
              for a in (w1, np.zeros(hidden), w2, np.log(pi / (1 - pi)))]
    xs = torch.from_numpy(((x - mean) / std).astype(np.float32))
    ys = torch.from_numpy(np.asarray(y, np.float32))
    optimiser = torch.optim.Adam(params, lr=lr, betas=(0.9, 0.999), eps=1e-8)
    loss = torch.tensor(float("nan"))
    for step in range(1, iterations + 1):
        optimiser.zero_grad()
        logit = torch.tanh(xs @ params[0] + params[1]) @ params[2] + params[3]
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logit, ys)
        loss.backward()
        if off:
            params[0].grad[off] = 0.0
        optimiser.step()
        if on_step:
            on_step(step, loss.item())
    w1, b1, w2, b2 = (p.detach().numpy() for p in params)
    model = ObservationModel(mean=mean.astype(np.float32), std=std.astype(np.float32),
                             w1=w1.astype(np.float32), b1=b1.astype(np.float32),
                             w2=w2.astype(np.float32), b2=float(b2), class_prior=pi)
    return model, loss.item()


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


def assemble(sim: list[tuple[np.ndarray, np.ndarray]],
             real: dict[str, tuple[np.ndarray, np.ndarray]] | None = None, seed: int = 0,
             max_samples: int = 300_000, hold_out: str | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """The training set: every simulated sequence but the last (held out for validation),
    at most `max_samples` of their pixels drawn uniformly, and every real clip's samples but
    those of `hold_out` (a clip's file name)."""
    x = np.concatenate([d[0] for d in sim[:-1]])
    y = np.concatenate([d[1] for d in sim[:-1]])
    if len(y) > max_samples:
        pick = np.sort(np.random.default_rng([seed, 13]).choice(len(y), max_samples,
                                                                replace=False))
        x, y = x[pick], y[pick]
    if real:
        if hold_out is not None and hold_out not in real:
            raise ValueError(f"--hold-out {hold_out!r} is none of the real clips: "
                             f"{', '.join(sorted(real))}")
        kept = [v for name, v in sorted(real.items()) if name != hold_out]
        x = np.concatenate([x] + [v[0] for v in kept])
        y = np.concatenate([y] + [v[1] for v in kept])
    return x, y


def train_observation(out: Path, seed: int = 0, sequences: int = 24, frames: int = 45,
                      iterations: int = 1500, hidden: int = 16, width: int = 640,
                      height: int = 480, max_samples: int = 300_000, command: str = "",
                      commit: str = "unknown", colour: bool = True,
                      real: Sequence[Path] = (), negatives: Sequence[Path] = (),
                      hold_out: str | None = None, stream=None) -> dict:
    """Collect the data, fit, write ``out`` (.npz) and its .json; returns the metadata.

    `real` clips add their composites and `negatives` (a subset of them) their frames
    without flowing blood (collect_real); `hold_out` leaves one of them out by file name.
    """
    if sequences < 2:
        raise ValueError(f"--sequences must be at least 2 (one is held out), got {sequences}.")
    if frames < 3:
        raise ValueError(f"--frames must be at least 3, got {frames}.")
    real = [Path(p) for p in real]
    names = {p.name for p in real}
    stray = sorted(Path(n).name for n in negatives if Path(n).name not in names)
    if stray:
        raise ValueError(f"--negative clips must be among the real clips: {', '.join(stray)}")
    if hold_out is not None and hold_out not in names:
        raise ValueError(f"--hold-out {hold_out!r} is none of the real clips")
    tic = time.perf_counter()
    with Progress("simulate", sequences * frames, stream=stream) as bar:
        data = collect(seed, sequences, frames, width, height, lambda _: bar.advance())
    real_data = {}
    if real:
        with Progress("real clips", len(real), stream=stream, unit="clips") as bar:
            real_data = collect_real([p for p in real if p.name != hold_out], negatives, seed,
                                     on_clip=lambda _: bar.advance())
    x, y = assemble(data, real_data, seed, max_samples)
    sim_s = time.perf_counter() - tic
    with Progress("train observation", iterations, stream=stream, unit="steps") as bar:
        def on_step(step: int, loss: float) -> None:
            bar.label = f"train observation cross-entropy {loss:.4f}"
            bar.advance()

        model, loss = fit(x, y, seed, hidden=hidden, iterations=iterations, on_step=on_step,
                          unused=() if colour else COLOUR_FEATURES)
    negative_names = sorted({Path(n).name for n in negatives} - {hold_out})
    data_note = (f"sim cavity scene, randomised look (light, white balance, blood tone, "
                 f"stains, clamp) through sim.scope's moving scope (motion, foreign "
                 f"instruments, smoke, fog), seeds 5000 + 100 * {seed} + "
                 f"0..{sequences - 1} (the last held out), {frames} frames at "
                 f"{width}x{height}, features as the default Pipeline reads them")
    if real_data:
        data_note += (f"; real footage: {len(real_data)} clips' composites (bleeds "
                      f"clip_seed + 100 x {list(REAL_VARIANTS)}), their frames without "
                      f"flowing blood for {len(negative_names)} of them, {REAL_SAMPLES} pixels "
                      f"a clip")
    meta = {"command": command, "seed": seed, "commit": commit,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "seconds": round(time.perf_counter() - tic, 1), "simulation_seconds": round(sim_s, 1),
            "features": list(FEATURE_NAMES),
            "unused_features": [] if colour else list(COLOUR_FEATURES),
            "hidden": hidden, "iterations": iterations,
            "class_prior": round(model.class_prior, 4), "training_samples": int(len(y)),
            "training_cross_entropy": round(loss, 4),
            "validation": _metrics(model, *data[-1]),
            "real_clips": sorted(real_data), "negative_clips": negative_names,
            "held_out": hold_out,
            "data": data_note}
    save_model(model, out, meta)
    return meta
