"""The frame loop: cameras (source -> detector -> tracker -> zoner) -> policy -> controller
-> robot.

Every stage runs inside a guard: an exception, a value outside its contract
(fencekit.contracts), a stage that does not answer in time or a robot fault
becomes a fault cause, the policy turns it into STOP, and the cause is logged and
put in the frame's event. One rule is enforced in one place, `_execute`, the only
door to the robot: no move leaves while any fault is active, or on a decision
older than the bound. Replays run on the file's own timeline (a simulated clock),
so they are deterministic and can run faster than real time. With several cameras
(`cameras:`), each frame of the loop is one frame from every camera; their zone hits meet
at the policy, so the most restrictive camera wins, and a fault on any camera is a fault.
"""

from __future__ import annotations

import contextlib
import logging
import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from fencekit import faults
from fencekit.audit import AuditLog
from fencekit.capture import CaptureThread
from fencekit.config import CAMERA_SECTIONS, Config
from fencekit.contracts import (
    ContractViolation,
    check_decision,
    check_decision_floor,
    check_robot_state,
    show,
    what,
)
from fencekit.controller import MotionController
from fencekit.fault_records import FaultRecords
from fencekit.gate import SEND_WAIT_S, RobotGate
from fencekit.observers import FrameObserver, Observers, RunContext
from fencekit.perception import Camera, CameraLane
from fencekit.results import FrameResult, frame_event
from fencekit.telemetry import EventSink, RunStats
from fencekit.tick import Tick, guarded
from fencekit.timeline import Pacer, ReplayClock
from fencekit.types import (
    Command,
    Decision,
    Detector,
    DurationProblem,
    DurationSolver,
    FencekitError,
    Frame,
    Mode,
    Policy,
    RobotBackend,
    RobotState,
    Solution,
    Source,
    Tracker,
    ZoneHit,
    Zoner,
)
from fencekit.watchdog import Watchdog
from fencekit.worker import StageBusy, StageHung, StageWorker

if TYPE_CHECKING:
    from fencekit.views.hub import Views

log = logging.getLogger("fencekit")
T = TypeVar("T")
SOLVER_GRACE_S = 0.2
"""A solve still running this long after a stop request is abandoned."""
STOP_POLL_S = 0.01
"""How often the stop thread looks for a stop request (a signal)."""
FUTURE_TOLERANCE_S = 0.01
"""A live frame stamped later than now by more than this has an untrustworthy age."""
_NO_PIXELS = np.zeros((0, 0, 3), np.uint8)
RETIRE_S = 1.0
"""At the end of a run, how long the stage calls still in flight (an inference a signal
interrupted: 20-150 ms here) may take to finish before their threads are left behind."""
LATENCY_WINDOW = 31
"""Frames in the running median of capture-to-command latency handed to the tracker."""


@dataclass
class Stages:
    """The built plugins. source, detector, zoner and tracker are the first camera's;
    `more_cameras` the others, when the config has `cameras:`."""

    source: Source
    detector: Detector
    zoner: Zoner
    policy: Policy
    controller: MotionController
    robot: RobotBackend
    frame_counter: faults.FrameCounter = field(default_factory=faults.FrameCounter)
    tracker: Tracker | None = None
    camera_name: str = "main"
    more_cameras: list[Camera] = field(default_factory=list)

    def cameras(self) -> list[Camera]:
        first = Camera(self.camera_name, self.source, self.detector, self.zoner, self.tracker)
        return [first, *self.more_cameras]


def build_stages(config: Config) -> Stages:
    """Construct every plugin (this loads the models) before any device is opened."""
    counter = faults.FrameCounter()
    shared = {k: c for k, c in config.stages.items() if k not in CAMERA_SECTIONS}
    built = _build(shared, config, counter, None)
    several = bool(config.cameras)
    first, *more = (
        _camera(name, sections, config, counter, several)
        for name, sections in config.perception().items()
    )
    return Stages(
        source=first.source,
        detector=first.detector,
        zoner=first.zoner,
        policy=built["policy"],
        controller=MotionController(built["optimizer"], config.motion),
        robot=built["robot"],
        frame_counter=counter,
        tracker=first.tracker,
        camera_name=first.name,
        more_cameras=more,
    )


def _camera(
    name: str,
    sections: dict[str, Any],
    config: Config,
    counter: faults.FrameCounter,
    several: bool,
) -> Camera:
    built = _build(sections, config, counter, name if several else None)
    return Camera(name, built["source"], built["detector"], built["zoner"], built.get("tracker"))


def _build(
    choices: dict[str, Any], config: Config, counter: faults.FrameCounter, camera: str | None
) -> dict[str, Any]:
    """Each plugin of `choices` built (faults wrapped in as planned); a failure names it,
    under `cameras.NAME.` for one of several cameras."""
    path = f"cameras.{camera}." if camera is not None else ""
    built: dict[str, Any] = {}
    for section, choice in choices.items():
        try:
            built[section] = choice.build()
        except FencekitError:
            raise
        except Exception as exc:
            raise FencekitError(
                f"{path}{section}: plugin {choice.plugin.name!r} failed to start: "
                f"{type(exc).__name__}: {exc}"
            ) from exc
    return faults.wrap(built, config.faults, counter, camera)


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
        clock: Callable[[], float] = time.monotonic,
        observers: Sequence[FrameObserver] = (),
    ):
        self.config = config
        self.stages = stages or build_stages(config)
        self.views: Views | None = None
        """The video file and the web view when telemetry asks for them; fed the newest
        result after each frame, off this thread (fencekit.views)."""
        if config.telemetry.video or config.telemetry.web is not None:
            from fencekit.views.hub import Views

            cameras = [camera.name for camera in self.stages.cameras()]
            self.views = Views(
                config.telemetry, self.stages.zoner, self.stages.source, self.counts, cameras
            )
        self.observers = Observers([*([self.views] if self.views else []), *observers])
        """Told of every result after each frame (fencekit.observers): the views, recorders,
        publishers; each guarded, none can hold up the loop."""
        self._holds_halted = 0
        self.realtime = realtime
        self.max_frames = max_frames
        self.on_frame = on_frame
        self.clock = clock
        self.stats = RunStats()
        self.audit = AuditLog(config.telemetry.audit, config.telemetry.audit_fsync)
        """Opened first: a run refused the log (another run holds it) truncates no events file."""
        try:
            events = EventSink(config.telemetry.events, config.telemetry.events_every)
        except BaseException:
            self.audit.close()
            raise
        self.event_sink = events
        """The sink itself (`events` may be a fault drill's wrapper around it)."""
        counter = self.stages.frame_counter
        self.events = faults.wrap({"events": events}, config.faults, counter)["events"]
        self.fault_records = FaultRecords(self._audit)
        self.mode: Mode | None = None
        self.robot_state = RobotState(t=0.0)
        self.stop_requested: str | None = None
        self.watchdog: Watchdog | None = None
        self.replay_clock: ReplayClock | None = None
        """The file's timeline for a replay (None for live sources, which run on `clock`)."""
        self.dropped_frames = 0
        self._labels = {name: f"{name} {c.plugin.name!r}" for name, c in config.stages.items()}
        self.lanes = self._lanes(clock)
        self.policy_worker = (
            self.lanes[0].worker if len(self.lanes) == 1 else StageWorker("policy", clock)
        )
        """With one camera the policy lives on its worker (its job ends with the decision)."""
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._tracking = any(lane.camera.tracker is not None for lane in self.lanes)
        """A tracker is handed the latency; without one it is not kept."""
        self._solver_worker = StageWorker("optimizer", clock)
        self._stop_at: float | None = None
        self.watchdog_trips = 0
        self.gate = RobotGate(
            self.stages.robot,
            self._labels["robot"],
            self._force_stop,
            self._audit,
            self._audit_or_log,
            self.fault_records,
            clock,
            self.decision_bound,
            lambda: self.stop_requested,
            self._raised,
        )
        """The only door to the robot (fencekit/gate.py)."""
        self._ended = False
        self._stop_thread_off = False
        self.abandoned: list[str] = []
        """Stage threads still inside a plugin when the run ended (fencekit run then exits
        without waiting for them)."""
        self._stop_halt_claim = threading.Lock()
        """Taken, never released, by whoever sends a stop request's halt: it is owed once.
        Claimed without blocking, so it cannot hold up a halt (unlike the send lock)."""

    def _lanes(self, clock: Callable[[], float]) -> list[CameraLane]:
        cameras = self.stages.cameras()
        if len({bool(c.source.live) for c in cameras}) > 1:
            raise FencekitError("cameras: all live or all replays (a replay's clock is its file)")
        several = len(cameras) > 1
        policy = {"policy": self._labels["policy"]}
        return [CameraLane(c, self._camera_labels(c) | policy, several, clock) for c in cameras]

    def _camera_labels(self, camera: Camera) -> dict[str, str]:
        """`detector 'yolov8-onnx'`: each perception stage by the plugin the config chose."""
        choices = self.config.perception().get(camera.name, {})
        return {
            stage: f"{stage} {choices[stage].plugin.name!r}"
            if stage in choices
            else f"{stage} {type(getattr(camera, stage)).__name__!r}"
            for stage in CAMERA_SECTIONS
        }

    def counts(self) -> tuple[int, int]:
        """Frames the live capture has dropped so far, and watchdog trips (for the views)."""
        dropped = sum(lane.capture.dropped for lane in self.lanes if lane.capture)
        return self.dropped_frames + dropped, self.watchdog_trips

    def request_stop(self, reason: str) -> None:
        """End the run: the robot is halted at once (by the stop thread) and the loop ends
        without waiting for a hung stage. Safe in a signal handler: it takes no lock."""
        if self.stop_requested is None:
            self._stop_at = time.monotonic()
            self.stop_requested = reason

    def hold_stop(self, reason: str) -> None:
        """Halt the arm now and refuse every move for the rest of the run (an observer's
        stop command: integrations may make the cell stricter, never release it)."""
        if self.gate.hold(reason):
            log.warning("stop held for the rest of the run: %s", reason)
        # the stop thread halts for it (within STOP_POLL_S): after the loop has ended it is
        # gone, so nothing reaches the robot after the final STOP

    def run(self) -> dict[str, Any]:
        wall0 = time.perf_counter()
        end_reason = "run aborted"
        self.audit.write(
            "start",
            config_sha256=self.config.sha256,
            config=self.config.path,
            plugins=self.config.plugin_versions(),
        )
        halter = threading.Thread(target=self._halt_on_stop, name="fencekit-stop", daemon=True)
        try:
            self._open_sources()
            try:
                self._connect_robot()
                halter.start()
                self.watchdog = self._start_watchdog()
                try:
                    self.observers.start(self._run_context())
                    end_reason = self._loop()
                finally:
                    if self.watchdog is not None:
                        self.watchdog.stop()
                    self._stop_halter(halter)
                    self.gate.final_stop(end_reason, self.robot_state.t)
                    self._close_robot()
            finally:
                self._close_sources()
        finally:
            self._ended = True
            self.abandoned = self._retire_workers()
            self._close_events()
            self._end_records(end_reason)
            self.audit.close()
            self.observers.close()
        summary = self.stats.summary(time.perf_counter() - wall0)
        summary["end"] = end_reason
        summary["dropped_frames"] = self.dropped_frames
        summary["events_dropped"] = self.event_sink.dropped
        if len(self.lanes) > 1:
            summary["cameras"] = {
                lane.camera.name: {
                    "frames": lane.frames,
                    "faults": lane.faults,
                    "frames_with_people": lane.people,
                }
                for lane in self.lanes
            }
        return summary

    def _run_context(self) -> RunContext:
        cameras = tuple((lane.camera.name, lane.camera.zoner) for lane in self.lanes)
        return RunContext(
            self.config, self.stages.source, self.stages.zoner, self.hold_stop, self.counts, cameras
        )

    def _retire_workers(self) -> list[str]:
        """Let every stage call still in flight finish and end the workers' threads; the
        names of those still running after RETIRE_S (a hung plugin), each logged."""
        workers = {id(w): w for w in [lane.worker for lane in self.lanes]}
        workers |= {id(self.policy_worker): self.policy_worker}
        workers |= {id(self._solver_worker): self._solver_worker}
        end = time.monotonic() + RETIRE_S
        stuck = [w.name for w in workers.values() if not w.retire(max(end - time.monotonic(), 0.0))]
        for name in stuck:
            log.error("stage thread %s still inside its plugin after %g s", name, RETIRE_S)
        return stuck

    def _close_events(self) -> None:
        """The last events are written; a failure now (the robot is stopped) is recorded."""
        try:
            self.events.close()
        except OSError as exc:
            cause = f"event sink failed: {exc}"
            log.critical("%s (at the end of the run)", cause)
            self._audit_or_log("fault", cause=cause, t=self.robot_state.t, frame=-1)

    def _stop_halter(self, halter: threading.Thread) -> None:
        """The loop is over: the stop thread ends (a halt it is sending finishes first), so
        nothing reaches the robot or the audit log after the final STOP and the end. A stop
        request or a held stop the loop saw before the stop thread did is halted for here,
        before that STOP."""
        self._stop_thread_off = True
        if halter.is_alive():
            halter.join(timeout=2 * SEND_WAIT_S)
        self._halt_for_holds()
        self._halt_for_stop_request()

    def _halt_on_stop(self) -> None:
        """The stop thread: polls, so that a signal handler needs no lock to wake it."""
        while not (self._ended or self._stop_thread_off):
            self._halt_for_holds()
            if self._halt_for_stop_request():
                return
            time.sleep(STOP_POLL_S)

    def _halt_for_holds(self) -> None:
        """Halt once for each stop an observer has asked to hold since the last look."""
        holds = self.gate.holds
        for reason in holds[self._holds_halted :]:
            self.gate.trip(f"stop held: {reason}")
        self._holds_halted = len(holds)

    def _halt_for_stop_request(self) -> bool:
        """Halt for the stop request, if there is one and nobody has yet; True if there is."""
        reason = self.stop_requested
        if reason is None:
            return False
        if self._stop_halt_claim.acquire(blocking=False):
            self.gate.trip(f"stop requested: {reason}")
        return True

    def _end_records(self, end_reason: str) -> None:
        with contextlib.suppress(RunEnded):  # the audit failure is already recorded
            self.fault_records.end_run(self.robot_state.t, -1)
        t, frames = self.robot_state.t, self.stats.frames
        dropped = self.event_sink.dropped
        self._audit_or_log("end", reason=end_reason, t=t, frames=frames, events_dropped=dropped)

    def _open_sources(self) -> None:
        """Open every camera's source (closing those opened if one fails) and its capture."""
        opened: list[CameraLane] = []
        try:
            for lane in self.lanes:
                lane.camera.source.open()
                opened.append(lane)
            self._check_replay_rates()
            for lane in self.lanes:
                self._start_capture(lane)
        except BaseException:
            for lane in reversed(opened):
                self._stop_capture(lane)
                with contextlib.suppress(Exception):
                    lane.camera.source.close()
            raise

    def _check_replay_rates(self) -> None:
        """Replays are paired frame by frame, so their frame rates must agree (live cameras
        each give their newest frame, whatever their rates)."""
        if self.stages.source.live or len(self.lanes) < 2:
            return
        rates = {lane.camera.name: 1.0 / _period(lane.camera.source) for lane in self.lanes}
        if max(rates.values()) - min(rates.values()) > 1e-6 * max(rates.values()):
            shown = ", ".join(f"{name} {fps:g} fps" for name, fps in rates.items())
            raise FencekitError(
                f"cameras: replays at different frame rates ({shown}) cannot be paired frame "
                "by frame; set each source's fps"
            )

    def _close_sources(self) -> None:
        for lane in self.lanes:
            self._stop_capture(lane)
        for lane in self.lanes:
            try:
                lane.camera.source.close()
            except BaseException as exc:
                log.error("%s close raised %s", lane.labels["source"], self._raised(exc, "source"))

    def _start_capture(self, lane: CameraLane) -> None:
        wanted = self.config.runtime.capture_thread
        source = lane.camera.source
        if wanted or (wanted is None and source.live):
            prefetch = self.config.runtime.prefetch_frames
            lane.capture = CaptureThread(source, prefetch, _preparer(lane.camera.detector))
            lane.capture.start()

    def _stop_capture(self, lane: CameraLane) -> None:
        if lane.capture is not None:
            self.dropped_frames += lane.capture.dropped
            lane.capture.close()
            lane.capture = None

    def _read(self, lane: CameraLane) -> Frame | None:
        """The camera's next frame, from its capture thread if it has one; None at the end."""
        if lane.capture is None:
            return lane.camera.source.read()
        while True:
            try:
                return lane.capture.read(timeout=0.1)
            except TimeoutError:
                self._keep_waiting()

    def _keep_waiting(self) -> None:
        """Called while the loop waits on a stage: a stop request ends the wait."""
        if self.stop_requested:
            raise RunEnded(self.stop_requested)

    def _solver_wait(self) -> None:
        """A solve still running SOLVER_GRACE_S after a stop request is abandoned (a fault:
        the controller stops the arm), so a hung optimizer cannot keep the process alive."""
        if self._stop_at is not None and time.monotonic() - self._stop_at > SOLVER_GRACE_S:
            raise StageHung(f"abandoned after the stop request ({self.stop_requested})")

    def _guard_solver(self) -> None:
        """Put the optimizer on its worker (also when a caller swapped the controller)."""
        controller = self.stages.controller
        if not isinstance(controller.solver, SolverOnWorker):
            controller.solver = SolverOnWorker(
                controller.solver, self._solver_worker, self._solver_wait
            )

    def watchdog_timeout(self) -> float | None:
        """The configured limit, else 3 frame periods (at most 0.2 s) when time is real."""
        if self.config.safety.watchdog_s is not None:
            return self.config.safety.watchdog_s
        live = bool(self.stages.source.live)
        if not (live or self.realtime):
            return None
        period = max(_period(lane.camera.source) for lane in self.lanes)
        return min(3 * period, 0.2) if live else 3 * period

    def decision_bound(self) -> float | None:
        """How old (wall clock, from capture) a frame may be when its command is sent."""
        return self.config.safety.max_frame_age_s or self.watchdog_timeout()

    def _start_watchdog(self) -> Watchdog | None:
        timeout = self.watchdog_timeout()
        if timeout is None:
            return None
        dog = Watchdog(timeout, self._watchdog_trip, self.clock)
        dog.start()
        return dog

    def _loop(self) -> str:
        """Run frames until the source ends, a stop is requested or the run cannot go on."""
        try:
            return self._frames()
        except RunEnded as exc:
            return str(exc)

    def _frames(self) -> str:
        live = bool(self.stages.source.live)
        pacer = Pacer(self.replay_step_bound(), self._sleep_unless_stopped)
        while self.max_frames is None or self.stats.frames < self.max_frames:
            if self.stop_requested:
                return self.stop_requested
            t0 = time.perf_counter()
            frames: list[object] = []
            for lane in self.lanes:
                try:
                    frame = self._read(lane)
                except RunEnded:
                    raise
                except BaseException as exc:
                    cause = f"{lane.named('source failed')}: {self._raised(exc, 'source read')}"
                    if not live:
                        return cause
                    self._source_fault(lane, cause)
                    break
                if frame is None:
                    return lane.named("source ended")
                frames.append(frame)
            if len(frames) < len(self.lanes):
                continue
            first = frames[0]
            if self.realtime and not live and (stamp := _capture_time(first)) is not None:
                pacer.wait_for(stamp)
            result = self.step(first, (time.perf_counter() - t0) * 1e3, frames[1:])
            self.observers.observe(result)
            if self.on_frame is not None:
                self.on_frame(result)
        return f"max_frames {self.max_frames} reached"

    def _source_fault(self, lane: CameraLane, cause: str) -> None:
        """A live source failed: STOP now, then reopen it with back-off."""
        now = self.clock()
        self.fault_records.note([cause], now, -1)
        self.fault_records.end_frame(now, -1)
        self.gate.tell_policy_later([cause])
        self.stats.faults[cause.split(":")[0]] += 1
        lane.faults += 1
        if self.stages.controller.last is None or self.stages.controller.last.mode != Mode.STOP:
            stop = self.stages.controller.force_stop(f"fault: {cause}", -1, now)
            self.gate.send(stop, [cause], None, {})
            self.stats.commands += 1
        delay = 0.05
        self._stop_capture(lane)
        source = lane.camera.source
        while not self.stop_requested:
            try:
                source.close()
                source.open()
                self._start_capture(lane)
                log.info("%s reopened after: %s", lane.labels["source"], cause)
                return
            except BaseException as exc:
                reason = self._raised(exc, "source open")
                log.warning("source still unavailable (%s); retrying in %.2f s", reason, delay)
                self._sleep_unless_stopped(delay)
                delay = min(delay * 2, 2.0)

    def _sleep_unless_stopped(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while self.stop_requested is None and (left := end - time.monotonic()) > 0:
            time.sleep(min(left, STOP_POLL_S))

    def step(
        self, frame: object, read_ms: float = 0.0, others: Sequence[object] = ()
    ) -> FrameResult:
        """Run one frame (and one of every other camera, `others`) through every stage after
        the sources: phases of one record (fencekit/tick.py), each adding to what the ones
        before it found. The rule about what may reach the robot is the gate's alone."""
        tick = self._begin([frame, *others], read_ms)
        self._poll(tick)
        self._perceive(tick)
        self._decide(tick)
        self._control(tick)
        self._send(tick)
        return self._finish(tick)

    def _begin(self, read: list[object], read_ms: float) -> Tick:
        """The frame's clock and checks, and the faults that stand before it (the gate's)."""
        arrived = self._lane_frames(read)
        live = bool(self.stages.source.live)
        started = time.perf_counter() - read_ms / 1e3
        captured = _oldest_capture(arrived) if live else self.clock()
        clock_problems: list[str] = []
        now = self._clock(arrived, clock_problems)
        problems = [
            p
            for lane, f in zip(self.lanes, arrived, strict=True)
            if (p := self._check_frame(lane, f, now))
        ]
        problems += clock_problems
        frames = [
            f if isinstance(f, Frame) and isinstance(f.index, int) else Frame(_NO_PIXELS, -1, now)
            for f in arrived
        ]
        if self.replay_clock is not None and self.replay_clock.rebased:
            frames = [self.replay_clock.on_pipeline_clock(f) for f in frames]
        tick = Tick(frames, now, captured, self.decision_bound(), started, frame_problems=problems)
        tick.timings_ms["source"] = read_ms
        self.stages.frame_counter.frame = tick.index
        tick.trips, tick.tripped = self.gate.trips, self.gate.tripped
        tick.faults.extend(self.gate.standing())
        return tick

    def _poll(self, tick: Tick) -> None:
        """The robot's state; one it cannot give, or gives wrong, is a fault."""
        label = f"{self._labels['robot']} poll"
        with tick.timed("robot_poll"):
            state = guarded(
                tick,
                label,
                lambda: check_robot_state(self.stages.robot.poll(tick.now)),
                self._raised,
            )
        if state is None:
            state = RobotState(t=tick.now, fault="robot state unavailable")
        elif state.fault:
            tick.fault(f"robot: {state.fault}")
        tick.state = self.robot_state = state

    def _perceive(self, tick: Tick) -> None:
        """Every camera's chain, started together and collected in camera order, when the
        frame can be used at all (any fault but a standing trip means STOP anyway); with
        one camera its chain ends with the policy's decision."""
        tick.faults.extend(tick.frame_problems)
        if not tick.only_the_trip():
            return
        latency = statistics.median(self._latencies) if self._latencies else 0.0
        decide = None
        if len(self.lanes) == 1:
            policy, now, cause = self.stages.policy, tick.now, "; ".join(tick.faults) or None
            decide = lambda hits: checked_decision(policy, hits, now, cause)  # noqa: E731
        t0 = time.perf_counter()
        tickets = [
            lane.start(f, latency, decide) for lane, f in zip(self.lanes, tick.frames, strict=True)
        ]
        tick.seen = [
            lane.finish(t, tick.deadline, self._keep_waiting)
            for lane, t in zip(self.lanes, tickets, strict=True)
        ]
        for one in tick.seen:
            tick.timings_ms.update(one.timings)
            if one.fault is not None:
                tick.fault(one.fault)
        if len(self.lanes) > 1:
            tick.timings_ms["perceive"] = (time.perf_counter() - t0) * 1e3

    def _decide(self, tick: Tick) -> None:
        """The policy's decision: the one the camera's job made, else asked now (with the
        faults as the cause); STOP when it gives none, and it hears the faults later."""
        seen = tick.seen
        decision = seen[0].decision if len(seen) == 1 else None
        if decision is None and len(seen) == 1 and seen[0].policy_fault is not None:
            tick.fault(seen[0].policy_fault)
        elif decision is None:
            cause = "; ".join(tick.faults) if tick.faults else None
            deadline = tick.deadline
            if cause is not None and tick.bound is not None:
                deadline = self.clock() + tick.bound  # the policy must hear of the fault
            policy, hits, now = self.stages.policy, tick.hits, tick.now
            decision = self._call_policy(
                tick, lambda: checked_decision(policy, hits, now, cause), deadline
            )
        if decision is None:
            self.gate.tell_policy_later(tick.faults)
            decision = Decision(Mode.STOP, f"fault: {'; '.join(tick.faults)}")
        else:
            self.gate.policy_told()
        tick.decision = decision

    def _call_policy(
        self, tick: Tick, fn: Callable[[], Decision], deadline: float | None
    ) -> Decision | None:
        """fn() on the policy's worker, guarded: any failure is a fault naming the plugin
        (or, when the policy shares a busy camera worker, the stage that worker is stuck in,
        unless the camera has said so this frame)."""
        label = self._labels["policy"]
        lane = self.lanes[0]
        shared = self.policy_worker is lane.worker
        job = lane.policy_job(fn) if shared else fn
        with tick.timed("policy"):
            try:
                return self.policy_worker.call(job, deadline, self._keep_waiting)
            except RunEnded:
                raise
            except StageBusy as exc:
                stuck = lane.labels[lane.stage] if shared else label
                if not any(f.startswith(f"{stuck} still busy") for f in tick.faults):
                    tick.fault(f"{stuck} {exc}")
            except StageHung as exc:
                tick.fault(f"{label} {exc}")
            except ContractViolation as exc:
                tick.fault(f"{label} returned {exc}")
            except Exception as exc:
                tick.fault(f"{label} raised {what(exc)}")
        return None

    def _control(self, tick: Tick) -> None:
        """The controller's command for the decision; a controller failure is a STOP."""
        assert tick.decision is not None
        self._guard_solver()
        controller = self.stages.controller
        with tick.timed("control"):
            try:
                tick.command = controller.step(
                    tick.decision, self.robot_state, tick.index, tick.now
                )
            except BaseException as exc:
                ours = isinstance(exc, FencekitError)
                failure = (
                    str(exc) if ours else f"controller raised {self._raised(exc, 'controller')}"
                )
                tick.fault(show(failure, 300))
                self.gate.tell_policy_later(tick.faults[-1:])
                tick.decision = Decision(Mode.STOP, f"fault: {tick.faults[-1]}")
                tick.command = controller.force_stop(tick.decision.reason, tick.index, tick.now)

    def _send(self, tick: Tick) -> None:
        """Through the gate; the frame's decision then says what the robot was told."""
        assert tick.decision is not None
        self.fault_records.note(tick.faults, tick.now, tick.index)
        if tick.command is None:
            return
        decided = len(tick.faults)
        tick.command = self.gate.send(tick.command, tick.faults, tick.captured, tick.timings_ms)
        self.stats.commands += 1
        if tick.decision.mode != Mode.STOP and len(tick.faults) > decided:
            tick.decision = Decision(Mode.STOP, f"fault: {'; '.join(tick.faults[decided:])}")
        elif tick.decision.mode != Mode.STOP and tick.command.mode == Mode.STOP:
            tick.decision = Decision(Mode.STOP, tick.command.reason)

    def _finish(self, tick: Tick) -> FrameResult:
        """Records, the trip a clean frame clears, the result, the event, the watchdog."""
        assert tick.decision is not None and tick.state is not None
        self.fault_records.note(tick.faults, tick.now, tick.index)
        self.fault_records.end_frame(tick.now, tick.index)
        if tick.tripped and tick.only_the_trip() and self.gate.too_old(tick.captured) is None:
            self.gate.clear_trip(tick.trips)
        self._note_mode(tick.decision, tick.now, tick.index)
        result = FrameResult(
            tick.frames[0],
            tick.now,
            [d for one in tick.seen for d in one.detections],
            tick.hits,
            tick.decision,
            tick.command,
            tick.state,
            tick.faults,
            tick.timings_ms,
        )
        if len(self.lanes) > 1:
            result.cameras = {
                lane.camera.name: f for lane, f in zip(self.lanes, tick.frames, strict=True)
            }
            result.camera_of = [
                lane.camera.name
                for lane, one in zip(self.lanes, tick.seen, strict=False)
                for _ in one.detections
            ]
        self._record(result)
        if self._tracking:
            self._latencies.append(self._latency(tick.frames, tick.started))
        if self.watchdog is not None:
            self.watchdog.beat()
        return result

    def _lane_frames(self, frames: list[object]) -> list[object]:
        """One frame per camera: a missing one is None (a fault), extra ones are refused."""
        if len(frames) > len(self.lanes):
            raise FencekitError(f"step got {len(frames)} frames for {len(self.lanes)} cameras")
        return frames + [None] * (len(self.lanes) - len(frames))

    def _latency(self, frames: Sequence[object], t_step: float) -> float:
        """Capture to command: from the oldest capture stamp for a live source; for a replay,
        whose stamps are the file's timeline, the frame's processing time (read and step)."""
        if self.stages.source.live and (t := _oldest_capture(frames)) is not None:
            return max(self.clock() - t, 0.0)
        return time.perf_counter() - t_step

    def _watchdog_trip(self, cause: str) -> None:
        self.watchdog_trips += 1
        self.gate.trip(cause)

    def _clock(self, frames: list[object], problems: list[str]) -> float:
        """Wall-monotonic for live sources; for replays the file's timeline (the latest of
        the cameras' stamps), where a stamp out of order or too far ahead is a fault."""
        if self.stages.source.live:
            return self.clock()
        if self.replay_clock is None:
            bound = self.replay_step_bound()
            self.replay_clock = ReplayClock(_period(self.stages.source), bound)
        stamps = [t for f in frames if (t := _capture_time(f)) is not None]
        problem = self.replay_clock.advance(max(stamps) if stamps else None)
        if problem is not None:
            index = getattr(frames[0], "index", None)
            problems.append(f"source: replay frame {show(index)} {problem}")
        return self.replay_clock.now

    def replay_step_bound(self) -> float:
        """How far apart two replayed frames' stamps may be: what a live camera's watchdog
        would allow (`safety.watchdog_s`, else 3 frame periods)."""
        if self.config.safety.watchdog_s is not None:
            return self.config.safety.watchdog_s
        return 3 * max(_period(lane.camera.source) for lane in self.lanes)

    def _note_mode(self, decision: Decision, now: float, index: int) -> None:
        if decision.mode != self.mode:
            self._audit("mode", mode=str(decision.mode), reason=decision.reason, t=now, frame=index)

    def _audit(self, kind: str, **fields: Any) -> None:
        try:
            self.audit.write(kind, **fields)
        except OSError as exc:
            cause = f"audit log failed: {exc}"
            log.critical("%s; halting", cause)
            self.gate.halt(cause)
            raise RunEnded(cause) from exc

    def _audit_or_log(self, kind: str, **fields: Any) -> None:
        """An audit record on a path that must go on even if the log cannot be written."""
        try:
            self.audit.write(kind, **fields)
        except OSError as exc:
            log.critical("audit log failed writing a %s record: %s", kind, exc)

    def _force_stop(self, reason: str, frame_index: int, now: float) -> Command:
        return self.stages.controller.force_stop(reason, frame_index, now)

    def _raised(self, exc: BaseException, call: str) -> str:
        """`Type: message` of what a plugin raised in `call` on the loop's thread, whatever
        it raised. A KeyboardInterrupt or SystemExit there is the plugin's fault like any
        other, and also ends the run: it may be a Ctrl-C that reached the process while no
        signal handler was installed. (On a worker thread, where no signal lands, it is a
        fault only.)"""
        if isinstance(exc, KeyboardInterrupt | SystemExit):
            self.request_stop(f"{type(exc).__name__} raised in {call}")
        return what(exc)

    def _connect_robot(self) -> None:
        try:
            self.stages.robot.connect()
        except FencekitError:
            raise
        except BaseException as exc:
            label = self._labels["robot"]
            raise FencekitError(f"{label} connect raised {self._raised(exc, 'connect')}") from exc

    def _close_robot(self) -> None:
        """After the final STOP: a failure to close is logged, the run still ends cleanly."""
        try:
            self.stages.robot.close()
        except BaseException as exc:
            label = self._labels["robot"]
            log.error("%s close raised %s", label, self._raised(exc, f"{label} close"))

    def _check_frame(self, lane: CameraLane, frame: object, now: float) -> str | None:
        """Why this frame cannot be used, or None (camera-named when there are several)."""
        problem = self._frame_problem(lane, frame, now)
        return lane.named(problem) if problem is not None else None

    def _frame_problem(self, lane: CameraLane, frame: object, now: float) -> str | None:
        if not isinstance(frame, Frame):
            return f"source returned {type(frame).__name__}, not a Frame: {show(frame)}"
        t = _capture_time(frame)
        if not isinstance(frame.index, int) or t is None:
            return f"source: frame with a bad index or capture time: {show(frame)}"
        if (problem := _check_pixels(frame)) is not None:
            return problem
        if self.stages.source.live:
            if t > now + FUTURE_TOLERANCE_S:
                return f"source: frame {frame.index} stamped {t - now:.3f} s in the future"
            if t < lane.last_live_capture:
                return f"source: frame {frame.index} out of order (captured before the last one)"
            lane.last_live_capture = t
        max_age = self._max_age()
        latest = now if self.replay_clock is None else self.replay_clock.age_reference
        if max_age is not None and latest - t > max_age:
            return f"source: stale frame {frame.index}: {latest - t:.3f} s old"
        return None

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
        self.mode = r.decision.mode
        self.stats.record_frame(r.now, r.decision.mode, r.timings_ms)
        t0 = time.perf_counter()
        try:
            if self.events.wants(changed):
                timings = dict(r.timings_ms)  # the event's own: "events" is added below
                build = lambda: frame_event(r, timings)  # noqa: E731
                self.events.emit(build, changed, r.frame.index, self._keep_waiting)
        except OSError as exc:
            cause = f"event sink failed: {exc}"
            log.critical("%s; stopping", cause)
            self._audit("fault", cause=cause, t=r.now, frame=r.frame.index)
            self.gate.halt(cause)
            raise RunEnded(cause) from exc
        r.timings_ms["events"] = (time.perf_counter() - t0) * 1e3


def checked_decision(
    policy: Policy, hits: list[ZoneHit], now: float, cause: str | None
) -> Decision:
    decision = check_decision_floor(check_decision(policy.decide(hits, now, cause)), hits)
    if cause is not None and decision.mode != Mode.STOP:
        raise ContractViolation(f"{decision.mode} during a fault")
    return decision


def _period(source: Source) -> float:
    fps = source.fps
    return 1.0 / fps if isinstance(fps, int | float) and math.isfinite(fps) and fps > 0 else 0.1


def _oldest_capture(frames: Sequence[object]) -> float | None:
    """When the oldest of the frames was captured; None if any stamp is unusable."""
    stamps = [_capture_time(f) for f in frames]
    return None if any(t is None for t in stamps) else min(stamps)  # type: ignore[type-var]


def _preparer(detector: Detector) -> Callable[[Frame], Frame] | None:
    """The detector's optional prepare step, for the capture thread; what it raises is
    carried with the frame, and its detection is then a fault."""
    prepare = getattr(detector, "prepare", None)
    if not callable(prepare):
        return None

    def prepared(frame: Frame) -> Frame:
        try:
            return replace(frame, prepared=prepare(frame.pixels))
        except BaseException as exc:
            return replace(frame, prepared=exc)

    return prepared


def _capture_time(frame: object) -> float | None:
    """The frame's capture time if it is a finite number, else None."""
    t = getattr(frame, "t_capture", None)
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        return None
    return float(t)


def _check_pixels(frame: Frame) -> str | None:
    px = frame.pixels
    if not isinstance(px, np.ndarray) or px.dtype != np.uint8 or px.ndim != 3 or px.shape[2] != 3:
        shape, dtype = getattr(px, "shape", None), getattr(px, "dtype", type(px).__name__)
        return f"source: bad frame {frame.index}: expected HxWx3 uint8, got {shape} {dtype}"
    if px.shape[0] == 0 or px.shape[1] == 0:
        return f"source: empty frame {frame.index}"
    return None


class SolverOnWorker:
    """The optimizer plugin on a worker thread the loop can abandon.

    No deadline: a slow solve is caught at the door (its decision is too old when sent)
    while the watchdog holds the arm; a stop request abandons a solve that hangs, so a
    signal ends the run within a second whatever the plugin does.
    """

    def __init__(
        self, solver: DurationSolver, worker: StageWorker, keep_waiting: Callable[[], None]
    ):
        self.solver = solver
        self.worker = worker
        self.keep_waiting = keep_waiting

    def solve(self, problem: DurationProblem) -> Solution:
        return self.worker.call(lambda: self.solver.solve(problem), None, self.keep_waiting)
