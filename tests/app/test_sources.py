"""A recorded video as the loop's frame source: its pace, its end, replay, a stereo pair."""

import cv2
import numpy as np
import pytest

from app.io.sources import VideoFileSource
from app.io.video import InputError
from core.ports import SteppingClock


def frames_folder(path, count=6, shape=(24, 32), offset=0):
    path.mkdir()
    for k in range(count):
        image = np.full((*shape, 3), 10 * k + offset, np.uint8)
        cv2.imwrite(str(path / f"{k:03d}.png"), image)
    return path


def test_frames_come_at_their_rate_on_the_loops_clock(tmp_path):
    clock = SteppingClock()
    source = VideoFileSource(frames_folder(tmp_path / "v"), clock, fps=10.0)
    first = source.read()
    assert first.index == 0 and first.image[0, 0, 0] == 0
    assert source.read() is None  # the next is due at 0.1 s
    clock.advance(0.1)
    assert source.read().image[0, 0, 0] == 10
    clock.advance(0.25)  # frames 2 and 3 are due: the newest is returned, one dropped
    assert source.read().image[0, 0, 0] == 30 and source.dropped == 1
    clock.advance(0.3)
    source.read()
    clock.advance(0.1)
    assert source.read() is None and source.ended


def test_loop_replays_from_the_start(tmp_path):
    clock = SteppingClock()
    source = VideoFileSource(frames_folder(tmp_path / "v", count=3), clock, fps=10.0,
                             loop=True)
    seen = []
    for _ in range(8):
        frame = source.read()
        if frame is not None:
            seen.append(int(frame.image[0, 0, 0]))
        clock.advance(0.1)
    assert seen[:6] == [0, 10, 20, 0, 10, 20] and not source.ended and source.passes >= 2


def test_a_stereo_pair_comes_as_one_frame_and_mismatches_are_named(tmp_path):
    clock = SteppingClock()
    left = frames_folder(tmp_path / "left")
    right = frames_folder(tmp_path / "right", offset=5)
    frame = VideoFileSource(left, clock, right=right).read()
    assert frame.has_right and frame.right[0, 0, 0] == 5
    small = frames_folder(tmp_path / "small", shape=(12, 16))
    with pytest.raises(InputError, match="the right eye is 16x12"):
        VideoFileSource(left, clock, right=small).read()
    with pytest.raises(InputError, match="no such file"):
        VideoFileSource(tmp_path / "missing.mp4", clock)
