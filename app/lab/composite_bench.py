"""Blood on real tissue with exact truth: sim.composite's bleed over a real clip, scored.

A clip is read (at most REAL_FRAMES frames, scaled to at most MAX_WIDTH_PX wide), a bleed laid
over it at a seed drawn from the clip's name (so every run, `bench real` and `bench detect`
alike, scores the same picture), and the default detector (`Pipeline(PipelineConfig())`) run
over it: the IoU of its region `FrameResult.mask` against the truth, per frame and averaged
over every frame as `bench detect` does (frames before the bleed count: an empty truth and an
empty detection agree), and the share of the frame outside the truth that it flags.

The composite ends where the clip's view motion cannot be measured (sim.composite's
`end_at_cut`: a cut, or sampled stills too far apart); one left shorter than
MIN_COMPOSITE_FRAMES is not scored (`unscored` says why): no flowing blood can be drawn on
such a clip, nor seen by a detector that needs time.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from app.io.video import InputError, VideoSource, VideoWriter
from core import Pipeline, PipelineConfig, iou
from sim.composite import Composite, CompositeConfig, composite_bleed

__all__ = ["MAX_WIDTH_PX", "MIN_COMPOSITE_FRAMES", "REAL_FRAMES", "clip_seed", "composite_clip",
           "read_frames", "score_composite", "unscored", "write_composite"]

REAL_FRAMES = 120  # frames of a clip composited and scored (the first ones)
MAX_WIDTH_PX = 640  # clips wider than this are scaled down first (the detector works at 160)
# The fewest connected frames a composite is scored on: the shortest clip that is video
# (the 2 Hz stills' 20); the bleed starts at a tenth of them, and the detector's filter
# needs frames to see it flow.
MIN_COMPOSITE_FRAMES = 20


def read_frames(path: Path, frames: int = REAL_FRAMES, max_width_px: int = MAX_WIDTH_PX
                ) -> tuple[list[np.ndarray], float]:
    """The first `frames` frames of a clip, scaled to at most `max_width_px` wide; (frames,
    the header's frame rate).

    Raises:
        InputError: an unreadable clip, or one of fewer than 2 frames.
    """
    video = VideoSource(Path(path))
    out: list[np.ndarray] = []
    for frame in video:
        if frame.shape[1] > max_width_px:
            size = (max_width_px, max(32, round(frame.shape[0] * max_width_px / frame.shape[1])))
            frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
        out.append(frame)
        if len(out) >= frames:
            break
    if len(out) < 2:
        raise InputError(f"{path}: a composite needs at least 2 frames, read {len(out)}")
    return out, video.fps


def clip_seed(path: Path) -> int:
    """The bleed's seed for a clip: from its file name, so that a clip always gets the same."""
    return zlib.crc32(Path(path).stem.encode())


def composite_clip(path: Path, seed: int | None = None, frames: int = REAL_FRAMES,
                   config: CompositeConfig | None = None) -> tuple[Composite, float]:
    """(the composite, the clip's fps) of a clip; the seed defaults to `clip_seed`."""
    images, fps = read_frames(path, frames)
    seed = clip_seed(path) if seed is None else seed
    return composite_bleed(images, seed=seed, fps=fps, config=config), fps


def unscored(composite: Composite) -> str | None:
    """Why a composite is not scored (None: it is): its clip's view could not be followed
    for MIN_COMPOSITE_FRAMES frames."""
    n = len(composite.frames)
    if composite.cut_at is None or n >= MIN_COMPOSITE_FRAMES:
        return None
    k = composite.cut_at
    return (f"not video: the view's motion from frame {k - 1} to frame {k} cannot be measured "
            f"(a cut, or stills too far apart), so only {k} of its {composite.clip_frames} "
            f"frames are connected, fewer than the {MIN_COMPOSITE_FRAMES} a composite needs")


def score_composite(composite: Composite, config: PipelineConfig | None = None,
                    on_frame: Callable[[int], None] | None = None) -> dict:
    """The detector over a composite: {"composite_iou" (mean over every frame),
    "composite_iou_bleeding" (mean over frames with blood in the truth),
    "composite_outside" (mean share of the pixels outside the truth that are flagged),
    "composite_truth" (mean share of the frame that is blood), "composite_frames",
    "composite_start_frame", "per_frame": {"iou", "outside", "truth"}}."""
    pipeline = Pipeline(config or PipelineConfig())
    ious, outside, truth_share = [], [], []
    for t, (frame, truth) in enumerate(zip(composite.frames, composite.masks, strict=True)):
        detected = pipeline.step(frame).mask
        ious.append(iou(detected, truth))
        rest = ~truth
        outside.append(float(np.count_nonzero(detected & rest) / max(1, np.count_nonzero(rest))))
        truth_share.append(float(truth.mean()))
        if on_frame is not None:
            on_frame(t)
    bleeding = [v for v, s in zip(ious, truth_share, strict=True) if s > 0]
    return {"composite_iou": float(np.mean(ious)),
            "composite_iou_bleeding": float(np.mean(bleeding)) if bleeding else None,
            "composite_outside": float(np.mean(outside)),
            "composite_truth": float(np.mean(truth_share)),
            "composite_frames": len(ious), "composite_start_frame": composite.start_frame,
            "per_frame": {"iou": [round(v, 5) for v in ious],
                          "outside": [round(v, 5) for v in outside],
                          "truth": [round(v, 5) for v in truth_share]}}


def write_composite(composite: Composite, fps: float, out_dir: Path) -> None:
    """Write composite.mp4 (the frames), truth.npz (masks (K, H, W) bool, frames (K,) int64,
    as `clearfield eval --truth` reads), and ground_truth.npz (flowing, hidden (K, H, W) bool,
    camera (K, 2, 3)), and composite.json (start frame, source, slope).

    Raises:
        OSError: a file that cannot be written.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with VideoWriter(out_dir / "composite.mp4", fps) as writer:
        for frame in composite.frames:
            writer.write(frame)
    n = len(composite.frames)
    np.savez_compressed(out_dir / "truth.npz", masks=composite.masks,
                        frames=np.arange(n, dtype=np.int64))
    np.savez_compressed(out_dir / "ground_truth.npz", flowing=composite.flowing,
                        hidden=composite.hidden, camera=composite.camera)
    slope, downhill = composite.slope
    (out_dir / "composite.json").write_text(json.dumps({
        "frames": n, "fps": fps, "start_frame": composite.start_frame,
        "cut_at": composite.cut_at, "clip_frames": composite.clip_frames,
        "source_rc_px": composite.source_rc, "slope": slope, "downhill_rc": downhill,
        "width": int(composite.frames.shape[2]), "height": int(composite.frames.shape[1])},
        indent=1))

