"""When a live camera's picture was taken, on this machine's `time.monotonic()`.

A camera with a clock says when it exposed a frame: an RTSP stream in its RTP timestamps,
tied to wall time by its RTCP sender reports; a V4L2 driver in its buffer timestamp (the
kernel's monotonic clock). `sensor_stamp` turns that into `Frame.t_capture`, less the
configured `latency_s`, and refuses a time that cannot be true: a frame stamped in the future
or older than any buffer holds says the camera's clock is not synchronised with this one
(NTP/PTP), and such a frame would otherwise be decided with an age that is not its own.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from pydantic import Field

from fencekit.plugin import StageFault

NTP_UNIX_OFFSET_S = 2_208_988_800
"""Seconds from the NTP epoch (1900) to the Unix epoch (1970)."""
FUTURE_TOLERANCE_S = 0.005
"""A sensor time this far after the read is still taken as now (clock granularity); any
more means the camera's clock runs ahead of this machine's."""


def latency_field() -> Any:
    """The `latency_s` setting every live source takes."""
    return Field(
        0.0,
        ge=0,
        le=5,
        allow_inf_nan=False,
        description="glass-to-sensor-time delay no clock shows (exposure, the camera's "
        "encoder before it stamps), s; subtracted from every frame's capture time, so it is "
        "part of every frame's age (docs/CAMERAS.md)",
    )


def max_sensor_age_field() -> Any:
    """The `max_sensor_age_s` setting of sources that read a camera's clock."""
    return Field(
        5.0,
        gt=0,
        le=60,
        allow_inf_nan=False,
        description="a frame whose sensor time says it is older than this when it is read is "
        "a clock fault (the camera's clock is not synchronised), s; the pipeline's own, "
        "tighter bound (safety.max_frame_age_s) refuses old frames whatever this is",
    )


def wall_to_monotonic(wall_s: float, now_wall: float, now_mono: float) -> float:
    """A wall-clock (Unix) time on the monotonic clock, by the offset read just now."""
    return wall_s - (now_wall - now_mono)


def ntp_ns_to_monotonic(ntp_ns: int, now_wall: float, now_mono: float) -> float:
    """An NTP time in ns since 1900 (a GStreamer `timestamp/x-ntp` reference) on the
    monotonic clock."""
    return wall_to_monotonic(ntp_ns / 1e9 - NTP_UNIX_OFFSET_S, now_wall, now_mono)


def sensor_stamp(
    sensor: float | None,
    received: float,
    latency_s: float,
    camera: str,
    max_age_s: float,
) -> float:
    """`Frame.t_capture` for a frame read at `received` whose sensor says `sensor` (None: the
    camera has no clock, so the read time stands for it). Raises StageFault naming the camera
    when the sensor time is in the future or older than `max_age_s`."""
    if sensor is None:
        return received - latency_s
    age = received - sensor
    if age < -FUTURE_TOLERANCE_S:
        raise StageFault(
            f"{camera}: sensor time is {-age:.3f} s in the future of this machine's clock; "
            "the camera's clock is not synchronised (NTP/PTP)"
        )
    if age > max_age_s:
        raise StageFault(
            f"{camera}: sensor time says the frame is {age:.3f} s old when read (more than "
            f"max_sensor_age_s {max_age_s:g}); the camera's clock is not synchronised "
            "(NTP/PTP), or the stream is that far behind"
        )
    return min(sensor, received) - latency_s


class Backoff:
    """Reconnect back-off for a live source: after each failure the next `open()` is refused
    without touching the camera until the delay has passed; the delay doubles up to `cap_s`
    and a delivered frame resets it. `open()` refuses rather than sleeps, so the loop (which
    retries on its own schedule) is never blocked and a stop request is heard at once."""

    def __init__(
        self, first_s: float, cap_s: float, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.first_s = first_s
        self.cap_s = max(cap_s, first_s)
        self.clock = clock
        self.failures = 0
        self.retry_at = 0.0

    @property
    def delay_s(self) -> float:
        """The wait after the latest failure."""
        if self.failures == 0:
            return 0.0
        return min(self.first_s * 2 ** (self.failures - 1), self.cap_s)

    def failed(self) -> None:
        self.failures += 1
        self.retry_at = self.clock() + self.delay_s

    def succeeded(self) -> None:
        self.failures = 0
        self.retry_at = 0.0

    def wait_left(self) -> float:
        """Seconds until the next attempt is allowed (0 when it is)."""
        return max(self.retry_at - self.clock(), 0.0)
