"""Events (one JSON line per frame or per change) and the run summary."""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import os
import queue
import select
import stat
import sys
import threading
import time
from array import array
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fencekit.errors import FencekitError, os_reason, shown_path
from fencekit.types import Mode

EVENT_BACKLOG = 16
"""Events the writer may be behind by; beyond it the newest event is dropped and counted (the
loop never waits for a reader). An event holds its frame, so this bounds the memory too."""
WAIT_S = 0.1
"""How often the writer, waiting on a reader that does not read, looks whether closing gave up
on it."""
CLOSE_WAIT_S = 2.0
"""How long closing waits for the writer to write what is queued: a stopped run is never kept
alive longer than CLOSE_WAIT_S + WAIT_S by its events (a stdout that blocks is left to its
writer after CLOSE_WAIT_S)."""

FIFO_READER_WAIT_S = 5.0
"""How long opening a FIFO waits for its reader before the run is refused."""

log = logging.getLogger(__name__)


def _go_on() -> None:
    return None


_STREAM = -1
"""Stands for a stdout that has no file descriptor: it is written through sys.stdout."""


def _stdout_fd() -> int:
    """stdout's file descriptor, written unbuffered (nothing left to flush at exit), or
    _STREAM. Never set non-blocking: the description is shared with the shell."""
    try:
        sys.stdout.flush()
        return sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        return _STREAM


def _open_events(target: str) -> int:
    """The events file opened for writing (a FIFO, socket or device non-blocking), or one
    line naming it. A FIFO gets FIFO_READER_WAIT_S for its reader to open it."""
    shown = shown_path(target)
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC | os.O_NONBLOCK
    deadline = time.monotonic() + FIFO_READER_WAIT_S
    try:
        Path(target).parent.mkdir(parents=True, exist_ok=True)
        while True:
            try:
                fd = os.open(target, flags, 0o666)
                break
            except OSError as exc:  # ENXIO: a FIFO nobody reads yet
                if exc.errno != errno.ENXIO or time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        if stat.S_ISREG(os.fstat(fd).st_mode):
            os.set_blocking(fd, True)
        return fd
    except OSError as exc:
        if exc.errno == errno.ENXIO:
            reason = f"a FIFO nobody opened for reading within {FIFO_READER_WAIT_S:g} s"
        else:
            reason = os_reason(exc)
        raise FencekitError(f"telemetry.events: cannot open {shown}: {reason}") from None
    except ValueError as exc:  # a NUL byte in the path
        raise FencekitError(f"telemetry.events: cannot open {shown}: {exc}") from None


class _GaveUp(Exception):
    """Closing gave up on a reader that does not read."""


class EventSink:
    """Writes JSON lines to a file, a FIFO or stdout on a thread of its own; `every='change'`
    keeps only mode changes, commands and faults.

    Why: events are for people and tools, and a slow reader (a FIFO read a line a second, a
    stuck network disk) must never hold up a decision. The loop hands each frame's event over
    as a function that builds it, so building and encoding it is off the loop, and `emit` never
    waits: an event beyond EVENT_BACKLOG queued ones is dropped, unbuilt, and counted
    (`dropped`). Closing writes what is queued for at most CLOSE_WAIT_S, then gives up on the
    writer; when anything was dropped the stream ends with one line
    `{"kind": "events_dropped", "dropped": N, "written": M}` and the count is logged. A write
    that failed (a full disk) is raised by the next `emit`, and by `close` when no emit came
    after it; so is a close that gave up, with how many events were not written. The audit
    log, not this, is the record that is never dropped.

    A FIFO, socket or device this sink opens is written without blocking (its own open file
    description is set O_NONBLOCK), so a writer waiting on its reader ends when closing gives
    up; a regular file is written as usual.
    """

    def __init__(self, target: str | None, every: str = "frame"):
        self.every = every
        self.dropped = 0
        """Events not written because the writer was EVENT_BACKLOG behind."""
        self.written = 0
        self._accepted = 0
        self._fd: int | None = None
        self._owned = False
        if target == "-":
            self._fd = _stdout_fd()
        elif target:
            self._fd = _open_events(target)
            self._owned = True
        self._events: queue.Queue[Callable[[], dict[str, Any]] | None] = queue.Queue(EVENT_BACKLOG)
        """Events to write; None (when there is room for it) wakes the writer to end."""
        self._closing = threading.Event()
        self._give_up = threading.Event()
        self._failure: BaseException | None = None
        self._failed = False
        self._writer: threading.Thread | None = None

    def wants(self, changed: bool) -> bool:
        """Whether a frame's event would be written: the loop builds it only then."""
        return self._fd is not None and (self.every == "frame" or changed)

    def emit(
        self,
        event: Callable[[], dict[str, Any]],
        changed: bool,
        frame: int,
        keep_waiting: Callable[[], None] = _go_on,
    ) -> None:
        """Queue `event()` for writing, or drop it if the writer is EVENT_BACKLOG behind;
        never waits. Raises (OSError) what an earlier write raised.

        `keep_waiting` is the loop's stop check, kept for callers: nothing here waits."""
        if self._fd is None or not self.wants(changed):
            return
        self._raise_failure()
        if self._writer is None:
            self._writer = threading.Thread(
                target=self._write, args=(self._fd,), name="fencekit-events", daemon=True
            )
            self._writer.start()
        try:
            self._events.put_nowait(event)
        except queue.Full:
            if self.dropped == 0:
                log.warning(
                    "the event reader is %d events behind: events are dropped and counted "
                    "until it catches up (decisions go on)",
                    EVENT_BACKLOG,
                )
            self.dropped += 1
        else:
            self._accepted += 1

    def _write(self, fd: int) -> None:
        try:
            while True:
                try:
                    batch = [self._events.get(timeout=WAIT_S)]
                except queue.Empty:
                    if self._closing.is_set():
                        break
                    continue
                with contextlib.suppress(queue.Empty):
                    while len(batch) < EVENT_BACKLOG and batch[-1] is not None:
                        batch.append(self._events.get_nowait())
                events = [e for e in batch if e is not None]
                if self._failure is None and not self._failed:
                    self._write_batch(fd, events)
                if len(events) < len(batch):
                    break
            if self.dropped and self._failure is None and not self._failed:
                end = {"kind": "events_dropped", "dropped": self.dropped, "written": self.written}
                self._write_all(fd, (json.dumps(end) + "\n").encode())
        except _GaveUp:
            return

    def _write_batch(self, fd: int, batch: list[Callable[[], dict[str, Any]]]) -> None:
        """Build and write the events in one write, up to the first that fails."""
        lines: list[str] = []
        try:
            try:
                for event in batch:
                    lines.append(json.dumps(event(), separators=(",", ":")) + "\n")
            finally:
                self._write_all(fd, "".join(lines).encode("utf-8"))
                self.written += len(lines)
        except _GaveUp:
            raise
        except BaseException as exc:  # the loop raises it at its next emit
            self._failure = exc

    def _write_all(self, fd: int, data: bytes) -> None:
        """Write all of `data`, waiting on a reader that does not read until closing gives up."""
        if fd == _STREAM:  # a stdout without a file descriptor (a test runner's)
            sys.stdout.write(data.decode("utf-8"))
            sys.stdout.flush()
            return
        view = memoryview(data)
        while view:
            if self._give_up.is_set():
                raise _GaveUp
            try:
                view = view[os.write(fd, view) :]
            except BlockingIOError:
                select.select([], [fd], [], WAIT_S)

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
        """Write what is queued for at most CLOSE_WAIT_S, then close; raises a write failure
        no emit raised, or, when the writer could not finish, how many events it did not
        write. Logs how many were dropped."""
        writer, self._writer = self._writer, None
        fd, self._fd = self._fd, None
        hung = False
        if writer is not None:
            self._closing.set()
            with contextlib.suppress(queue.Full):
                self._events.put_nowait(None)
            writer.join(timeout=CLOSE_WAIT_S)
            if writer.is_alive():
                self._give_up.set()
                writer.join(timeout=2 * WAIT_S)
                hung = True
        if self.dropped:
            log.warning(
                "%d events dropped (the event reader was %d behind), %d written",
                self.dropped,
                EVENT_BACKLOG,
                self.written,
            )
        if fd is not None and self._owned and not (writer is not None and writer.is_alive()):
            os.close(fd)  # a writer still in a blocking write keeps its fd (stdout's is not ours)
        if hung:
            raise OSError(
                f"event writer could not finish within {CLOSE_WAIT_S:g} s at the end; "
                f"{self._accepted - self.written} queued events not written, "
                f"{self.dropped} dropped"
            )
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
