"""What a run leaves behind: the audit log, the event stream and the run's counts.

The audit log is the record a reviewer trusts (start, every mode change, every fault's
start and end, every command before it is sent, the end), so a record that cannot be
written halts the arm and ends the run (`RunEnded`): fencekit does not move a robot it
cannot account for. The event stream is for people and dashboards: it never blocks the
loop (a slow reader costs dropped events, counted), but a sink that fails is the same
kind of end as the audit's.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any

from fencekit import faults
from fencekit.audit import AuditLog
from fencekit.config import Config
from fencekit.fault_records import FaultRecords
from fencekit.results import FrameResult, frame_event
from fencekit.telemetry import EventSink, RunStats
from fencekit.types import Mode

log = logging.getLogger("fencekit")


class RunEnded(Exception):
    """Raised inside the loop when the run cannot go on (e.g. the event sink failed)."""


class RunRecords:
    def __init__(
        self, config: Config, counter: faults.FrameCounter, halt: Callable[[str], None]
    ) -> None:
        self.halt = halt
        """Stops the arm (the gate's halt) when a record cannot be written."""
        telemetry = config.telemetry
        self.audit = AuditLog(telemetry.audit, telemetry.audit_fsync)
        """Opened first: a run refused the log (another run holds it) truncates no events file."""
        try:
            sink = EventSink(telemetry.events, telemetry.events_every)
        except BaseException:
            self.audit.close()
            raise
        self.event_sink = sink
        """The sink itself (`events` may be a fault drill's wrapper around it)."""
        self.events = faults.wrap({"events": sink}, config.faults, counter)["events"]
        self.faults = FaultRecords(self.write)
        self.stats = RunStats()
        self.mode: Mode | None = None
        """The mode of the last frame recorded."""

    def write(self, kind: str, **fields: Any) -> None:
        """An audit record; one that cannot be written halts the arm and ends the run."""
        try:
            self.audit.write(kind, **fields)
        except OSError as exc:
            cause = f"audit log failed: {exc}"
            log.critical("%s; halting", cause)
            self.halt(cause)
            raise RunEnded(cause) from exc

    def write_or_log(self, kind: str, **fields: Any) -> None:
        """An audit record on a path that must go on even if the log cannot be written."""
        try:
            self.audit.write(kind, **fields)
        except OSError as exc:
            log.critical("audit log failed writing a %s record: %s", kind, exc)

    def frame(self, r: FrameResult, keep_waiting: Callable[[], None]) -> None:
        """The frame's mode change (audit, log), counts and event."""
        if r.decision.mode != self.mode:
            mode, reason = str(r.decision.mode), r.decision.reason
            self.write("mode", mode=mode, reason=reason, t=r.now, frame=r.frame.index)
            log.info("frame %d: %s (%s)", r.frame.index, r.decision.mode, r.decision.reason)
        changed = r.decision.mode != self.mode or r.command is not None or bool(r.faults)
        self._count_faults(r.faults)
        self.mode = r.decision.mode
        self.stats.record_frame(r.now, r.decision.mode, r.timings_ms)
        t0 = time.perf_counter()
        if self.events.wants(changed):
            timings = dict(r.timings_ms)  # the event's own: "events" is added below
            event = lambda: frame_event(r, timings)  # noqa: E731
            self._emit(event, changed, r.frame.index, r.now, keep_waiting)
        r.timings_ms["events"] = (time.perf_counter() - t0) * 1e3

    def fault_between_frames(self, cause: str, t: float) -> None:
        """A fault no frame carries (a live source that failed to read): its audit record,
        at once, and its count."""
        self.faults.note([cause], t, -1)
        self.faults.end_frame(t, -1)
        self._count_faults([cause])

    def camera(
        self,
        camera: str,
        online: bool,
        cause: str | None,
        t: float,
        keep_waiting: Callable[[], None],
    ) -> None:
        """A camera went offline or came back: an event line of its own (the frames stop
        while it is gone, so no frame's event can say so)."""
        line = {"kind": "camera", "camera": camera, "online": online, "cause": cause, "t": t}
        self._emit(lambda: line, True, -1, t, keep_waiting)

    def _count_faults(self, causes: list[str]) -> None:
        for cause in causes:
            self.stats.faults[cause.split(":")[0]] += 1

    def _emit(
        self,
        event: Callable[[], dict[str, Any]],
        changed: bool,
        frame: int,
        t: float,
        keep_waiting: Callable[[], None],
    ) -> None:
        """Queue an event line; a sink that has failed halts the arm and ends the run."""
        try:
            self.events.emit(event, changed, frame, keep_waiting)
        except OSError as exc:
            cause = f"event sink failed: {exc}"
            log.critical("%s; stopping", cause)
            self.write("fault", cause=cause, t=t, frame=frame)
            self.halt(cause)
            raise RunEnded(cause) from exc

    def close_events(self, t: float) -> None:
        """The last events are written; a failure now (the robot is stopped) is recorded."""
        try:
            self.events.close()
        except OSError as exc:
            cause = f"event sink failed: {exc}"
            log.critical("%s (at the end of the run)", cause)
            self.write_or_log("fault", cause=cause, t=t, frame=-1)

    def end(self, end_reason: str, t: float) -> None:
        """The faults still open end, then the run's end record; the audit log closes."""
        with contextlib.suppress(RunEnded):  # the audit failure is already recorded
            self.faults.end_run(t, -1)
        frames, dropped = self.stats.frames, self.event_sink.dropped
        self.write_or_log("end", reason=end_reason, t=t, frames=frames, events_dropped=dropped)
        self.audit.close()
