"""What makes a frame unusable, checked before anything is decided on it.

contracts.py checks what the plugins return; this module checks what the sources give: a
Frame with a whole-number index, a finite capture time and HxWx3 uint8 pixels; for a live
camera, capture times that only go forward and are not in the future; and, for every
source, a frame no older than the bound (`safety.max_frame_age_s`, else the watchdog's).
A problem here is a fault for the frame (STOP), named for its camera. The same bound is
checked again at the robot's door when the command is sent (fencekit/gate.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from fencekit.contracts import show
from fencekit.results import finite_time
from fencekit.types import Frame, Source

FUTURE_TOLERANCE_S = 0.01
"""A live frame stamped later than now by more than this has an untrustworthy age."""
NO_PIXELS = np.zeros((0, 0, 3), np.uint8)
"""The placeholder frame's pixels, where a camera gave nothing usable."""


class CaptureOrder:
    """A live camera's capture times: each must be later than the one before it (a camera
    that repeats or goes back in time is showing an old picture as new)."""

    def __init__(self) -> None:
        self.last = -math.inf

    def problem(self, index: int, t: float) -> str | None:
        if t < self.last:
            return f"source: frame {index} out of order (captured before the last one)"
        if t == self.last:
            return f"source: frame {index} repeats the last frame's capture time"
        self.last = t
        return None


def frame_problem(
    frame: object,
    now: float,
    max_age: float | None,
    age_reference: float,
    order: CaptureOrder | None,
) -> str | None:
    """Why `frame` cannot be decided on, or None.

    `now` is the pipeline's clock; `age_reference` what a frame's age is counted against
    (now, live; the replay clock's own reference in a replay); `order` the camera's capture
    order for a live source (None for a replay, whose stamps the replay clock checks)."""
    if not isinstance(frame, Frame):
        return f"source returned {type(frame).__name__}, not a Frame: {show(frame)}"
    t = capture_time(frame)
    if not _whole(frame.index) or t is None:
        return f"source: frame with a bad index or capture time: {show(frame)}"
    if (problem := pixels_problem(frame)) is not None:
        return problem
    if order is not None:
        if t > now + FUTURE_TOLERANCE_S:
            return f"source: frame {frame.index} stamped {t - now:.3f} s in the future"
        if (problem := order.problem(frame.index, t)) is not None:
            return problem
    if max_age is not None and age_reference - t > max_age:
        return f"source: stale frame {frame.index}: {age_reference - t:.3f} s old"
    return None


def pixels_problem(frame: Frame) -> str | None:
    px = frame.pixels
    if not isinstance(px, np.ndarray) or px.dtype != np.uint8 or px.ndim != 3 or px.shape[2] != 3:
        shape, dtype = getattr(px, "shape", None), getattr(px, "dtype", type(px).__name__)
        return f"source: bad frame {frame.index}: expected HxWx3 uint8, got {shape} {dtype}"
    if px.shape[0] == 0 or px.shape[1] == 0:
        return f"source: empty frame {frame.index}"
    return None


def usable(frame: object, now: float) -> Frame:
    """The frame, or the placeholder (index -1) that stands for one that is not a Frame."""
    if isinstance(frame, Frame) and _whole(frame.index):
        return frame
    return Frame(NO_PIXELS, -1, now)


def _whole(index: object) -> bool:
    """A whole-number index (a bool is not one, whatever Python says)."""
    return isinstance(index, int) and not isinstance(index, bool)


def capture_time(frame: object) -> float | None:
    """The frame's capture time if it is a finite number, else None."""
    return finite_time(getattr(frame, "t_capture", None))


def received_time(frame: object) -> float | None:
    """When the frame arrived (`t_received`, else its capture time), if finite: a replay's
    clock follows it, so a simulated frame that shows an earlier scene is that much old."""
    received = getattr(frame, "t_received", None)
    return capture_time(frame) if received is None else finite_time(received)


def oldest_capture(frames: Sequence[object]) -> float | None:
    """When the oldest of the frames was captured; None if any stamp is unusable."""
    stamps = [capture_time(f) for f in frames]
    return None if any(t is None for t in stamps) else min(stamps)  # type: ignore[type-var]


def arrival_age(frames: Sequence[object]) -> float:
    """How old the oldest frame already was when it arrived (0 when none says)."""
    ages = [
        r - t
        for f in frames
        if (t := capture_time(f)) is not None and (r := received_time(f)) is not None
    ]
    return max([0.0, *ages])


def period(source: Source) -> float:
    """The source's frame period; 0.1 s when its fps is not a positive finite number."""
    fps = source.fps
    return 1.0 / fps if isinstance(fps, int | float) and math.isfinite(fps) and fps > 0 else 0.1
