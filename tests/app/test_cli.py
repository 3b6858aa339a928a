"""The command line as a user meets it: real files in a temporary folder."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli import main
from app.lab.detect_bench import ALL_SCENES
from sim.clips import ClipSpec, make_clip, write_clip


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clip") / "channel"
    write_clip(make_clip(ClipSpec("channel", frames=30, height=240, width=320, seed=11)), out)
    return out


def run(args, capsys):
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_detect_writes_masks_and_overlay(clip_dir, tmp_path, capsys):
    masks, overlay = tmp_path / "m.npz", tmp_path / "o.mp4"
    code, out, _ = run(["detect", clip_dir / "frames", "--masks", masks, "--overlay", overlay],
                       capsys)
    assert code == 0 and "30 frames" in out
    with np.load(masks) as data:
        assert data["masks"].shape == (30, 240, 320) and data["masks"].dtype == bool
        assert data["ready"].shape == (30,) and data["ready"].dtype == bool
        assert data["trajectory"].ndim == 2 and data["trajectory"].shape[1] == 2
        assert data["masks"][-1].any()
    video = cv2.VideoCapture(str(overlay))
    ok, frame = video.read()
    assert ok and frame.shape == (240, 320, 3)
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 30


def test_detect_reads_a_video_file(clip_dir, capsys):
    code, out, _ = run(["detect", clip_dir / "preview.mp4"], capsys)
    assert code == 0 and "30 frames" in out


@pytest.mark.parametrize("method", ["pipeline", "threshold", "evidence"])
def test_eval_json_scores_every_annotated_frame(clip_dir, capsys, method):
    code, out, _ = run(["eval", clip_dir / "frames", "--truth", clip_dir / "truth.npz",
                        "--method", method, "--json"], capsys)
    assert code == 0
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["method"] == method and len(summary["per_frame"]) == 30
    ious = [row["iou"] for row in summary["per_frame"]]
    assert all(0.0 <= v <= 1.0 for v in ious)
    assert summary["mean_iou"] == pytest.approx(np.mean(ious))
    assert summary["median_iou"] == pytest.approx(np.median(ious))


def test_eval_on_a_subset_of_annotated_frames(clip_dir, tmp_path, capsys):
    with np.load(clip_dir / "truth.npz") as data:
        masks = data["masks"]
    truth = tmp_path / "ten.npz"
    picked = np.arange(2, 30, 3)
    np.savez(truth, masks=masks[picked], frames=picked)
    code, out, _ = run(["eval", clip_dir / "frames", "--truth", truth, "--json"], capsys)
    summary = json.loads(out.strip().splitlines()[-1])
    assert code == 0 and [r["frame"] for r in summary["per_frame"]] == picked.tolist()


def errors(args, capsys):
    code, out, err = run(args, capsys)
    assert code == 2 and "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if "/s" not in line]  # progress bars
    assert len(lines) == 1 and lines[0].startswith("clearfield: error:")
    return lines[0]


def test_bad_inputs_give_one_clear_line(clip_dir, tmp_path, capsys):
    assert "no such file" in errors(["detect", tmp_path / "nope.mp4"], capsys)
    (tmp_path / "empty").mkdir()
    assert "no images" in errors(["detect", tmp_path / "empty"], capsys)
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video")
    assert "not a video" in errors(["detect", junk], capsys)
    mixed = tmp_path / "mixed"
    shutil.copytree(clip_dir / "frames", mixed)
    cv2.imwrite(str(mixed / "999999.png"), np.zeros((100, 100, 3), np.uint8))
    assert "100x100" in errors(["detect", mixed], capsys)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "000.png").write_bytes(b"garbage")
    assert "not a readable image" in errors(["detect", broken], capsys)


def test_bad_truth_gives_one_clear_line(clip_dir, tmp_path, capsys):
    frames = clip_dir / "frames"
    assert "no such truth" in errors(["eval", frames, "--truth", tmp_path / "x.npz"], capsys)
    wrong_keys = tmp_path / "keys.npz"
    np.savez(wrong_keys, gt=np.zeros((1, 240, 320), bool))
    assert "'masks' and 'frames'" in errors(["eval", frames, "--truth", wrong_keys], capsys)
    wrong_size = tmp_path / "size.npz"
    np.savez(wrong_size, masks=np.zeros((1, 120, 160), bool), frames=np.array([3]))
    assert "160x120" in errors(["eval", frames, "--truth", wrong_size], capsys)
    past_end = tmp_path / "end.npz"
    np.savez(past_end, masks=np.zeros((1, 240, 320), bool), frames=np.array([99]))
    assert "frame 99" in errors(["eval", frames, "--truth", past_end], capsys)
    mismatch = tmp_path / "count.npz"
    np.savez(mismatch, masks=np.zeros((2, 240, 320), bool), frames=np.array([1]))
    assert "(K, H, W)" in errors(["eval", frames, "--truth", mismatch], capsys)
    not_npz = tmp_path / "text.npz"
    not_npz.write_text("hello")
    assert "not a readable .npz" in errors(["eval", frames, "--truth", not_npz], capsys)


def test_console_script_is_installed(clip_dir):
    script = Path(sys.executable).with_name("clearfield")
    done = subprocess.run([str(script), "eval", str(clip_dir / "frames"), "--truth",
                           str(clip_dir / "truth.npz")], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "mean IoU" in done.stdout


def test_sim_clip_writes_a_clip(tmp_path, capsys):
    code, out, _ = run(["sim", "clip", "pool", "--out", tmp_path / "p", "--frames", "5",
                        "--width", "160", "--height", "120"], capsys)
    assert code == 0
    assert len(list((tmp_path / "p" / "frames").glob("*.png"))) == 5


def test_sim_export_then_eval(tmp_path, capsys):
    out = tmp_path / "d"
    code, text, _ = run(["sim", "export", "cavity", "--injection", "top-left", "--frames", "12",
                         "--width", "320", "--height", "240", "--out", out], capsys)
    assert code == 0 and "top-left" in text
    assert len(list((out / "frames").glob("*.png"))) == 12
    with np.load(out / "ground_truth.npz") as truth:
        assert truth["flow_px"].shape == (12, 240, 320, 2)
        assert truth["thickness_mm"].shape == truth["depth_mm"].shape == (12, 240, 320)
        assert truth["liquid_ml"].shape == (12,) and truth["liquid_ml"][-1] > 0
    camera = json.loads((out / "camera.json").read_text())
    assert np.array(camera["K"]).shape == (3, 3) and camera["sequence"]["injection"] == "top-left"
    code, text, _ = run(["eval", out / "frames", "--truth", out / "truth.npz", "--json"], capsys)
    assert code == 0 and len(json.loads(text.strip().splitlines()[-1])["per_frame"]) == 12
    assert "not empty" in errors(["sim", "export", "cavity", "--frames", "2", "--out", out],
                                 capsys)


def test_sim_export_names_the_valid_scenes_and_injections(tmp_path, capsys):
    line = errors(["sim", "export", "kidney", "--out", tmp_path / "x"], capsys)
    assert "cavity" in line and "dim-clamp" in line
    line = errors(["sim", "export", "cavity", "--injection", "middle", "--out", tmp_path / "y"],
                  capsys)
    assert "top-left, top-right, bottom-left, bottom-right" in line


def test_sim_scenes_lists_the_catalogue(capsys):
    code, text, _ = run(["sim", "scenes"], capsys)
    assert code == 0 and "cavity" in text and "bottom-left" in text and "shallow-spread" in text


@pytest.mark.slow
def test_bench_detect_json_and_plot(tmp_path, capsys):
    plot = tmp_path / "box.png"
    code, text, _ = run(["bench", "detect", "--flow", "dis", "--frames", "6", "--plot", plot,
                         "--json"], capsys)
    assert code == 0
    rows = json.loads(text.strip().splitlines()[-1])["rows"]
    assert len(rows) == len(ALL_SCENES) * 2  # still and motion scenes, pipeline and threshold
    assert [r["scene"] for r in rows[::2]] == list(ALL_SCENES)
    assert {r["method"] for r in rows} == {"pipeline", "threshold"}
    for r in rows:
        assert {"scene", "flow", "method", "mean_iou", "median_iou"} <= set(r)
        assert 0.0 <= r["mean_iou"] <= 1.0
    assert cv2.imread(str(plot)) is not None
