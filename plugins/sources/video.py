"""A recorded video file, replayed on its own timeline."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator

from fencekit import hookimpl
from fencekit.registry import PluginSettings

from ._capture import CaptureSource


class VideoSettings(PluginSettings):
    path: Path = Field(description="video file (anything OpenCV's FFmpeg reads: mp4, avi, gif)")
    fps: float | None = Field(None, gt=0, description="override the file's frame rate")
    loop: bool = Field(False, description="start over at the end (soak tests)")

    @field_validator("path")
    @classmethod
    def _exists(cls, path: Path) -> Path:
        if not path.is_file():
            raise ValueError(f"video file not found: {path}")
        return path


class VideoSource(CaptureSource):
    """A video file replayed frame by frame on the file's timeline (deterministic)."""

    def __init__(self, settings: VideoSettings):
        super().__init__(
            str(settings.path), f"video file {settings.path}", settings.fps, settings.loop
        )


@hookimpl
def register_sources(register):
    register("video", VideoSource, VideoSettings)
