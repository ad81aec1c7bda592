"""A run's time: its limits (`Bounds`), and a replay's clock, the file's own timeline made
safe to decide on.

A replay runs on the stamps of its frames, so that it is deterministic and can run faster
than real time. The policy's holds (T_buffer, stop_release) count seconds on this clock, so
the clock must move as the world did: a frame stamped before the last one, or further after
it than a live camera could go unnoticed (the watchdog's bound), is a fault like a live
frame out of order, and the clock steps one frame period over it instead of jumping. The
timeline then continues from that frame's stamp: a stamp glitch costs a STOP and the holds
after it, and never releases one early or freezes the clock.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from fencekit.types import Frame

if TYPE_CHECKING:
    from fencekit.config import SafetyConfig


class ReplayClock:
    """The pipeline clock of a replay: the stamps as they are until they first jump, then
    the sum of the steps between them (one frame period over each jump). Never goes back,
    whatever the stamps (even at 1e300, where an offset would round away)."""

    def __init__(self, period_s: float, max_step_s: float):
        self.period_s = period_s
        self.max_step_s = max_step_s
        """The largest step between two frames' stamps taken as it is."""
        self.now = -math.inf
        self.rebased = False
        """True once the clock has stepped over a jump: it no longer equals the stamps."""
        self.age_reference = -math.inf
        """What this frame's age counts from, on the file's timeline: the newest of its own
        stamp and the one before it (a frame stamped back in time is that much old)."""
        self._last: float | None = None

    @property
    def latest_stamp(self) -> float:
        """The stamp of the frame the clock moved to last, on the file's own timeline."""
        return -math.inf if self._last is None else self._last

    def on_pipeline_clock(self, frame: Frame) -> Frame:
        """The frame stamped on the pipeline's clock, so that the stages after the source
        (a tracker's motion model) see the same continuous time as the policy."""
        t = frame.t_capture
        if self._last is None or not isinstance(t, float | int) or not math.isfinite(t):
            return frame
        return replace(frame, t_capture=self.now + (t - self._last))

    def advance(self, stamp: float | None) -> str | None:
        """Move to a frame stamped `stamp` (None: a frame without a usable stamp, which
        is refused elsewhere: the clock steps one period); why the stamp is not trusted,
        or None."""
        started = math.isfinite(self.now)
        if stamp is None:  # a period passes; the clock no longer equals the stamps
            self.rebased = self.rebased or started
            self.now = self.now + self.period_s if started else 0.0
            return None
        self.age_reference = stamp if self._last is None else max(self._last, stamp)
        if self._last is None:  # the first stamp starts the timeline, after what came before
            self._last = stamp
            self._step_over() if started else self._follow(stamp, 0.0)
            return None
        step = stamp - self._last
        self._last = stamp
        problem = None
        if step < 0:
            problem = f"stamped {-step:.3f} s before the frame before it (out of order)"
        elif step > self.max_step_s:
            bound = self.max_step_s
            problem = f"stamped {step:.3f} s after the frame before it (bound {bound:g} s)"
        if problem is not None:
            self._step_over()
        else:
            self._follow(stamp, step)
        return problem

    def _step_over(self) -> None:
        self.rebased = True
        self.now += self.period_s

    def _follow(self, stamp: float, step: float) -> None:
        self.now = self.now + step if self.rebased else stamp


class Pacer:
    """Paces a replay at its file's rate (`--realtime`): sleeps until each frame's stamp is
    due, never longer than `max_sleep_s` (a stamp further ahead is a fault, not a wait) and
    never past a stop request."""

    def __init__(self, max_sleep_s: float, sleep: Callable[[float], None]):
        self.max_sleep_s = max_sleep_s
        self.sleep = sleep
        """Sleeps at most the given seconds, returning early on a stop request."""
        self._origin: tuple[float, float] | None = None
        """(monotonic time, stamp) the pacing counts from."""

    def wait_for(self, stamp: float) -> None:
        wall = time.monotonic()
        if self._origin is None:
            self._origin = (wall, stamp)
            return
        wall0, stamp0 = self._origin
        delay = (stamp - stamp0) - (wall - wall0)
        if not math.isfinite(delay) or delay > self.max_sleep_s or stamp < stamp0:
            self._origin = (wall, stamp)  # a jump in the stamps: pace on from here
            return
        if delay > 0:
            self.sleep(delay)


@dataclass(frozen=True)
class Bounds:
    """The run's time limits, computed once from `safety` and the cameras' frame periods.

    - `watchdog_s`: STOP if no frame completes the pipeline within this (None: no watchdog,
      a replay as fast as it goes). Default: 3 frame periods, at most 0.2 s live.
    - `send_age_s`: how old (from capture) a frame may be when its command is sent, checked
      at the robot's door; `safety.max_frame_age_s`, else the watchdog's limit.
    - `frame_age_s`: how old a frame may be when it is checked on arrival: the same as at
      sending for a live camera; for a replay only an explicit `safety.max_frame_age_s`
      (its stamps are the file's timeline, checked step by step by the ReplayClock).
    - `replay_step_s`: how far apart two replayed frames' stamps may be: what a live
      camera's watchdog would allow (`safety.watchdog_s`, else 3 frame periods).
    """

    watchdog_s: float | None
    send_age_s: float | None
    frame_age_s: float | None
    replay_step_s: float

    @classmethod
    def of(cls, safety: SafetyConfig, period_s: float, live: bool, realtime: bool) -> Bounds:
        """`period_s`: the longest of the cameras' frame periods."""
        watchdog = safety.watchdog_s
        if watchdog is None and (live or realtime):
            watchdog = min(3 * period_s, 0.2) if live else 3 * period_s
        send = safety.max_frame_age_s or watchdog
        step = safety.watchdog_s if safety.watchdog_s is not None else 3 * period_s
        return cls(watchdog, send, send if live else safety.max_frame_age_s, step)
