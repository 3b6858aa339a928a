"""Speed of the simulated field: fluid step and 640x480 render, per scene."""

from __future__ import annotations

import time

import numpy as np

from sim.field import SurgicalField
from sim.scenes import SCENES


def run(out=None, frames: int = 90) -> dict:
    print(f"== simulated field, 640x480 at 30 frames/s, {frames} frames a scene after 2 s of "
          "bleeding; ms (median / p95)")
    print(f"{'scene':>15} {'fluid 1/30 s':>14} {'render':>14} {'both':>8} {'frames/s':>9} "
          f"{'headless x realtime':>20} {'blood in view':>14}")
    results = {}
    for name in SCENES:
        field = SurgicalField(name)
        for _ in range(60):
            field.advance(1 / 30)
        fluid, render, coverage = [], [], []
        for _ in range(frames):
            tic = time.perf_counter()
            field.advance(1 / 30)
            mid = time.perf_counter()
            frame = field.capture()
            toc = time.perf_counter()
            fluid.append((mid - tic) * 1e3)
            render.append((toc - mid) * 1e3)
            coverage.append(frame.mask.mean())
        f, r = np.array(fluid), np.array(render)
        both = np.median(f + r)
        results[name] = {"fluid_ms": [float(np.median(f)), float(np.percentile(f, 95))],
                         "render_ms": [float(np.median(r)), float(np.percentile(r, 95))],
                         "frames_per_s": 1e3 / both, "headless_x_realtime": 33.3 / np.median(f),
                         "blood_in_view": float(np.mean(coverage))}
        row = results[name]
        print(f"{name:>15} {row['fluid_ms'][0]:6.2f} / {row['fluid_ms'][1]:5.2f} "
              f"{row['render_ms'][0]:6.2f} / {row['render_ms'][1]:5.2f} {both:8.2f} "
              f"{row['frames_per_s']:9.0f} {row['headless_x_realtime']:20.0f} "
              f"{100 * row['blood_in_view']:13.0f}%")
    return results
