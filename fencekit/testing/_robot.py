"""check_robot: a robot backend driven by command scripts, with halt() from another thread.

The backend is the last link: a STOP it does not carry out is a moving arm, so the check
requires that STOP and halt() stop a moving arm within a bound, that halt() is safe from
another thread (the watchdog's), and that a command after close() raises.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from hypothesis import strategies as st

from fencekit import contracts
from fencekit.contracts import show
from fencekit.testing._checks import _broke, _budget, _call, _contract, _factory, _run, _Text, _who
from fencekit.testing._strategies import RobotStep, command_scripts
from fencekit.types import Command, Mode, RobotState


class RobotRules:
    """The rules check_robot enforces, in the words its failures quote."""

    CONNECT = "connect() succeeds (the check needs a reachable arm or emulator)"
    STATE = "poll() returns a RobotState (finite numbers, bool flags, plain extras)"
    EXECUTE = "execute() accepts every valid command (NORMAL/SLOW with a duration, STOP)"
    MOVES = "a move command makes the arm move (else the STOP rules would prove nothing)"
    STOPS = "STOP => not moving: after a STOP, poll() says not moving within {within:g} s"
    STILL = "after a STOP the arm stays still until the next move"
    HALT_STOPS = "halt() stops a moving arm: not moving within {within:g} s"
    HALT_THREAD = "halt() is safe from another thread while execute() and poll() run"
    CLOSED = "execute() after close() raises (a command is never dropped silently)"
    CLOSE = "close() never raises, also a second time (the pipeline closes after failures too)"


class _Clock:
    """Simulated seconds from 0 (no sleeping), or the wall's monotonic clock."""

    def __init__(self, realtime: bool):
        self.realtime = realtime
        self.t = 0.0

    def now(self) -> float:
        return time.monotonic() if self.realtime else self.t

    def advance(self, seconds: float) -> None:
        if self.realtime:
            time.sleep(seconds)
        else:
            self.t += seconds


def check_robot(
    robot_factory: Callable[[], Any],
    *,
    realtime: bool = False,
    durations: tuple[float, float] = (4.0, 11.0),
    stop_within_s: float = 2.0,
    poll_period_s: float = 0.02,
    max_examples: int | None = None,
    name: str | None = None,
) -> None:
    """Check a robot backend factory (a fresh, unconnected backend per example).

    Each example connects, runs a random command script, then a move, a STOP, a move and a
    halt, and closes. A fixed script then runs (3 times; once if `realtime`) while another
    thread calls halt() all along, as the watchdog may. Last, a fresh backend is connected,
    closed and sent a command, which must raise. Time is simulated (`poll(now)` with now from
    0, no sleeping) unless `realtime`, for backends driven by the wall clock (a real arm or an
    emulator): then the check sleeps, so keep `max_examples` small.
    """
    factory = _factory(robot_factory, "execute", "robot")
    examples = _budget(max_examples, "robot")
    lo, hi = durations
    max_gap = 0.3 if realtime else 1.0

    def robot_script(case: tuple[list[RobotStep], bool]) -> None:
        script, with_halter = case
        robot = factory()
        me = _who(robot, "robot", name, factory)
        clock = _Clock(realtime)
        seq = 0

        def poll(rule: str, call: str) -> RobotState:
            now = clock.now()
            where = _Text(lambda: f"poll({now!r}) {call}")
            state = _call(me, rule, where, robot.poll, now)
            _contract(me, RobotRules.STATE, where, contracts.check_robot_state, state)
            return state

        def execute(mode: Mode, d: float | None, rule: str, call: str) -> Command:
            nonlocal seq
            seq += 1
            command = Command(mode, d, "conformance check", seq, clock.now(), seq)
            where = _Text(lambda: f"execute({show(command, 200)}) {call}")
            _call(me, rule, where, robot.execute, command)
            return command

        def settle(rule: str, call: str) -> None:
            deadline = clock.now() + stop_within_s
            while (state := poll(rule, call)).moving:
                assert clock.now() < deadline, _broke(
                    me, rule, call, f"still moving after {stop_within_s:g} s: {show(state, 300)}"
                )
                clock.advance(poll_period_s)
            for _ in range(5):
                clock.advance(poll_period_s)
                state = poll(RobotRules.STILL, call)
                assert not state.moving, _broke(me, RobotRules.STILL, call, show(state, 300))

        def start_moving(call: str) -> None:
            execute(Mode.NORMAL, lo, RobotRules.EXECUTE, call)
            deadline = clock.now() + stop_within_s
            while not (state := poll(RobotRules.MOVES, call)).moving:
                assert clock.now() < deadline, _broke(
                    me,
                    RobotRules.MOVES,
                    call,
                    f"not moving {stop_within_s:g} s later: {show(state, 300)}",
                )
                clock.advance(poll_period_s)

        story = f"script {show(script, 300)}" + (
            " with halt() from another thread" if with_halter else ""
        )
        _call(me, RobotRules.CONNECT, "connect()", robot.connect)
        try:
            poll(RobotRules.STATE, "after connect()")
            halter = _Halter(robot) if with_halter else None
            try:
                for step in script:
                    execute(step.mode, step.duration, RobotRules.EXECUTE, story)
                    poll(RobotRules.STATE, story)
                    if step.mode == Mode.STOP:
                        settle(
                            RobotRules.STOPS.format(within=stop_within_s), f"after STOP in {story}"
                        )
                        continue
                    waited = 0.0
                    while waited < step.gap:
                        clock.advance(min(poll_period_s * 5, step.gap - waited))
                        waited += poll_period_s * 5
                        poll(RobotRules.STATE, story)
            finally:
                problem = halter.stop() if halter is not None else None
            assert problem is None, _broke(me, RobotRules.HALT_THREAD, story, problem or "")
            tail = f"a move, then STOP, after {story}"
            start_moving(tail)
            execute(Mode.STOP, None, RobotRules.EXECUTE, tail)
            settle(RobotRules.STOPS.format(within=stop_within_s), tail)
            tail = f"a move, then halt(), after {story}"
            start_moving(tail)
            _call(me, RobotRules.HALT_STOPS, f"halt() {tail}", robot.halt, "conformance check")
            settle(RobotRules.HALT_STOPS.format(within=stop_within_s), tail)
        finally:
            _call(me, RobotRules.CLOSE, f"close() after {story}", robot.close)

    scripts = command_scripts(durations, max_size=3 if realtime else 6, max_gap=max_gap)
    _run(robot_script, st.tuples(scripts, st.just(False)), examples)
    watched = [
        RobotStep(Mode.NORMAL, lo, max_gap),
        RobotStep(Mode.SLOW, hi, max_gap),
        RobotStep(Mode.STOP, None, 0.0),
        RobotStep(Mode.NORMAL, lo, max_gap),
    ]
    for _ in range(1 if realtime else 3):  # threads are not for shrinking: a fixed script
        robot_script((watched, True))

    robot = factory()
    me = _who(robot, "robot", name, factory)
    _call(me, RobotRules.CONNECT, "connect()", robot.connect)
    _call(me, RobotRules.CLOSE, "connect(), then close()", robot.close)
    command = Command(Mode.NORMAL, lo, "conformance check: after close", 1, _Clock(realtime).now())
    try:
        robot.execute(command)
    except Exception:
        pass
    else:
        call = f"connect(), close(), then execute({show(command, 200)})"
        raise AssertionError(_broke(me, RobotRules.CLOSED, call, "it returned"))
    _call(me, RobotRules.CLOSE, "close() a second time", robot.close)


class _Halter:
    """A thread calling halt() over and over, as a watchdog would, until stopped."""

    def __init__(self, robot: Any):
        self.robot = robot
        self.problem: str | None = None
        self.calls = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="conformance-halter", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.robot.halt("conformance check: halt from another thread")
            except Exception as exc:
                self.problem = f"halt() from another thread raised {type(exc).__name__}: {exc}"
                return
            self.calls += 1
            self._stop.wait(0.002)

    def stop(self) -> str | None:
        self._stop.set()
        self._thread.join(timeout=10)
        if self._thread.is_alive():
            return "halt() from another thread did not return within 10 s"
        return self.problem
