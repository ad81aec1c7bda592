"""Stage calls on a thread of their own, so the control loop can abandon one that hangs.

Each stage (detector, zoner, policy) has one worker thread, so a plugin is never
called from two threads at once. The loop waits for the answer until a deadline
and, past it, abandons the call: the late answer is discarded by its generation
number, and until the plugin returns the stage is busy, so every new call is a
fault at once instead of a second call into a stuck plugin.

Calls and answers travel on two `queue.SimpleQueue`s (C-implemented, one lock each): a
round trip costs about half of what a `threading.Condition` does (35 against 72 us on
2 cores), and the loop makes two every frame.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

from fencekit.contracts import show
from fencekit.errors import StageFault

T = TypeVar("T")
POLL_S = 0.02
"""How often a waiting loop looks at its deadline and at stop requests."""
IDLE_S = 1.0
"""An idle worker thread ends after this; the next call starts a new one."""
_RETIRE = -1
"""The job number that tells the worker thread to end (after the call it is in)."""
SPIN_S = 0.001
"""After a call, the worker looks for the next one this long before it sleeps.

The loop hands a camera's next frame over within a millisecond of the last answer. A worker
that sleeps in between lets its core go idle between frames, and on this VM the runtime's
next inference then ran slower: OpenVINO f32 224x384 against a bare loop 0.890 sleeping and
0.966 looking, 0.970 and 1.030 in a second set (medians of 10 and 8 alternating runs;
DETECTOR.md). Each look gives the GIL back, so the loop making that call is not held up.

Only when time is real (a live source, `--realtime`): a replay off the clock has no next
frame to be ready for, and its look takes CPU that replays side by side need
(`StageWorker.spin_s`, set by the pipeline; docs/measurements/replay-scaling-2026-12-23.md)."""


class StageHung(StageFault):
    """The stage gave no answer by the deadline, or is still busy with an abandoned call."""


class StageBusy(StageHung):
    """The worker is still busy with an abandoned call: this one was not made."""


@dataclass(slots=True)
class _Outcome:
    generation: int
    value: object
    error: BaseException | None


class StageWorker:
    def __init__(self, name: str, clock: Callable[[], float] = time.monotonic):
        self.name = name
        self.clock = clock
        self._lock = threading.Lock()
        """Guards the generation, `_started` and the thread; a call is queued under it."""
        self._jobs: queue.SimpleQueue[tuple[int, Callable[[], object]]] = queue.SimpleQueue()
        self._outcomes: queue.SimpleQueue[_Outcome] = queue.SimpleQueue()
        self._generation = 0
        self._started: float | None = None
        """Clock time the running call started; None when the worker is free."""
        self._running = 0
        """The generation of the call running now (0: none yet)."""
        self._thread: threading.Thread | None = None
        self.spin_s = SPIN_S
        """How long the worker looks for its next call before it sleeps (0: it sleeps at once)."""

    def still_wanted(self) -> bool:
        """Called from inside a running call: whether the loop still waits for its answer
        (False once the call was abandoned), so a job can skip work nobody will use."""
        with self._lock:
            return self._running == self._generation

    @property
    def busy(self) -> bool:
        with self._lock:
            return self._started is not None

    def call(
        self, fn: Callable[[], T], deadline: float | None, keep_waiting: Callable[[], None]
    ) -> T:
        """fn() on the worker; raises what it raised, or StageHung past `deadline`.

        `keep_waiting` runs every POLL_S while waiting; it may raise to abandon the
        wait (a stop request).
        """
        return self.wait(self.start(fn), deadline, keep_waiting)  # type: ignore[return-value]

    def start(self, fn: Callable[[], object]) -> int:
        """Hand fn to the worker and return at once; the ticket for `wait`.

        Raises StageHung when the worker is still busy with an abandoned call.
        """
        with self._lock:
            if self._started is not None:
                busy = self.clock() - self._started
                raise StageBusy(f"still busy with an abandoned call ({busy:.3f} s)")
            self._generation += 1
            self._started = self.clock()
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._serve, name=f"fencekit-{self.name}", daemon=True
                )
                self._thread.start()
            self._jobs.put((self._generation, fn))  # under the lock: an idle exit sees it
            return self._generation

    def retire(self, timeout: float) -> bool:
        """Wait for the call in flight, if any, then end the thread; False if the call is
        still running after `timeout` (a plugin that hangs).

        At the end of a run: a native runtime (onnxruntime, OpenVINO) still inside a call
        while the interpreter exits aborts the process ("terminate called without an active
        exception", exit 134), so the run lets the inference it interrupted finish first.
        Answers still to come are discarded; a later call starts a new thread.
        """
        with self._lock:
            self._generation += 1
            thread = self._thread
            if thread is None:
                return True
            self._jobs.put((_RETIRE, _retired))
        thread.join(timeout)
        return not thread.is_alive()

    def wait(self, ticket: int, deadline: float | None, keep_waiting: Callable[[], None]) -> object:
        """The answer of the call `ticket` named; past `deadline` it is abandoned."""
        try:
            outcome = self._wait(ticket, deadline, keep_waiting)
        except BaseException:
            with self._lock:
                if self._generation == ticket:
                    self._generation += 1  # the late answer, if it ever comes, is discarded
            raise
        if outcome.error is None:
            return outcome.value
        if isinstance(outcome.error, Exception):
            raise outcome.error
        raise StageFault(f"{type(outcome.error).__name__}: {show(outcome.error)}")

    def _wait(
        self, generation: int, deadline: float | None, keep_waiting: Callable[[], None]
    ) -> _Outcome:
        """The outcome of `generation`; outcomes of abandoned calls are dropped on the way."""
        started = self._started or self.clock()
        timeout = 0.0
        while True:
            outcome = self._next(timeout)
            if outcome is None:
                keep_waiting()
                left = POLL_S if deadline is None else deadline - self.clock()
                if left <= 0:
                    raise StageHung(f"gave no answer within {deadline - started:.3f} s")  # type: ignore[operator]
                timeout = min(left, POLL_S)
            elif outcome.generation == generation:
                return outcome

    def _next(self, timeout: float) -> _Outcome | None:
        """The next outcome, waiting at most `timeout` (0: only one already there)."""
        try:
            return self._outcomes.get(timeout=timeout) if timeout else self._outcomes.get_nowait()
        except queue.Empty:
            return None

    def _next_job(self) -> tuple[int, Callable[[], object]]:
        """The next call: looked for during `spin_s`, then waited for up to IDLE_S."""
        until = time.perf_counter() + self.spin_s
        while time.perf_counter() < until:
            try:
                return self._jobs.get_nowait()
            except queue.Empty:
                time.sleep(0)  # lets the loop, which is making that call, run
        return self._jobs.get(timeout=IDLE_S)

    def _serve(self) -> None:
        while True:
            try:
                generation, fn = self._next_job()
            except queue.Empty:
                with self._lock:
                    if self._jobs.empty():
                        self._thread = None
                        return
                continue
            if generation == _RETIRE:
                with self._lock:
                    if self._thread is threading.current_thread():
                        self._thread = None
                return
            with self._lock:
                if generation != self._generation:  # abandoned before it started
                    self._started = None
                    continue
                self._running = generation
            value: object = None
            error: BaseException | None = None
            try:
                value = fn()
            except BaseException as exc:  # handed to the loop, which decides
                error = exc
            with self._lock:
                self._started = None
                current = generation == self._generation
            if current:
                self._outcomes.put(_Outcome(generation, value, error))


def _retired() -> None:
    """The job that ends a worker thread (never called)."""
