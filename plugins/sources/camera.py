"""A local camera by index or device path."""

from __future__ import annotations

from pydantic import Field

from fencekit import hookimpl
from fencekit.registry import PluginSettings
from fencekit.types import Register, Source

from ._capture import CaptureSource


class CameraSettings(PluginSettings):
    device: int | str = Field(0, description="camera index (0) or device path (/dev/video0)")
    width: int | None = Field(None, gt=0)
    height: int | None = Field(None, gt=0)
    fps: float | None = Field(None, gt=0)


class CameraSource(CaptureSource):
    """A live camera (V4L2 index or /dev/videoN), timestamped on the monotonic clock."""

    live = True

    def __init__(self, settings: CameraSettings):
        super().__init__(settings.device, f"camera {settings.device!r}", settings.fps)
        self.settings = settings

    def open(self) -> None:
        import cv2

        super().open()
        assert self.cap is not None
        if self.settings.width:
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.settings.width)
        if self.settings.height:
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.settings.height)


@hookimpl
def register_sources(register: Register[Source]) -> None:
    register("camera", CameraSource, CameraSettings)
