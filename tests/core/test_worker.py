"""StageWorker: every call gets its own answer, a hung call is abandoned and stays a fault
until it returns, and its late answer never reaches a later call.

Generated sequences of calls (answering, raising, hanging, released, called while busy,
idle long enough for the thread to end) run on real threads; deadlines only bound calls
that hang (they block until released), so a loaded machine changes timing, not outcomes.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from fencekit import worker as worker_module
from fencekit.errors import StageFault
from fencekit.worker import StageHung, StageWorker, _Outcome

FAR = 10.0
"""A deadline no answering call can miss, even on a loaded machine."""
HANG_WAIT_S = 0.05


def never(*_: Any) -> None:
    return None


def wait_until(predicate: Any, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


class WorkerMachine(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.worker = StageWorker("test")
        self.gate: threading.Event | None = None
        """Set while a hung call is outstanding (abandoned, still running)."""
        self.started = threading.Event()
        self.finished = threading.Event()
        self.calls = 0

    def _deadline(self) -> float:
        return time.monotonic() + FAR

    @precondition(lambda self: self.gate is None)
    @rule(value=st.integers())
    def answers(self, value: int) -> None:
        self.calls += 1
        token = (self.calls, value)
        assert self.worker.call(lambda: token, self._deadline(), never) == token

    @precondition(lambda self: self.gate is None)
    @rule(message=st.text(max_size=20))
    def raises(self, message: str) -> None:
        with pytest.raises(ValueError) as info:
            self.worker.call(lambda: (_ for _ in ()).throw(ValueError(message)), FAR + 1e9, never)
        assert str(info.value) == message

    @precondition(lambda self: self.gate is None)
    @rule(kind=st.sampled_from([KeyboardInterrupt, SystemExit, GeneratorExit]))
    def raises_a_base_exception(self, kind: type[BaseException]) -> None:
        def fn() -> None:
            raise kind("stop")

        with pytest.raises(StageFault, match=kind.__name__):
            self.worker.call(fn, self._deadline(), never)

    def _stuck(self) -> tuple[threading.Event, Any]:
        gate, started, finished = threading.Event(), threading.Event(), threading.Event()

        def stuck() -> str:
            started.set()
            gate.wait(FAR)
            finished.set()
            return "late answer"

        self.started, self.finished = started, finished
        return gate, stuck

    @precondition(lambda self: self.gate is None)
    @rule()
    def hangs(self) -> None:
        gate, stuck = self._stuck()
        with pytest.raises(StageHung, match="gave no answer"):
            self.worker.call(stuck, time.monotonic() + HANG_WAIT_S, never)
        self.gate = gate

    @precondition(lambda self: self.gate is None)
    @rule()
    def stop_request_abandons_the_wait(self) -> None:
        """The stop comes while the plugin runs (not before it started: that call is dropped)."""
        gate, stuck = self._stuck()

        def stop_requested() -> None:
            if self.started.is_set():
                raise RuntimeError("stop requested")

        with pytest.raises(RuntimeError, match="stop requested"):
            self.worker.call(stuck, None, stop_requested)
        self.gate = gate

    @precondition(lambda self: self.gate is not None)
    @rule()
    def called_while_busy(self) -> None:
        with pytest.raises(StageHung, match="still busy with an abandoned call"):
            self.worker.start(lambda: "must not run")

    @precondition(lambda self: self.gate is not None)
    @rule()
    def hung_call_returns(self) -> None:
        assert self.gate is not None
        self.gate.set()
        assert self.finished.wait(FAR)
        assert wait_until(lambda: not self.worker.busy)
        assert self.worker._outcomes.empty(), "an abandoned call's answer was queued"
        self.gate = None

    @precondition(lambda self: self.gate is None)
    @rule()
    def stale_answer_in_the_queue(self) -> None:
        """An answer that raced its own abandonment is dropped by the next wait."""
        self.worker._outcomes.put(_Outcome(self.worker._generation, "stale", None))
        assert self.worker.call(lambda: "fresh", self._deadline(), never) == "fresh"

    @precondition(lambda self: self.gate is None)
    @rule()
    def idle_until_the_thread_ends(self) -> None:
        assert wait_until(lambda: self.worker._thread is None)

    @invariant()
    def busy_exactly_while_a_hung_call_runs(self) -> None:
        if self.gate is not None:
            assert self.worker.busy

    def teardown(self) -> None:
        if self.gate is not None:
            self.gate.set()


@pytest.fixture(autouse=True)
def short_idle(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(worker_module, "IDLE_S", 0.02)


TestWorkerMachine = WorkerMachine.TestCase
TestWorkerMachine.settings = settings(max_examples=40, stateful_step_count=12, deadline=None)


def test_calls_racing_the_idle_exit_are_all_answered() -> None:
    """A call started just as the idle thread decides to end is still served."""
    worker = StageWorker("race")
    for i in range(200):
        time.sleep(worker_module.IDLE_S * (0.5 + (i % 5) / 4))
        assert worker.call(lambda i=i: i, time.monotonic() + FAR, never) == i


def test_the_deadline_counts_from_the_call_and_names_it() -> None:
    worker = StageWorker("slow")
    gate = threading.Event()
    t0 = time.monotonic()
    with pytest.raises(StageHung, match=r"gave no answer within 0\.[01]\d\d s"):
        worker.call(lambda: gate.wait(FAR), t0 + HANG_WAIT_S, never)
    assert time.monotonic() - t0 >= HANG_WAIT_S
    gate.set()
    assert wait_until(lambda: not worker.busy)
    assert worker.call(lambda: "next", time.monotonic() + FAR, never) == "next"


def test_an_answer_ready_at_the_deadline_is_taken() -> None:
    """The answer is looked for before the deadline is: a call that finished is not a hang."""
    worker = StageWorker("ready")
    ticket = worker.start(lambda: "done")
    assert wait_until(lambda: not worker.busy)
    assert worker.wait(ticket, time.monotonic() - 1.0, never) == "done"


@pytest.mark.parametrize("gap_spins", [0.0, 0.5, 2.0, 10.0])
def test_a_call_handed_over_while_the_worker_looks_or_sleeps_runs_on_the_same_thread(
    gap_spins: float,
) -> None:
    """After a call the worker looks for the next one for SPIN_S, then sleeps (up to IDLE_S):
    a call arriving in either phase is answered, by the same thread."""
    worker = StageWorker("spin")
    first = worker.call(threading.get_ident, time.monotonic() + FAR, never)
    for _ in range(5):
        time.sleep(worker_module.SPIN_S * gap_spins)
        assert worker.call(threading.get_ident, time.monotonic() + FAR, never) == first
    assert worker_module.SPIN_S * 10 < worker_module.IDLE_S


class _Source:
    fps = 10.0

    def __init__(self, live: bool):
        self.live = live


@pytest.mark.parametrize(
    ("live", "realtime", "spin_s"),
    [(False, False, 0.0), (False, True, worker_module.SPIN_S), (True, False, worker_module.SPIN_S)],
)
def test_a_replay_off_the_clock_lets_its_workers_sleep_at_once(
    tmp_path, registry, live, realtime, spin_s
) -> None:
    """The look for the next call keeps a core warm for a frame that comes in real time; a
    replay as fast as it goes has no such frame, and its look takes CPU that replays side by
    side need (fencekit replay)."""
    from loop_doubles import Detector, pipeline

    from fencekit.pipeline import Pipeline

    run, _, _ = pipeline(tmp_path, registry, Detector(), _Source(live))
    run.audit.close()  # this test builds a second pipeline on the same log
    again = Pipeline(run.config, stages=run.stages, realtime=realtime)
    workers = [*(lane.worker for lane in again.lanes), again.policy_worker, again._solver_worker]
    assert {w.spin_s for w in workers} == {spin_s}
    again.audit.close()
