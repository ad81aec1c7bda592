"""OpenCV VideoCapture shared by the video, camera and stream sources.

A live frame is stamped when its picture was taken: `sensor_time()` is the camera's own
clock where the backend exposes one (the V4L2 driver's buffer time, plugins/sources/camera.py);
where it does not (OpenCV's FFmpeg backend hides RTP time), the read time stands for it and
the frame's age is `latency_s` plus what the read shows, which the start-up log says.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING, Any

from pydantic import Field

from fencekit.plugin import FencekitError, Frame, StageFault

from ._clock import sensor_stamp

log = logging.getLogger("fencekit")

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
        latency_s: float = 0.0,
        max_sensor_age_s: float = 5.0,
    ):
        self.target = target
        self.latency_s = latency_s
        self.max_sensor_age_s = max_sensor_age_s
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
        self._pending: tuple[np.ndarray, float, float | None] | None = (
            first,
            time.monotonic(),
            None,
        )
        reported = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = self._fps_override or (reported if 0 < reported < 1000 else 30.0)
        self.cap = cap
        self.index = 0
        if self.live:
            self._pending = (first, self._pending[1], self.sensor_time())
            self._log_clock(self._pending[2] is not None)

    def sensor_time(self) -> float | None:
        """When the frame just read was taken, on `time.monotonic()`, by the camera's own
        clock; None when the backend gives none (the read time then stands for it)."""
        return None

    def _log_clock(self, has_clock: bool) -> None:
        if has_clock:
            log.info(
                "%s: frame age from the camera's sensor time, plus latency_s %g s",
                self.description,
                self.latency_s,
            )
        else:
            log.warning(
                "%s has no sensor clock here: its frame age is latency_s (%g s) plus the "
                "time since the read, blind to what the camera, decoder and network held "
                "(docs/CAMERAS.md)",
                self.description,
                self.latency_s,
            )

    def read(self) -> Frame | None:
        if self.cap is None:
            raise StageFault(f"source {self.description} is not open")
        grabbed = self._grab()
        if grabbed is None:
            return None
        pixels, received, sensor = grabbed
        if self.live:
            t = sensor_stamp(
                sensor, received, self.latency_s, self.description, self.max_sensor_age_s
            )
            frame = Frame(pixels, self.index, t, t_received=received)
        else:
            frame = Frame(pixels, self.index, self.index / self.fps)
        self.index += 1
        return frame

    def _grab(self) -> tuple[np.ndarray, float, float | None] | None:
        """The next pixels, when they were read and the sensor's time for them."""
        assert self.cap is not None
        if self._pending is not None:
            pending, self._pending = self._pending, None
            return pending
        ok, pixels = self.cap.read()
        if not ok and self.loop and self.index > 0:
            import cv2

            self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, pixels = self.cap.read()
        if not ok:
            if self.live:
                raise StageFault(f"source {self.description} gave no frame (disconnected?)")
            return None
        received = time.monotonic()
        return pixels, received, self.sensor_time() if self.live else None

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None
