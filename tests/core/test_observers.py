"""Frame observers watch a run without touching it: they never slow or stop a decision,
one that fails is switched off, and the one thing they may do is hold the cell in STOP."""

from __future__ import annotations

import threading

from hypothesis import given, settings
from hypothesis import strategies as st
from loop_doubles import ATTENTION, Detector, Replay, pipeline

from fencekit.observers import FrameObserver, QueuedObserver
from fencekit.types import Mode


class Recorder(QueuedObserver):
    """Keeps every result it is handed; `gate` (when set) holds its thread until released."""

    name = "recorder"

    def __init__(self, capacity: int = 256, gate: threading.Event | None = None):
        super().__init__(capacity)
        self.gate = gate
        self.seen: list[int] = []
        self.finished = False

    def handle(self, result):
        if self.gate is not None:
            self.gate.wait(30)
        self.seen.append(result.frame.index)

    def finish(self):
        self.finished = True


def test_an_observer_sees_every_frame_in_order_with_its_final_decision(tmp_path, registry):
    recorder = Recorder()
    run, _, results = pipeline(tmp_path, registry, Detector({3: [ATTENTION]}), Replay(10))
    run.observers.active.append(recorder)
    run.run()
    assert recorder.seen == [r.frame.index for r in results] == list(range(10))
    assert recorder.finished and recorder.dropped == 0


def test_a_stalled_observer_drops_and_counts_and_the_loop_goes_on(tmp_path, registry):
    gate = threading.Event()
    recorder = Recorder(capacity=4, gate=gate)
    run, _, results = pipeline(tmp_path, registry, Detector(), Replay(40))
    run.observers.active.append(recorder)
    summary = run.run()  # the recorder's thread is held the whole run
    assert summary["frames"] == 40 and len(results) == 40
    assert recorder.dropped >= 40 - 4 - 1, recorder.dropped
    gate.set()


class Broken:
    name = "broken"

    def __init__(self, where: str):
        self.where = where

    def start(self, run):
        if self.where == "start":
            raise RuntimeError("cannot open")

    def observe(self, result):
        if self.where == "observe" and result.frame.index == 2:
            raise KeyboardInterrupt  # even this: the observer's fault, not the run's end

    def close(self):
        if self.where == "close":
            raise OSError("disk gone")


@settings(max_examples=6, deadline=None)
@given(where=st.sampled_from(["start", "observe", "close"]))
def test_an_observer_that_raises_is_switched_off_and_the_run_goes_on(
    tmp_path_factory, registry, where
):
    tmp = tmp_path_factory.mktemp("broken")
    broken, recorder = Broken(where), Recorder()
    assert isinstance(broken, FrameObserver)
    run, robot, _ = pipeline(tmp, registry, Detector(), Replay(6))
    run.observers.active += [broken, recorder]
    summary = run.run()
    assert summary["frames"] == 6 and summary["end"] == "source ended"
    assert "broken" in run.observers.off and recorder.seen == list(range(6))
    assert robot.received[-1][1].mode == Mode.STOP


class Stopper(QueuedObserver):
    """An inbound stop command, from the observer's own thread, at frame `at`."""

    name = "stopper"

    def __init__(self, at: int):
        super().__init__()
        self.at = at
        self.asked = threading.Event()

    def handle(self, result):
        if result.frame.index == self.at:
            self.run.hold_stop("test: stop command")
            self.asked.set()


class WaitingReplay(Replay):
    """Gives frame `at + 1` only once the stop was asked for, so it lands inside the run."""

    def __init__(self, n: int, stopper: Stopper):
        super().__init__(n)
        self.stopper = stopper

    def read(self):
        if self.i == self.stopper.at + 1:
            assert self.stopper.asked.wait(30)
        return super().read()


@settings(max_examples=8, deadline=None)
@given(at=st.integers(0, 20))
def test_a_held_stop_halts_and_refuses_every_move_until_the_run_ends(
    tmp_path_factory, registry, at
):
    tmp = tmp_path_factory.mktemp("hold")
    stopper = Stopper(at)
    run, robot, results = pipeline(tmp, registry, Detector(), WaitingReplay(30, stopper))
    robot.awaiting = True  # a move is asked for every frame
    run.observers.active.append(stopper)
    run.run()
    assert any("stop held: test: stop command" in reason for _, reason in robot.halts)
    (halted, _) = next((t, r) for t, r in robot.halts if "stop held" in r)
    after = [c for t, c in robot.received if t >= halted]
    assert after and all(c.mode == Mode.STOP for c in after), after
    held = [r for r in results if any(f.startswith("stop held") for f in r.faults)]
    assert held and held[-1].frame.index == 29, "held to the last frame: never released"
    assert all(r.decision.mode == Mode.STOP for r in results[at + 1 :])
