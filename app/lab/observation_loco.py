"""The observation model trained with real footage, judged leave-one-clip-out.

`clearfield train observation --real ...` learns from real clips too: a simulated bleed
composited on each (exact truth) and, for clips without flowing blood, every pixel of their
frames as a true negative (app.lab.train_observation.collect_real). A figure on a clip the
model learned from says little; `run_leave_one_clip_out` collects the data once, then for
each clip fits a model on the simulator and every other clip, and scores it on the clip it
never saw: the composite's IoU (the benchmark's bleed, variant 0, which training never
uses) and, on a clip without flowing blood, the share of its frames flagged and the frames
with a path ready over the whole clip. The default configuration (the shipped weights) is
scored beside it on the same clips, in the same run. `python -m bench loco`.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from app.io.sources import VideoSource
from app.lab.composite_bench import composite_clip, score_composite, unscored
from app.lab.train_observation import assemble, collect, collect_real, fit
from core import Pipeline, PipelineConfig
from core.observation import ObservationParams, save_model

__all__ = ["NO_FLOWING_BLOOD", "flagged_over_clip", "run_leave_one_clip_out", "table"]

# The clips of ../shared/data/real/ without flowing blood (its SOURCES.md; issue 19's goals).
NO_FLOWING_BLOOD = ("endonerf_cutting_davinci.mp4", "lap_smoke_nobleed_desmoke-lap_input6.avi",
                    "lap_smoke_nobleed_desmoke-lap_input9.avi",
                    "robotic_suturing_endovis_2hz_intel.mp4")


def flagged_over_clip(path: Path, config: PipelineConfig) -> dict:
    """The detector over a whole clip at its own size: {"flagged_mean_pct",
    "flagged_max_pct", "frames_ready", "frames"} (what `clearfield detect --masks` writes,
    as `bench real` counts it, without the advisory session)."""
    pipeline, shares, ready = Pipeline(config), [], 0
    for frame in VideoSource(path):
        result = pipeline.step(frame)
        shares.append(float(result.mask.mean()))
        ready += bool(result.ready)
    return {"flagged_mean_pct": 100.0 * float(np.mean(shares)),
            "flagged_max_pct": 100.0 * float(np.max(shares)), "frames_ready": ready,
            "frames": len(shares)}


def _scores(path: Path, composite, config: PipelineConfig, negative: bool) -> dict:
    row = {"composite_iou": None if unscored(composite) else
           score_composite(composite, config)["composite_iou"]}
    if negative:
        row |= flagged_over_clip(path, config)
    return row


def run_leave_one_clip_out(clips: Sequence[Path], negatives: Sequence[str] = NO_FLOWING_BLOOD,
                           seed: int = 0, sequences: int = 24, frames: int = 45,
                           iterations: int = 1500, hidden: int = 16,
                           weights_dir: Path | None = None,
                           on_step: Callable[[str], None] | None = None) -> dict:
    """Train and score one model per clip, as the module docstring says.

    Args:
        clips: the real clips (at least 2).
        negatives: file names of the clips without flowing blood.
        seed, sequences, frames, iterations, hidden: as `clearfield train observation`.
        weights_dir: where each fold's weights go (observation-without-STEM.npz); None: a
            temporary folder, removed after.
        on_step: called with a line of progress.

    Returns:
        {"rows": [{"clip", "negative", "default": {...}, "held_out": {...}}], "seconds",
        "mean_composite_iou": {"default", "held_out"}}.
    """
    clips = [Path(c) for c in clips]
    if len(clips) < 2:
        raise ValueError("leave-one-clip-out needs at least 2 clips")
    negative_names = {Path(n).name for n in negatives}
    say = on_step or (lambda _: None)
    tic = time.perf_counter()
    say(f"simulating {sequences} training sequences")
    sim = collect(seed, sequences, frames)
    say(f"compositing {len(clips)} clips for training")
    real = collect_real(clips, [c for c in clips if c.name in negative_names], seed,
                        on_clip=lambda name: say(f"  {name}"))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(weights_dir) if weights_dir is not None else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for clip in clips:
            negative = clip.name in negative_names
            x, y = assemble(sim, real, seed, hold_out=clip.name)
            model, loss = fit(x, y, seed, hidden=hidden, iterations=iterations)
            path = folder / f"observation-without-{clip.stem}.npz"
            save_model(model, path, {"held_out": clip.name, "seed": seed,
                                     "training_samples": int(len(y)),
                                     "training_cross_entropy": round(loss, 4)})
            held = PipelineConfig(observation_params=ObservationParams(weights=str(path)))
            composite, _ = composite_clip(clip)  # the benchmark's bleed, made once
            row = {"clip": clip.name, "negative": negative,
                   "default": _scores(clip, composite, PipelineConfig(), negative),
                   "held_out": _scores(clip, composite, held, negative)}
            rows.append(row)
            if row["default"]["composite_iou"] is None:
                say(f"{clip.name}: composite not scored ({unscored(composite)})")
            else:
                say(f"{clip.name}: composite IoU {row['default']['composite_iou']:.3f} "
                    f"(default) -> {row['held_out']['composite_iou']:.3f} (trained without it)")
    return {"rows": rows, "seconds": time.perf_counter() - tic, "seed": seed,
            "mean_composite_iou": {
                k: float(np.mean([r[k]["composite_iou"] for r in rows
                                  if r[k]["composite_iou"] is not None]))
                for k in ("default", "held_out")}}


def table(result: dict) -> str:
    """The result as a Markdown table, a row per clip and the mean."""
    lines = ["| clip | composite IoU, default | composite IoU, trained without the clip | "
             "flagged mean %, default | trained without | path ready, default | "
             "trained without |", "|---|---|---|---|---|---|---|"]
    for row in result["rows"]:
        d, h = row["default"], row["held_out"]
        if row["negative"]:
            tail = (f"{d['flagged_mean_pct']:.2f} | {h['flagged_mean_pct']:.2f} | "
                    f"{d['frames_ready']} of {d['frames']} | {h['frames_ready']}")
        else:
            tail = "- | - | - | -"
        iou = ("not video | not video" if d["composite_iou"] is None else
               f"{d['composite_iou']:.3f} | {h['composite_iou']:.3f}")
        lines.append(f"| `{row['clip']}` | {iou} | {tail} |")
    means = result["mean_composite_iou"]
    lines.append(f"| **mean** | **{means['default']:.3f}** | **{means['held_out']:.3f}** | "
                 f"| | | |")
    return "\n".join(lines)
