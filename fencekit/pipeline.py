"""The frame loop: source -> detector -> zoner -> policy -> controller -> robot.

Every stage runs inside a guard: an exception, a malformed result or a robot
fault becomes a fault cause, the policy turns it into STOP, and the cause is
logged and put in the frame's event. Replays run on the file's own timeline (a
simulated clock), so they are deterministic and can run faster than real time.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from fencekit import faults
from fencekit.audit import AuditLog
from fencekit.capture import CaptureThread
from fencekit.config import Config
from fencekit.controller import MotionController
from fencekit.telemetry import EventSink, RunStats
from fencekit.types import (
    Command,
    Decision,
    Detection,
    Detector,
    FencekitError,
    Frame,
    Mode,
    Policy,
    RobotBackend,
    RobotState,
    Source,
    StageFault,
    ZoneHit,
    Zoner,
)
from fencekit.watchdog import Watchdog

log = logging.getLogger("fencekit")
T = TypeVar("T")


@dataclass
class Stages:
    source: Source
    detector: Detector
    zoner: Zoner
    policy: Policy
    controller: MotionController
    robot: RobotBackend
    frame_counter: faults.FrameCounter = field(default_factory=faults.FrameCounter)


def build_stages(config: Config) -> Stages:
    """Construct every plugin (this loads the model) before any device is opened."""
    built: dict[str, Any] = {}
    for section, choice in config.stages.items():
        try:
            built[section] = choice.build()
        except FencekitError:
            raise
        except Exception as exc:
            raise FencekitError(
                f"{section}: plugin {choice.plugin.name!r} failed to start: "
                f"{type(exc).__name__}: {exc}"
            ) from exc
    counter = faults.FrameCounter()
    built = faults.wrap(built, config.faults, counter)
    return Stages(
        source=built["source"],
        detector=built["detector"],
        zoner=built["zoner"],
        policy=built["policy"],
        controller=MotionController(built["optimizer"], config.motion),
        robot=built["robot"],
        frame_counter=counter,
    )


@dataclass
class FrameResult:
    frame: Frame
    now: float
    detections: list[Detection]
    hits: list[ZoneHit]
    decision: Decision
    command: Command | None
    robot: RobotState
    faults: list[str]
    timings_ms: dict[str, float] = field(default_factory=dict)


class RunEnded(Exception):
    """Raised inside the loop when the run cannot go on (e.g. the event sink failed)."""


class Pipeline:
    def __init__(
        self,
        config: Config,
        stages: Stages | None = None,
        realtime: bool = False,
        max_frames: int | None = None,
        on_frame: Callable[[FrameResult], None] | None = None,
    ):
        self.config = config
        self.stages = stages or build_stages(config)
        self.realtime = realtime
        self.max_frames = max_frames
        self.on_frame = on_frame
        self.stats = RunStats()
        events = EventSink(config.telemetry.events, config.telemetry.events_every)
        counter = self.stages.frame_counter
        self.events = faults.wrap({"events": events}, config.faults, counter)["events"]
        self.audit = AuditLog(config.telemetry.audit, config.telemetry.audit_fsync)
        self.mode: Mode | None = None
        self.robot_state = RobotState(t=0.0)
        self.stop_requested: str | None = None
        self.watchdog: Watchdog | None = None
        self._replay_now = -math.inf
        self.capture: CaptureThread | None = None
        self.dropped_frames = 0

    def request_stop(self, reason: str) -> None:
        """Ask the loop to end after the current frame (signal handlers call this)."""
        self.stop_requested = reason

    def run(self) -> dict[str, Any]:
        s = self.stages
        wall0 = time.perf_counter()
        end_reason = "run aborted"
        self.audit.write(
            "start",
            config_sha256=self.config.sha256,
            config=self.config.path,
            plugins=self.config.plugin_versions(),
        )
        try:
            s.source.open()
            self._start_capture()
            try:
                s.robot.connect()
                self.watchdog = self._start_watchdog()
                try:
                    end_reason = self._loop()
                finally:
                    if self.watchdog is not None:
                        self.watchdog.stop()
                    self._final_stop(end_reason)
                    s.robot.close()
            finally:
                self._stop_capture()
                s.source.close()
        finally:
            self.events.close()
            self._audit("end", reason=end_reason, t=self.robot_state.t, frames=self.stats.frames)
            self.audit.close()
        summary = self.stats.summary(time.perf_counter() - wall0)
        summary["end"] = end_reason
        summary["dropped_frames"] = self.dropped_frames
        return summary

    def _start_capture(self) -> None:
        wanted = self.config.runtime.capture_thread
        if wanted or (wanted is None and self.stages.source.live):
            self.capture = CaptureThread(self.stages.source, self.config.runtime.prefetch_frames)
            self.capture.start()

    def _stop_capture(self) -> None:
        if self.capture is not None:
            self.dropped_frames += self.capture.dropped
            self.capture.close()
            self.capture = None

    def _read(self) -> Frame | None:
        """The next frame, from the capture thread if there is one; None at the end."""
        if self.capture is None:
            return self.stages.source.read()
        while True:
            try:
                return self.capture.read(timeout=0.1)
            except TimeoutError:
                if self.stop_requested:
                    raise RunEnded(self.stop_requested) from None

    def watchdog_timeout(self) -> float | None:
        """The configured limit, else 3 frame periods (at most 0.2 s) when time is real."""
        if self.config.safety.watchdog_s is not None:
            return self.config.safety.watchdog_s
        source = self.stages.source
        if not (source.live or self.realtime):
            return None
        period = 1.0 / source.fps if source.fps and source.fps > 0 else 0.1
        return min(3 * period, 0.2) if source.live else 3 * period

    def _start_watchdog(self) -> Watchdog | None:
        timeout = self.watchdog_timeout()
        if timeout is None:
            return None
        dog = Watchdog(timeout, self._halt)  # the loop records the fault when it gets the trip
        dog.start()
        return dog

    def _loop(self) -> str:
        """Run frames until the source ends, a stop is requested or the run cannot go on."""
        try:
            return self._frames()
        except RunEnded as exc:
            return str(exc)

    def _frames(self) -> str:
        s = self.stages
        wall_start: float | None = None
        t_first: float | None = None
        while self.max_frames is None or self.stats.frames < self.max_frames:
            if self.stop_requested:
                return self.stop_requested
            t0 = time.perf_counter()
            try:
                frame = self._read()
            except RunEnded:
                raise
            except Exception as exc:
                cause = f"source failed: {type(exc).__name__}: {exc}"
                if not s.source.live:
                    return cause
                self._source_fault(cause)
                continue
            if frame is None:
                return "source ended"
            if self.realtime and not s.source.live:
                wall_start, t_first = _pace(frame, wall_start, t_first)
            result = self.step(frame, read_ms=(time.perf_counter() - t0) * 1e3)
            if self.on_frame is not None:
                self.on_frame(result)
        return f"max_frames {self.max_frames} reached"

    def _source_fault(self, cause: str) -> None:
        """A live source failed: STOP now, then reopen it with back-off."""
        now = time.monotonic()
        decision = _safe_decide(self.stages.policy, now, cause)
        self._audit("fault", cause=cause, t=now)
        log.warning("fault -> STOP: %s", cause)
        self.stats.faults["source"] += 1
        if self.stages.controller.last is None or self.stages.controller.last.mode != Mode.STOP:
            self._send(self.stages.controller.force_stop(decision.reason, -1, now), {})
        delay = 0.05
        self._stop_capture()
        while not self.stop_requested:
            try:
                self.stages.source.close()
                self.stages.source.open()
                self._start_capture()
                log.info("source reopened after: %s", cause)
                return
            except Exception as exc:
                log.warning("source still unavailable (%s); retrying in %.2f s", exc, delay)
                time.sleep(delay)
                delay = min(delay * 2, 2.0)

    def step(self, frame: Frame, read_ms: float = 0.0) -> FrameResult:
        """Run one frame through every stage after the source."""
        s = self.stages
        faults: list[str] = []
        timings: dict[str, float] = {"source": read_ms}
        now = self._clock(frame)
        s.frame_counter.frame = frame.index
        if self.watchdog is not None and (tripped := self.watchdog.take_trip()):
            faults.append(tripped)
        state = _timed(timings, "robot_poll", lambda: s.robot.poll(now), faults, "robot poll")
        state = state or RobotState(t=now, fault="robot state unavailable")
        if state.fault:
            faults.append(f"robot: {state.fault}")
        self.robot_state = state
        detections: list[Detection] = []
        if (problem := _check_frame(frame, now, self._max_age())) is not None:
            faults.append(problem)
        elif not faults:  # with a fault already known the answer is STOP: don't wait for it
            got = _timed(timings, "detect", lambda: s.detector.detect(frame), faults, "detector")
            detections = _check_detections(got, faults)
        hits = (
            _timed(
                timings,
                "zone",
                lambda: s.zoner.zones(detections, frame.width, frame.height),
                faults,
                "zoner",
            )
            or []
        )
        decision, command = self._decide(frame, now, hits, faults, timings)
        if command is not None and (failure := self._send(command, timings)) is not None:
            faults.append(failure)
            decision = _safe_decide(s.policy, now, failure)
            s.controller.force_stop(decision.reason, frame.index, now)
        self._note_mode(decision, now, frame.index)
        result = FrameResult(
            frame, now, detections, hits, decision, command, state, faults, timings
        )
        self._record(result)
        if self.watchdog is not None:
            self.watchdog.beat()
        return result

    def _decide(
        self,
        frame: Frame,
        now: float,
        hits: list[ZoneHit],
        faults: list[str],
        timings: dict[str, float],
    ) -> tuple[Decision, Command | None]:
        s = self.stages
        t0 = time.perf_counter()
        cause = "; ".join(faults) if faults else None
        try:
            decision = s.policy.decide(hits, now, cause)
            if cause is not None and decision.mode != Mode.STOP:
                raise StageFault(f"policy returned {decision.mode} during a fault")
        except Exception as exc:
            cause = f"policy raised {type(exc).__name__}: {exc}"
            faults.append(cause)
            decision = Decision(Mode.STOP, f"fault: {cause}")
        timings["policy"] = (time.perf_counter() - t0) * 1e3
        t1 = time.perf_counter()
        try:
            command = s.controller.step(decision, self.robot_state, frame.index, now)
        except Exception as exc:
            cause = str(exc) if isinstance(exc, StageFault) else f"controller raised {exc!r}"
            faults.append(cause)
            decision = _safe_decide(s.policy, now, cause)
            command = s.controller.force_stop(decision.reason, frame.index, now)
        timings["control"] = (time.perf_counter() - t1) * 1e3
        for fault in faults:
            self._audit("fault", cause=fault, t=now, frame=frame.index)
        return decision, command

    def _clock(self, frame: Frame) -> float:
        """Wall-monotonic for live sources; for replays the file's timeline, never going back."""
        if self.stages.source.live:
            return time.monotonic()
        self._replay_now = max(self._replay_now, frame.t_capture)
        return self._replay_now

    def _note_mode(self, decision: Decision, now: float, index: int) -> None:
        if decision.mode != self.mode:
            self._audit("mode", mode=str(decision.mode), reason=decision.reason, t=now, frame=index)

    def _send(self, command: Command, timings: dict[str, float]) -> str | None:
        """Write the command to the audit log first, then send it; the failure, if any."""
        t0 = time.perf_counter()
        self._audit("command", command=command.as_dict())
        failure = None
        try:
            self.stages.robot.execute(command)
        except Exception as exc:
            failure = f"robot execute raised {type(exc).__name__}: {exc}"
            log.error("%s; halting", failure)
            self._audit("fault", cause=failure, t=command.t_decided)
            self._halt(failure)
        self.stats.commands += 1
        timings["robot_send"] = (time.perf_counter() - t0) * 1e3
        return failure

    def _audit(self, kind: str, **fields: Any) -> None:
        try:
            self.audit.write(kind, **fields)
        except OSError as exc:
            cause = f"audit log failed: {exc}"
            log.critical("%s; halting", cause)
            self._halt(cause)
            raise RunEnded(cause) from exc

    def _audit_or_log(self, kind: str, **fields: Any) -> None:
        """An audit record on a path that must go on even if the log cannot be written."""
        try:
            self.audit.write(kind, **fields)
        except OSError as exc:
            log.critical("audit log failed writing a %s record: %s", kind, exc)

    def _halt(self, reason: str) -> None:
        """Halt the robot directly (also from the watchdog thread); never raises."""
        self._audit_or_log("halt", reason=reason)
        try:
            self.stages.robot.halt(reason)
        except Exception as exc:
            log.critical("robot halt failed (%s): %s", reason, exc)

    def _final_stop(self, reason: str) -> None:
        cmd = self.stages.controller.force_stop(f"run ended: {reason}", -1, self.robot_state.t)
        log.info("stopping the robot: %s", reason)
        self._audit_or_log("command", command=cmd.as_dict())
        try:
            self.stages.robot.execute(cmd)
        except Exception as exc:
            log.error("final STOP failed (%s); halting", exc)
            self._halt(cmd.reason)

    def _max_age(self) -> float | None:
        if not self.stages.source.live:
            return self.config.safety.max_frame_age_s
        return self.config.safety.max_frame_age_s or self.watchdog_timeout()

    def _record(self, r: FrameResult) -> None:
        changed = r.decision.mode != self.mode or r.command is not None or bool(r.faults)
        if r.decision.mode != self.mode:
            log.info("frame %d: %s (%s)", r.frame.index, r.decision.mode, r.decision.reason)
        for cause in r.faults:
            self.stats.faults[cause.split(":")[0]] += 1
            log.warning("frame %d: fault -> STOP: %s", r.frame.index, cause)
        self.mode = r.decision.mode
        self.stats.record_frame(r.now, r.decision.mode, r.timings_ms)
        t0 = time.perf_counter()
        try:
            self.events.emit(frame_event(r), changed)
        except OSError as exc:
            cause = f"event sink failed: {exc}"
            log.critical("%s; stopping", cause)
            self._audit("fault", cause=cause, t=r.now, frame=r.frame.index)
            self._halt(cause)
            raise RunEnded(cause) from exc
        r.timings_ms["events"] = (time.perf_counter() - t0) * 1e3


def frame_event(r: FrameResult) -> dict[str, Any]:
    index = {id(d): i for i, d in enumerate(r.detections)}
    return {
        "frame": r.frame.index,
        "t": round(r.now, 6),
        "mode": str(r.decision.mode),
        "reason": r.decision.reason,
        "detections": [d.as_dict() for d in r.detections],
        "zones": [
            {"det": index.get(id(h.detection)), "zone": h.zone, "level": str(h.level)}
            for h in r.hits
        ],
        "command": r.command.as_dict() if r.command else None,
        "robot": r.robot.as_dict(),
        "faults": r.faults,
        "timings_ms": {k: round(v, 3) for k, v in r.timings_ms.items()},
    }


def _timed(
    timings: dict[str, float],
    stage: str,
    call: Callable[[], T],
    faults: list[str],
    label: str,
) -> T | None:
    t0 = time.perf_counter()
    try:
        return call()
    except Exception as exc:
        faults.append(f"{label} raised {type(exc).__name__}: {exc}")
        return None
    finally:
        timings[stage] = (time.perf_counter() - t0) * 1e3


def _safe_decide(policy: Policy, now: float, cause: str) -> Decision:
    try:
        decision = policy.decide([], now, cause)
    except Exception:
        return Decision(Mode.STOP, f"fault: {cause}")
    if decision.mode != Mode.STOP:
        return Decision(Mode.STOP, f"fault: {cause}")
    return decision


def _check_frame(frame: Frame, now: float, max_age: float | None) -> str | None:
    px = frame.pixels
    if not isinstance(px, np.ndarray) or px.dtype != np.uint8 or px.ndim != 3 or px.shape[2] != 3:
        shape = getattr(px, "shape", None)
        return f"source: bad frame {frame.index}: expected HxWx3 uint8, got {shape} {px.dtype}"
    if px.shape[0] == 0 or px.shape[1] == 0:
        return f"source: empty frame {frame.index}"
    if max_age is not None and now - frame.t_capture > max_age:
        return f"source: stale frame {frame.index}: {now - frame.t_capture:.3f} s old"
    return None


def _check_detections(got: object, faults: list[str]) -> list[Detection]:
    if got is None:
        return []
    if not isinstance(got, list) or not all(isinstance(d, Detection) for d in got):
        faults.append(f"detector returned {type(got).__name__}, not a list of Detection")
        return []
    for d in got:
        values = (d.x1, d.y1, d.x2, d.y2, d.score)
        if not all(math.isfinite(v) for v in values):
            faults.append(f"detector returned a non-finite detection {values}")
            return []
    return got


def _pace(frame: Frame, wall_start: float | None, t_first: float | None) -> tuple[float, float]:
    if wall_start is None or t_first is None:
        return time.monotonic(), frame.t_capture
    delay = (frame.t_capture - t_first) - (time.monotonic() - wall_start)
    if delay > 0:
        time.sleep(delay)
    return wall_start, t_first
