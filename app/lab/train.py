"""`clearfield train flow`: train the learned flow backend (core.flow_cnn) on the simulator
(and `clearfield train observation`, app.lab.train_observation, beside it).

Triplets come from sim.flowdata, generated on the fly (never the benchmark scenes or
seeds); the loss is the mean end-point error of the 1/8, 1/4 and 1/2 estimates upsampled
to the frame (weights 0.3, 0.5, 1). Adam, a short warm-up, then a cosine decay over the
run. The run is as long as ``--steps`` says, or else as many steps as fit in
``--minutes`` (the learning-rate schedule and the validation then follow the clock, so a
time-budgeted run is not bit-identical from one machine or load to the next);
``--steps N --seed S`` repeats a run exactly. The weights with the lowest validation
error are written with their metadata (command, seed, commit, steps, validation EPE)
beside them as JSON.
"""

from __future__ import annotations

import argparse
import math
import shlex
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from app.io.progress import Progress

__all__ = ["add_parser", "train_flow"]

LEVEL_WEIGHTS = (0.3, 0.5, 1.0)  # 1/8, 1/4, 1/2 estimates


def _commit() -> str:
    root = Path(__file__).resolve().parents[1]
    try:
        done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "core", "sim", "app"],
                               cwd=root, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if done.returncode:
        return "unknown"
    return done.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")


def _batch(gen, size: int):
    import torch

    samples = [gen.sample() for _ in range(size)]
    frames = torch.from_numpy(np.stack([s.frames for s in samples])).float()
    # One triplet in ten starts a stream: its oldest frame repeats the middle one (and a
    # two-frame pair, FlyingChairs', goes in that way).
    repeat = torch.from_numpy(gen.rng.random(size) < 0.1)
    frames[repeat, 0] = frames[repeat, 1]
    flow = torch.from_numpy(np.stack([s.flow for s in samples])).permute(0, 3, 1, 2)
    return frames, flow.contiguous()


def epe(pred, truth) -> float:
    """Mean end-point error (px) of (n, 2, h, w) flows."""
    return float((pred - truth).norm(dim=1).mean())


def train_flow(out: Path, seed: int = 0, minutes: float = 50.0, steps: int | None = None,
               batch: int = 8, height: int = 96, width: int = 128, val_samples: int = 64,
               lr: float = 1e-3, command: str = "", stream=None) -> dict:
    """Train the flow CNN and write its weights to ``out`` (and ``out`` .json).

    Returns:
        The metadata written: steps, seconds, best validation EPE (px) and where.
    """
    import torch

    from core.flow_cnn import forward, init_params, save_weights
    from sim.flowdata import FlowDataGenerator

    if height % 8 or width % 8:
        raise ValueError(f"training frames must be multiples of 8 px, got {height}x{width}.")
    if steps is None and not minutes > 0:
        raise ValueError(f"--minutes must be > 0, got {minutes}.")
    torch.set_num_threads(1)  # the machine's cores are shared; one is plenty for this size
    torch.manual_seed(seed)
    gen = FlowDataGenerator(seed, "train", height, width)
    val_gen = FlowDataGenerator(seed, "validation", height, width, bank=4)
    val = [_batch(val_gen, min(8, val_samples)) for _ in range(math.ceil(val_samples / 8))]
    params = init_params(seed)
    for p in params.values():
        p.requires_grad_(True)
    optimiser = torch.optim.Adam(params.values(), lr=lr)
    budget_s = minutes * 60.0
    tic = last_val = time.perf_counter()
    best = (math.inf, 0, None)
    step, running, val_epe = 0, None, math.nan

    def validate() -> float:
        with torch.no_grad():
            return float(np.mean([epe(forward(params, f, all_levels=False)[-1], g)
                                  for f, g in val]))

    with Progress("train flow", steps or 0, stream=stream, unit="steps") as bar:
        while True:
            elapsed = time.perf_counter() - tic
            frac = step / steps if steps else elapsed / budget_s
            if frac >= 1.0:
                break
            warm_up = min(1.0, (step + 1) / 200)
            scale = warm_up * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
            for group in optimiser.param_groups:
                group["lr"] = lr * scale
            frames, truth = _batch(gen, batch)
            outs = forward(params, frames, all_levels=True)
            losses = [(o - truth).norm(dim=1).mean() for o in outs]
            loss = sum(w * v for w, v in zip(LEVEL_WEIGHTS, losses, strict=True))
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params.values(), 10.0)
            optimiser.step()
            step += 1
            value = float(losses[-1].detach())
            running = value if running is None else 0.98 * running + 0.02 * value
            now = time.perf_counter()
            # Validation every 60 s of a time budget; every 200 steps of a fixed run, so
            # that which weights are kept does not depend on the machine's speed.
            if (now - last_val >= 60.0) if not steps else (step % 200 == 0):
                last_val, val_epe = now, validate()
                if val_epe < best[0]:
                    best = (val_epe, step, {k: v.detach().clone() for k, v in params.items()})
            bar.label = f"train flow EPE {running:.3f} px, validation {val_epe:.3f} px"
            bar.advance()
    val_epe = validate()  # the last weights, too
    if val_epe < best[0] or best[2] is None:
        best = (val_epe, step, {k: v.detach().clone() for k, v in params.items()})
    seconds = time.perf_counter() - tic
    meta = {"command": command, "seed": seed, "commit": _commit(),
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "steps": step, "best_step": best[1], "seconds": round(seconds, 1),
            "validation_epe_px": round(best[0], 4), "batch": batch,
            "frames": [height, width], "validation_samples": val_samples,
            "data": "sim.flowdata.FlowDataGenerator(seed, 'train'), validation stream apart",
            "torch": torch.__version__, "threads": 1}
    save_weights(best[2], out, meta)
    return meta


def _cmd(args: argparse.Namespace) -> int:
    command = "clearfield " + shlex.join(sys.argv[1:]) if sys.argv[1:2] == ["train"] else \
        "clearfield train flow " + shlex.join(
            [f"--seed={args.seed}", f"--minutes={args.minutes}", f"--out={args.out}"])
    meta = train_flow(args.out, seed=args.seed, minutes=args.minutes, steps=args.steps,
                      batch=args.batch, height=args.height, width=args.width,
                      val_samples=args.val_samples, command=command)
    print(f"{meta['steps']} steps in {meta['seconds']:.0f} s; best validation EPE "
          f"{meta['validation_epe_px']:.3f} px (step {meta['best_step']}); weights: {args.out}")
    return 0


def add_parser(commands) -> None:
    """Add `train flow` to the `clearfield` subcommands."""
    from core.flow_cnn import SHIPPED_WEIGHTS

    train = commands.add_parser("train", help="train learned models on the simulator")
    models = train.add_subparsers(dest="train_command", required=True)
    p = models.add_parser("flow", help="the learned optical flow backend (--flow cnn)")
    p.add_argument("--minutes", type=float, default=50.0,
                   help="time budget when --steps is not given (default 50)")
    p.add_argument("--steps", type=int, help="train exactly this many steps (reproducible)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=SHIPPED_WEIGHTS,
                   help=f"weights file (default: the shipped {SHIPPED_WEIGHTS.name})")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--height", type=int, default=96, help="training frame height, px")
    p.add_argument("--width", type=int, default=128, help="training frame width, px")
    p.add_argument("--val-samples", type=int, default=64)
    p.set_defaults(func=_cmd)
    _add_observation(models)


def _cmd_observation(args: argparse.Namespace) -> int:
    from app.lab.train_observation import train_observation

    command = "clearfield " + shlex.join(sys.argv[1:]) if sys.argv[1:2] == ["train"] else \
        "clearfield train observation " + shlex.join(
            [f"--seed={args.seed}", f"--sequences={args.sequences}", f"--frames={args.frames}",
             f"--out={args.out}"] + (["--no-colour"] if args.no_colour else []))
    from app.lab.real_bench import find_clips

    real = find_clips(args.real) if args.real else []
    negatives = [Path(n) for n in args.negative]
    meta = train_observation(args.out, seed=args.seed, sequences=args.sequences,
                             frames=args.frames, iterations=args.iterations,
                             hidden=args.hidden, width=args.width, height=args.height,
                             command=command, commit=_commit(), colour=not args.no_colour,
                             real=real, negatives=negatives, hold_out=args.hold_out)
    val = meta["validation"]
    print(f"{meta['training_samples']} pixels, {meta['iterations']} steps in "
          f"{meta['seconds']:.0f} s; validation cross-entropy {val['cross_entropy']:.4f}, "
          f"accuracy {val['accuracy']:.3f}; weights: {args.out}")
    return 0


def _add_observation(models) -> None:
    from core.observation import SHIPPED_OBSERVATION

    p = models.add_parser("observation", help="the learned observation model "
                          "(PipelineConfig(observation='learned'), --observation learned)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sequences", type=int, default=24,
                   help="simulated sequences, the last held out (default 24)")
    p.add_argument("--frames", type=int, default=45, help="frames a sequence (default 45)")
    p.add_argument("--iterations", type=int, default=1500, help="full-batch Adam steps")
    p.add_argument("--hidden", type=int, default=16, help="hidden units")
    p.add_argument("--width", type=int, default=640, help="simulated frame width, px")
    p.add_argument("--height", type=int, default=480, help="simulated frame height, px")
    p.add_argument("--no-colour", action="store_true",
                   help="leave the colour features out (their weights held at zero)")
    p.add_argument("--real", type=Path, nargs="+", metavar="CLIP|DIR",
                   help="real clips (or folders of them) to learn from too: a simulated bleed "
                        "composited on each, with exact truth")
    p.add_argument("--negative", action="append", default=[], metavar="CLIP",
                   help="a --real clip without flowing blood: every pixel of its frames a "
                        "true negative (repeatable; a file name or path)")
    p.add_argument("--hold-out", metavar="CLIP",
                   help="leave this --real clip (file name) out, to judge on it")
    p.add_argument("--out", type=Path, default=SHIPPED_OBSERVATION,
                   help=f"weights file (default: the shipped {SHIPPED_OBSERVATION.name})")
    p.set_defaults(func=_cmd_observation)
