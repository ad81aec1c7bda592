"""OpenCV VideoCapture shared by the video, camera and stream sources."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from pydantic import Field

from fencekit.types import FencekitError, Frame, StageFault

if TYPE_CHECKING:
    import cv2
    import numpy as np


def decode_threads_field() -> Any:
    """The `decode_threads` setting of the sources that decode with FFmpeg."""
    return Field(
        1,
        ge=0,
        le=64,
        strict=True,
        description="FFmpeg decoding threads (0: FFmpeg's choice, one per core); 1 leaves the "
        "cores to the detector and costs less CPU per frame (docs/DETECTOR.md)",
    )


class CaptureSource:
    """Frames from cv2.VideoCapture; replays use the file's timeline, live sources the clock."""

    live = False

    def __init__(
        self,
        target: str | int,
        description: str,
        fps: float | None,
        loop: bool = False,
        decode_threads: int | None = None,
    ):
        self.target = target
        self.decode_threads = decode_threads
        self.description = description
        self.fps = fps or 0.0
        self._fps_override = fps
        self.loop = loop
        self.cap: cv2.VideoCapture | None = None
        self.index = 0

    def open(self) -> None:
        import cv2

        if self.decode_threads is None:
            cap = cv2.VideoCapture(self.target)
        else:
            params = [cv2.CAP_PROP_N_THREADS, self.decode_threads]
            cap = cv2.VideoCapture(self.target, cv2.CAP_FFMPEG, params)
        if not cap.isOpened():
            raise FencekitError(f"source: cannot open {self.description}")
        ok, first = cap.read()
        if not ok or first is None:
            cap.release()
            raise FencekitError(f"source: {self.description} opened but gave no frame")
        self._pending: np.ndarray | None = first
        reported = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = self._fps_override or (reported if 0 < reported < 1000 else 30.0)
        self.cap = cap
        self.index = 0

    def read(self) -> Frame | None:
        if self.cap is None:
            raise StageFault(f"source {self.description} is not open")
        pixels = self._grab()
        if pixels is None:
            return None
        t = time.monotonic() if self.live else self.index / self.fps
        frame = Frame(pixels, self.index, t)
        self.index += 1
        return frame

    def _grab(self) -> np.ndarray | None:
        assert self.cap is not None
        if self._pending is not None:
            pixels, self._pending = self._pending, None
            return pixels
        ok, pixels = self.cap.read()
        if not ok and self.loop and self.index > 0:
            import cv2

            self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, pixels = self.cap.read()
        if not ok:
            if self.live:
                raise StageFault(f"source {self.description} gave no frame (disconnected?)")
            return None
        return pixels

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None
