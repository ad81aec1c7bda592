"""The frame loop: cameras (source -> detector -> tracker -> zoner) -> policy -> controller
-> robot, one frame at a time.

`Pipeline.step` is the whole of one frame: seven phases of one record (fencekit/tick.py),
each adding what it found. Every call into a plugin is guarded: an exception, a value
outside its contract (fencekit/contracts.py), a stage that does not answer in time or a
robot fault becomes a fault on the frame, and a fault means STOP, logged and in the event.
What may reach the robot is decided in one place, the gate (fencekit/gate.py): no move
while a fault stands, or on a frame older than the bound. A frame that cannot be used is
found at the start (fencekit/frame_checks.py). Around the frames: fencekit/lifecycle.py
(cameras opened and reopened, the stop thread), fencekit/run_records.py (audit and
events), fencekit/stages.py (the plugins built from the config).

Replays run on the file's own timeline (fencekit/timeline.py), so they are deterministic
and can run faster than real time. With several cameras (`cameras:`) each frame of the
loop is one frame from every camera; their zone hits meet at the policy, so the most
restrictive camera wins, and a fault on any camera is a fault.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from fencekit import lifecycle
from fencekit.audit import AuditLog
from fencekit.config import CAMERA_SECTIONS, Config
from fencekit.contracts import (
    checked_decision,
    what,
)
from fencekit.frame_checks import (
    period,
    received_time,
)
from fencekit.gate import RobotGate
from fencekit.observers import FrameObserver, Observers, RunContext
from fencekit.perception import Camera, CameraLane
from fencekit.results import FrameResult
from fencekit.run_records import RunEnded, RunRecords
from fencekit.stages import Stages, build_stages
from fencekit.step import run_frame
from fencekit.telemetry import EventSink, RunStats
from fencekit.timeline import Bounds, Pacer, ReplayClock
from fencekit.types import (
    DurationProblem,
    DurationSolver,
    FencekitError,
    Mode,
    RobotState,
    Solution,
)
from fencekit.watchdog import Watchdog
from fencekit.worker import StageHung, StageWorker

if TYPE_CHECKING:
    from fencekit.views.hub import Views

__all__ = ["FrameResult", "Pipeline", "RunEnded", "Stages", "build_stages", "checked_decision"]
log = logging.getLogger("fencekit")
SOLVER_GRACE_S = 0.2
"""A solve still running this long after a stop request is abandoned."""
LATENCY_WINDOW = 31
"""Frames in the running median of capture-to-command latency handed to the tracker."""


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
        self.realtime = realtime
        self.max_frames = max_frames
        self.on_frame = on_frame
        self.clock = clock
        self.live = bool(self.stages.source.live)
        self.labels = {name: f"{name} {c.plugin.name!r}" for name, c in config.stages.items()}
        self.lanes = self._lanes(clock)
        self.bounds = Bounds.of(
            config.safety,
            max(period(lane.camera.source) for lane in self.lanes),
            self.live,
            realtime,
        )
        self.views: Views | None = None
        """The video file and the web view when telemetry asks for them; fed the newest
        result after each frame, off this thread (fencekit.views)."""
        if config.telemetry.video or config.telemetry.web is not None:
            from fencekit.views.hub import Views

            cameras = [camera.name for camera in self.stages.cameras()]
            self.views = Views(
                config.telemetry,
                self.stages.zoner,
                self.stages.source,
                self.counts,
                cameras,
                self.camera_status,
            )
        self.observers = Observers([*([self.views] if self.views else []), *observers])
        """Told of every result after each frame (fencekit.observers): the views, recorders,
        publishers; each guarded, none can hold up the loop."""
        self.records = RunRecords(config, self.stages.frame_counter, lambda c: self.gate.halt(c))
        self.robot_state = RobotState(t=0.0)
        self.stop_requested: str | None = None
        self._stop_at: float | None = None
        self.watchdog: Watchdog | None = None
        self.watchdog_trips = 0
        self.replay_clock = (
            None
            if self.live
            else ReplayClock(period(self.stages.source), self.bounds.replay_step_s)
        )
        """The file's timeline for a replay (None for live sources, which run on `clock`)."""
        self.dropped_frames = 0
        self.policy_worker = (
            self.lanes[0].worker if len(self.lanes) == 1 else StageWorker("policy", clock)
        )
        """With one camera the policy lives on its worker (its job ends with the decision)."""
        self.latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.tracking = any(lane.camera.tracker is not None for lane in self.lanes)
        """A tracker is handed the latency; without one it is not kept."""
        self._solver_worker = StageWorker("optimizer", clock)
        if not (self.live or realtime):
            for worker in self._stage_workers():
                worker.spin_s = 0.0  # off the clock: no next frame to keep a core warm for
        self._wire_solver()
        self.gate = RobotGate(
            self.stages.robot,
            self.labels["robot"],
            self.stages.controller.force_stop,
            self.records.write,
            self.records.write_or_log,
            self.records.faults,
            clock,
            self.decision_bound,
            lambda: self.stop_requested,
            self.raised,
        )
        """The only door to the robot (fencekit/gate.py)."""
        self.abandoned: list[str] = []
        """Stage threads still inside a plugin when the run ended (fencekit run then exits
        without waiting for them)."""

    @property
    def stats(self) -> RunStats:
        """The run's counts (kept by its records)."""
        return self.records.stats

    @stats.setter
    def stats(self, stats: RunStats) -> None:
        self.records.stats = stats

    @property
    def events(self) -> EventSink:
        """The event stream (its sink, or a fault drill's wrapper around it)."""
        return self.records.events

    @property
    def audit(self) -> AuditLog:
        return self.records.audit

    def step(
        self, frame: object, read_ms: float = 0.0, others: Sequence[object] = ()
    ) -> FrameResult:
        """One frame (and one of every other camera, `others`) through every stage after the
        sources: fencekit/step.py, phase by phase."""
        return run_frame(self, frame, read_ms, others)

    def _stage_workers(self) -> list[StageWorker]:
        """Every stage thread of the run, each once (with one camera the policy shares the
        camera's)."""
        workers = [*(lane.worker for lane in self.lanes), self.policy_worker, self._solver_worker]
        return list({id(w): w for w in workers}.values())

    def _lanes(self, clock: Callable[[], float]) -> list[CameraLane]:
        cameras = self.stages.cameras()
        if len({bool(c.source.live) for c in cameras}) > 1:
            raise FencekitError("cameras: all live or all replays (a replay's clock is its file)")
        several = len(cameras) > 1
        policy = {"policy": self.labels["policy"]}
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

    def camera_status(self) -> dict[str, dict[str, object]]:
        """Each camera's health (online, since, cause, losses, reopens, the source's own
        status): safe from any thread, also while the loop is reopening a camera."""
        return {lane.camera.name: lane.health.as_dict() for lane in self.lanes}

    def decision_bound(self) -> float | None:
        """How old (from capture) a frame may be when its command is sent."""
        return self.bounds.send_age_s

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
        self.records.audit.write(  # a log that cannot take this is one line, exit 2
            "start",
            config_sha256=self.config.sha256,
            config=self.config.path,
            plugins=self.config.plugin_versions(),
        )
        stop_thread = lifecycle.StopThread(self.gate, lambda: self.stop_requested)
        robot, robot_label = self.stages.robot, self.labels["robot"]
        try:
            lifecycle.open_sources(self.lanes, self.config.runtime)
            for lane in self.lanes:
                lane.health.opened()
            try:
                lifecycle.connect_robot(robot, robot_label, self.raised)
                stop_thread.start()
                self.watchdog = self._start_watchdog()
                try:
                    self._wire_solver()  # again: a caller may have swapped the controller
                    self.observers.start(self._run_context())
                    end_reason = self._loop()
                finally:
                    if self.watchdog is not None:
                        self.watchdog.stop()
                    stop_thread.end()
                    self.gate.final_stop(end_reason, self.robot_state.t)
                    lifecycle.close_robot(robot, robot_label, self.raised)
            finally:
                self.dropped_frames += lifecycle.close_sources(self.lanes, self.raised)
        finally:
            self.abandoned = lifecycle.retire_workers(self._stage_workers())
            self.records.close_events(self.robot_state.t)
            self.records.end(end_reason, self.robot_state.t)
            self.observers.close()
        summary = self.stats.summary(time.perf_counter() - wall0)
        summary["end"] = end_reason
        summary["dropped_frames"] = self.dropped_frames
        summary["events_dropped"] = self.records.event_sink.dropped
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
            self.config,
            self.stages.source,
            self.stages.zoner,
            self.hold_stop,
            self.counts,
            cameras,
            self.camera_status,
        )

    def _start_watchdog(self) -> Watchdog | None:
        if self.bounds.watchdog_s is None:
            return None
        dog = Watchdog(self.bounds.watchdog_s, self._watchdog_trip, self.clock)
        dog.start()
        return dog

    def _watchdog_trip(self, cause: str) -> None:
        self.watchdog_trips += 1
        self.gate.trip(cause)

    def _loop(self) -> str:
        """Run frames until the source ends, a stop is requested or the run cannot go on."""
        try:
            return self._frames()
        except RunEnded as exc:
            return str(exc)

    def _frames(self) -> str:
        pacer = Pacer(self.bounds.replay_step_s, self._sleep_unless_stopped)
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
                    cause = f"{lane.named('source failed')}: {self.raised(exc, 'source read')}"
                    if not self.live:
                        return cause
                    self._source_fault(lane, cause)
                    break
                if frame is None:
                    return lane.named("source ended")
                frames.append(frame)
            if len(frames) < len(self.lanes):
                continue
            first = frames[0]
            if self.realtime and not self.live and (stamp := received_time(first)) is not None:
                pacer.wait_for(stamp)
            result = self.step(first, (time.perf_counter() - t0) * 1e3, frames[1:])
            self.observers.observe(result)
            if self.on_frame is not None:
                self.on_frame(result)
        return f"max_frames {self.max_frames} reached"

    def _read(self, lane: CameraLane) -> object:
        """The camera's next frame, from its capture thread if it has one; None at the end."""
        if lane.capture is None:
            return lane.camera.source.read()
        while True:
            try:
                return lane.capture.read(timeout=0.1)
            except TimeoutError:
                self.keep_waiting()

    def _source_fault(self, lane: CameraLane, cause: str) -> None:
        """A live source failed: STOP now (through the gate), then reopen it with back-off."""
        now = self.clock()
        self.records.fault_between_frames(cause, now)
        self.gate.tell_policy_later([cause])
        lane.faults += 1
        if self.stages.controller.last is None or self.stages.controller.last.mode != Mode.STOP:
            stop = self.stages.controller.force_stop(f"fault: {cause}", -1, now)
            self.gate.send(stop, [cause], None, {})
            self.stats.commands += 1
        lane.health.lost(cause)
        self.records.camera(lane.camera.name, False, cause, now, self.keep_waiting)
        self.dropped_frames += lifecycle.stop_capture(lane)
        stopped = lambda: self.stop_requested  # noqa: E731
        runtime = self.config.runtime
        if lifecycle.reopen(lane, runtime, cause, stopped, self._sleep_unless_stopped, self.raised):
            lane.health.reopened()
            self.records.camera(lane.camera.name, True, None, self.clock(), self.keep_waiting)

    def _sleep_unless_stopped(self, seconds: float) -> None:
        lifecycle.sleep_unless(lambda: self.stop_requested, seconds)

    def keep_waiting(self) -> None:
        """Called while the loop waits on a stage: a stop request ends the wait."""
        if self.stop_requested:
            raise RunEnded(self.stop_requested)

    def _solver_wait(self) -> None:
        """A solve still running SOLVER_GRACE_S after a stop request is abandoned (a fault:
        the controller stops the arm), so a hung optimizer cannot keep the process alive."""
        if self._stop_at is not None and time.monotonic() - self._stop_at > SOLVER_GRACE_S:
            raise StageHung(f"abandoned after the stop request ({self.stop_requested})")

    def _wire_solver(self) -> None:
        """Put the optimizer on its worker, where the loop can abandon a hung solve."""
        controller = self.stages.controller
        if not isinstance(controller.solver, SolverOnWorker):
            controller.solver = SolverOnWorker(
                controller.solver, self._solver_worker, self._solver_wait
            )

    def raised(self, exc: BaseException, call: str) -> str:
        """`Type: message` of what a plugin raised in `call` on the loop's thread, whatever
        it raised. A KeyboardInterrupt or SystemExit there is the plugin's fault like any
        other, and also ends the run: it may be a Ctrl-C that reached the process while no
        signal handler was installed. (On a worker thread, where no signal lands, it is a
        fault only.)"""
        if isinstance(exc, KeyboardInterrupt | SystemExit):
            self.request_stop(f"{type(exc).__name__} raised in {call}")
        return what(exc)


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
