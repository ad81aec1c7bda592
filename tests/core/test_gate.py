"""The gate is the only door to the robot, and its rule is the whole rule.

A move leaves only when nothing stands in its way (this frame's faults, a trip not yet
cleared, a held stop, a fault the policy has not been told of, a stop request) and its frame
is within the bound; otherwise a STOP leaves instead. Every command is audited first.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

from hypothesis import example, given
from hypothesis import strategies as st
from loop_doubles import Detector, Replay, pipeline

from fencekit.types import Command, Mode

ROOT = Path(__file__).resolve().parents[2]
MOVE = Command(Mode.NORMAL, 5.0, "test", 0, 0.0, seq=1)
BOUND = 0.2


@given(
    frame_fault=st.booleans(),
    tripped=st.booleans(),
    held=st.booleans(),
    untold=st.booleans(),
    stop=st.booleans(),
    age=st.floats(0.0, 2 * BOUND),
)
@example(False, False, False, False, False, BOUND)  # exactly on the bound: it leaves
@example(False, False, False, False, False, BOUND + 1e-6)  # just over: refused
@example(False, False, False, False, False, 0.0)
def test_a_move_leaves_exactly_when_nothing_stands_in_its_way(
    tmp_path_factory, registry, frame_fault, tripped, held, untold, stop, age
):
    run, robot, _ = pipeline(
        tmp_path_factory.mktemp("gate"), registry, Detector(), Replay(1), max_frame_age_s=BOUND
    )
    gate = run.gate
    now = 0.0  # so that now - (now - age) == age exactly
    gate._clock = lambda: now
    faults = ["detector broke"] if frame_fault else []
    if tripped:
        gate.tripped = "watchdog: tripped"
    if held:
        gate.hold("mqtt: stop command")
    if untold:
        gate.tell_policy_later(["source failed"])
    if stop:
        run.request_stop("signal SIGTERM")
    sent = gate.send(MOVE, faults, now - age, {})
    blocked = frame_fault or tripped or held or untold or stop or age > BOUND
    assert robot.received[-1][1] is sent and not robot.unlogged, "audited, then sent"
    if blocked:
        assert sent.mode == Mode.STOP, sent
        assert sent.reason.startswith("run ending: " if stop else "fault: "), sent.reason
    else:
        assert sent is MOVE


def test_a_stop_is_never_refused(tmp_path, registry):
    run, _, _ = pipeline(tmp_path, registry, Detector(), Replay(1))
    run.gate.tripped = "watchdog: tripped"
    stop = Command(Mode.STOP, None, "test", 0, 0.0, seq=1)
    assert run.gate.send(stop, ["broken"], time.monotonic(), {}) is stop


def test_a_trip_stands_until_a_clean_frame_clears_it_and_only_that_trip(tmp_path, registry):
    run, _, _ = pipeline(tmp_path, registry, Detector(), Replay(1))
    gate = run.gate
    gate.trip("watchdog: first")
    first = gate.trips
    gate.trip("watchdog: second")
    gate.clear_trip(first)  # a frame that started before the second trip
    assert gate.tripped == "watchdog: second"
    gate.clear_trip(gate.trips)
    assert gate.tripped is None


ROBOT_CALL = re.compile(r"\brobot\.(execute|halt)\(|\.robot\.(execute|halt)\(")
ALLOWED = {
    "fencekit/gate.py": "the door itself",
    "fencekit/faults.py": "a fault drill's wrapper around the backend, called by the gate",
    "fencekit/testing/_robot.py": "the conformance kit drives a backend under test directly",
    "tools/bench/faults.py": "a benchmark's wrapper around the backend, called by the gate",
    "tools/bench/ur.py": "the UR backend's own latency benchmark, no pipeline",
}


def test_nothing_but_the_gate_calls_the_robot():
    """Every `robot.execute(` / `robot.halt(` in fencekit's code is in the gate, or in a
    wrapper the gate calls, or in a tool that measures a backend on its own."""
    callers = set()
    for folder in ("fencekit", "plugins", "tools"):
        for path in (ROOT / folder).rglob("*.py"):
            text = path.read_text()
            if ROBOT_CALL.search(text) or re.search(r"\binner\.(execute|halt)\(", text):
                callers.add(path.relative_to(ROOT).as_posix())
    assert callers - ALLOWED.keys() == set(), callers - ALLOWED.keys()
    assert "fencekit/gate.py" in callers
