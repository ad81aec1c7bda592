"""Stage calls on a thread of their own, so the control loop can abandon one that hangs.

Each stage (detector, zoner, policy) has one worker thread, so a plugin is never
called from two threads at once. The loop waits for the answer until a deadline
and, past it, abandons the call: the late answer is discarded by its generation
number, and until the plugin returns the stage is busy, so every new call is a
fault at once instead of a second call into a stuck plugin.
"""

from __future__ import annotations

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


class StageHung(StageFault):
    """The stage gave no answer by the deadline, or is still busy with an abandoned call."""


@dataclass(slots=True)
class _Outcome:
    generation: int
    value: object
    error: BaseException | None


class StageWorker:
    def __init__(self, name: str, clock: Callable[[], float] = time.monotonic):
        self.name = name
        self.clock = clock
        self._cond = threading.Condition()
        self._generation = 0
        self._job: tuple[int, Callable[[], object]] | None = None
        self._outcome: _Outcome | None = None
        self._started: float | None = None
        """Clock time the running call started; None when the worker is free."""
        self._thread: threading.Thread | None = None

    @property
    def busy(self) -> bool:
        with self._cond:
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
        with self._cond:
            if self._started is not None:
                busy = self.clock() - self._started
                raise StageHung(f"still busy with an abandoned call ({busy:.3f} s)")
            self._generation += 1
            self._job, self._outcome, self._started = (self._generation, fn), None, self.clock()
            self._ensure_thread()
            self._cond.notify_all()
            return self._generation

    def wait(self, ticket: int, deadline: float | None, keep_waiting: Callable[[], None]) -> object:
        """The answer of the call `ticket` named; past `deadline` it is abandoned."""
        with self._cond:
            try:
                outcome = self._wait(ticket, deadline, keep_waiting)
            except BaseException:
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
        started = self._started or self.clock()
        while self._outcome is None or self._outcome.generation != generation:
            keep_waiting()
            left = POLL_S if deadline is None else deadline - self.clock()
            if left <= 0:
                raise StageHung(f"gave no answer within {deadline - started:.3f} s")  # type: ignore[operator]
            self._cond.wait(min(left, POLL_S))
        outcome, self._outcome = self._outcome, None
        return outcome

    def _ensure_thread(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._serve, name=f"fencekit-{self.name}", daemon=True
            )
            self._thread.start()

    def _serve(self) -> None:
        while True:
            with self._cond:
                if not self._cond.wait_for(lambda: self._job is not None, IDLE_S):
                    self._thread = None
                    return
                assert self._job is not None
                generation, fn = self._job
                self._job = None
                if generation != self._generation:  # abandoned before it started
                    self._started = None
                    continue
            value: object = None
            error: BaseException | None = None
            try:
                value = fn()
            except BaseException as exc:  # handed to the loop, which decides
                error = exc
            with self._cond:
                self._started = None
                if generation == self._generation:
                    self._outcome = _Outcome(generation, value, error)
                self._cond.notify_all()
