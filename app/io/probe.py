"""Opening a video source once before anything runs, to say in one line what is wrong with it.

`clearfield serve` probes its --source and --right here, in the command, so that a file
OpenCV cannot read or a camera that does not answer stops it before the server starts
(where it would end in the engine's traceback instead).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from pathlib import Path

import cv2

from app.io.video import InputError, VideoSource

__all__ = ["CAMERA_WAIT_S", "probe", "probe_camera", "probe_video"]

CAMERA_WAIT_S = 5.0  # a camera's first frame, as app.devices.camera.CameraSource waits


def probe(name: str, option: str = "--source") -> tuple[int, int]:
    """(H, W) of a source's first frame: a camera index (digits), else a video or folder.

    Raises:
        InputError: "<option> <name>: <why>", when it cannot be opened or gives no frame.
    """
    try:
        return probe_camera(int(name)) if name.isdigit() else probe_video(Path(name))
    except InputError as error:
        raise InputError(f"{option} {error}") from None


def probe_video(path: Path) -> tuple[int, int]:
    """(H, W) of the first frame of a video file or a folder of images.

    Raises:
        InputError: missing, empty, unreadable, or without a single frame.
    """
    with _quiet_opencv():
        return next(iter(VideoSource(Path(path)))).shape[:2]


def probe_camera(index: int, wait_s: float = CAMERA_WAIT_S) -> tuple[int, int]:
    """(H, W) of a camera's first frame; the camera is released again.

    Raises:
        InputError: when OpenCV cannot open it, or it gives no frame within wait_s.
    """
    with _quiet_opencv():
        capture = cv2.VideoCapture(index)
        if not capture.isOpened():
            capture.release()
            raise InputError(f"{index}: OpenCV cannot open camera {index}")
    frame: list = []
    reader = threading.Thread(target=lambda: frame.append(capture.read()), daemon=True,
                              name="clearfield-probe")
    reader.start()
    reader.join(wait_s)
    if reader.is_alive():  # a read that hangs: leave the thread, say so
        raise InputError(f"{index}: camera {index} gave no frame within {wait_s:g} s")
    capture.release()
    ok, image = frame[0]
    if not ok or image is None:
        raise InputError(f"{index}: camera {index} opened but gave no frame")
    return image.shape[:2]


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """OpenCV's warnings ("can't open camera by index") off while probing: the InputError
    says what is wrong."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)
