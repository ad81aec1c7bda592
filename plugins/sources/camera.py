"""A local camera by index or device path (V4L2 / USB).

On Linux's V4L2 backend, OpenCV's `CAP_PROP_POS_MSEC` is the driver's buffer timestamp: the
kernel's `CLOCK_MONOTONIC` (the clock `time.monotonic()` reads) when the driver filled the
buffer, for UVC cameras the start of the frame's transfer. That is the frame's sensor time;
`latency_s` adds what no clock shows (exposure, the camera's own processing). A backend that
gives no timestamp (not V4L2, or 0 before the first buffer) falls back to the read time, and
the start-up log says which one a camera got (docs/CAMERAS.md).
"""

from __future__ import annotations

from pydantic import Field

from fencekit.plugin import PluginSettings, Register, Source, hookimpl

from ._capture import CaptureSource
from ._clock import latency_field, max_sensor_age_field


class CameraSettings(PluginSettings):
    device: int | str = Field(0, description="camera index (0) or device path (/dev/video0)")
    width: int | None = Field(None, gt=0)
    height: int | None = Field(None, gt=0)
    fps: float | None = Field(None, gt=0)
    latency_s: float = latency_field()
    max_sensor_age_s: float = max_sensor_age_field()


def v4l2_buffer_time(backend: str, pos_msec: float) -> float | None:
    """The V4L2 driver's buffer time on the monotonic clock from OpenCV's reading, or None
    when the backend is not V4L2 or gave no time (0, negative, not finite)."""
    if backend != "V4L2" or not (pos_msec > 0 and pos_msec < float("inf")):
        return None
    return pos_msec / 1e3


class CameraSource(CaptureSource):
    """A live camera (V4L2 index or /dev/videoN), stamped with the driver's buffer time."""

    live = True

    def __init__(self, settings: CameraSettings):
        super().__init__(
            settings.device,
            f"camera {settings.device!r}",
            settings.fps,
            latency_s=settings.latency_s,
            max_sensor_age_s=settings.max_sensor_age_s,
        )
        self.settings = settings
        self._backend = ""

    def open(self) -> None:
        import cv2

        super().open()
        assert self.cap is not None
        if self.settings.width:
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.settings.width)
        if self.settings.height:
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.settings.height)

    def sensor_time(self) -> float | None:
        import cv2

        if self.cap is None:
            return None
        if not self._backend:
            try:
                self._backend = str(self.cap.getBackendName())
            except cv2.error:
                self._backend = "unknown"
        return v4l2_buffer_time(self._backend, float(self.cap.get(cv2.CAP_PROP_POS_MSEC)))


@hookimpl
def register_sources(register: Register[Source]) -> None:
    register("camera", CameraSource, CameraSettings)
