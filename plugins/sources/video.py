"""A recorded video file, replayed on its own timeline."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from pydantic import Field, ValidationInfo, field_validator

from fencekit.plugin import FencekitError, Frame, PluginSettings, Register, Source, hookimpl

from ._capture import CaptureSource, decode_threads_field
from ._probe import MAX_FPS, check_video


class VideoSettings(PluginSettings):
    """`fps` comes before `path`: the path's probe accepts a file without a rate if fps is set."""

    fps: float | None = Field(
        None, gt=0, le=MAX_FPS, allow_inf_nan=False, description="override the file's frame rate"
    )
    path: Path = Field(description="video file: MP4/MOV, AVI, Matroska/WebM, MPEG-TS/PS, GIF, ...")
    loop: bool = Field(False, description="start over at the end (soak tests)")
    decode_threads: int = decode_threads_field()
    start_s: float = Field(
        0.0,
        ge=0,
        le=86_400,
        allow_inf_nan=False,
        description="skip this much of the file first (its timeline still starts at 0): "
        "two cameras replaying one recording offset in time",
    )

    @field_validator("path")
    @classmethod
    def _is_video(cls, path: Path, info: ValidationInfo) -> Path:
        check_video(path, info.data.get("fps"))
        return path


class VideoSource(CaptureSource):
    """A video file replayed frame by frame on the file's timeline (deterministic)."""

    def __init__(self, settings: VideoSettings):
        super().__init__(
            str(settings.path),
            f"video file {settings.path}",
            settings.fps,
            settings.loop,
            settings.decode_threads,
        )
        self.item = settings.path.name
        self.start_s = settings.start_s

    def open(self) -> None:
        """Open the file and skip `start_s` of it, frame by frame (exact for any codec)."""
        super().open()
        skip = round(self.start_s * self.fps)
        for skipped in range(skip):
            if self._grab() is None:
                self.close()
                raise FencekitError(
                    f"source: {self.description} ends after {skipped} frames, before "
                    f"start_s {self.start_s:g} s ({skip} frames)"
                )

    def read(self) -> Frame | None:
        """The next frame, named by the file it came from."""
        frame = super().read()
        return None if frame is None else dataclasses.replace(frame, item=self.item)


@hookimpl
def register_sources(register: Register[Source]) -> None:
    register("video", VideoSource, VideoSettings)
