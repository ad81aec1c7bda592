"""A network stream (RTSP, HTTP MJPEG) through OpenCV's FFmpeg backend.

OpenCV hides the stream's RTP time, so this source has no sensor clock: a frame's age is
`latency_s` plus the time since the read, and misses what FFmpeg, the network and the camera
held (about 0.1 s at 10 fps here, and ~3 s on the first frame after an open; measured in
docs/CAMERAS.md). For an IP camera on RTSP use the `rtsp` source, which stamps each frame with
the camera's own time.
"""

from __future__ import annotations

from pydantic import Field

from fencekit import hookimpl
from fencekit.registry import PluginSettings
from fencekit.types import Register, Source

from ._capture import CaptureSource, decode_threads_field
from ._clock import latency_field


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


@hookimpl
def register_sources(register: Register[Source]) -> None:
    register("stream", StreamSource, StreamSettings)
