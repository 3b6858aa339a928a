"""`clearfield bench real`: the default detector and an advisory session over real clips.

No truth comes with a user's own footage, so this measures what a user would see: the share
of each frame the detector marks as flowing blood (`FrameResult.mask`, what `clearfield
detect --masks` writes), the frames with a suction path ready (`FrameResult.ready`), and the
proposals an advisory session (`clearfield serve --source CLIP`: `app.supervision.session`'s
`VideoSession`, its autonomy loop with no arm, and the supervision `Workflow` answering its
hook, as the app's Supervisor does) would have shown a surgeon over the clip, with the clip
time of the first. Nobody decides (`decide="wait"`: each proposal stays open until it
expires), or a surgeon vetoes each one at once (`"veto"`: how often one would be asked). One
pass serves all of it: the loop's own pipeline (`PipelineConfig()`) detects every frame.

A contact sheet per clip (a few evenly spaced frames with `app.io.overlay`'s drawing and a
caption) is for a person to judge what was flagged.
"""

from __future__ import annotations

import fnmatch
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from app.io.bag import is_bag
from app.io.overlay import draw_overlay
from app.io.progress import Progress
from app.io.video import IMAGE_SUFFIXES, InputError, VideoSource

__all__ = ["DECISIONS", "SHARED_REAL", "VIDEO_SUFFIXES", "SheetLayout", "find_clips",
           "run_clip", "run_real_benchmark", "sheet_frames", "table"]

VIDEO_SUFFIXES = (".mp4", ".avi", ".mpeg", ".mpg", ".mov", ".mkv", ".m4v", ".webm", ".wmv")
# The real clips beside the project (../shared/data/real/, described in its SOURCES.md).
SHARED_REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"
# The clips of ../shared/data/real/ without flowing blood (its SOURCES.md), with a short
# label for tables: issue 19's negatives, every pixel of which is a true negative.
NO_FLOWING_BLOOD = {"endonerf_cutting_davinci.mp4": "endonerf",
                    "lap_smoke_nobleed_desmoke-lap_input6.avi": "input6",
                    "lap_smoke_nobleed_desmoke-lap_input9.avi": "input9",
                    "robotic_suturing_endovis_2hz_intel.mp4": "2 Hz"}
DECISIONS = ("wait", "veto")  # nobody decides (proposals expire), or each is vetoed at once
SHEET_TILES = 8
SHEET_COLUMNS = 4
TILE_BOX_PX = (240, 320)  # (height, width): each frame scaled to fit inside it
CAPTION_PX = 20  # below each tile: frame, clip time, share flagged, READY
HEADER_PX = 24  # above the grid: the clip and its figures
JPEG_QUALITY = 70


def find_clips(paths: Sequence[Path], patterns: Sequence[str] = ()) -> list[Path]:
    """The clips named: files as given, a folder's videos and recorded ROS sessions (bags)
    in name order (a folder with no video but images is one clip, its frames); `patterns`
    (globs on the file name) select.

    Raises:
        InputError: a path that does not exist, or nothing left to run.
    """
    clips: list[Path] = []
    for path in map(Path, paths):
        if not path.exists():
            raise InputError(f"{path}: no such file or folder")
        if is_bag(path):  # a ROS 2 bag is a folder, and one clip
            clips.append(path)
        elif path.is_dir():
            videos = sorted(p for p in path.iterdir()
                            if (p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES)
                            or is_bag(p))
            if videos:
                clips += videos
            elif any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir()):
                clips.append(path)
            else:
                raise InputError(f"{path}: holds no videos ({', '.join(VIDEO_SUFFIXES)}) "
                                 f"and no images")
        else:
            clips.append(path)
    if patterns:
        clips = [c for c in clips if any(fnmatch.fnmatch(c.name, p) for p in patterns)]
        if not clips:
            raise InputError(f"--clips {' '.join(patterns)}: matches none of the clips given")
    if not clips:
        raise InputError("no clips given")
    for clip in clips:
        VideoSource(clip)  # unreadable: fails here, before any clip runs
    return clips


def sheet_frames(total: int, tiles: int = SHEET_TILES) -> list[int]:
    """`tiles` frame indices spread evenly over `total` frames (the middle of equal parts,
    so never frame 0, where nothing can have been detected yet)."""
    tiles = max(1, min(tiles, total))
    return sorted({int((k + 0.5) * total / tiles) for k in range(tiles)})


@dataclass(frozen=True)
class SheetLayout:
    """The contact sheet's grid: a header, then `rows` x `columns` tiles, each a frame
    `tile_width_px` x `tile_height_px` (the frame scaled to fit TILE_BOX_PX) with a caption
    of CAPTION_PX below it."""

    tiles: int
    columns: int
    tile_width_px: int
    tile_height_px: int

    @classmethod
    def fit(cls, tiles: int, frame_hw: tuple[int, int]) -> SheetLayout:
        h, w = frame_hw
        scale = min(TILE_BOX_PX[0] / h, TILE_BOX_PX[1] / w)
        return cls(tiles, min(tiles, SHEET_COLUMNS), max(1, round(w * scale)),
                   max(1, round(h * scale)))

    @property
    def rows(self) -> int:
        return math.ceil(self.tiles / self.columns)

    @property
    def width_px(self) -> int:
        return self.columns * self.tile_width_px

    @property
    def height_px(self) -> int:
        return HEADER_PX + self.rows * (self.tile_height_px + CAPTION_PX)


def _text(image: np.ndarray, text: str, origin: tuple[int, int], scale: float = 0.42) -> None:
    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                cv2.LINE_AA)


def _write_sheet(path: Path, tiles: list[tuple[np.ndarray, str]], header: str,
                 frame_hw: tuple[int, int]) -> SheetLayout:
    layout = SheetLayout.fit(len(tiles), frame_hw)
    sheet = np.full((layout.height_px, layout.width_px, 3), 24, np.uint8)
    _text(sheet, header, (6, HEADER_PX - 8), 0.45)
    for k, (tile, caption) in enumerate(tiles):
        row, col = divmod(k, layout.columns)
        y = HEADER_PX + row * (layout.tile_height_px + CAPTION_PX)
        x = col * layout.tile_width_px
        sheet[y:y + layout.tile_height_px, x:x + layout.tile_width_px] = tile
        _text(sheet, caption, (x + 4, y + layout.tile_height_px + CAPTION_PX - 6))
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), sheet, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
        raise OSError(f"{path}: cannot write the contact sheet here")
    return layout


def _advisory_session(path: Path, decide: str):
    """The session `clearfield serve --source PATH` supervises, with the Workflow the
    Supervisor puts behind its loop's hook; returns (session, workflow, opened), where
    `opened` collects (clip time s, frame index) of each proposal a surgeon was shown."""
    from app.supervision.session import SourceSpec, TrialRequest, make_session
    from app.supervision.workflow import Workflow
    from app.web.settings import Settings
    from core.autonomy import Decision

    spec = SourceSpec(source=str(path), arm="none")
    spec.check()
    request = TrialRequest(realtime=False)  # serve's trial, headless: as fast as it can
    session = make_session(request, spec, Settings.cooldown_s)
    loop = session.loop
    workflow = Workflow("real", lambda: loop.phase, Settings.expiry_s, Settings.cooldown_s,
                        to_world_mm=session.to_world_mm)
    opened: list[tuple[float, int]] = []

    def hook(proposal):
        now = session.time_s
        decision, events = workflow.offer(proposal, now)
        if any(e.kind == "proposal" for e in events):
            opened.append((now, session.loop.last_frame.index))
        if decide == "veto" and decision is Decision.WAIT:
            workflow.veto(f"real.{proposal.id}", now, "bench real", "vetoed by bench real")
            return Decision.VETO
        return decision

    session.loop.hook = hook
    return session, workflow, opened


def run_clip(path: Path, *, frames: int | None = None, sheet: Path | None = None,
             tiles: int = SHEET_TILES, decide: str = "wait",
             on_frame: Callable[[int], None] | None = None, composite: bool = False) -> dict:
    """One clip through an advisory session: its row of figures (see docs/cli.md).

    Args:
        path: a video file or a folder of frames (read at the file header's frame rate).
        frames: stop after this many frames (None: the whole clip).
        sheet: write the contact sheet (JPEG) here, or None.
        tiles: frames on the sheet.
        decide: "wait" (nobody decides) or "veto" (each proposal vetoed when it opens).
        on_frame: called with each frame's index once it is detected.
        composite: also score the default detector on the clip with a simulated bleed
            composited on (app.lab.composite_bench): the row's `composite_iou` and the
            other `composite_*` fields, its per-frame IoU in per_frame["composite_iou"]; a
            clip that is not video has `composite_iou` None and `composite_unscored`, why.
    """
    if decide not in DECISIONS:
        raise ValueError(f"decide must be one of {', '.join(DECISIONS)}, got {decide!r}")
    video = VideoSource(path)
    fps = video.fps
    claimed = len(video)
    limit = frames
    expected = min(claimed, limit) if claimed and limit else (claimed or limit or 0)
    # The sheet's frames, chosen before the run from the container's frame count; a file
    # that does not say keeps a tile of every frame and chooses at the end.
    targets = set(sheet_frames(expected, tiles)) if expected else None
    session, workflow, opened = _advisory_session(path, decide)
    flagged: list[float] = []
    ready: list[bool] = []
    thumbs: dict[int, tuple[np.ndarray, str]] = {}
    shape: tuple[int, int] | None = None
    wall_s, last = 0.0, None
    try:
        while not session.done and (limit is None or len(flagged) < limit):
            began = time.perf_counter()
            session.tick()
            wall_s += time.perf_counter() - began
            result = session.loop.last_result
            if result is None or result is last:
                continue
            last, index = result, len(flagged)
            flagged.append(float(result.mask.mean()))
            ready.append(bool(result.ready))
            image = session.loop.last_frame.image
            shape = image.shape[:2]
            if sheet is not None and (targets is None or index in targets):
                layout = SheetLayout.fit(1, shape)
                tile = cv2.resize(draw_overlay(image, result), (layout.tile_width_px,
                                  layout.tile_height_px), interpolation=cv2.INTER_AREA)
                thumbs[index] = (tile, f"#{index}  {index / fps:.2f} s  "
                                       f"{100 * flagged[-1]:.1f} %"
                                 + ("  READY" if result.ready else ""))
            if on_frame is not None:
                on_frame(index)
        if not session.done:
            session.loop.stop("bench real: frame limit")
        workflow.finish(session.time_s, "the clip ended")
    finally:
        session.close()
    if not flagged:
        raise InputError(f"{path}: no frame was detected")
    n = len(flagged)
    first_ready = next((i for i, r in enumerate(ready) if r), None)
    row = {"clip": path.name, "path": str(path), "fps": fps,
           "width": shape[1], "height": shape[0], "frames": n, "duration_s": n / fps,
           "flagged_mean": float(np.mean(flagged)), "flagged_max": float(np.max(flagged)),
           "ready_frames": int(sum(ready)), "first_ready_frame": first_ready,
           "first_ready_s": None if first_ready is None else first_ready / fps,
           "proposals": len(opened),
           "first_proposal_s": round(opened[0][0], 6) if opened else None,
           "first_proposal_frame": opened[0][1] if opened else None,
           "decide": decide, "frames_dropped": int(getattr(session.frames, "dropped", 0)),
           "seconds": wall_s, "seconds_per_frame": wall_s / n,
           "per_frame": {"flagged": [round(v, 5) for v in flagged], "ready": ready}}
    if composite:
        from app.lab.composite_bench import composite_clip, score_composite, unscored

        made = composite_clip(path)[0]
        row["composite_cut_at"] = made.cut_at
        row["composite_unscored"] = unscored(made)
        if row["composite_unscored"] is None:
            scored = score_composite(made)
            row["per_frame"]["composite_iou"] = scored.pop("per_frame")["iou"]
            row.update(scored)
        else:
            row["composite_iou"] = None
    if sheet is not None and thumbs:
        chosen = sorted(thumbs) if targets is not None else sheet_frames(n, tiles)
        header = (f"{path.name}: {n} frames at {fps:g} fps, flagged {100 * row['flagged_mean']:.1f}"
                  f" % (max {100 * row['flagged_max']:.1f} %), path ready in "
                  f"{row['ready_frames']} frames, proposals: {row['proposals']}")
        layout = _write_sheet(sheet, [thumbs[i] for i in chosen], header, shape)
        row["sheet"] = {"path": str(sheet), "frames": chosen, "rows": layout.rows,
                        **asdict(layout), "width_px": layout.width_px,
                        "height_px": layout.height_px}
    return row


def run_real_benchmark(clips: Sequence[Path], *, frames: int | None = None,
                       sheets: Path | None = None, tiles: int = SHEET_TILES,
                       decide: str = "wait", progress: bool = True,
                       composite: bool = False) -> dict:
    """Every clip through `run_clip`, a progress bar each on stderr; {"rows", "seconds"}."""
    if frames is not None and frames < 2:
        raise InputError(f"--frames must be at least 2, got {frames}")
    if not 1 <= tiles <= 64:
        raise InputError(f"--tiles must be 1 to 64, got {tiles}")
    began = time.perf_counter()
    rows = []
    for clip in clips:
        sheet = None if sheets is None else sheets / f"{clip.stem}.jpg"
        total = len(VideoSource(clip))
        total = min(total, frames) if total and frames else (total or frames or 0)
        if progress:
            with Progress(clip.name, total) as bar:
                rows.append(run_clip(clip, frames=frames, sheet=sheet, tiles=tiles,
                                     decide=decide, on_frame=lambda _: bar.advance(),
                                     composite=composite))
        else:
            rows.append(run_clip(clip, frames=frames, sheet=sheet, tiles=tiles, decide=decide,
                                 composite=composite))
    return {"rows": rows, "seconds": time.perf_counter() - began, "decide": decide,
            "frames_limit": frames}


def table(rows: Sequence[dict]) -> str:
    """The rows as a Markdown table a person can read (and docs/results.md shows); with
    `composite_iou` in the rows (run_clip's `composite`), the composite's IoU and the share
    outside its truth flagged too."""
    extra = any("composite_iou" in r for r in rows)
    lines = ["| clip | fps | frames | flagged mean % | max % | path ready | proposals | "
             "first proposal s | s/frame |" + (" composite IoU | outside flagged % |"
                                               if extra else ""),
             "|---|---|---|---|---|---|---|---|---|" + ("---|---|" if extra else "")]
    for r in rows:
        first = "-" if r["first_proposal_s"] is None else f"{r['first_proposal_s']:.2f}"
        line = (f"| {r['clip']} | {r['fps']:g} | {r['frames']} | "
                f"{100 * r['flagged_mean']:.1f} | {100 * r['flagged_max']:.1f} | "
                f"{r['ready_frames']} | {r['proposals']} | {first} | "
                f"{r['seconds_per_frame']:.3f} |")
        if extra:
            line += (f" {r['composite_iou']:.3f} | {100 * r['composite_outside']:.1f} |"
                     if r.get("composite_iou") is not None else
                     " not video | - |" if r.get("composite_unscored") else " - | - |")
        lines.append(line)
    return "\n".join(lines)
