"""A camera device (OpenCV's index) as the loop's frame source, read in its own thread."""

from __future__ import annotations

import threading
import time

import cv2

from app.io.video import InputError
from core.ports import Clock, Frame, FrameSource

__all__ = ["CameraSource"]


class CameraSource(FrameSource):
    """The newest frame of a camera (or of two, a stereo pair), never blocking the loop.

    A thread grabs frames as the camera delivers them; `read` returns the newest one not
    yet returned, stamped on the loop's clock when it was grabbed. A camera that stops
    delivering simply has nothing new: the loop decides what a stall means.

    Raises:
        InputError: when the device cannot be opened or gives no first frame within 5 s.
    """

    def __init__(self, index: int, clock: Clock, right_index: int | None = None) -> None:
        self.clock = clock
        self._captures = [self._open(index)]
        if right_index is not None:
            self._captures.append(self._open(right_index))
        self._lock = threading.Lock()
        self._newest: Frame | None = None
        self._count = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._grab, name="clearfield-camera",
                                        daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 5.0
        while self._newest is None and time.monotonic() < deadline:
            time.sleep(0.01)
        if self._newest is None:
            self.close()
            raise InputError(f"camera {index} gave no frame within 5 s")
        self._shape = self._newest.shape

    @staticmethod
    def _open(index: int) -> cv2.VideoCapture:
        capture = cv2.VideoCapture(index)
        if not capture.isOpened():
            raise InputError(f"camera {index}: OpenCV cannot open it")
        return capture

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the camera's frames, from its first."""
        return self._shape

    @property
    def fps(self) -> float | None:
        fps = self._captures[0].get(cv2.CAP_PROP_FPS)
        return fps if fps and fps > 0 else None

    def _grab(self) -> None:
        while not self._stop.is_set():
            images = []
            for capture in self._captures:
                ok, image = capture.read()
                if not ok:
                    break
                images.append(image)
            if len(images) != len(self._captures):
                time.sleep(0.01)
                continue
            frame = Frame(images[0], self.clock.now_s(), self._count,
                          right=images[1] if len(images) > 1 else None)
            with self._lock:
                self._newest = frame
                self._count += 1

    def read(self) -> Frame | None:
        with self._lock:
            frame, self._newest = self._newest, None
        return frame

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        for capture in self._captures:
            capture.release()
