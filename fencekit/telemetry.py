"""Events (one JSON line per frame or per change) and the run summary."""

from __future__ import annotations

import contextlib
import json
import math
import queue
import sys
import threading
from array import array
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

from fencekit.types import Mode

EVENT_BACKLOG = 16
"""Events the writer may be behind by; the loop then waits for it (an event is never
dropped), so a slow disk holds at most this many frames' results in memory."""
WAIT_S = 0.1
"""How often a loop waiting on a full backlog looks for a stop request."""
CLOSE_WAIT_S = 2.0
"""How long closing waits for the writer: a hung disk must not keep a stopped run alive."""


def _go_on() -> None:
    return None


class EventSink:
    """Writes JSON lines to a file or stdout on a thread of its own; `every='change'` keeps
    only mode changes, commands and faults.

    The loop hands each frame's event over as a function that builds it, so building and
    encoding it is off the loop (about 0.1 ms a frame after an inference). A write that
    failed is raised by the next `emit`, and by `close` when no emit came after it. A write
    that hangs holds the loop once the backlog is full (the watchdog then halts the arm);
    a stop request ends that wait, and `close` gives up on the writer after CLOSE_WAIT_S,
    raising how many events were not written.
    """

    def __init__(self, target: str | None, every: str = "frame"):
        self.every = every
        self._owned = False
        self._out: IO[str] | None = None
        if target == "-":
            self._out = sys.stdout
        elif target:
            Path(target).parent.mkdir(parents=True, exist_ok=True)
            self._out = open(target, "w", encoding="utf-8")  # noqa: SIM115 - closed in close()
            self._owned = True
        self._events: queue.Queue[Callable[[], dict[str, Any]] | None] = queue.Queue(EVENT_BACKLOG)
        self._failure: BaseException | None = None
        self._failed = False
        self._writer: threading.Thread | None = None

    def wants(self, changed: bool) -> bool:
        """Whether a frame's event would be written: the loop builds it only then."""
        return self._out is not None and (self.every == "frame" or changed)

    def emit(
        self,
        event: Callable[[], dict[str, Any]],
        changed: bool,
        frame: int,
        keep_waiting: Callable[[], None] = _go_on,
    ) -> None:
        """Queue `event()` for writing; raises (OSError) what an earlier write raised.

        On a full backlog it waits, calling `keep_waiting` every WAIT_S (it may raise: a
        stop request)."""
        if self._out is None or not self.wants(changed):
            return
        self._raise_failure()
        if self._writer is None:
            self._writer = threading.Thread(
                target=self._write, args=(self._out,), name="fencekit-events", daemon=True
            )
            self._writer.start()
        while True:
            try:
                self._events.put(event, timeout=WAIT_S)
                return
            except queue.Full:
                keep_waiting()

    def _write(self, out: IO[str]) -> None:
        while (event := self._events.get()) is not None:
            if self._failure is None and not self._failed:
                try:
                    out.write(json.dumps(event(), separators=(",", ":")) + "\n")
                except BaseException as exc:  # the loop raises it at its next emit
                    self._failure = exc

    def _raise_failure(self) -> None:
        """Raise a write failure, once."""
        failure, self._failure = self._failure, None
        if failure is None:
            return
        self._failed = True  # the writer goes on draining without writing
        if isinstance(failure, OSError):
            raise failure
        raise OSError(f"event writer failed: {type(failure).__name__}: {failure}") from failure

    def close(self) -> None:
        """Write what is queued, then flush and close; raises a write failure no emit raised,
        or, when the writer hangs, how many events it did not write."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            with contextlib.suppress(queue.Full):
                self._events.put(None, timeout=CLOSE_WAIT_S)
            writer.join(timeout=CLOSE_WAIT_S)
            if writer.is_alive():  # stuck in a write: its file is left to it
                self._out = None
                raise OSError(
                    f"event writer hung for {CLOSE_WAIT_S:g} s at the end; "
                    f"{self._events.qsize()} queued events not written"
                )
        if self._out is not None:
            out, self._out = self._out, None
            try:
                out.flush()
            finally:
                if self._owned:
                    out.close()
        self._raise_failure()


class TimingHistogram:
    """Mean, max and quantiles of a stream of durations (ms) in fixed memory.

    Why: a run may last for days; keeping every sample grows without bound. The
    counts live in fixed log-spaced bins of relative width GAMMA = (1+ALPHA)/(1-ALPHA),
    each read back at the point within ALPHA of everything in it, and quantiles
    interpolate between order statistics exactly as numpy.percentile does. Error
    bound, for samples in [0, HIGH_MS]: |estimate - exact| <= ALPHA * exact + LOW_MS / 2
    (ALPHA = 1 %, LOW_MS = 1 us: samples below LOW_MS share one bin). Samples above
    HIGH_MS (11.6 days) share one bin read back as the largest sample. Every estimate
    lies within [min, max]; the mean and the max are exact.
    """

    ALPHA = 0.01
    GAMMA = (1 + ALPHA) / (1 - ALPHA)
    LOW_MS = 1e-3
    HIGH_MS = 1e9
    BINS = math.ceil(math.log(HIGH_MS / LOW_MS) / math.log(GAMMA))
    _LOG_GAMMA = math.log(GAMMA)

    def __init__(self) -> None:
        self.counts = array("q", bytes(8 * (self.BINS + 2)))  # underflow, BINS, overflow
        self.n = 0
        self.total = 0.0
        self.min = math.inf
        self.max = -math.inf

    def add(self, ms: float) -> None:
        self.counts[self._bin(ms)] += 1
        self.n += 1
        self.total += ms
        if ms < self.min:
            self.min = ms
        if ms > self.max:
            self.max = ms

    def _bin(self, ms: float) -> int:
        if not ms >= self.LOW_MS:  # also NaN
            return 0
        if ms >= self.HIGH_MS:
            return self.BINS + 1
        return 1 + min(self.BINS - 1, int(math.log(ms / self.LOW_MS) / self._LOG_GAMMA))

    def _value(self, index: int) -> float:
        """The value a bin is read back as."""
        if index == 0:
            return self.LOW_MS / 2
        if index == self.BINS + 1:
            return self.max
        return self.LOW_MS * self.GAMMA ** (index - 1) * 2 * self.GAMMA / (1 + self.GAMMA)

    def quantile(self, q: float) -> float:
        """The q-th percentile (0..100), linear between order statistics like numpy."""
        if self.n == 0:
            return math.nan
        rank = (self.n - 1) * q / 100
        below = math.floor(rank)
        cumulative = np.cumsum(np.frombuffer(self.counts, dtype=np.int64))
        lo, hi = np.searchsorted(cumulative, [below, min(below + 1, self.n - 1)], side="right")
        low, high = self._value(int(lo)), self._value(int(hi))
        estimate = low + (rank - below) * (high - low)
        return min(max(estimate, self.min), self.max)

    def summary(self) -> dict[str, float]:
        return {
            "mean_ms": round(self.total / self.n, 3),
            "p50_ms": round(self.quantile(50), 3),
            "p99_ms": round(self.quantile(99), 3),
            "max_ms": round(self.max, 3),
        }


class RunStats:
    """Per-stage timings (ms, as bounded histograms) and the time spent in each mode on the
    pipeline clock."""

    def __init__(self) -> None:
        self.timings: dict[str, TimingHistogram] = defaultdict(TimingHistogram)
        self.mode_time: dict[str, float] = {str(m): 0.0 for m in Mode}
        self.frames = 0
        self.commands = 0
        self.faults: dict[str, int] = defaultdict(int)
        self.mode_changes = 0
        self._last: tuple[float, Mode] | None = None

    def record_frame(self, now: float, mode: Mode, timings_ms: dict[str, float]) -> None:
        self.frames += 1
        for stage, ms in timings_ms.items():
            self.timings[stage].add(ms)
        if self._last is not None:
            t_prev, mode_prev = self._last
            self.mode_time[str(mode_prev)] += max(0.0, now - t_prev)
            if mode != mode_prev:
                self.mode_changes += 1
        self._last = (now, mode)

    def summary(self, wall_s: float) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "wall_s": round(wall_s, 3),
            "fps": round(self.frames / wall_s, 2) if wall_s > 0 else None,
            "time_per_mode_s": {k: round(v, 3) for k, v in self.mode_time.items()},
            "mode_changes": self.mode_changes,
            "commands": self.commands,
            "faults": dict(self.faults),
            "stages": {stage: h.summary() for stage, h in self.timings.items()},
        }
