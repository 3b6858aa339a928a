"""`clearfield bench real`: its table, JSON and contact sheets on real clips from
../shared/data/real/ and on a synthetic clip; the fields are there and consistent. No
figure of the detector's quality is asserted here (issue 19's goals come later)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli import main
from app.io.video import VideoWriter
from app.lab.real_bench import (
    CAPTION_PX,
    HEADER_PX,
    SHARED_REAL,
    TILE_BOX_PX,
    find_clips,
    sheet_frames,
)
from sim.clips import ClipSpec, make_clip
from tests.samples import missing

# Two short clips of different sizes and rates (SOURCES.md): smoke at 256x256, 7 fps, and a
# da Vinci at 1920x1080, 10 fps.
REAL_CLIPS = ("lap_smoke_nobleed_desmoke-lap_input9.avi", "robotic_suturing_endovis_2hz_intel.mp4")
FIELDS = {"clip", "path", "fps", "width", "height", "frames", "duration_s", "flagged_mean",
          "flagged_max", "ready_frames", "first_ready_frame", "first_ready_s", "proposals",
          "first_proposal_s", "first_proposal_frame", "decide", "seconds_per_frame",
          "per_frame", "sheet"}


@pytest.fixture(scope="module")
def real_dir() -> Path:
    absent = [c for c in REAL_CLIPS if not (SHARED_REAL / c).is_file()]
    if absent:
        missing(f"real clips not found in {SHARED_REAL}: {', '.join(absent)}")
    return SHARED_REAL


@pytest.fixture(scope="module")
def synthetic_clip(tmp_path_factory) -> Path:
    """A procedural bleeding clip as an .mp4 at 15 fps (no ../shared needed); its stream
    grows long enough for a path, so the proposal's fields are filled in."""
    clip = make_clip(ClipSpec("channel", frames=40, height=120, width=160, seed=3))
    path = tmp_path_factory.mktemp("synthetic") / "channel.mp4"
    with VideoWriter(path, fps=15.0) as writer:
        for frame in clip.frames:
            writer.write(frame)
    return path


def run(args, capsys):
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def check_row(row: dict, frames: int, fps: float, shape: tuple[int, int]) -> None:
    assert FIELDS <= set(row)
    assert row["frames"] == frames and row["fps"] == pytest.approx(fps)
    assert (row["height"], row["width"]) == shape
    assert row["duration_s"] == pytest.approx(frames / fps)
    flagged = row["per_frame"]["flagged"]
    ready = row["per_frame"]["ready"]
    assert len(flagged) == len(ready) == frames
    assert all(0.0 <= f <= 1.0 for f in flagged)
    assert 0.0 <= row["flagged_mean"] <= row["flagged_max"] <= 1.0
    assert row["flagged_max"] == pytest.approx(max(flagged), abs=1e-5)
    assert 0 <= row["ready_frames"] == sum(ready) <= frames
    if row["ready_frames"]:
        assert ready[row["first_ready_frame"]] and not any(ready[:row["first_ready_frame"]])
        assert row["first_ready_s"] == pytest.approx(row["first_ready_frame"] / fps)
    else:
        assert row["first_ready_frame"] is None and row["first_ready_s"] is None
    # Advisory proposals come from ready trajectories, at or after the first one.
    assert 0 <= row["proposals"] <= row["ready_frames"]
    if row["proposals"]:
        assert row["first_proposal_frame"] >= row["first_ready_frame"]
        assert 0.0 <= row["first_proposal_s"] <= row["duration_s"] + 0.02
    else:
        assert row["first_proposal_s"] is None
    assert row["seconds_per_frame"] > 0


def check_sheet(sheet: dict, frames: int, tiles: int, shape: tuple[int, int]) -> None:
    image = cv2.imread(sheet["path"])
    assert image is not None, f"{sheet['path']} is not a decodable image"
    h, w = shape
    scale = min(TILE_BOX_PX[0] / h, TILE_BOX_PX[1] / w)
    tile_h, tile_w = round(h * scale), round(w * scale)
    columns = min(tiles, 4)
    rows = -(-tiles // columns)
    assert (sheet["tiles"], sheet["columns"], sheet["rows"]) == (tiles, columns, rows)
    assert (sheet["tile_height_px"], sheet["tile_width_px"]) == (tile_h, tile_w)
    assert image.shape == (HEADER_PX + rows * (tile_h + CAPTION_PX), columns * tile_w, 3)
    assert sheet["frames"] == sheet_frames(frames, tiles) and len(sheet["frames"]) == tiles
    assert all(0 <= f < frames for f in sheet["frames"])


def test_real_clips_table_json_and_sheets(real_dir, tmp_path, capsys):
    out, sheets = tmp_path / "real.json", tmp_path / "sheets"
    code, text, err = run(["bench", "real", real_dir, *[f"--clips={c}" for c in REAL_CLIPS],
                           "--frames", 8, "--json", out, "--sheets", sheets], capsys)
    assert code == 0, err
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert [r["clip"] for r in rows] == sorted(REAL_CLIPS)
    assert result["frames_limit"] == 8 and result["decide"] == "wait"
    sizes = {REAL_CLIPS[0]: ((256, 256), 7.0), REAL_CLIPS[1]: ((1080, 1920), 10.0)}
    for row in rows:
        shape, fps = sizes[row["clip"]]
        check_row(row, 8, fps, shape)
        check_sheet(row["sheet"], 8, 8, shape)
        assert Path(row["sheet"]["path"]) == sheets / f"{Path(row['clip']).stem}.jpg"
        # The table has the clip's line, its figures as in the JSON.
        line = next(ln for ln in text.splitlines() if ln.startswith(f"| {row['clip']} |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[2:7] == [str(row["frames"]), f"{100 * row['flagged_mean']:.1f}",
                              f"{100 * row['flagged_max']:.1f}", str(row["ready_frames"]),
                              str(row["proposals"])]
    header = text.splitlines()[1]
    for column in ("clip", "frames", "flagged mean %", "max %", "path ready", "proposals",
                   "first proposal s", "s/frame"):
        assert column in header
    assert "[" in err  # a progress bar per clip on stderr


def test_synthetic_clip_whole(synthetic_clip, tmp_path, capsys):
    out = tmp_path / "out.json"
    code, text, err = run(["bench", "real", synthetic_clip, "--json", out, "--sheets",
                           tmp_path / "sheets", "--tiles", 6], capsys)
    assert code == 0, err
    (row,) = json.loads(out.read_text())["rows"]
    check_row(row, 40, 15.0, (120, 160))
    check_sheet(row["sheet"], 40, 6, (120, 160))
    assert "channel.mp4" in text


def test_veto_decides_and_folder_selection(synthetic_clip, tmp_path, capsys):
    out = tmp_path / "out.json"
    code, _, err = run(["bench", "real", synthetic_clip.parent, "--clips", "*.mp4",
                        "--decide", "veto", "--no-sheets", "--frames", 10, "--json", out],
                       capsys)
    assert code == 0, err
    (row,) = json.loads(out.read_text())["rows"]
    assert row["decide"] == "veto" and "sheet" not in row
    check_row({**row, "sheet": None}, 10, 15.0, (120, 160))


def test_find_clips_folders_and_errors(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "000.png"), np.zeros((8, 8, 3), np.uint8))
    assert find_clips([frames]) == [frames]  # a folder of images is one clip
    (tmp_path / "empty").mkdir()
    with pytest.raises(Exception, match="no videos"):
        find_clips([tmp_path / "empty"])
    with pytest.raises(Exception, match="no such file"):
        find_clips([tmp_path / "missing.mp4"])
    with pytest.raises(Exception, match="matches none"):
        find_clips([frames], ["*.mp4"])


@pytest.mark.parametrize("args", [["--frames", "1"], ["--tiles", "0"]])
def test_bad_options_exit_2(synthetic_clip, capsys, args):
    code, _, err = run(["bench", "real", synthetic_clip, "--no-sheets", *args], capsys)
    assert code == 2 and "clearfield: error:" in err


def test_sheet_frames_spread():
    assert sheet_frames(250, 8) == [15, 46, 78, 109, 140, 171, 203, 234]
    assert sheet_frames(3, 8) == [0, 1, 2]
    assert sheet_frames(20, 6) == sorted(set(sheet_frames(20, 6)))


@pytest.mark.slow  # over 2.4 s: the full suite only (make check keeps the quick ones)
def test_real_clip_with_a_composite_bleed(real_dir, tmp_path, capsys):
    """`bench real --composite`: the composite's figures beside the clip's, in the JSON and
    in the table's last two columns, each consistent with its per-frame record; a clip of
    sampled stills gets none, and the table and the summary say why."""
    clip, stills = ("lap_blood_oozing_desmoke-lap_input16.avi",
                    "lap_smoke_nobleed_desmoke-lap_input9.avi")
    out = tmp_path / "real.json"
    code, text, err = run(["bench", "real", real_dir, f"--clips={clip}", f"--clips={stills}",
                           "--frames", 8, "--composite", "--no-sheets", "--json", out], capsys)
    assert code == 0, err
    rows = {r["clip"]: r for r in json.loads(out.read_text())["rows"]}
    row = rows[clip]
    ious = row["per_frame"]["composite_iou"]
    assert len(ious) == row["composite_frames"] > row["composite_start_frame"] >= 0
    assert all(0.0 <= v <= 1.0 for v in ious)
    assert row["composite_iou"] == pytest.approx(np.mean(ious), abs=1e-6)
    assert 0.0 <= row["composite_outside"] <= 1.0 and 0.0 < row["composite_truth"] < 1.0
    line = next(ln for ln in text.splitlines() if ln.startswith(f"| {clip} |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[-2:] == [f"{row['composite_iou']:.3f}", f"{100 * row['composite_outside']:.1f}"]
    skipped = rows[stills]
    assert skipped["composite_iou"] is None and "not video" in skipped["composite_unscored"]
    line = next(ln for ln in text.splitlines() if ln.startswith(f"| {stills} |"))
    assert [c.strip() for c in line.strip("|").split("|")][-2:] == ["not video", "-"]
    assert f"over the 1 clips scored {row['composite_iou']:.3f}" in text
    assert f"{stills}: not video" in text
    assert "composite IoU" in text.splitlines()[1]


def test_bench_detect_leaves_out_a_composite_that_is_not_video(real_dir):
    """`bench detect --scenes real`: a clip of sampled stills is named as not scored, not
    scored as if a bleed had flowed over it."""
    from app.lab.detect_bench import REAL_PREFIX, run_detection_benchmark

    scene = f"{REAL_PREFIX}lap_smoke_nobleed_desmoke-lap_input9"
    result = run_detection_benchmark(["dis"], scenes=[scene], observations=("learned",))
    assert result["rows"] == [] and "not video" in result["skipped"][scene]
