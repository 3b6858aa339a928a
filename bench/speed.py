"""Speed of the core: per-stage and per-frame times, the planner, memory."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from core import Pipeline, PipelineConfig
from core.flow import FLOW_BACKENDS
from core.planner import plan_path
from sim.clips import ClipSpec, make_clip, write_clip

SIZES = ((480, 640), (720, 1280), (1080, 1920))  # the paper's camera is 1920x1080
STAGES = ("resize", "instruments", "flow", "motion", "observation", "hmm", "region", "age",
          "plan", "mask")


def _stats(values_ms: list[float]) -> tuple[float, float]:
    return float(np.median(values_ms)), float(np.percentile(values_ms, 95))


def pipeline_times(frames: np.ndarray, config: PipelineConfig, repeats: int = 3) -> dict:
    """Per-stage and whole-step times (ms) over `repeats` passes of a clip, the first
    pass a warm-up that is not counted."""
    pipeline = Pipeline(config)
    stages: dict[str, list[float]] = {s: [] for s in STAGES}
    steps: list[float] = []
    for rep in range(repeats + 1):
        pipeline.reset()
        for frame in frames:
            tic = time.perf_counter()
            result = pipeline.step(frame)
            toc = time.perf_counter()
            if rep:
                steps.append((toc - tic) * 1e3)
                for s in STAGES:
                    if s in result.timings_ms:
                        stages[s].append(result.timings_ms[s])
    row = {"step": _stats(steps)}
    row.update({s: _stats(v) for s, v in stages.items() if v})
    return row


def flow_times(repeats: int = 3) -> dict:
    """The flow backends alone at the working resolution of a 640x480 input (160x120), ms
    per frame over a 61-frame stream (median / p95), as the pipeline configures them; the
    CNN also with 2 torch threads (its default is 1)."""
    import cv2

    from core.flow import make_flow
    from core.flow_cnn import CNNParams

    frames = make_clip(ClipSpec("channel", height=480, width=640)).frames
    grays = [cv2.resize(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY), (160, 120),
                        interpolation=cv2.INTER_AREA) for f in frames]
    default = PipelineConfig()
    cases = {name: (name, default.with_flow(name).flow_params) for name in FLOW_BACKENDS}
    cases["cnn, 2 threads"] = ("cnn", CNNParams(threads=2))
    out = {}
    for label, (name, params) in cases.items():
        est = make_flow(name, params)
        n = est.num_frames
        times = []
        for rep in range(repeats + 1):
            for i in range(n - 1, len(grays)):
                tic = time.perf_counter()
                est.estimate(grays[i - n + 1:i + 1])
                if rep:
                    times.append((time.perf_counter() - tic) * 1e3)
        out[label] = _stats(times)
    return out


def planner_times(repeats: int = 30) -> dict:
    out = {}
    h, w = 120, 160
    half = np.zeros((h, w), bool)
    half[30:90, :] = True
    rr, cc = np.mgrid[:h, :w]
    snake = (np.abs(rr - (60 + 35 * np.sin(cc / 18.0))) < 14)
    for name, region, start, end in (
            ("band 60x160 (50 % of 160x120)", half, (60, 159), (60, 0)),
            ("winding stream 160x120", snake, tuple(np.argwhere(snake)[0]),
             tuple(np.argwhere(snake)[-1])),
            ("whole 160x120 frame, corner to corner", np.ones((h, w), bool), (119, 159), (0, 0))):
        times = []
        for _ in range(repeats):
            tic = time.perf_counter()
            plan_path(region, start, end)
            times.append((time.perf_counter() - tic) * 1e3)
        out[name] = {"pixels": int(region.sum()), "ms": _stats(times)}
    return out


_MEMORY_PROBE = """
import sys
from app.io.video import VideoSource
from core import Pipeline

def status(key):
    with open("/proc/self/status") as f:
        return next(line.split()[1] for line in f if line.startswith(key))

source = VideoSource(sys.argv[1])
pipeline = Pipeline()
print(status("VmRSS:"))
for _ in range(5):
    for frame in source:
        pipeline.step(frame)
print(status("VmRSS:"), status("VmHWM:"))
"""


def peak_rss_mb() -> tuple[float, float, float]:
    """Peak RSS (MB) of a fresh process streaming 305 frames of 640x480 from PNG files
    through the default pipeline (VmHWM), its RSS before the first frame (interpreter and
    imports) and after the last, so that the pipeline's own share shows."""
    with tempfile.TemporaryDirectory() as folder:
        write_clip(make_clip(ClipSpec("channel", frames=61)), Path(folder) / "clip")
        done = subprocess.run([sys.executable, "-c", _MEMORY_PROBE,
                               str(Path(folder) / "clip" / "frames")],
                              check=True, capture_output=True, text=True)
    before_kb, after_kb, peak_kb = (float(v) for v in done.stdout.split()[-3:])
    return peak_kb / 1024, before_kb / 1024, after_kb / 1024


def _configs(default: PipelineConfig) -> dict[str, PipelineConfig]:
    """The rows of the table: the default, the other evidence, the other flow backends
    with the default's evidence, and the paper's preset (1/4 of the input)."""
    other = "threshold" if default.observation == "learned" else "learned"
    rows = {f"dis+{default.observation}": default,
            f"dis+{other}": dataclasses.replace(default, observation=other)}
    rows |= {f"{flow}+{default.observation}": default.with_flow(flow)
             for flow in FLOW_BACKENDS if flow != "dis"}
    rows["paper preset"] = PipelineConfig.paper()
    return rows


def _row(label: str, size: str, row: dict) -> str:
    cells = " ".join(f"{row[s][0]:5.2f}/{row[s][1]:5.2f}" if s in row else f"{'-':>11}"
                     for s in ("step",) + STAGES)
    return f"{size:>9} {label:>17} {cells} {1e3 / row['step'][0]:8.0f}"


def run(out=None) -> dict:
    default = PipelineConfig()
    print(f"== Pipeline.step, ms per frame (median / p95 over 3 passes of a 61-frame clip), "
          f"the default config (grid {default.describe_grid()}, {default.observation} "
          f"evidence) unless named; 'channel' clip (still scope), and the 'pan' motion "
          f"scene (moving scope) at 1920x1080")
    results: dict = {"pipeline": {}, "planner": {}, "memory": {}}
    print(f"{'input':>9} {'config':>17} " + " ".join(f"{s:>11}" for s in ("step",) + STAGES)
          + f" {'frames/s':>8}")
    for h, w in SIZES:
        frames = make_clip(ClipSpec("channel", height=h, width=w)).frames
        for label, config in _configs(default).items():
            if label.startswith("cnn") and w > 640:
                continue  # the CNN's cost does not depend on the input size: 640x480 says it
            row = pipeline_times(frames, config)
            results["pipeline"][f"{w}x{h}/{label}"] = row
            print(_row(label, f"{w}x{h}", row))
    from sim.scope import motion_frames

    moving = np.stack(motion_frames("pan", 61, seed=2000, width=1920, height=1080)[0])
    row = pipeline_times(moving, default)
    results["pipeline"]["1920x1080/pan"] = row
    print(_row("pan, default", "1920x1080", row))
    print("\n== flow alone at 160x120 (the working resolution of 640x480), ms (median / p95)")
    for label, ms in flow_times().items():
        results.setdefault("flow", {})[label] = ms
        print(f"{label:>16}: {ms[0]:6.2f} / {ms[1]:6.2f}")
    print("\n== planner alone (Algorithm 2), ms (median / p95)")
    for name, row in planner_times().items():
        results["planner"][name] = row
        print(f"{name:>40}: {row['pixels']:6d} px  {row['ms'][0]:6.2f} / {row['ms'][1]:6.2f}")
    peak, base, after = peak_rss_mb()
    results["memory"] = {"peak_rss_mb": peak, "rss_before_mb": base, "rss_after_mb": after}
    print(f"\n== memory: peak RSS {peak:.0f} MB streaming 305 frames of 640x480 from PNG files "
          f"through the default pipeline; RSS {base:.0f} MB before the first frame "
          f"(interpreter and imports), {after:.0f} MB after the last")
    return results
