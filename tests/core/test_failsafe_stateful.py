"""A stateful hypothesis test: the real Pipeline.run() against adversarial plugins.

The pipeline runs in its own thread on a controllable clock (its watchdog and stage
deadlines read the same clock). Rules push frames (fresh, late, out of order, from
the future), make the detector, tracker, zoner or policy raise (BaseException subclasses
too), hang past the bound or return wrong types and values, answer well-formed but below
the floor the zone hits demand, make the robot disconnect or refuse, and request a stop.
The invariants are checked at the robot backend:

- every move (NORMAL / SLOW) it receives was decided on a frame no older than the
  bound at that moment, on a clean frame, with no fault active and after the
  policy's STOP hold since the last fault;
- every command is in the audit log before the backend sees it;
- after any fault the arm is in STOP within the bound;
- `run()` never raises.

Budget: 40 examples of up to 40 steps by default (about 10-30 s on a loaded 2-core
machine). For a longer search set FENCEKIT_STATEFUL_EXAMPLES, e.g.
`FENCEKIT_STATEFUL_EXAMPLES=2000 pytest tests/core/test_failsafe_stateful.py`.
"""

from __future__ import annotations

import asyncio
import os
import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights
from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings
from fencekit_plugins.zoners.vertical_three import VerticalThreeSettings, VerticalThreeZoner
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
)
from scene_model import write_scene

from fencekit.audit import read_audit
from fencekit.config import parse_config
from fencekit.controller import MotionController
from fencekit.pipeline import FrameResult, Pipeline, Stages
from fencekit.types import Command, Decision, Detection, Frame, Mode, RobotState, ZoneHit

W, H = 640, 360
PIXELS = np.zeros((H, W, 3), np.uint8)
BOUND = 0.1
"""safety.watchdog_s: also the frame age bound (max_frame_age_s defaults to it)."""
STOP_RELEASE = 0.2
WAIT_S = 5.0
"""Real time to wait for the pipeline to act (generous: the machine is loaded)."""
EXAMPLES = int(os.environ.get("FENCEKIT_STATEFUL_EXAMPLES", "40"))

NOBODY: list[Detection] = []
ATTENTION = [Detection(10.0, 50.0, 60.0, 300.0, 0.9)]
CRITICAL = [Detection(300.0, 50.0, 340.0, 300.0, 0.9)]
GOOD_ANSWERS = st.sampled_from([NOBODY, NOBODY, ATTENTION, NOBODY, CRITICAL, ATTENTION + CRITICAL])

CLEAN_RUNS = st.lists(st.tuples(st.floats(0.02, BOUND * 0.8), GOOD_ANSWERS), min_size=1, max_size=8)
BAD_NUMBERS = st.one_of(
    st.text(max_size=4),
    st.none(),
    st.booleans(),
    st.sampled_from([float("nan"), float("inf"), -float("inf"), 10**400, "12.5"]),
)
BAD_DETECTIONS = st.one_of(
    st.builds(lambda v: Detection(v, 50.0, 60.0, 300.0, 0.9), BAD_NUMBERS),
    st.builds(lambda v: Detection(10.0, 50.0, 60.0, v, 0.9), BAD_NUMBERS),
    st.builds(
        lambda s: Detection(10.0, 50.0, 60.0, 300.0, s),
        st.one_of(BAD_NUMBERS, st.floats(1.0001, 1e9), st.floats(-1e9, -0.0001)),
    ),
    st.just(Detection(60.0, 50.0, 10.0, 300.0, 0.9)),  # x1 > x2
    st.just(Detection(700.0, 50.0, 900.0, 300.0, 0.9)),  # outside the frame
)
BAD_ANSWERS = st.one_of(
    st.sampled_from([None, (), {}, "nobody", 0, np.zeros((1, 6)), [None], [(1, 2, 3, 4)]]),
    st.builds(lambda d: [d], BAD_DETECTIONS),
)


class PluginBaseException(BaseException):
    """Something a plugin might define and raise: not an Exception."""


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self.t

    def advance(self, dt: float) -> None:
        with self._lock:
            self.t += dt


class Feed:
    """A live source fed by the test: each item is a Frame or an exception to raise.

    Each open() starts a new queue and close() releases a read blocked on the old one,
    as closing a real camera does.
    """

    live = True
    fps = 10.0

    def __init__(self) -> None:
        self.items: queue.Queue[object] = queue.Queue()
        self.opens = 0

    def open(self) -> None:
        self.items = queue.Queue()
        self.opens += 1

    def close(self) -> None:
        self.items.put(None)

    def read(self) -> Frame | None:
        item = self.items.get(timeout=60)
        if isinstance(item, BaseException):
            raise item
        return item  # type: ignore[return-value]


class Script:
    """What each stage does with frame `index`; unscripted frames behave."""

    def __init__(self) -> None:
        self.detector: dict[int, Any] = {}
        self.tracker: dict[int, Any] = {}
        self.zoner: dict[int, Any] = {}
        self.policy: dict[int, Any] = {}
        self.robot_poll: dict[int, Any] = {}
        self.stall = threading.Event()
        self.stalling = threading.Event()
        self.solver: dict[int, str] = {}
        self.solving = threading.Event()
        self.solved = threading.Event()
        self.frame = -1


class Detector:
    def __init__(self, script: Script):
        self.script = script

    def detect(self, frame: Frame) -> Any:
        action = self.script.detector.get(frame.index, NOBODY)
        if action == "raise":
            raise RuntimeError("adversarial detector")
        if isinstance(action, type):
            raise action("adversarial detector")
        if action == "stall":
            self.script.stalling.set()
            self.script.stall.wait()
            return ATTENTION  # the dangerous late answer: it must be discarded
        return action


class Zoner(VerticalThreeZoner):
    def __init__(self, script: Script):
        super().__init__(VerticalThreeSettings())
        self.script = script

    def zones(self, detections: list[Detection], width: int, height: int) -> Any:
        action = self.script.zoner.get(self.script.frame)
        if action == "raise":
            raise KeyError("adversarial zoner")
        if action == "none":
            return None
        if action == "stranger":
            return [ZoneHit(Detection(1.0, 1.0, 2.0, 2.0, 0.5), "critical", Mode.NORMAL)]
        if action == "int_level":
            return [ZoneHit(d, "critical", 2) for d in detections] or [None]  # type: ignore[arg-type]
        if action == "forget":  # well-formed, and leaves out the person its layout places
            return []
        if isinstance(action, type):
            raise action("adversarial zoner")
        return super().zones(detections, width, height)


class Tracker:
    """Passes the detector's boxes through; on a scripted frame drops them or raises."""

    def __init__(self, script: Script):
        self.script = script

    def track(self, detections: list[Detection], frame: Frame, latency_s: float) -> Any:
        action = self.script.tracker.get(frame.index)
        if action == "drop":  # well-formed, and loses the person the detector saw
            return []
        if isinstance(action, type):
            raise action("adversarial tracker")
        return detections


class Policy(PaperPolicy):
    def __init__(self, script: Script):
        super().__init__(PaperPolicySettings(t_buffer_s=0.3, stop_release_s=STOP_RELEASE))
        self.script = script

    def decide(self, hits: list[ZoneHit], now: float, fault: str | None) -> Any:
        action = self.script.policy.get(self.script.frame)
        if action == "stall":
            self.script.stalling.set()
            self.script.stall.wait()
            return Decision(Mode.NORMAL, "late")  # the dangerous late answer: discarded
        decision = super().decide(hits, now, fault)
        if action == "raise":
            raise ValueError("adversarial policy")
        if action == "none":
            return None
        if action == "int_mode":
            return Decision(0, "int")  # type: ignore[arg-type]
        if action == "normal_always":
            return Decision(Mode.NORMAL, "ignores faults")
        if action in ("normal", "slow") and fault is None:  # well-formed, below the floor
            return Decision(Mode[action.upper()], "I know better")
        if isinstance(action, type):
            raise action("adversarial policy")
        return decision


class Solver(ClosedFormSolver):
    """The real solver; on a scripted frame it waits for the test before answering."""

    def __init__(self, script: Script):
        super().__init__(QPWeights())
        self.script = script

    def solve(self, problem: Any) -> Any:
        if self.script.solver.get(self.script.frame) == "slow":
            self.script.solving.set()
            self.script.solved.wait(WAIT_S)
        return super().solve(problem)


class Robot:
    """The backend: records what it receives and checks the write-ahead rule."""

    def __init__(self, script: Script, clock: Clock, audit: Path):
        self.script, self.clock, self.audit = script, clock, audit
        self.received: list[tuple[float, Command]] = []
        self.halts: list[tuple[float, str]] = []
        self.unlogged: list[Command] = []
        self.stopped = True
        self.refuse = False

    def connect(self) -> None: ...
    def close(self) -> None: ...

    def halt(self, reason: str) -> None:
        self.halts.append((self.clock(), reason))
        self.stopped = True

    def execute(self, command: Command) -> None:
        logged = {r["command"]["seq"] for r in read_audit(self.audit)[0] if r["kind"] == "command"}
        if command.seq not in logged:
            self.unlogged.append(command)
        self.received.append((self.clock(), command))
        self.stopped = command.mode == Mode.STOP
        if self.refuse and command.mode != Mode.STOP:
            raise ConnectionResetError("adversarial robot refuses")

    def poll(self, now: float) -> Any:
        action = self.script.robot_poll.get(self.script.frame)
        if action == "disconnect":
            return RobotState(t=now, fault="adversarial disconnect")
        if action == "raise":
            raise OSError("adversarial poll")
        if action == "wrong_type":
            return {"t": now}
        if isinstance(action, type):
            raise action("adversarial poll")
        return RobotState(t=now, awaiting_move=True)


class FrameIndexing(Pipeline):
    """The real pipeline; notes the frame being processed for the scripted stages."""

    script: Script

    def step(
        self, frame: object, read_ms: float = 0.0, others: Sequence[object] = ()
    ) -> FrameResult:
        self.script.frame = frame.index if isinstance(frame, Frame) else -1
        return super().step(frame, read_ms, others)


class FailSafe(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.tmp = Path(TMP[0]) / f"run{id(self)}-{time.monotonic_ns()}"
        self.tmp.mkdir()
        self.clock = Clock()
        self.script = Script()
        self.feed = Feed()
        audit = self.tmp / "audit.jsonl"
        self.robot = Robot(self.script, self.clock, audit)
        config = parse_config(
            {
                "source": {"plugin": "images", "path": TMP[1]},
                "detector": {"plugin": "yolov8-onnx", "model": __file__},
                "telemetry": {"audit": str(audit), "audit_fsync": False, "summary": False},
                "safety": {"watchdog_s": BOUND},
            },
            REGISTRY[0],
        )
        stages = Stages(
            self.feed,
            Detector(self.script),
            Zoner(self.script),
            Policy(self.script),
            MotionController(Solver(self.script), config.motion),
            self.robot,
            tracker=Tracker(self.script),
        )
        self.done: queue.Queue[FrameResult] = queue.Queue()
        self.pipeline = FrameIndexing(
            config, stages=stages, on_frame=self.done.put, clock=self.clock
        )
        self.pipeline.script = self.script
        self.crash: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        wait_for(lambda: self.feed.opens > 0)  # frames go to the queue open() made
        self.index = 0
        self.last_fault = -1e9
        self.fault_mark = 0
        self.starved = False
        self.in_order = -1e10
        self.stalled = False
        self.stopped = False
        self.clean: dict[int, float] = {}
        """Clean frames (no fault of any kind) -> their capture time."""

    def _run(self) -> None:
        try:
            self.pipeline.run()
        except BaseException as exc:
            self.crash = exc

    # --- frames -------------------------------------------------------------------------

    def _push(self, t_capture: float, faulty: bool, **actions: Any) -> FrameResult:
        self.starved = False
        if self.in_order <= t_capture <= self.clock() + 0.01:
            self.in_order = t_capture  # the newest capture time the pipeline has accepted
        index = self.index
        self.index += 1
        for stage, action in actions.items():
            getattr(self.script, stage)[index] = action
        faulty = faulty or self.stalled
        if faulty:
            self._fault_now()
        else:
            self.clean[index] = t_capture
        self.feed.items.put(Frame(PIXELS, index, t_capture))
        result = self.done.get(timeout=WAIT_S)
        assert result.frame.index == index
        if faulty:
            assert result.decision.mode == Mode.STOP, (result.faults, result.decision)
            assert self.robot.stopped, "the arm is in STOP in the frame of the fault"
        assert not faulty or result.faults
        return result

    @precondition(lambda self: not self.stopped)
    @rule(dt=st.floats(0.0, BOUND * 0.8), answer=GOOD_ANSWERS)
    def fresh_frame(self, dt: float, answer: list[Detection]) -> None:
        self.clock.advance(dt)
        self._push(self.clock(), False, detector=answer)

    @initialize(steps=CLEAN_RUNS)
    def the_arm_is_moving(self, steps: list[tuple[float, list[Detection]]]) -> None:
        self.fresh_frames(steps)

    @precondition(lambda self: not self.stopped)
    @rule(steps=CLEAN_RUNS)
    def fresh_frames(self, steps: list[tuple[float, list[Detection]]]) -> None:
        """A run of clean frames: the holds elapse and the arm is told to move again."""
        for dt, answer in steps:
            self.fresh_frame(dt, answer)

    @precondition(lambda self: not self.stopped)
    @rule(late=st.floats(BOUND * 1.1, 10.0))
    def late_frame(self, late: float) -> None:
        self._push(self.clock() - late, True)

    @precondition(lambda self: not self.stopped and self.in_order > -1e9)
    @rule(back=st.floats(0.001, BOUND * 0.5))
    def out_of_order_frame(self, back: float) -> None:
        self._push(self.in_order - back, True)

    @precondition(lambda self: not self.stopped)
    @rule(ahead=st.floats(0.02, 5.0))
    def frame_from_the_future(self, ahead: float) -> None:
        self._push(self.clock() + ahead, True)

    # --- stages -------------------------------------------------------------------------

    @precondition(lambda self: not self.stopped)
    @rule(answer=BAD_ANSWERS)
    def detector_returns_garbage(self, answer: Any) -> None:
        self._push(self.clock(), True, detector=answer)

    @precondition(lambda self: not self.stopped)
    @rule(stage=st.sampled_from(["detector", "zoner", "policy"]))
    def stage_raises(self, stage: str) -> None:
        self._push(self.clock(), True, **{stage: "raise"})

    @precondition(lambda self: not self.stopped)
    @rule(action=st.sampled_from(["none", "stranger", "int_level"]))
    def zoner_returns_garbage(self, action: str) -> None:
        self._push(self.clock(), True, detector=ATTENTION, zoner=action)

    @precondition(lambda self: not self.stopped)
    @rule(action=st.sampled_from(["none", "int_mode"]))
    def policy_returns_garbage(self, action: str) -> None:
        self._push(self.clock(), True, policy=action)

    @precondition(lambda self: not self.stopped)
    @rule(mode=st.sampled_from(["normal", "slow"]))
    def policy_answers_below_the_floor(self, mode: str) -> None:
        """A person in the critical band, and a well-formed NORMAL or SLOW from the policy."""
        self._push(self.clock(), True, detector=CRITICAL, policy=mode)

    @precondition(lambda self: not self.stopped)
    @rule(stage=st.sampled_from(["zoner", "tracker"]))
    def stage_lowers_the_floor(self, stage: str) -> None:
        """A zoner that leaves out the person its layout places, or a tracker that drops
        the box the detector saw: both would lower what the hits demand."""
        action = "forget" if stage == "zoner" else "drop"
        self._push(self.clock(), True, detector=CRITICAL, **{stage: action})

    @precondition(lambda self: not self.stopped)
    @rule(
        stage=st.sampled_from(["detector", "tracker", "zoner", "policy", "robot_poll"]),
        exc_type=st.sampled_from([asyncio.CancelledError, GeneratorExit, PluginBaseException]),
    )
    def stage_raises_a_base_exception(self, stage: str, exc_type: type) -> None:
        self._push(self.clock(), True, **({"detector": ATTENTION} | {stage: exc_type}))

    @precondition(lambda self: not self.stopped)
    @rule(
        stage=st.sampled_from(["detector", "tracker", "zoner", "policy"]),
        exc_type=st.sampled_from([KeyboardInterrupt, SystemExit]),
    )
    def worker_stage_raises_an_interrupt(self, stage: str, exc_type: type) -> None:
        """On a worker thread no signal ever lands: the plugin's fault, and the run goes on."""
        self._push(self.clock(), True, **({"detector": ATTENTION} | {stage: exc_type}))

    @precondition(lambda self: not self.stopped)
    @rule()
    def policy_ignores_a_fault(self) -> None:
        self._push(self.clock(), True, detector="raise", policy="normal_always")

    @precondition(lambda self: not self.stopped and not self.stalled)
    @rule(stage=st.sampled_from(["detector", "policy"]))
    def stage_hangs_past_the_bound(self, stage: str) -> None:
        """With one camera the policy runs at the end of the camera's job: a hang there
        is caught by the same deadline, and the policy hears of it once it is back."""
        self.script.stall.clear()
        self.script.stalling.clear()
        self.stalled = True
        self.starved = False
        index = self.index
        self.index += 1
        getattr(self.script, stage)[index] = "stall"
        self.in_order = self.clock()
        self.feed.items.put(Frame(PIXELS, index, self.clock()))
        wait_for(lambda: self.script.stalling.is_set() or not self.done.empty())
        if self.script.stalling.is_set():
            self.clock.advance(BOUND + 0.001)
        else:  # a fault carried over from the frame before: the detector was skipped
            self.stalled = False
        self._fault_now()
        result = self.done.get(timeout=WAIT_S)
        assert result.decision.mode == Mode.STOP and self.robot.stopped
        if self.stalled:
            assert any("gave no answer" in f or "watchdog" in f for f in result.faults)
            assert any(f.startswith(stage) for f in result.faults), result.faults

    @precondition(lambda self: not self.stopped)
    @rule()
    def optimizer_slower_than_the_bound(self) -> None:
        """The move is decided on a fresh frame, but the solve outlasts the bound: at the
        door to the robot the decision is too old (and the watchdog may trip)."""
        self.script.solving.clear()
        self.script.solved.clear()
        index = self.index
        self.index += 1
        self.script.solver[index] = "slow"
        self.in_order = self.clock()
        t = self.clock()
        self.feed.items.put(Frame(PIXELS, index, t))
        wait_for(lambda: self.script.solving.is_set() or not self.done.empty())
        if not self.script.solving.is_set():  # no move this frame: the solver was not asked
            if not self.stalled:
                self.clean[index] = t
            self.done.get(timeout=WAIT_S)
            return
        self.clock.advance(BOUND + 0.001)
        self._fault_now()
        self.script.solved.set()
        result = self.done.get(timeout=WAIT_S)
        assert result.decision.mode == Mode.STOP and self.robot.stopped, result.faults
        assert any("old when sent" in f or "watchdog" in f for f in result.faults)

    @precondition(lambda self: self.stalled and not self.stopped)
    @rule()
    def hung_stage_comes_back(self) -> None:
        self.script.stall.set()
        wait_for(lambda: not self.pipeline.lanes[0].worker.busy)
        self.stalled = False

    # --- robot, loop, stop --------------------------------------------------------------

    @precondition(lambda self: not self.stopped)
    @rule(action=st.sampled_from(["disconnect", "raise", "wrong_type"]))
    def robot_poll_fails(self, action: str) -> None:
        self._push(self.clock(), True, robot_poll=action)

    @precondition(lambda self: not self.stopped)
    @rule(frames=st.integers(1, 3))
    def robot_refuses_moves(self, frames: int) -> None:
        """execute raises for moves: the pipeline halts; the refused move is itself legal."""
        self.robot.refuse = True
        for _ in range(frames):
            self.clock.advance(0.05)
            before = len(self.robot.received)
            self._push(self.clock(), False)
            if any(c.mode != Mode.STOP for _, c in self.robot.received[before:]):
                self._fault_now()
                assert self.robot.halts and self.robot.stopped
        self.robot.refuse = False

    @precondition(lambda self: not self.stopped and self.index > 0 and not self.starved)
    @rule()
    def loop_starves_past_the_bound(self) -> None:
        """No frame for longer than the watchdog: it halts the arm and latches STOP."""
        self.starved = True
        halts = len(self.robot.halts)
        self.clock.advance(BOUND + 0.001)
        self._fault_now()
        wait_for(lambda: len(self.robot.halts) > halts)
        assert self.robot.stopped

    @precondition(lambda self: not self.stopped)
    @rule(then=CLEAN_RUNS)
    def source_disconnects(self, then: list[tuple[float, list[Detection]]]) -> None:
        """The camera goes away and comes back: STOP, then the holds before any move."""
        opens = self.feed.opens
        self._fault_now()
        self.feed.items.put(ConnectionError("adversarial camera unplugged"))
        wait_for(lambda: self.feed.opens > opens)
        assert self.robot.stopped
        self.fresh_frames(then)

    @precondition(lambda self: not self.stopped)
    @rule()
    def stop_requested(self) -> None:
        """A signal: the arm is stopped (halt, or the final STOP) and the run ends, even
        with a stage hanging."""
        self.stopped = True
        self.pipeline.request_stop("signal SIGTERM")
        self.feed.items.put(None)
        self.thread.join(timeout=WAIT_S)
        assert not self.thread.is_alive(), "the run ends even with a stage hanging"
        assert self.robot.stopped

    @precondition(lambda self: self.stopped)
    @rule()
    def after_the_end(self) -> None:
        assert self.robot.stopped and not self.thread.is_alive()

    def _fault_now(self) -> None:
        self.last_fault = self.clock()
        self.fault_mark = len(self.robot.received)

    # --- invariants ---------------------------------------------------------------------

    @invariant()
    def every_move_was_decided_on_a_fresh_clean_frame_with_no_fault(self) -> None:
        for t, command in self.robot.received:
            if command.mode == Mode.STOP:
                continue
            assert command.frame_index in self.clean, f"move on a faulty frame: {command}"
            age = t - self.clean[command.frame_index]
            assert age <= BOUND, f"move on a frame {age:.3f} s old: {command}"

    @invariant()
    def moves_wait_for_the_stop_hold_after_a_fault(self) -> None:
        for t, command in self.robot.received[self.fault_mark :]:
            if command.mode != Mode.STOP:
                assert t - self.last_fault >= STOP_RELEASE - 1e-9, command

    @invariant()
    def every_command_is_in_the_audit_log_first(self) -> None:
        assert not self.robot.unlogged

    @invariant()
    def the_run_never_raises(self) -> None:
        assert self.crash is None, repr(self.crash)

    def teardown(self) -> None:
        self.script.stall.set()
        self.script.solved.set()
        self.pipeline.request_stop("test over")
        self.feed.items.put(None)  # unblocks the capture thread: a live camera that ended
        self.thread.join(timeout=WAIT_S)
        assert not self.thread.is_alive()
        assert self.crash is None, repr(self.crash)
        records, _ = read_audit(self.tmp / "audit.jsonl")
        assert records[-1]["kind"] == "end"


def wait_for(condition, timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "the pipeline did not act in time"
        time.sleep(0.002)


TMP: list[str] = []
REGISTRY: list[Any] = []


@pytest.fixture(scope="module", autouse=True)
def _environment(tmp_path_factory, registry) -> None:
    root = tmp_path_factory.mktemp("stateful")
    TMP[:] = [str(root), str(write_scene(root / "one", [False], size=(H, W)))]
    REGISTRY[:] = [registry]


FailSafe.TestCase.settings = settings(
    max_examples=EXAMPLES,
    stateful_step_count=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
test_fail_safe_against_adversity = FailSafe.TestCase
