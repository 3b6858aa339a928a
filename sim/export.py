"""Writing a simulated sequence to disk in the formats `clearfield eval` and training read."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from sim.field import SurgicalField

__all__ = ["export_sequence"]


def export_sequence(field: SurgicalField, frames: int, out_dir: Path,
                    on_frame: Callable[[int], None] | None = None) -> dict:
    """Run the field for `frames` camera frames and write them with their ground truth.

    Writes:
        frames/000000.png ...   the endoscope images (left camera), in time order
        truth.npz               masks (K, H, W) bool, frames (K,) int64: every frame annotated
        ground_truth.npz        thickness_mm (K, H, W) float16, flow_px (K, H, W, 2) float16
                                (image motion of the blood surface, (dx, dy) px/frame),
                                tool_mask (K, H, W) bool, depth_mm (K, H, W) float16,
                                liquid_ml (K,) float64 blood present in the cavity
        camera.json             intrinsics K, image size, T_world_camera, baseline, scene
        preview.mp4             the images as a video

    Returns:
        A summary dict (also written into camera.json under "sequence").

    Raises:
        ValueError: if frames < 1 or out_dir/frames already holds files.
    """
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    out_dir = Path(out_dir)
    frame_dir = out_dir / "frames"
    if frame_dir.is_dir() and any(frame_dir.iterdir()):
        raise ValueError(f"{frame_dir} is not empty; choose a new --out folder")
    frame_dir.mkdir(parents=True, exist_ok=True)
    k = field.endoscope.intrinsics
    video = cv2.VideoWriter(str(out_dir / "preview.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                            field.fps, (k.width, k.height))
    if not video.isOpened():
        raise OSError(f"cannot write {out_dir / 'preview.mp4'}")
    truth: dict[str, list] = {"masks": [], "thickness_mm": [], "flow_px": [], "tool_mask": [],
                              "depth_mm": [], "liquid_ml": []}
    try:
        for t in range(frames):
            frame = field.next_frame()
            if not cv2.imwrite(str(frame_dir / f"{t:06d}.png"), frame.image):
                raise OSError(f"cannot write frame {t} into {frame_dir}")
            video.write(frame.image)
            truth["masks"].append(frame.mask)
            truth["thickness_mm"].append(frame.thickness_mm.astype(np.float16))
            truth["flow_px"].append(frame.flow_px.astype(np.float16))
            truth["tool_mask"].append(frame.tool_mask)
            truth["depth_mm"].append(frame.depth_mm.astype(np.float16))
            truth["liquid_ml"].append(field.fluid.present_ml)
            if on_frame:
                on_frame(t)
    finally:
        video.release()
    masks = np.stack(truth.pop("masks"))
    np.savez_compressed(out_dir / "truth.npz", masks=masks,
                        frames=np.arange(frames, dtype=np.int64))
    np.savez_compressed(out_dir / "ground_truth.npz",
                        **{name: np.stack(values) for name, values in truth.items()})
    summary = {"scene": field.scene.name, "injection": field.injection_name,
               "frames": frames, "fps": field.fps, "duration_s": field.time_s,
               "injected_ml": field.fluid.injected_ml, "present_ml": field.fluid.present_ml}
    camera = {"width": k.width, "height": k.height, "K": k.K.tolist(),
              "T_world_camera": field.endoscope.left.camera.T_world_camera.tolist(),
              "baseline_mm": field.endoscope.baseline_mm,
              "world_frame": "mm; x along the field's columns, y along its rows, z down "
                             "(gravity); the scope looks along +z", "sequence": summary}
    (out_dir / "camera.json").write_text(json.dumps(camera, indent=1))
    return summary
