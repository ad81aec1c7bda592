"""A folder or glob of still images, replayed in name order at a fixed rate."""

from __future__ import annotations

import glob
from pathlib import Path

import cv2
from pydantic import Field

from fencekit import hookimpl
from fencekit.registry import PluginSettings
from fencekit.types import FencekitError, Frame, StageFault

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


class ImagesSettings(PluginSettings):
    path: str = Field(description="a folder, or a glob such as 'frames/*.png'")
    fps: float = Field(1.0, gt=0, description="replay rate: image k is at t = k / fps")


class ImagesSource:
    """Still images in name order, each a frame on a timeline of `fps`."""

    live = False

    def __init__(self, settings: ImagesSettings):
        self.settings = settings
        self.fps = settings.fps
        self.files: list[Path] = []
        self.index = 0

    def open(self) -> None:
        root = Path(self.settings.path)
        pattern = str(root / "*") if root.is_dir() else self.settings.path
        self.files = sorted(
            Path(p) for p in glob.glob(pattern) if Path(p).suffix.lower() in IMAGE_SUFFIXES
        )
        if not self.files:
            raise FencekitError(f"source: no images match {self.settings.path!r}")
        self.index = 0

    def read(self) -> Frame | None:
        if self.index >= len(self.files):
            return None
        path = self.files[self.index]
        pixels = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if pixels is None:
            raise StageFault(f"source: cannot decode image {path}")
        frame = Frame(pixels, self.index, self.index / self.fps)
        self.index += 1
        return frame

    def close(self) -> None:
        self.files = []


@hookimpl
def register_sources(register):
    register("images", ImagesSource, ImagesSettings)
