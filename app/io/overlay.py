"""The picture a surgeon looks at: blood region, age heat map and suction path over a frame."""

from __future__ import annotations

import cv2
import numpy as np

from core import FrameResult

__all__ = ["draw_overlay"]

_REGION_BGR = (255, 255, 255)  # the paper draws the region in white ...
_PATH_BGR = (255, 96, 0)  # ... and the trajectory in blue
_START_BGR = (80, 220, 80)
_END_BGR = (0, 215, 255)
_HIDDEN_BGR = (230, 200, 60)  # instruments found in the image: unobserved


def draw_overlay(frame: np.ndarray, result: FrameResult, *, age: bool = True,
                 region: bool = True, path: bool = True, hidden: bool = True,
                 label: str = "") -> np.ndarray:
    """Draw one FrameResult over its uint8 (H, W, 3) BGR frame; returns a new image.

    The age map is shown as a heat map (blue = newest, red = oldest) inside the region,
    the region's outline in white, the trajectory in blue from the start point (green)
    to the end point (yellow, the oldest blood, near the source); what the detector did
    not observe (instruments found in the image) outlined in light blue. The status line
    says when the scope moves, or when the view jumped (detection holds, and after a few
    such frames in a row forgets).
    """
    out = frame.copy()
    h, w = frame.shape[:2]
    if hidden and result.hidden is not None and result.hidden.any():
        unseen = cv2.resize(result.hidden.view(np.uint8), (w, h),
                            interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(unseen, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, _HIDDEN_BGR, 1, cv2.LINE_AA)
    if result.mask.any():
        mask = result.mask
        if age:
            counts = result.age.astype(np.float32) * result.region
            top = float(counts.max())
            heat = np.zeros(counts.shape, np.uint8) if top <= 0 else \
                (255.0 * counts / top).astype(np.uint8)
            heat = cv2.applyColorMap(cv2.resize(heat, (w, h), interpolation=cv2.INTER_NEAREST),
                                     cv2.COLORMAP_JET)
            out[mask] = (0.45 * out[mask] + 0.55 * heat[mask]).astype(np.uint8)
        if region:
            contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                           cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(out, contours, -1, _REGION_BGR, 2, cv2.LINE_AA)
    thick = max(2, round(min(h, w) / 160))
    if path and len(result.trajectory) > 1:
        points = result.trajectory[:, ::-1].astype(np.int32).reshape(-1, 1, 2)  # (x, y)
        cv2.polylines(out, [points], False, (0, 0, 0), thick + 2, cv2.LINE_AA)
        cv2.polylines(out, [points], False, _PATH_BGR, thick, cv2.LINE_AA)
    for pixel, colour in ((result.start, _START_BGR), (result.end, _END_BGR)):
        if pixel is not None:
            cv2.circle(out, (pixel[1], pixel[0]), 3 * thick, (0, 0, 0), -1, cv2.LINE_AA)
            cv2.circle(out, (pixel[1], pixel[0]), 2 * thick, colour, -1, cv2.LINE_AA)
    status = "READY" if result.ready else ("tracking" if result.mask.any() else "searching")
    view = result.background
    motion = "" if view is None else "  view jumped" if not view.reliable else \
        "  scope moving" if view.moving and view.shift_px > 0.1 else ""
    text = f"{label}  {status}  path {len(result.trajectory)} waypoints{motion}".strip()
    scale = max(0.4, min(h, w) / 800)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    band = out[: th + base + 12, : tw + 16]
    band[:] = (0.35 * band).astype(np.uint8)  # a dark band keeps the text legible
    cv2.putText(out, text, (8, th + 6), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                cv2.LINE_AA)
    return out
