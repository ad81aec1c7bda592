"""A network stream (RTSP, HTTP MJPEG) through OpenCV's FFmpeg backend.

OpenCV hides the stream's RTP time, so this source has no sensor clock: a frame's age is
`latency_s` plus the time since the read, and misses what FFmpeg, the network and the camera
held. For an IP camera on RTSP use the `rtsp` source, which stamps each frame with the
camera's own time (docs/CAMERAS.md).

One thing it can do without a clock: FFmpeg probes a stream for ~3 s at open and then hands
out the frames it buffered meanwhile, each one reported fresh. `open()` drains them: frames
that come back faster than a quarter of a frame period were already waiting, and the first
read that has to wait for the camera is the live edge, where the frames handed out start.
"""

from __future__ import annotations

import logging
import time

from pydantic import Field

from fencekit.plugin import PluginSettings, Register, Source, hookimpl

from ._capture import CaptureSource, decode_threads_field
from ._clock import latency_field

log = logging.getLogger("fencekit")
DRAIN_MAX_S = 10.0
"""At most this long spent draining an open's backlog (a stream faster than it says)."""
LIVE_EDGE = 0.25
"""A read that waits this fraction of a frame period had no frame buffered."""


class StreamSettings(PluginSettings):
    url: str = Field(pattern=r"^(rtsp|rtsps|http|https|udp|tcp)://", description="stream URL")
    fps: float | None = Field(None, gt=0)
    decode_threads: int = decode_threads_field()
    latency_s: float = latency_field()


class StreamSource(CaptureSource):
    """A live RTSP/HTTP stream, stamped at the read (it has no sensor clock here)."""

    live = True

    def __init__(self, settings: StreamSettings):
        super().__init__(
            settings.url,
            f"stream {settings.url}",
            settings.fps,
            decode_threads=settings.decode_threads,
            latency_s=settings.latency_s,
        )
        self.drained = 0
        """Frames the last open found buffered and dropped."""

    def open(self) -> None:
        super().open()
        assert self.cap is not None and self._pending is not None
        period, end = 1.0 / self.fps, time.monotonic() + DRAIN_MAX_S
        self.drained = 0
        while time.monotonic() < end:
            t0 = time.monotonic()
            ok, pixels = self.cap.read()
            waited = time.monotonic() - t0
            if not ok or pixels is None:
                break  # the first read() says so
            self._pending = (pixels, time.monotonic(), None)
            self.drained += 1
            if waited >= LIVE_EDGE * period:
                break
        if self.drained > 1:
            log.info("%s: dropped %d frames buffered at open", self.description, self.drained - 1)


@hookimpl
def register_sources(register: Register[Source]) -> None:
    register("stream", StreamSource, StreamSettings)
