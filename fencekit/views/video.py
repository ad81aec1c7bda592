"""`telemetry.video`: the annotated view written to a file on the source's timeline.

The view draws only the newest frame, so when it falls behind, the frames it skipped repeat
the last one drawn: the file keeps the source's frame rate and duration, and shows what the
view showed. cv2 is imported when the first frame is written.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("fencekit.views")

FOURCC = {".mp4": "mp4v", ".mov": "mp4v", ".mkv": "mp4v", ".avi": "MJPG"}
MAX_REPEAT_S = 10.0
"""A gap longer than this (a looped file restarting) is not filled with repeats."""


class VideoRecorder:
    def __init__(self, path: str):
        self.path = Path(path)
        self.written = 0
        self._writer: Any = None
        self._size: tuple[int, int] | None = None
        self._fps = 0.0
        self._last: tuple[np.ndarray, int] | None = None

    def write(self, image: np.ndarray, index: int, fps: float) -> None:
        """One annotated frame (source frame `index`); the skipped ones repeat the last."""
        import cv2

        if self._writer is None:
            self._open(image, fps)
        assert self._size is not None
        if (image.shape[1], image.shape[0]) != self._size:
            image = cv2.resize(image, self._size)
        previous, last_index = self._last or (image, -1)  # frames before the first: it
        for _ in range(min(index - last_index - 1, int(MAX_REPEAT_S * self._fps))):
            self._writer.write(previous)
            self.written += 1
        self._writer.write(image)
        self.written += 1
        self._last = (image, index)

    def _open(self, image: np.ndarray, fps: float) -> None:
        import cv2

        self._fps = fps if fps > 0 else 30.0
        self._size = (image.shape[1], image.shape[0])
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fourcc = cv2.VideoWriter.fourcc(*FOURCC[self.path.suffix.lower()])
        writer = cv2.VideoWriter(str(self.path), fourcc, self._fps, self._size)
        if not writer.isOpened():
            raise OSError(f"cannot write video {self.path} ({FOURCC[self.path.suffix.lower()]})")
        self._writer = writer
        log.info("writing the annotated view to %s at %.3g fps", self.path, self._fps)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
