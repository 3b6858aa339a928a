"""`clearfield serve` refuses a source or a calibration it cannot use as docs/cli.md says:
one line on stderr that names the input and the cause, exit code 2, and no server started.

The source is opened and the calibration read and checked in the command, before uvicorn's
lifespan (where they used to end in a 35-line "Application startup failed" traceback).
A few cases run as a real process, where OpenCV's and FFmpeg's own messages would show.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import app.web.serve as serve_module
from app.cli import main

W, H = 64, 48
K = [[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]]
T_MM = [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, -20], [0, 0, 0, 1]]  # 20 mm, written as 20


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    """A folder of three 64x48 frames."""
    folder = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:03}.png"), rng.integers(0, 255, (H, W, 3), np.uint8))
    return folder


@pytest.fixture
def started(monkeypatch) -> list:
    """The settings `serve` was called with; nothing actually serves."""
    calls: list = []

    def serve(settings):
        calls.append(settings)
        return 0

    monkeypatch.setattr(serve_module, "serve", serve)
    return calls


def write_calibration(folder: Path, text: str | None = None, **fields) -> Path:
    path = folder / "calibration.json"
    path.write_text(text if text is not None else
                    json.dumps({"K": K, "width_px": W, "height_px": H, **fields}))
    return path


def refused(args: list, capsys, tmp_path: Path, started: list) -> str:
    """The one line `clearfield serve ARGS` printed before exiting with 2 (and not serving)."""
    code = main(["serve", *map(str, args), "--port", "0", "--viser-port", "0",
                 "--db", str(tmp_path / "records.db")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert not started, "the server was started"
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("clearfield: error: "), err
    return lines[0]


def run_serve(args: list, tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "app.cli", "serve", *map(str, args),
                           "--port", "0", "--viser-port", "0", "--db",
                           str(tmp_path / "records.db")], capture_output=True, text=True,
                          cwd=tmp_path, timeout=60)


# -- finding 8: sources that cannot be used ----------------------------------------------
def bad_source(kind: str, folder: Path) -> str:
    """A source of this kind, made in folder."""
    if kind == "zero-byte file":
        (folder / "empty.mp4").write_bytes(b"")
        return "empty.mp4"
    if kind == "corrupt video":
        (folder / "corrupt.mp4").write_bytes(np.random.default_rng(1).bytes(5000))
        return "corrupt.mp4"
    if kind == "empty folder":
        (folder / "nothing").mkdir()
        return "nothing"
    if kind == "folder of non-images":
        (folder / "notes").mkdir()
        (folder / "notes" / "a.txt").write_text("not a frame")
        return "notes"
    if kind == "folder with a broken image":
        (folder / "broken").mkdir()
        (folder / "broken" / "000.png").write_text("not a png")
        return "broken"
    if kind == "a device":
        return "/dev/null"
    assert kind == "camera 97"
    return "97"


CAUSES = {"zero-byte file": "empty file", "corrupt video": "not a video OpenCV can read",
          "empty folder": "holds no images", "folder of non-images": "holds no images",
          "folder with a broken image": "000.png is not a readable image",
          "a device": "not a video file or a folder", "camera 97": "cannot open camera 97"}


@pytest.mark.parametrize("kind", ["empty folder", "folder of non-images",
                                  "folder with a broken image"])
def test_a_source_without_frames_is_refused_in_one_line(tmp_path, capsys, started, kind,
                                                        monkeypatch):
    monkeypatch.chdir(tmp_path)
    source = bad_source(kind, tmp_path)
    line = refused(["--source", source], capsys, tmp_path, started)
    assert f"--source {source}:" in line and CAUSES[kind] in line


@pytest.mark.parametrize("kind", ["zero-byte file", "corrupt video", "a device", "camera 97"])
def test_a_source_opencv_cannot_open_is_refused_in_one_line_by_the_process(tmp_path, kind):
    source = bad_source(kind, tmp_path)
    result = run_serve(["--source", source], tmp_path)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr  # nothing of OpenCV's or FFmpeg's own
    assert lines[0].startswith(f"clearfield: error: --source {source}:") \
        and CAUSES[kind] in lines[0], result.stderr
    assert "ClearField supervision: open" not in result.stdout


def test_a_right_eye_of_another_size_or_kind_is_refused(tmp_path, capsys, started, frames):
    small = tmp_path / "small"
    small.mkdir()
    cv2.imwrite(str(small / "000.png"), np.zeros((24, 32, 3), np.uint8))
    line = refused(["--source", frames, "--right", small], capsys, tmp_path, started)
    assert f"--right {small}" in line and "32x24" in line and f"{W}x{H}" in line
    line = refused(["--source", frames, "--right", "0"], capsys, tmp_path, started)
    assert "--right 0" in line and "two cameras or two videos" in line


# -- findings 8 and 9: calibrations that cannot be right ---------------------------------
CALIBRATIONS = {
    "width_px 0": ({"width_px": 0}, "width_px 0 is not an image size"),
    "width_px negative": ({"width_px": -64}, "width_px -64 is not an image size"),
    "width_px 1e400": (f'{{"K": {K}, "width_px": 1e400, "height_px": 48}}',
                       "width_px must be a whole number of pixels"),
    "deeply nested": ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    "infinite workspace": (f'{{"K": {K}, "width_px": 64, "height_px": 48, '
                           '"workspace_max_m": [0.07, Infinity, -0.06]}',
                           "workspace_max_m must be finite numbers"),
    "workspace in mm": ({"workspace_min_m": [-70, -70, -190], "workspace_max_m": [70, 70, -60]},
                        "has a side of 140 m, more than 1 m: it looks like millimetres"),
    "translation in mm": ({"T_base_camera_m": T_MM},
                          "camera 20 m from the arm's base, more than 3 m: it looks like "
                          "millimetres"),
    "baseline in m": ({"baseline_mm": 0.005}, "baseline_mm 0.005 is not a stereo endoscope's "
                      "baseline (1-20 mm; the da Vinci's is about 4-5.5 mm): it looks like "
                      "metres"),
}


@pytest.mark.parametrize("case", list(CALIBRATIONS))
def test_a_calibration_that_cannot_be_right_is_refused_in_one_line(tmp_path, capsys, started,
                                                                   frames, case):
    content, cause = CALIBRATIONS[case]
    path = write_calibration(tmp_path, content) if isinstance(content, str) \
        else write_calibration(tmp_path, **content)
    line = refused(["--source", frames, "--calibration", path], capsys, tmp_path, started)
    assert f"--calibration {path}:" in line and cause in line, line


def test_a_calibration_in_millimetres_is_refused_by_the_process(tmp_path, frames):
    path = write_calibration(tmp_path, workspace_min_m=[-70, -70, -190],
                             workspace_max_m=[70, 70, -60])
    result = run_serve(["--source", frames, "--calibration", path], tmp_path)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "looks like millimetres" in lines[0], result.stderr
    assert "ClearField supervision: open" not in result.stdout


def test_a_good_source_and_calibration_pass_to_the_server(tmp_path, capsys, started, frames):
    path = write_calibration(tmp_path, text=None, T_base_camera_m=[
        [1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, -0.02], [0, 0, 0, 1]], baseline_mm=4.5)
    code = main(["serve", "--source", str(frames), "--calibration", str(path), "--port", "0",
                 "--viser-port", "0", "--db", str(tmp_path / "records.db")])
    assert code == 0, capsys.readouterr().err
    assert started and started[0].spec.calibration == str(path)


# -- finding 10: --calibration with the simulator ----------------------------------------
@pytest.mark.parametrize("content", ["{not json", None])
def test_a_calibration_with_the_simulator_is_refused_not_ignored(tmp_path, capsys, started,
                                                                 content):
    path = write_calibration(tmp_path, content)
    line = refused(["--source", "sim", "--calibration", path], capsys, tmp_path, started)
    assert f"--calibration {path}:" in line and "--source sim" in line
