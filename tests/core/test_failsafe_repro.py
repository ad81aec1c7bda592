"""Fail-safe mechanisms, one test each, each reproducing a bug as it was found (each failed
before its fix).

Stages are small doubles around the real zoner, policy, controller and pipeline, so
each test shows one mechanism: a stalled frame coming back after the watchdog halt,
malformed plugin output, None from a detector, a signal while a stage hangs, and a
sustained fault writing one record, not one per frame.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights
from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings
from hypothesis import example, given, settings
from hypothesis import strategies as st
from loop_doubles import (
    ATTENTION,
    Detector,
    Replay,
    pipeline,
    records,
)
from scene_model import build_scene_model, write_scene

from fencekit.controller import MotionController
from fencekit.types import Decision, Detection, Mode


def test_a_stalled_frame_coming_back_never_moves_the_arm(tmp_path, registry):
    """Bug 1: the detector stalls on frame 5 past the watchdog, then answers 'a person in an
    attention zone'. The loop used to send SLOW on that 1.5 s old image after the halt."""
    source = Replay(30)
    detector = Detector({5: [ATTENTION]}, stall={5: 1.5})
    run, robot, _ = pipeline(tmp_path, registry, detector, source, watchdog_s=0.3)
    run.run()
    stops = [t for t, _ in robot.halts] + [t for t, c in robot.received if c.mode == Mode.STOP]
    stopped = min(t for t in stops if t > source.read_at[5]) - source.read_at[5]
    assert stopped < 0.3 + 0.2, "the watchdog or the loop's deadline stopped the arm in time"
    moves = [(t, c) for t, c in robot.received if c.mode != Mode.STOP]
    stale = [(c.frame_index, t - source.read_at[c.frame_index]) for t, c in moves]
    assert all(age < 0.3 + 0.2 for _, age in stale), f"moves on stale frames: {stale}"
    assert not any(c.frame_index == 5 for _, c in moves), "no move decided on the stalled frame"
    assert all(t < source.read_at[5] or c.frame_index > 5 for t, c in moves)
    assert not robot.unlogged, "every command was in the audit log before the robot saw it"


class SlowSolver(ClosedFormSolver):
    """Solves correctly, but takes `seconds` over it on the frames listed."""

    def __init__(self, seconds: float, frames: set[int], source: Replay):
        super().__init__(QPWeights())
        self.seconds, self.frames, self.source = seconds, frames, source

    then: Any = None
    """Called after the slow solve (e.g. a stop request arriving at that moment)."""

    def solve(self, problem):
        if self.source.i - 1 in self.frames:
            time.sleep(self.seconds)
            if self.then is not None:
                self.then()
        return super().solve(problem)


SLOW_FRAME = 3


def slow_solver_run(tmp_path, registry, seconds: float, **safety: Any):
    source = Replay(30)
    run, robot, results = pipeline(tmp_path, registry, Detector(), source, **safety)
    solver = SlowSolver(seconds, {SLOW_FRAME}, source)
    run.stages.controller = MotionController(solver, run.config.motion)
    robot.awaiting = True
    run.run()
    return source, robot, results


def test_a_move_older_than_the_bound_when_sent_is_refused(tmp_path, registry):
    """The age is checked again right before sending: here only that check can catch it
    (a replay with no watchdog; the optimizer takes 0.4 s over a 0.2 s bound)."""
    source, robot, results = slow_solver_run(tmp_path, registry, 0.4, max_frame_age_s=0.2)
    slow = [c for _, c in robot.received if c.frame_index == SLOW_FRAME]
    assert [c.mode for c in slow] == [Mode.STOP], slow
    assert "s old when sent (bound 0.2 s)" in results[SLOW_FRAME].faults[0]
    for t, c in robot.received:
        assert c.mode == Mode.STOP or t - source.read_at[c.frame_index] < 0.2 + 0.2


def test_a_watchdog_trip_during_the_decision_refuses_its_move(tmp_path, registry):
    """The watchdog trips while the optimizer is busy: its move may not follow the halt
    (only the fault check at the door can catch it: the age bound is a generous 5 s)."""
    _, robot, _ = slow_solver_run(tmp_path, registry, 0.4, watchdog_s=0.2, max_frame_age_s=5.0)
    halted = [t for t, reason in robot.halts if reason.startswith("watchdog")]
    assert halted, "the watchdog halted the arm while the optimizer ran"
    after = [c for t, c in robot.received if t > halted[0]]
    assert after and after[0].mode == Mode.STOP, after[:2]
    assert after[0].frame_index == SLOW_FRAME, "the move decided before the trip never left"


def stop_requested_while_deciding(tmp_path, registry):
    """A run whose stop is requested (SIGTERM) from the optimizer's solve of SLOW_FRAME."""
    source = Replay(30)
    run, robot, _ = pipeline(tmp_path, registry, Detector(), source)
    solver = SlowSolver(0.0, {SLOW_FRAME}, source)
    solver.then = lambda: run.request_stop("signal SIGTERM")
    run.stages.controller = MotionController(solver, run.config.motion)
    robot.awaiting = True
    return run, robot


def test_a_stop_request_during_the_decision_refuses_its_move(tmp_path, registry):
    """SIGTERM arrives while the optimizer solves (a handler runs on the loop's thread, as
    here): the move being decided may not leave, even before the stop thread halts."""
    run, robot = stop_requested_while_deciding(tmp_path, registry)
    run.run()
    at_stop = [c for _, c in robot.received if c.frame_index == SLOW_FRAME]
    assert [c.mode for c in at_stop] == [Mode.STOP], at_stop
    assert at_stop[0].reason == "run ending: signal SIGTERM"


def test_a_stop_request_the_loop_sees_first_is_still_halted_for_before_the_final_stop(
    tmp_path, registry, monkeypatch
):
    """The stop thread polls; on a loaded machine the loop can see the request and end first.
    The halt the request is owed (with its cause) still reaches the arm, before the final STOP."""
    import fencekit.lifecycle

    monkeypatch.setattr(fencekit.lifecycle, "STOP_POLL_S", 60.0)  # it looks once, then sleeps
    run, robot = stop_requested_while_deciding(tmp_path, registry)
    assert run.run()["end"] == "signal SIGTERM"
    halts = [(t, why) for t, why in robot.halts if why == "stop requested: signal SIGTERM"]
    assert len(halts) == 1, robot.halts
    final_t, final = robot.received[-1]
    assert final.frame_index == -1 and final.mode == Mode.STOP and halts[0][0] <= final_t


class CarelessPolicy(PaperPolicy):
    """Returns NORMAL whatever it is told, faults included."""

    def decide(self, hits, now, fault):
        super().decide(hits, now, fault)
        return Decision(Mode.NORMAL, "careless")


def test_a_policy_that_moves_during_a_fault_is_itself_a_fault(tmp_path, registry):
    run, robot, results = pipeline(tmp_path, registry, Detector({2: None}), Replay(5))
    run.stages.policy = CarelessPolicy(PaperPolicySettings())
    run.run()
    assert results[2].faults[-1] == "policy 'paper' returned normal during a fault"
    assert results[2].decision.mode == Mode.STOP
    assert [c.mode for _, c in robot.received if c.frame_index == 2] == [Mode.STOP]


BAD_VALUES = [
    ("x1", "12.5"),
    ("x1", None),
    ("x1", 10**400),
    ("x1", True),
    ("x1", float("nan")),
    ("y2", float("-inf")),
    ("score", 1.5),
    ("score", -0.1),
    ("x2", 5.0),  # x2 < x1 = 10
    ("x1", 5000.0),  # box entirely right of the frame (x1 > width)
    ("label", b"person"),
    ("class_id", 0.5),
]


def bad_detection(field: str, value: object) -> Detection:
    box: dict[str, Any] = {"x1": 10.0, "y1": 50.0, "x2": 60.0, "y2": 300.0, "score": 0.9}
    if field == "x1" and value == 5000.0:
        box["x2"] = 6000.0
    box[field] = value
    return Detection(**box)


@pytest.mark.parametrize(
    ("field", "value"), BAD_VALUES, ids=[f"{f}-{i}" for i, (f, _) in enumerate(BAD_VALUES)]
)
def test_a_malformed_detection_is_a_fault_naming_the_plugin(tmp_path, registry, field, value):
    """Bug 2: Detection(x1='12.5') raised TypeError outside every guard: traceback, no record."""
    detector = Detector({3: [bad_detection(field, value)]})
    run, robot, results = pipeline(tmp_path, registry, detector, Replay(10))
    summary = run.run()
    assert summary["end"] == "source ended"
    hit = results[3]
    assert hit.decision.mode == Mode.STOP
    assert len(hit.faults) == 1 and hit.faults[0].startswith("detector 'yolov8-onnx' returned ")
    assert len(hit.faults[0]) < 300, "the value is shown truncated"
    causes = [r["cause"] for r in records(tmp_path / "audit.jsonl") if r["kind"] == "fault"]
    assert causes == hit.faults
    assert all(c.mode == Mode.STOP for _, c in robot.received if c.frame_index == 3)


@pytest.mark.parametrize(
    "answer", [None, (ATTENTION,), {"boxes": []}, "nobody", np.zeros((0, 6)), [None], [[1, 2]]]
)
def test_a_detector_answer_that_is_not_a_list_of_detections_is_a_fault(tmp_path, registry, answer):
    """Bug 3: None from a detector meant 'nobody there' (NORMAL); any wrong type is a fault."""
    run, _, results = pipeline(tmp_path, registry, Detector({4: answer}), Replay(8))
    run.run()
    assert results[4].decision.mode == Mode.STOP
    assert results[4].faults and results[4].faults[0].startswith("detector 'yolov8-onnx'")


@settings(max_examples=60, deadline=None)
@given(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5)))
@example(10**5000)
@example(-(2**64))
@example(float("inf"))
@example(-1e300)
@example(60.0)
@example(math.nextafter(60.0, 61.0))
def test_any_non_number_or_out_of_range_coordinate_is_a_fault(tmp_path_factory, registry, value):
    tmp = tmp_path_factory.mktemp("fuzz")
    run, _, results = pipeline(
        tmp, registry, Detector({1: [bad_detection("x1", value)]}), Replay(3)
    )
    run.run()
    if (
        finite_number(value) and value <= 60
    ):  # x2 = 60: any x1 up to it makes a box reaching into the frame
        assert results[1].faults == []
    else:
        assert results[1].decision.mode == Mode.STOP and results[1].faults


def finite_number(value: object) -> bool:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def test_a_sustained_fault_is_one_record_with_a_count(tmp_path, registry):
    """Bug 10 (second half): a fault lasting 20 frames wrote 20 fsynced records."""
    answers: dict[int, Any] = {i: None for i in range(5, 25)}
    run, _, results = pipeline(tmp_path, registry, Detector(answers), Replay(40))
    run.run()
    assert all(r.faults for r in results[5:25]), "every frame's event still lists the fault"
    audit = records(tmp_path / "audit.jsonl")
    starts = [r for r in audit if r["kind"] == "fault"]
    ends = [r for r in audit if r["kind"] == "fault_end"]
    assert len(starts) == 1 and starts[0]["frame"] == 5
    assert len(ends) == 1 and ends[0]["count"] == 20 and ends[0]["frame"] == 25
    assert ends[0]["why"] == "cleared" and ends[0]["cause"] == starts[0]["cause"]


def test_a_changing_cause_is_recorded_when_it_changes(tmp_path, registry):
    answers: dict[int, Any] = {i: None for i in range(5, 10)} | {i: "x" for i in range(10, 15)}
    run, _, _ = pipeline(tmp_path, registry, Detector(answers), Replay(20))
    run.run()
    audit = records(tmp_path / "audit.jsonl")
    starts = [(r["frame"], r["cause"]) for r in audit if r["kind"] == "fault"]
    ends = [(r["frame"], r["count"]) for r in audit if r["kind"] == "fault_end"]
    assert [f for f, _ in starts] == [5, 10] and "NoneType" in starts[0][1]
    assert ends == [(10, 5), (15, 5)]


# --- a signal while a stage hangs -------------------------------------------------------


def test_sigterm_while_the_detector_hangs_halts_at_once_and_exits(tmp_path):
    """Bug 9: with an 8 s detector stall, SIGTERM was acted on only when the detector returned."""
    model = build_scene_model(tmp_path / "scene.onnx")
    scene = write_scene(tmp_path / "scene", [False] * 200, size=(90, 160))
    audit, robot_log = tmp_path / "audit.jsonl", tmp_path / "robot.jsonl"
    config = tmp_path / "config.yaml"
    stall = {"stage": "detector", "kind": "slow", "at_frame": 5, "seconds": 8}
    config.write_text(
        yaml.safe_dump(
            {
                "source": {"plugin": "images", "path": str(scene), "fps": 10},
                "detector": {"plugin": "yolov8-onnx", "model": str(model)},
                "robot": {"plugin": "log", "output": str(robot_log)},
                "telemetry": {"audit": str(audit), "summary": False},
                "safety": {"watchdog_s": 0.3},
                "faults": {"inject": [stall]},
            }
        )
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "fencekit", "-q", "run", str(config), "--realtime"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_until(lambda: "gave no answer" in (audit.read_text() if audit.exists() else ""), 60)
        time.sleep(0.3)  # well inside the 8 s stall
        halts_before = len(robot_halts(robot_log))
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        wait_until(lambda: len(robot_halts(robot_log)) > halts_before, 5)
        halted = time.monotonic() - sent
        proc.wait(timeout=10)
        exited = time.monotonic() - sent
    finally:
        proc.kill()
    _, stderr = proc.communicate()
    assert proc.returncode == 0 and "Traceback" not in stderr, stderr
    assert halted < 1.0, f"halt {halted:.3f} s after SIGTERM"
    assert exited < 4.0, f"exit {exited:.3f} s after SIGTERM (the stall had {8 - 0.3:.1f} s left)"
    end = records(audit)[-1]
    assert end["kind"] == "end" and end["reason"] == "signal SIGTERM"
    print(f"SIGTERM during an 8 s stall: halt after {halted:.3f} s, exit after {exited:.3f} s")


def wait_until(condition, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.02)


def robot_halts(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in lines if "halt" in r]


def test_a_stop_request_while_the_optimizer_hangs_ends_the_run_at_once(tmp_path, registry):
    """The optimizer runs on a worker too: a solve that never returns cannot keep the
    process alive after a signal (it is abandoned SOLVER_GRACE_S after the request)."""
    source = Replay(30)
    run, robot, results = pipeline(tmp_path, registry, Detector(), source)
    solver = SlowSolver(30.0, {SLOW_FRAME}, source)
    run.stages.controller = MotionController(solver, run.config.motion)
    robot.awaiting = True
    threading.Timer(0.5, run.request_stop, ("signal SIGTERM",)).start()
    started = time.monotonic()
    summary = run.run()
    took = time.monotonic() - started
    assert summary["end"] == "signal SIGTERM"
    assert took < 5.0, f"run() took {took:.2f} s with a 30 s solve pending"
    hung = results[-1]
    assert hung.frame.index == SLOW_FRAME
    assert any("abandoned after the stop request" in f for f in hung.faults), hung.faults
    moves_after = [c for _, c in robot.received if c.frame_index >= SLOW_FRAME]
    assert all(c.mode == Mode.STOP for c in moves_after), moves_after
    assert robot.received[-1][1].frame_index == -1 and robot.received[-1][1].mode == Mode.STOP
