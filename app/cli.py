"""The `clearfield` command line: detection and evaluation on video files, test clips."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from app.io.overlay import draw_overlay
from app.io.progress import Progress
from app.io.video import InputError, VideoSource, VideoWriter
from app.lab.evaluation import ALL_METHODS, score_stream
from app.ros.ral import RosUnavailable
from core import FrameResult, Pipeline, PipelineConfig
from core.flow import FLOW_BACKENDS
from core.pipeline import OBSERVATIONS, PRESETS

__all__ = ["main"]


def _config(args: argparse.Namespace) -> PipelineConfig:
    base = PipelineConfig.preset(args.preset)
    return base if args.flow is None else base.with_flow(args.flow)


def _run(source: VideoSource, config: PipelineConfig, label: str):
    """Yield (index, frame, result) for every frame, with a progress bar."""
    pipeline = Pipeline(config)
    with Progress(label, len(source)) as bar:
        for index, frame in enumerate(source):
            yield index, frame, pipeline.step(frame)
            bar.advance()


def cmd_detect(args: argparse.Namespace) -> int:
    source = VideoSource(args.input)
    config = _config(args)
    masks: list[np.ndarray] = []
    ready: list[bool] = []
    last: FrameResult | None = None
    writer = VideoWriter(args.overlay, source.fps) if args.overlay else None
    try:
        for index, frame, result in _run(source, config, "detect"):
            masks.append(result.mask)
            ready.append(result.ready)
            last = result
            if writer:
                writer.write(draw_overlay(frame, result, label=f"#{index}"))
    finally:
        if writer:
            writer.close()
    first = next((i for i, r in enumerate(ready) if r), None)
    print(f"{len(masks)} frames, flow {config.flow} on a grid {config.describe_grid()}; "
          + (f"trajectory first ready at frame {first}" if first is not None
             else "no trajectory became ready"))
    if args.masks:
        args.masks.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(args.masks, masks=np.stack(masks), ready=np.array(ready),
                            trajectory=last.trajectory, start=np.array(last.start or (-1, -1)),
                            end=np.array(last.end or (-1, -1)))
        print(f"masks: {args.masks}")
    if writer:
        print(f"overlay: {args.overlay}")
    return 0


def load_truth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth `masks` (K, H, W) bool and `frames` (K,) int from an npz, checked."""
    if not path.is_file():
        raise InputError(f"{path}: no such truth file")
    try:
        with np.load(path) as data:
            if "masks" not in data or "frames" not in data:
                raise InputError(f"{path}: truth needs arrays 'masks' and 'frames', "
                                 f"found {sorted(data.files)}")
            masks, frames = data["masks"], data["frames"]
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable .npz file ({exc})") from None
    if masks.ndim != 3 or frames.ndim != 1 or len(masks) != len(frames):
        raise InputError(f"{path}: masks must be (K, H, W) and frames (K,), got "
                         f"{masks.shape} and {frames.shape}")
    if not np.issubdtype(frames.dtype, np.integer) or len(np.unique(frames)) != len(frames):
        raise InputError(f"{path}: frames must be distinct integer frame indices")
    return masks.astype(bool), frames.astype(np.int64)


def cmd_eval(args: argparse.Namespace) -> int:
    source = VideoSource(args.input)
    masks, frames = load_truth(args.truth)
    config = _config(args)
    truth = {int(f): masks[k] for k, f in enumerate(frames)}
    with Progress("eval", len(source)) as bar:
        scores = score_stream(source, truth, config, [args.method],
                              on_frame=lambda _: bar.advance())[args.method]
    missing = sorted(set(truth) - set(scores))
    if missing:
        raise InputError(f"{args.truth}: annotates frame {missing[0]} but the input has only "
                         f"{bar.done} frames")
    values = np.array([scores[f] for f in sorted(scores)])
    summary = {"input": str(args.input), "method": args.method, "flow": config.flow,
               "work_width": config.work_width, "flow_scale": config.flow_scale,
               "preset": args.preset,
               "mean_iou": float(values.mean()), "median_iou": float(np.median(values)),
               "per_frame": [{"frame": f, "iou": scores[f]} for f in sorted(scores)]}
    print(f"{args.method} ({config.flow} {config.describe_grid()}, {args.preset}) on {len(values)} "
          f"annotated frames: mean IoU {summary['mean_iou']:.3f}, "
          f"median IoU {summary['median_iou']:.3f}")
    if args.json:
        print(json.dumps(summary))
    return 0


def cmd_sim_clip(args: argparse.Namespace) -> int:
    from sim.clips import ClipSpec, make_clip, write_clip

    clip = make_clip(ClipSpec(name=args.scene, frames=args.frames, seed=args.seed,
                              height=args.height, width=args.width))
    write_clip(clip, args.out)
    print(f"{args.scene}: {args.frames} frames of {args.width}x{args.height} in {args.out} "
          f"(frames/, truth.npz, preview.mp4)")
    return 0


def cmd_sim_scenes(args: argparse.Namespace) -> int:
    from sim.scenes import SCENES

    for scene in SCENES.values():
        print(f"{scene.name:15} {scene.description}; injection points: "
              f"{', '.join(scene.injections)}")
    return 0


def cmd_sim_export(args: argparse.Namespace) -> int:
    from sim.export import export_sequence
    from sim.field import SurgicalField

    field = SurgicalField(args.scene, args.injection, seed=args.seed, width=args.width,
                          height=args.height)
    with Progress(f"{args.scene}/{field.injection_name}", args.frames) as bar:
        summary = export_sequence(field, args.frames, args.out, lambda _: bar.advance())
    print(f"{args.scene} ({field.injection_name}): {args.frames} frames, "
          f"{summary['duration_s']:.1f} s simulated, {summary['injected_ml']:.1f} mL injected, "
          f"in {args.out} (frames/, truth.npz, ground_truth.npz, camera.json, preview.mp4)")
    return 0


def cmd_sim_composite(args: argparse.Namespace) -> int:
    from app.lab.composite_bench import composite_clip, write_composite

    if args.frames < 2:
        raise InputError(f"--frames must be at least 2, got {args.frames}")
    composite, fps = composite_clip(args.clip, args.seed, frames=args.frames)
    write_composite(composite, fps, args.out)
    n, h, w = composite.masks.shape
    print(f"{args.clip.name}: {n} frames of {w}x{h}, bleeding from frame "
          f"{composite.start_frame}, blood on {100 * composite.masks[-1].mean():.1f} % of the "
          f"last, in {args.out} (composite.mp4, truth.npz, ground_truth.npz, composite.json)")
    if composite.cut_at is not None:
        print(f"  ended at frame {composite.cut_at} of {composite.clip_frames}: the view's "
              f"motion to it from the frame before cannot be measured (a cut, or stills too "
              f"far apart), so the blood cannot be carried on")
    return 0


def cmd_bench_detect(args: argparse.Namespace) -> int:
    from app.lab.detect_bench import (
        ALL_SCENES,
        box_plot,
        real_scenes,
        run_detection_benchmark,
        table,
    )
    from app.lab.real_bench import SHARED_REAL
    from sim.scenes import DETECTION_SCENES
    from sim.scope import MOTION_SCENES

    flows = list(FLOW_BACKENDS) if args.flow == "all" else [args.flow]
    if args.frames < 2:
        raise InputError(f"--frames must be at least 2, got {args.frames}")
    config = PipelineConfig.preset(args.preset)
    observations = OBSERVATIONS if args.observation == "both" else \
        (config.observation,) if args.observation == "preset" else (args.observation,)
    if args.scenes == "real":
        scenes = real_scenes()
        if not scenes:
            raise InputError(f"--scenes real: no clips in {SHARED_REAL}")
    else:
        scenes = {"still": DETECTION_SCENES, "motion": MOTION_SCENES,
                  "all": ALL_SCENES}[args.scenes]
    if args.real_frames < 2:
        raise InputError(f"--real-frames must be at least 2, got {args.real_frames}")
    runs = len(scenes) * len(flows) * len(observations)
    with Progress("bench detect", runs, unit="runs") as bar:
        result = run_detection_benchmark(flows, config, frames=args.frames, scenes=scenes,
                                         on_step=lambda _: bar.advance(),
                                         observations=observations,
                                         workers=_workers(args.workers),
                                         real_frames=args.real_frames)
    where = (f"real clips with a simulated bleed, at most {args.real_frames} frames a clip "
             f"at up to 640 px wide" if args.scenes == "real"
             else f"{result['frames']} frames a scene at 640x480")
    print(f"Detection IoU, {where}, preset {args.preset}, {result['seconds']:.0f} s")
    print(table(result["rows"]))
    for why in result.get("skipped", {}).values():
        print(f"not scored: {why}")
    if args.plot:
        box_plot(result, args.plot)
        print(f"box plot: {args.plot}")
    if args.json:
        print(json.dumps({"preset": args.preset, "frames": result["frames"],
                          "seeds": result["seeds"], "rows": result["rows"]}))
    return 0


def cmd_bench_suction(args: argparse.Namespace) -> int:
    import dataclasses

    from app.lab.suction_bench import INJECTIONS, run_suction_benchmark, table

    if args.trials < 1:
        raise InputError(f"--trials must be at least 1, got {args.trials}")
    from app.lab.suction_bench import BENCH_CONFIG

    modes = ["paper", "closed-loop"] if args.mode == "both" else [args.mode]
    error_deg, error_mm = _calibration_error(args.calibration_error)
    width, height = _size("--camera", args.camera) if args.camera else (BENCH_CONFIG.width,
                                                                         BENCH_CONFIG.height)
    depth_size = _size("--depth-at", args.depth_at) if args.depth_at else None
    if depth_size and (depth_size[0] > width or depth_size[1] > height):
        raise InputError(f"--depth-at {args.depth_at} is larger than the camera's "
                         f"{width}x{height}")
    if not args.arm_lag >= 0:
        raise InputError(f"--arm-lag must be >= 0 s, got {args.arm_lag}")
    base = dataclasses.replace(BENCH_CONFIG, scene=args.scene, depth=args.depth,
                               calibration_error_deg=error_deg, calibration_error_mm=error_mm,
                               width=width, height=height, depth_size=depth_size,
                               arm_lag_s=args.arm_lag,
                               loop=dataclasses.replace(BENCH_CONFIG.loop,
                                                        registration=args.registration))
    with Progress("bench suction", args.trials * len(modes) * len(INJECTIONS),
                  unit="trials") as bar:
        result = run_suction_benchmark(args.trials, modes, base=base,
                                       on_trial=lambda *_: bar.advance(),
                                       workers=_workers(args.workers))
    matched = f" matched at {depth_size[0]}x{depth_size[1]}" if depth_size else ""
    print(f"Suction trials in {args.scene}, {args.trials} a point and mode, camera "
          f"{width}x{height}, depth {args.depth}{matched}, arm lag {args.arm_lag:g} s, "
          f"calibration error {error_deg:g} deg / {error_mm:g} mm, registration "
          f"{args.registration}, mean +- sd ({result['seconds']:.0f} s)")
    print(table(result["rows"]))
    if args.json:
        print(json.dumps({"trials": args.trials, "rows": result["rows"]}))
    return 0


def cmd_bench_real(args: argparse.Namespace) -> int:
    from app.lab.real_bench import find_clips, run_real_benchmark, table

    clips = find_clips(args.clips, args.select or ())
    sheets = None if args.no_sheets else args.sheets
    result = run_real_benchmark(clips, frames=args.frames, sheets=sheets, tiles=args.tiles,
                                decide=args.decide, composite=args.composite)
    limit = "whole clips" if args.frames is None else f"at most {args.frames} frames a clip"
    print(f"Real footage, default configuration, an advisory session (decide: {args.decide}), "
          f"{limit} ({result['seconds']:.0f} s)")
    print(table(result["rows"]))
    if args.composite:
        ious = [r["composite_iou"] for r in result["rows"] if r["composite_iou"] is not None]
        print(f"composite: a simulated bleed on at most 120 frames a clip, mean IoU over "
              f"frames; over the {len(ious)} clips scored "
              + (f"{np.mean(ious):.3f}" if ious else "-"))
        for r in result["rows"]:
            if r.get("composite_unscored"):
                print(f"  {r['clip']}: {r['composite_unscored']}")
    if sheets is not None:
        print(f"contact sheets: {sheets}/")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
        print(f"json: {args.json}")
    return 0


def _workers(workers: int | None) -> int | None:
    """--workers N: N tasks at once on a local Ray (the sweep machinery); None: in process."""
    if workers is None:
        return None
    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise InputError("--workers runs on Ray, which is not installed: "
                         "pip install 'clearfield[sweep]' (make test installs it)")
    return workers


def _size(option: str, text: str) -> tuple[int, int]:
    """'WxH' -> (width, height) in px, each at least 16."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"{option} takes WIDTHxHEIGHT in px (for example 640x480), got "
                         f"{text!r}") from None
    if width < 16 or height < 16:
        raise InputError(f"{option} must be at least 16x16 px, got {text!r}")
    return width, height


def _calibration_error(text: str) -> tuple[float, float]:
    """'DEG,MM' -> (deg, mm), both >= 0."""
    try:
        deg, mm = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"--calibration-error takes DEG,MM (for example 2,2), got {text!r}") \
            from None
    if not (deg >= 0 and mm >= 0):
        raise InputError(f"--calibration-error must be >= 0, got {text!r}")
    return deg, mm


def build_parser() -> argparse.ArgumentParser:
    from app.supervision.session import TRIAL_SCENES
    from core.autonomy import REGISTRATIONS
    from sim.clips import CLIP_NAMES
    from sim.world import DEPTH_SOURCES

    parser = argparse.ArgumentParser(prog="clearfield", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    def pipeline_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("input", type=Path, help="a video file, or a folder of images in name order")
        p.add_argument("--flow", choices=FLOW_BACKENDS, help="optical-flow backend "
                       "(default: the default config's)")
        p.add_argument("--preset", choices=PRESETS, default="default",
                       help="parameter set: ClearField's measured defaults or the paper's "
                       "Sec. IV-A values")

    detect = commands.add_parser("detect", help="detect flowing blood and plan suction paths")
    pipeline_options(detect)
    detect.add_argument("--masks", type=Path, help="write masks, ready flags, last trajectory")
    detect.add_argument("--overlay", type=Path, help="write an .mp4 with region, age and path")
    detect.set_defaults(func=cmd_detect)

    evaluate = commands.add_parser("eval", help="IoU of the detected region against truth")
    pipeline_options(evaluate)
    evaluate.add_argument("--truth", type=Path, required=True,
                          help="npz with masks (K, H, W) bool and frames (K,) int")
    evaluate.add_argument("--method", choices=ALL_METHODS, default="pipeline",
                          help="pipeline: the region B_t; threshold: the paper's baseline "
                          "|flow| > gamma_o, unfiltered; evidence: the per-frame evidence the "
                          "HMM is fed (learned: q > 0.5)")
    evaluate.add_argument("--json", action="store_true", help="end with one JSON line")
    evaluate.set_defaults(func=cmd_eval)

    sim = commands.add_parser("sim", help="the simulated surgical field")
    sim_commands = sim.add_subparsers(dest="sim_command", required=True)
    clip = sim_commands.add_parser("clip", help="write a procedural bleeding clip with truth")
    clip.add_argument("scene", choices=CLIP_NAMES)
    clip.add_argument("--out", type=Path, required=True)
    clip.add_argument("--frames", type=int, default=61)
    clip.add_argument("--seed", type=int, default=0)
    clip.add_argument("--width", type=int, default=640)
    clip.add_argument("--height", type=int, default=480)
    clip.set_defaults(func=cmd_sim_clip)
    export = sim_commands.add_parser("export", help="run a simulated field and write its "
                                     "frames with ground truth")
    export.add_argument("scene", help="a scene name (clearfield sim scenes lists them)")
    export.add_argument("--injection", help="injection point (default: the scene's first)")
    export.add_argument("--frames", type=int, default=61)
    export.add_argument("--seed", type=int, default=0)
    export.add_argument("--width", type=int, default=640)
    export.add_argument("--height", type=int, default=480)
    export.add_argument("--out", type=Path, required=True)
    export.set_defaults(func=cmd_sim_export)
    composite = sim_commands.add_parser(
        "composite", help="lay a simulated bleed over a real clip and write it with its exact "
        "truth (composite.mp4, truth.npz, ground_truth.npz, composite.json)")
    composite.add_argument("clip", type=Path, help="a video file or a folder of frames")
    composite.add_argument("--out", type=Path, required=True)
    composite.add_argument("--frames", type=int, default=120,
                           help="the clip's first N frames (default 120)")
    composite.add_argument("--seed", type=int, help="the bleed's seed (default: from the "
                           "clip's name, as the benchmarks use)")
    composite.set_defaults(func=cmd_sim_composite)
    scenes = sim_commands.add_parser("scenes", help="list the simulated scenes")
    scenes.set_defaults(func=cmd_sim_scenes)
    from app.ros.sim_node import add_parser as add_sim_ros
    add_sim_ros(sim_commands)
    bench = commands.add_parser("bench", help="benchmarks")
    bench_commands = bench.add_subparsers(dest="bench_command", required=True)
    bench_detect = bench_commands.add_parser(
        "detect", help="IoU of pipeline and threshold-only detection on the six simulated "
        "scenes (the paper's Fig. 5) and the motion scenes (moving scope, instruments, haze)")
    bench_detect.add_argument("--flow", choices=("all", *FLOW_BACKENDS), default="all")
    bench_detect.add_argument("--preset", choices=PRESETS, default="default")
    bench_detect.add_argument("--frames", type=int, default=61,
                              help="frames a scene (the paper's 61 by default)")
    bench_detect.add_argument("--observation", choices=("preset", "both", *OBSERVATIONS),
                              default="preset",
                              help="the HMM's evidence: the preset's own (default), the "
                                   "paper's threshold, the learned observation model, or "
                                   "both side by side")
    bench_detect.add_argument("--scenes", choices=("all", "still", "motion", "real"),
                              default="all",
                              help="the six still-scope scenes, the motion scenes, both, or "
                              "real: the clips in ../shared/data/real/ with a simulated bleed "
                              "composited on (real:<clip stem>, exact truth)")
    bench_detect.add_argument("--real-frames", type=int, default=120,
                              help="frames of each real clip composited (default 120)")
    bench_detect.add_argument("--plot", type=Path, help="write a box plot (PNG)")
    bench_detect.add_argument("--workers", type=int, help="run N scenes at once on a local "
                              "Ray (clearfield sweep's machinery); default: in this process")
    bench_detect.add_argument("--json", action="store_true", help="end with one JSON line")
    bench_detect.set_defaults(func=cmd_bench_detect)
    bench_suction = bench_commands.add_parser(
        "suction", help="autonomous suction trials at a cavity's four injection points "
        "(the paper's Table I)")
    bench_suction.add_argument("--trials", type=int, default=10, help="trials a point and mode")
    bench_suction.add_argument("--scene", choices=TRIAL_SCENES, default="cavity",
                               help="ClearField's bowl (default) or the paper's phantom from its "
                               "text (paper-phantom; docs/simulator.md)")
    bench_suction.add_argument("--camera", metavar="WxH", help="the endoscope's image size "
                               "(default 320x240; the paper's 1920x1080). Detection runs on "
                               "the 160 px grid whatever the size")
    bench_suction.add_argument("--depth-at", metavar="WxH", help="match stereo at this size, "
                               "the pair resized to it (the paper's 640x480); default: the "
                               "camera's")
    bench_suction.add_argument("--arm-lag", type=float, default=0.0, metavar="S",
                               help="the arm's joints trail the setpoint by this first-order "
                               "lag, s (default 0: kinematic; the paper does not give its "
                               "arm's)")
    bench_suction.add_argument("--mode", choices=("paper", "closed-loop", "both"),
                               default="paper",
                               help="the paper's single trajectory (default), ClearField's "
                               "closed loop, or both")
    bench_suction.add_argument("--depth", choices=DEPTH_SOURCES, default="stereo",
                               help="depth for the 3D goals: SGBM on the simulated stereo pair "
                               "(default), or the simulator's exact depth (an oracle, for "
                               "ablation)")
    bench_suction.add_argument("--calibration-error", default="0,0", metavar="DEG,MM",
                               help="a deliberate error in the camera-to-arm registration "
                               "(default 0,0)")
    bench_suction.add_argument("--registration", choices=REGISTRATIONS, default="online",
                               help="the camera-to-arm transform estimated from the tool seen "
                               "in the image, the calibration its prior (default), or fixed "
                               "as the calibration has it")
    bench_suction.add_argument("--json", action="store_true", help="end with one JSON line")
    bench_suction.add_argument("--workers", type=int, help="run N trials at once on a local "
                               "Ray (clearfield sweep's machinery); default: in this process")
    bench_suction.set_defaults(func=cmd_bench_suction)
    bench_real = bench_commands.add_parser(
        "real", help="the default detector and an advisory session over your own clips: "
        "share flagged, paths ready, proposals, contact sheets")
    bench_real.add_argument("clips", type=Path, nargs="+", metavar="CLIP|DIR",
                            help="video files, or folders (their videos; a folder of images "
                            "is one clip)")
    bench_real.add_argument("--clips", dest="select", action="append", metavar="GLOB",
                            help="only the clips whose file name matches (repeatable)")
    bench_real.add_argument("--frames", type=int, help="at most N frames a clip "
                            "(default: whole clips)")
    bench_real.add_argument("--decide", choices=("wait", "veto"), default="wait",
                            help="nobody decides, each proposal stays open until it expires "
                            "(default), or each is vetoed as it opens")
    bench_real.add_argument("--sheets", type=Path, default=Path("bench-out/real"),
                            metavar="DIR", help="a contact sheet JPEG per clip here "
                            "(default bench-out/real)")
    bench_real.add_argument("--no-sheets", action="store_true", help="write no contact sheets")
    bench_real.add_argument("--tiles", type=int, default=8, help="frames on a contact sheet")
    bench_real.add_argument("--json", type=Path, metavar="FILE", help="write the figures, "
                            "per clip and per frame, as JSON")
    bench_real.add_argument("--composite", action="store_true", help="also the IoU of the "
                            "detector on each clip with a simulated bleed composited on "
                            "(clearfield sim composite), against its exact truth")
    bench_real.set_defaults(func=cmd_bench_real)
    from app.web.serve import add_parser as add_serve
    add_serve(commands)
    from app.ros.check import add_parser as add_robot
    add_robot(commands)
    from app.web.users import add_parser as add_users
    add_users(commands)
    from app.lab.train import add_parser as add_train
    add_train(commands)
    from app.lab.sweep_cli import add_parser as add_sweep
    add_sweep(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (InputError, ValueError, OSError, RosUnavailable) as exc:
        print(f"clearfield: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("clearfield: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
