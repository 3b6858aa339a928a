"""The detection benchmark (the paper's Fig. 5): IoU of the pipeline against threshold-only
detection on the six simulated detection scenes (a still scope) and the motion scenes of
sim.scope (a moving scope, foreign instruments, smoke and fog), per flow backend and per
kind of HMM evidence (the paper's threshold, or the learned observation model of
core.observation)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from app.lab.composite_bench import REAL_FRAMES, clip_seed, composite_clip, unscored
from app.lab.evaluation import METHODS, score_stream
from app.lab.executor import Task, execute
from app.lab.params import SpecError, configure
from app.lab.real_bench import SHARED_REAL, VIDEO_SUFFIXES
from core import FrameResult, PipelineConfig
from sim.composite import Composite, CompositeConfig
from sim.field import (
    SurgicalField,
    project_world_mm,
    record,
    source_error,
    source_world_mm,
    tissue_world_mm,
)
from sim.scenes import DETECTION_SCENES
from sim.scope import MOTION_SCENES, MovingScope

__all__ = ["ALL_SCENES", "BENCH_FRAMES", "BENCH_SEEDS", "REAL_PREFIX", "SOURCE_KEYS",
           "SourceError", "box_plot", "moving_source_px", "real_scenes", "run_detection_benchmark",
           "scene_frames", "scene_stream", "source_summary", "table", "variant"]

BENCH_FRAMES = 61  # as the paper's simulated scenes
REAL_PREFIX = "real:"  # composites of sim.composite over the real clips in SHARED_REAL
ALL_SCENES = DETECTION_SCENES + MOTION_SCENES  # still scope, then moving things
# Fixed, never tuned on: the still scenes' as they always were, the motion scenes' apart.
BENCH_SEEDS = {name: 1000 + i for i, name in enumerate(DETECTION_SCENES)} \
    | {name: 2000 + i for i, name in enumerate(MOTION_SCENES)}


def real_scenes(folder: Path = SHARED_REAL) -> tuple[str, ...]:
    """`real:<clip stem>` for each video in the folder (none when it is missing): a bleed of
    sim.composite over the clip's first REAL_FRAMES frames (app.lab.composite_bench)."""
    if not folder.is_dir():
        return ()
    return tuple(f"{REAL_PREFIX}{p.stem}" for p in sorted(folder.iterdir())
                 if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES)


def _real_clip(scene: str, folder: Path = SHARED_REAL) -> Path:
    stem = scene.removeprefix(REAL_PREFIX)
    found = [p for p in sorted(folder.glob(f"{stem}.*")) if p.suffix.lower() in VIDEO_SUFFIXES]
    if not found:
        raise ValueError(f"{scene}: no clip {stem}.* in {folder}")
    return found[0]


# Issue 23: how far an image point (row, col px; a path's end point, the planner's estimate
# of the bleeding source) in frame `index` lies from the scene's true source: (px in that
# frame, mm at the tissue, whether the source lies inside that frame at all).
SourceError = Callable[[int, np.ndarray], tuple[float, float, bool]]
# What a pipeline row adds (None where no path was planned): the end point's distance to the
# true source, the median over the frames with a path and at the first ready path (the one
# the autonomy loop would offer), that frame, in how many frames there was a path, and in
# how many of those the source itself was in view (a moving scope's view spans 65 % of the
# field: most motion scenes' sources lie outside it).
SOURCE_KEYS = ("source_error_px_median", "source_error_mm_median", "source_error_px_first",
               "source_error_mm_first", "source_first_frame", "source_frames",
               "source_in_view")


def _inside(row: float, col: float, shape: tuple[int, ...]) -> bool:
    return bool(-0.5 <= row < shape[0] - 0.5 and -0.5 <= col < shape[1] - 0.5)


def _field_source(field: SurgicalField) -> SourceError:
    """A still scope's: its one view of the field."""
    view = field.endoscope.left
    row, col = project_world_mm(view, source_world_mm(field))
    seen = _inside(row, col, view.depth_mm.shape)
    return lambda index, end_rc: (*source_error(field, end_rc, view), seen)


def _out_from_big(scope: MovingScope, index: int) -> np.ndarray:
    """The 2x3 affine from the big render's pixels (x, y) to frame `index`'s, as
    MovingScope.next_frame warps it."""
    base_from_big = np.vstack([cv2.invertAffineTransform(scope.big_from_base), [0.0, 0.0, 1.0]])
    return np.asarray(scope.camera_at(index) @ base_from_big)


def moving_source_px(scope: MovingScope, index: int) -> tuple[float, float]:
    """Where a motion scene's true source is in frame `index`: (row, col) px, perhaps
    outside the frame."""
    row, col = project_world_mm(scope.field.endoscope.left, source_world_mm(scope.field))
    x, y = _out_from_big(scope, index) @ np.array([col, row, 1.0])
    return float(y), float(x)


def _moving_source(scope: MovingScope) -> SourceError:
    """A moving scope's (sim.scope): frame `index` is a similarity warp of the field's big
    render, so its pixel is taken back into that render and lifted there."""
    view = scope.field.endoscope.left
    source = source_world_mm(scope.field)

    def error(index: int, end_rc: np.ndarray) -> tuple[float, float, bool]:
        end = np.asarray(end_rc, float).reshape(2)
        y, x = moving_source_px(scope, index)
        big_from_out = cv2.invertAffineTransform(_out_from_big(scope, index))
        bx, by = big_from_out @ np.array([end[1], end[0], 1.0])
        return (float(np.hypot(end[0] - y, end[1] - x)),
                float(np.linalg.norm(tissue_world_mm(view, np.array([by, bx])) - source)),
                _inside(y, x, (scope.height, scope.width)))

    return error


def _composite_source(composite: Composite, config: CompositeConfig | None = None
                      ) -> SourceError:
    """A real composite's (sim.composite): its source is a point of the first frame, carried
    into frame t by `camera[t]`; mm on its fluid's flat grid (the first frame's width spans
    `view_width_mm`)."""
    mm_per_px = (config or CompositeConfig()).view_width_mm / composite.frames.shape[2]
    row, col = composite.source_rc

    def error(index: int, end_rc: np.ndarray) -> tuple[float, float, bool]:
        camera = composite.camera[index]
        end = np.asarray(end_rc, float).reshape(2)
        x, y = camera @ np.array([col, row, 1.0])
        fx, fy = cv2.invertAffineTransform(camera) @ np.array([end[1], end[0], 1.0])
        return (float(np.hypot(end[0] - y, end[1] - x)),
                float(mm_per_px * np.hypot(fy - row, fx - col)),
                _inside(y, x, composite.frames.shape[1:3]))

    return error


class NotScored(ValueError):
    """A `real:` scene whose clip is not video: no composite is scored on it
    (app.lab.composite_bench.unscored)."""


def scene_stream(scene: str, frames: int = BENCH_FRAMES, variant: int = 0
                 ) -> tuple[list[np.ndarray], dict[int, np.ndarray], SourceError]:
    """scene_frames' sequence and where its true bleeding source is, frame by frame."""
    if scene.startswith(REAL_PREFIX):
        path = _real_clip(scene)
        composite, _ = composite_clip(path, clip_seed(path) + 100 * variant,
                                      frames=min(frames, REAL_FRAMES))
        reason = unscored(composite)
        if reason is not None:
            raise NotScored(f"{scene}: {reason}")
        return (list(composite.frames), dict(enumerate(composite.masks)),
                _composite_source(composite))
    seed = BENCH_SEEDS[scene] + 100 * variant
    if scene in MOTION_SCENES:
        scope = MovingScope(scene, seed=seed)
        return (*record(scope, frames), _moving_source(scope))
    field = SurgicalField(scene, seed=seed)
    return (*record(field, frames), _field_source(field))


def scene_frames(scene: str, frames: int = BENCH_FRAMES, variant: int = 0
                 ) -> tuple[list[np.ndarray], dict[int, np.ndarray]]:
    """The scene's benchmark sequence: (images, {frame: truth mask}); `variant` > 0 renders
    it at another seed (BENCH_SEEDS + 100 x variant), for sweeps over seeds. A `real:` scene
    is the composite of its clip's first `frames` frames (REAL_FRAMES at most, fewer if the
    clip is shorter), at the clip's seed (clip_seed) + 100 x variant."""
    images, truth, _ = scene_stream(scene, frames, variant)
    return images, truth


def _score_and_locate(frames: Iterable[np.ndarray], truth: Mapping[int, np.ndarray],
                      config: PipelineConfig, methods: Iterable[str] = METHODS
                      ) -> tuple[dict[str, dict[int, float]], list[tuple[np.ndarray, bool] | None]]:
    """app.lab.evaluation.score_stream's scores, and from the same one pipeline run each
    frame's path end point with whether the path was ready ((row, col) input px, ready), or
    None where the frame had no path."""
    ends: list[tuple[np.ndarray, bool] | None] = []

    def keep_end(index: int, result: FrameResult) -> None:
        path = result.trajectory
        ends.append((np.asarray(path[-1], float), bool(result.ready)) if len(path) else None)

    return score_stream(frames, truth, config, methods, on_result=keep_end), ends


def source_summary(ends: Sequence[tuple[np.ndarray, bool] | None],
                   locate: SourceError | None) -> dict[str, Any]:
    """SOURCE_KEYS from each frame's path end point (None: no path) and the scene's source
    (None: unknown, every key None but the counts, 0)."""
    out: dict[str, Any] = dict.fromkeys(SOURCE_KEYS)
    out["source_frames"] = out["source_in_view"] = 0
    if locate is None:
        return out
    # (frame, px, mm, source in view, ready)
    errors = [(index, *locate(index, end[0]), end[1]) for index, end in enumerate(ends)
              if end is not None]
    if not errors:
        return out
    out["source_frames"] = len(errors)
    out["source_in_view"] = sum(bool(e[3]) for e in errors)
    out["source_error_px_median"] = float(np.median([e[1] for e in errors]))
    out["source_error_mm_median"] = float(np.median([e[2] for e in errors]))
    ready = next((e for e in errors if e[4]), None)
    if ready is not None:
        out["source_first_frame"] = ready[0]
        out["source_error_px_first"], out["source_error_mm_first"] = ready[1], ready[2]
    return out


def variant(flow: str, observation: str) -> str:
    """The label of a backend and evidence pair: "dis", or "dis+learned"."""
    return flow if observation == "threshold" else f"{flow}+{observation}"


def run_detection_benchmark(flows: Sequence[str], config: PipelineConfig | None = None,
                            scenes: Sequence[str] = ALL_SCENES,
                            frames: int = BENCH_FRAMES,
                            on_step: Callable[[str], None] | None = None,
                            observations: Sequence[str] = ("threshold",),
                            workers: int | None = None, real_frames: int = REAL_FRAMES) -> dict:
    """Score every scene with every flow backend and every kind of HMM evidence, in this
    process or, with `workers`, as that many tasks at once on a local Ray (app.lab.sweep;
    the config must then be the default or the paper's preset);
    returns {"rows": [...], "per_frame": {...}}.

    `real:` scenes (real_scenes) are composites of `real_frames` frames (fewer where the
    clip is shorter), in this process only; one whose clip is not video is left out, its
    reason in "skipped" ({scene: why}).

    Each row holds scene, flow, observation, method, mean_iou, median_iou and frames; a
    "pipeline" row also SOURCE_KEYS, how far its paths' end points lie from the scene's true
    bleeding source (source_summary); per_frame maps "scene/variant/method" to the list of
    per-frame IoUs (for the box plot), variant as `variant` writes it.
    """
    config = config or PipelineConfig()
    rows, per_frame = [], {}
    tic = time.perf_counter()
    if workers is not None and any(s.startswith(REAL_PREFIX) for s in scenes):
        raise ValueError("the real composites run in this process; leave out --workers")
    done = None if workers is None else \
        _on_workers(config, flows, scenes, frames, observations, workers, on_step)
    skipped: dict[str, str] = {}
    for scene in scenes:
        if done is None:
            try:
                images, truth, locate = scene_stream(
                    scene, real_frames if scene.startswith(REAL_PREFIX) else frames)
            except NotScored as error:
                skipped[scene] = str(error)
                if on_step:
                    for _ in range(len(flows) * len(observations)):
                        on_step(f"{scene}: not scored")
                continue
        for flow in flows:
            for observation in observations:
                if done is None:
                    run = dataclasses.replace(config.with_flow(flow), observation=observation)
                    scores, ends = _score_and_locate(images, truth, run, METHODS)
                    source = source_summary(ends, locate)
                else:
                    scores = done[scene, flow, observation]
                    source = scores["source"]
                label = variant(flow, observation)
                for method in METHODS:
                    values = np.array([scores[method][t] for t in sorted(scores[method])])
                    rows.append({"scene": scene, "flow": flow, "observation": observation,
                                 "method": method, "mean_iou": float(values.mean()),
                                 "median_iou": float(np.median(values)),
                                 "frames": len(values),
                                 **(source if method == "pipeline" else {})})
                    per_frame[f"{scene}/{label}/{method}"] = values.tolist()
                if on_step and done is None:
                    on_step(f"{scene}/{label}")
    return {"rows": rows, "per_frame": per_frame, "seconds": time.perf_counter() - tic,
            "seeds": BENCH_SEEDS, "frames": frames, "skipped": skipped}


def detect_config(params: dict, seed: int) -> tuple[str, int, PipelineConfig]:
    """A detection task's (scene, frames, pipeline) from its `detect.*` and `pipeline.*`
    parameters (app.lab.params); SpecError for one that does not fit."""
    from core.flow import FLOW_BACKENDS

    pipeline, _, detect = configure("detect", params)
    if detect["scene"] not in ALL_SCENES:
        raise SpecError(f"detect.scene {detect['scene']!r} is not a scene; choose one of "
                        f"{', '.join(ALL_SCENES)}")
    if detect["flow"] is not None:
        if detect["flow"] not in FLOW_BACKENDS:
            raise SpecError(f"detect.flow {detect['flow']!r}: choose one of "
                            f"{', '.join(FLOW_BACKENDS)}")
        pipeline = pipeline.with_flow(detect["flow"])
    if not isinstance(detect["frames"], int) or detect["frames"] < 2:
        raise SpecError(f"detect.frames must be an integer >= 2, got {detect['frames']!r}")
    return detect["scene"], detect["frames"], pipeline


def run_detect_task(task: Task) -> dict:
    """One detection task's stream, scored here: mean, median and per-frame IoU of each
    method (the threshold's prefixed `threshold_`), and the pipeline's paths' end points
    against the true source (SOURCE_KEYS)."""
    scene, frames, config = detect_config(task.params, task.seed)
    images, truth, locate = scene_stream(scene, frames, variant=task.seed)
    scores, ends = _score_and_locate(images, truth, config)
    out = source_summary(ends, locate)
    for method, values in scores.items():
        iou = np.array([values[t] for t in sorted(values)])
        prefix = "" if method == "pipeline" else f"{method}_"
        out[f"{prefix}mean_iou"] = float(iou.mean())
        out[f"{prefix}median_iou"] = float(np.median(iou))
        out[f"{prefix}per_frame_iou"] = [float(v) for v in iou]
    return out


def _on_workers(config: PipelineConfig, flows, scenes, frames, observations, workers,
                on_step) -> dict:
    """{(scene, flow, observation): {method: {frame: IoU}}} from tasks on Ray
    (app.lab.executor)."""
    from core.pipeline import PRESETS

    preset = next((name for name in PRESETS if dataclasses.replace(
        PipelineConfig.preset(name), observation=config.observation) == config), None)
    if preset is None:
        raise ValueError("the detection benchmark on workers runs the default or the paper's "
                         "preset; this config is neither")
    tasks = [Task("detect", {"detect.scene": scene, "detect.flow": flow, "detect.frames": frames,
                             "detect.preset": preset, "pipeline.observation": observation}, 0)
             for scene in scenes for flow in flows for observation in observations]
    out = {}

    def on_result(task: Task, outcome: dict) -> None:
        p = task.params
        if outcome["status"] != "ok":
            raise RuntimeError(f"{p['detect.scene']}/{p['detect.flow']} failed: "
                               f"{outcome['error']}")
        m = outcome["metrics"]
        out[p["detect.scene"], p["detect.flow"], p["pipeline.observation"]] = {
            "pipeline": dict(enumerate(m["per_frame_iou"])),
            "threshold": dict(enumerate(m["threshold_per_frame_iou"])),
            "source": {key: m.get(key) for key in SOURCE_KEYS}}
        if on_step:
            on_step(f"{p['detect.scene']}/{variant(p['detect.flow'], p['pipeline.observation'])}")

    execute(tasks, on_result, run_detect_task, workers=workers)
    return out


def _label(row: dict) -> str:
    return variant(row["flow"], row.get("observation", "threshold"))


def _source(row: dict[str, Any], which: str) -> str:
    px, mm = row.get(f"source_error_px_{which}"), row.get(f"source_error_mm_{which}")
    return "-" if px is None or mm is None else f"{px:5.1f} / {mm:4.1f}"


def _in_view(row: dict[str, Any]) -> str:
    frames = row.get("source_frames")
    return "-" if not frames else f"{row.get('source_in_view', 0)}/{frames}"


def table(rows: list[dict]) -> str:
    """A readable table: one line per scene and backend, pipeline and threshold side by side,
    then the mean over the still scenes, the motion scenes and all, per backend. `source`:
    how far the pipeline's path end point lies from the true bleeding source, px in the
    frame / mm at the tissue, the median over the frames with a path and at the first ready
    path ("-": no path, or no known source); `in view`: of the frames with a path, those
    whose true source lies inside the frame (out of view, no end point can reach it)."""
    index = {(r["scene"], _label(r), r["method"]): r for r in rows}
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    flows = list(dict.fromkeys(_label(r) for r in rows))
    width = max([15, *(len(s) for s in scenes)])
    lines = [f"{'scene':>{width}} {'flow':>16} {'pipeline mean/median':>22} "
             f"{'threshold mean/median':>22} {'source px/mm median':>20} "
             f"{'first ready':>15} {'in view':>8}"]
    for scene in scenes:
        for flow in flows:
            p, t = index[(scene, flow, "pipeline")], index[(scene, flow, "threshold")]
            lines.append(f"{scene:>{width}} {flow:>16} {p['mean_iou']:12.3f} / "
                         f"{p['median_iou']:.3f} {t['mean_iou']:12.3f} / {t['median_iou']:.3f} "
                         f"{_source(p, 'median'):>20} {_source(p, 'first'):>15} "
                         f"{_in_view(p):>8}")
    still = [s for s in scenes if s in DETECTION_SCENES]
    moving = [s for s in scenes if s in MOTION_SCENES]
    real = [s for s in scenes if s.startswith(REAL_PREFIX)]
    groups = {"still scenes": still, "motion scenes": moving}
    if still and moving:
        groups["all scenes"] = still + moving
    groups["real composites"] = real
    for label, group in groups.items():
        if not group:
            continue
        for flow in flows:
            p = np.mean([index[(s, flow, "pipeline")]["mean_iou"] for s in group])
            t = np.mean([index[(s, flow, "threshold")]["mean_iou"] for s in group])
            lines.append(f"{label:>{width}} {flow:>16} {p:12.3f}{'':8} {t:12.3f}")
    return "\n".join(lines)


def group_means(rows: list[dict]) -> dict:
    """{"still"|"motion"|"all": {variant: {method: mean of the scenes' mean IoU}}}."""
    out: dict = {}
    for group, names in (("still", DETECTION_SCENES), ("motion", MOTION_SCENES),
                         ("all", ALL_SCENES)):
        picked = [r for r in rows if r["scene"] in names]
        for r in picked:
            out.setdefault(group, {}).setdefault(_label(r), {}).setdefault(r["method"], [])
            out[group][_label(r)][r["method"]].append(r["mean_iou"])
    return {g: {v: {m: float(np.mean(x)) for m, x in ms.items()} for v, ms in vs.items()}
            for g, vs in out.items()}


def box_plot(result: dict, path) -> None:
    """A box plot per scene, pipeline and threshold side by side for each backend (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    flows = list(dict.fromkeys(_label(r) for r in rows))
    fig, axes = plt.subplots(1, len(flows), figsize=(5.5 * len(flows), 4.2), squeeze=False,
                             sharey=True)
    colours = {"pipeline": "#2f6fb0", "threshold": "#c8553d"}
    for ax, flow in zip(axes[0], flows, strict=True):
        for m, method in enumerate(METHODS):
            data = [result["per_frame"][f"{s}/{flow}/{method}"] for s in scenes]
            positions = np.arange(len(scenes)) * 3 + m
            box = ax.boxplot(data, positions=positions, widths=0.8, patch_artist=True,
                             flierprops={"markersize": 3, "alpha": 0.5})
            for patch in box["boxes"]:
                patch.set_facecolor(colours[method])
                patch.set_alpha(0.75)
            ax.plot([], [], color=colours[method], lw=8, alpha=0.75, label=method)
        ax.set_xticks(np.arange(len(scenes)) * 3 + 0.5, scenes, rotation=30, ha="right")
        ax.set_title(f"flow: {flow}")
        ax.set_ylim(0, 1)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("IoU per frame")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper right", ncols=2)
    fig.suptitle(f"Blood-flow detection on the simulated scenes ({result['frames']} frames each)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
