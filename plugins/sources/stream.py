"""A network stream (RTSP, HTTP MJPEG) through OpenCV's FFmpeg backend."""

from __future__ import annotations

from pydantic import Field

from fencekit import hookimpl
from fencekit.registry import PluginSettings
from fencekit.types import Register, Source

from ._capture import CaptureSource, decode_threads_field


class StreamSettings(PluginSettings):
    url: str = Field(pattern=r"^(rtsp|rtsps|http|https|udp|tcp)://", description="stream URL")
    fps: float | None = Field(None, gt=0)
    decode_threads: int = decode_threads_field()


class StreamSource(CaptureSource):
    """A live RTSP/HTTP stream, timestamped on the monotonic clock."""

    live = True

    def __init__(self, settings: StreamSettings):
        super().__init__(
            settings.url,
            f"stream {settings.url}",
            settings.fps,
            decode_threads=settings.decode_threads,
        )


@hookimpl
def register_sources(register: Register[Source]) -> None:
    register("stream", StreamSource, StreamSettings)
