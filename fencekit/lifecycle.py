"""A run's life around its frames: the cameras opened and reopened, the stop thread, the
robot connected and closed, and the stage threads retired at the end.

Nothing here decides a move. What each part owes the safety rule:
- the stop thread halts the arm within STOP_POLL_S of a stop request (a signal) or an
  observer's held stop, even while the loop is stuck in a stage; a stop request's halt is
  sent once, by whoever claims it first (the thread, or the loop at its end);
- a live camera that fails is reopened with back-off (never past a stop request); the
  frames its capture thread held from before the loss are dropped with it;
- at the end, stage calls still in flight get RETIRE_S to finish, so the interpreter does
  not tear an inference runtime down under a running call (the crash a Ctrl-C caused).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace

from fencekit.capture import CaptureThread
from fencekit.config import RuntimeConfig
from fencekit.frame_checks import period
from fencekit.gate import SEND_WAIT_S, RobotGate
from fencekit.perception import CameraLane
from fencekit.types import Detector, FencekitError, Frame, RobotBackend
from fencekit.worker import StageWorker

log = logging.getLogger("fencekit")
STOP_POLL_S = 0.01
"""How often the stop thread looks for a stop request (a signal)."""
RETIRE_S = 1.0
"""At the end of a run, how long the stage calls still in flight (an inference a signal
interrupted: 20-150 ms here) may take to finish before their threads are left behind."""
REOPEN_FIRST_S, REOPEN_MAX_S = 0.05, 2.0
"""A failed live camera is reopened after 0.05 s, then twice as long each time, up to 2 s."""

Raised = Callable[[BaseException, str], str]
"""`Type: message` of what a plugin raised in a call (the pipeline's, which also ends the
run on a KeyboardInterrupt or SystemExit from the loop's thread)."""


class StopThread:
    """Halts the arm for a stop request or a held stop while the loop may be stuck.

    It polls rather than waits on an event, so that a signal handler, which must take no
    lock, only has to set `stop_requested`."""

    def __init__(self, gate: RobotGate, stop_requested: Callable[[], str | None]):
        self.gate = gate
        self.stop_requested = stop_requested
        self._off = False
        self._holds_halted = 0
        self._claim = threading.Lock()
        """Taken, never released, by whoever sends a stop request's halt: it is owed once.
        Claimed without blocking, so it cannot hold up a halt (unlike the send lock)."""
        self._thread = threading.Thread(target=self._run, name="fencekit-stop", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def end(self) -> None:
        """The loop is over: the thread ends (a halt it is sending finishes first), so
        nothing reaches the robot after the final STOP. A stop request or a held stop the
        loop saw before the thread did is halted for here, before that STOP."""
        self._off = True
        if self._thread.is_alive():
            self._thread.join(timeout=2 * SEND_WAIT_S)
        self._halt_for_holds()
        self._halt_for_stop_request()

    def _run(self) -> None:
        while not self._off:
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
        reason = self.stop_requested()
        if reason is None:
            return False
        if self._claim.acquire(blocking=False):
            self.gate.trip(f"stop requested: {reason}")
        return True


def open_sources(lanes: Sequence[CameraLane], runtime: RuntimeConfig) -> None:
    """Open every camera's source (closing those opened if one fails) and its capture."""
    opened: list[CameraLane] = []
    try:
        for lane in lanes:
            lane.camera.source.open()
            opened.append(lane)
        check_replay_rates(lanes)
        for lane in lanes:
            start_capture(lane, runtime)
    except BaseException:
        for lane in reversed(opened):
            stop_capture(lane)
            with contextlib.suppress(Exception):
                lane.camera.source.close()
        raise


def check_replay_rates(lanes: Sequence[CameraLane]) -> None:
    """Replays are paired frame by frame, so their frame rates must agree (live cameras
    each give their newest frame, whatever their rates)."""
    if len(lanes) < 2 or lanes[0].camera.source.live:
        return
    rates = {lane.camera.name: 1.0 / period(lane.camera.source) for lane in lanes}
    if max(rates.values()) - min(rates.values()) > 1e-6 * max(rates.values()):
        shown = ", ".join(f"{name} {fps:g} fps" for name, fps in rates.items())
        raise FencekitError(
            f"cameras: replays at different frame rates ({shown}) cannot be paired frame "
            "by frame; set each source's fps"
        )


def close_sources(lanes: Sequence[CameraLane], raised: Raised) -> int:
    """Stop every capture and close every source (a failure is logged); the frames the
    captures dropped."""
    dropped = sum(stop_capture(lane) for lane in lanes)
    for lane in lanes:
        try:
            lane.camera.source.close()
        except BaseException as exc:
            log.error("%s close raised %s", lane.labels["source"], raised(exc, "source"))
    return dropped


def start_capture(lane: CameraLane, runtime: RuntimeConfig) -> None:
    """A capture thread for the camera when the config wants one (auto: live sources)."""
    source = lane.camera.source
    if runtime.capture_thread or (runtime.capture_thread is None and source.live):
        prepare = preparer(lane.camera.detector)
        lane.capture = CaptureThread(source, runtime.prefetch_frames, prepare)
        lane.capture.start()


def stop_capture(lane: CameraLane) -> int:
    """End the camera's capture thread, if it has one; the frames it dropped."""
    if lane.capture is None:
        return 0
    dropped = lane.capture.dropped
    lane.capture.close()
    lane.capture = None
    return dropped


def reopen(
    lane: CameraLane,
    runtime: RuntimeConfig,
    cause: str,
    stop_requested: Callable[[], str | None],
    sleep: Callable[[float], None],
    raised: Raised,
) -> bool:
    """Close and reopen a failed live camera until it opens (True) or a stop is requested."""
    delay = REOPEN_FIRST_S
    source = lane.camera.source
    while not stop_requested():
        try:
            source.close()
            source.open()
            start_capture(lane, runtime)
            log.info("%s reopened after: %s", lane.labels["source"], cause)
            return True
        except BaseException as exc:
            reason = raised(exc, "source open")
            log.warning("source still unavailable (%s); retrying in %.2f s", reason, delay)
            sleep(delay)
            delay = min(delay * 2, REOPEN_MAX_S)
    return False


def preparer(detector: Detector) -> Callable[[Frame], Frame] | None:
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


def retire_workers(workers: Sequence[StageWorker]) -> list[str]:
    """Let every stage call still in flight finish and end the workers' threads; the
    names of those still running after RETIRE_S (a hung plugin), each logged."""
    end = time.monotonic() + RETIRE_S
    stuck = [w.name for w in workers if not w.retire(max(end - time.monotonic(), 0.0))]
    for name in stuck:
        log.error("stage thread %s still inside its plugin after %g s", name, RETIRE_S)
    return stuck


def connect_robot(robot: RobotBackend, label: str, raised: Raised) -> None:
    try:
        robot.connect()
    except FencekitError:
        raise
    except BaseException as exc:
        raise FencekitError(f"{label} connect raised {raised(exc, 'connect')}") from exc


def close_robot(robot: RobotBackend, label: str, raised: Raised) -> None:
    """After the final STOP: a failure to close is logged, the run still ends cleanly."""
    try:
        robot.close()
    except BaseException as exc:
        log.error("%s close raised %s", label, raised(exc, f"{label} close"))


def sleep_unless(stop_requested: Callable[[], str | None], seconds: float) -> None:
    """Sleep, waking within STOP_POLL_S when a stop is requested."""
    end = time.monotonic() + seconds
    while stop_requested() is None and (left := end - time.monotonic()) > 0:
        time.sleep(min(left, STOP_POLL_S))
