"""When the optimizer runs and what the robot is told."""

from __future__ import annotations

import pytest
from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights

from fencekit.config import MotionConfig
from fencekit.controller import MotionController
from fencekit.types import Decision, DurationProblem, Mode, RobotState, Solution

IDLE = RobotState(t=0.0)
LEG_DONE = RobotState(t=0.0, awaiting_move=True)


def controller(**motion) -> MotionController:
    return MotionController(ClosedFormSolver(QPWeights()), MotionConfig(**motion))


def test_per_move_reproduces_the_papers_logged_sequence():
    c = controller()
    first = c.step(Decision(Mode.NORMAL, "empty"), IDLE, 0, 0.0)
    assert first is not None and first.duration == pytest.approx(5.0)
    durations = []
    slow = Decision(Mode.SLOW, "person at the side")
    cmd = c.step(slow, IDLE, 1, 0.1)  # mode change: re-issue at once
    durations.append(cmd.duration)
    assert c.step(slow, IDLE, 2, 0.2) is None, "no new move while the leg runs"
    for i in range(3):
        durations.append(c.step(slow, LEG_DONE, 3 + i, 1.0 + i).duration)
    assert durations == pytest.approx([7.7027027, 8.9444850, 9.5150337, 9.7771776], abs=1e-4)
    back = [c.step(Decision(Mode.NORMAL, "clear"), IDLE, 10, 10.0).duration]
    back += [
        c.step(Decision(Mode.NORMAL, "clear"), LEG_DONE, 11 + i, 11.0 + i).duration
        for i in range(2)
    ]
    assert back[0] < durations[-1] and back == sorted(back, reverse=True)


def test_stop_bypasses_the_solver_and_is_sent_once():
    c = controller()
    c.step(Decision(Mode.NORMAL, "x"), IDLE, 0, 0.0)
    stop = c.step(Decision(Mode.STOP, "person in critical"), IDLE, 1, 0.1)
    assert stop.mode == Mode.STOP and stop.duration is None
    assert c.step(Decision(Mode.STOP, "person in critical"), LEG_DONE, 2, 0.2) is None
    resumed = c.step(Decision(Mode.SLOW, "side"), IDLE, 3, 0.3)
    assert resumed.mode == Mode.SLOW and resumed.duration == pytest.approx(7.7027027, abs=1e-6)
    assert [stop.seq, resumed.seq] == [2, 3]


def test_per_frame_update_converges_every_frame():
    c = controller(d_prev_update="per_frame")
    c.step(Decision(Mode.NORMAL, "x"), IDLE, 0, 0.0)
    sent = [c.step(Decision(Mode.SLOW, "side"), IDLE, i, i / 30) for i in range(1, 40)]
    assert sent[0].duration == pytest.approx(7.7027027, abs=1e-6)
    assert c.d_prev == pytest.approx(10.0, abs=1e-3)


class Broken:
    def __init__(self, solution: Solution | None = None):
        self.solution = solution

    def solve(self, problem: DurationProblem) -> Solution:
        if self.solution is None:
            raise ZeroDivisionError("solver crashed")
        return self.solution


@pytest.mark.parametrize(
    ("solution", "message"),
    [
        (None, "optimizer raised ZeroDivisionError: solver crashed"),
        (Solution(None, "infeasible"), "optimizer status 'infeasible'"),
        (Solution(float("nan"), "optimal"), "optimizer status 'optimal'"),
        (Solution(12.5, "optimal"), "optimizer returned d=12.5 outside [4.0, 11.0]"),
    ],
)
def test_solver_failures_are_stage_faults(solution, message):
    from fencekit.types import StageFault

    c = MotionController(Broken(solution), MotionConfig())
    with pytest.raises(StageFault, match=message.replace("[", r"\[").replace("(", r"\(")):
        c.step(Decision(Mode.NORMAL, "x"), IDLE, 0, 0.0)
