"""A folder or glob of still images, replayed in name order at a fixed rate."""

from __future__ import annotations

import glob
from pathlib import Path

from pydantic import Field, field_validator

from fencekit.plugin import (
    FencekitError,
    Frame,
    PluginSettings,
    Register,
    Source,
    StageFault,
    hookimpl,
)

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


class ImagesSettings(PluginSettings):
    path: str = Field(description="a folder, or a glob such as 'frames/*.png'")
    fps: float = Field(1.0, gt=0, description="replay rate: image k is at t = k / fps")

    @field_validator("path")
    @classmethod
    def _matches(cls, path: str) -> str:
        if not image_files(path):
            raise ValueError(f"no images match {path!r}")
        return path


def image_files(path: str) -> list[Path]:
    """The images a folder or glob names, in name order."""
    pattern = str(Path(path) / "*") if Path(path).is_dir() else path
    return sorted(Path(p) for p in glob.glob(pattern) if Path(p).suffix.lower() in IMAGE_SUFFIXES)


class ImagesSource:
    """Still images in name order, each a frame on a timeline of `fps`."""

    live = False

    def __init__(self, settings: ImagesSettings):
        self.settings = settings
        self.fps = settings.fps
        self.files: list[Path] = []
        self.index = 0

    def open(self) -> None:
        self.files = image_files(self.settings.path)
        if not self.files:
            raise FencekitError(f"source: no images match {self.settings.path!r}")
        self.index = 0

    def read(self) -> Frame | None:
        if self.index >= len(self.files):
            return None
        import cv2

        path = self.files[self.index]
        pixels = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if pixels is None:
            raise StageFault(f"source: cannot decode image {path}")
        frame = Frame(pixels, self.index, self.index / self.fps, item=path.name)
        self.index += 1
        return frame

    def close(self) -> None:
        self.files = []


@hookimpl
def register_sources(register: Register[Source]) -> None:
    register("images", ImagesSource, ImagesSettings)
