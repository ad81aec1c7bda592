"""Continuous speed scaling: a zone's speed fraction reaches the move duration at
once when it falls, and only after the hold when it rises."""

from __future__ import annotations

import math

import pytest
from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights
from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings
from hypothesis import example, given
from hypothesis import strategies as st

from fencekit.config import MotionConfig
from fencekit.contracts import ContractViolation, check_decision, check_zone_hits
from fencekit.controller import SPEED_STEP, MotionController
from fencekit.types import Decision, Detection, Mode, RobotState, ZoneHit

PERSON = Detection(0.0, 0.0, 10.0, 10.0, 0.9)
SPEEDS = st.floats(min_value=0.01, max_value=1.0)


def controller() -> MotionController:
    return MotionController(ClosedFormSolver(QPWeights(alpha=1.0, beta=0.0)), MotionConfig())


@given(st.lists(SPEEDS, min_size=1, max_size=30))
@example([1.0, 1.0 - SPEED_STEP - 1e-6])
@example([1.0, 1.0 - SPEED_STEP])
@example([0.5, 1.0])
def test_a_falling_speed_reissues_the_move_at_once_a_rising_one_waits(speeds):
    """Mid-leg (the arm not awaiting a move): a drop of more than SPEED_STEP below the running
    move's speed re-issues it with the stretched duration; anything else keeps it."""
    c = controller()
    mid_leg = RobotState(t=0.0)
    c.step(Decision(Mode.NORMAL, "start", speeds[0]), mid_leg, 0, 0.0)
    running = speeds[0]
    for i, speed in enumerate(speeds[1:], 1):
        command = c.step(Decision(Mode.NORMAL, "go", speed), mid_leg, i, float(i))
        if speed < running - SPEED_STEP:
            assert command is not None, (running, speed)
            assert command.duration == pytest.approx(min(5.0 / speed, 11.0))
            running = speed
        else:
            assert command is None, (running, speed)


@given(SPEEDS, st.sampled_from([Mode.NORMAL, Mode.SLOW]))
@example(1.0, Mode.NORMAL)
@example(5.0 / 11.0, Mode.NORMAL)
def test_the_duration_is_the_modes_stretched_by_the_speed_and_bounded(speed, mode):
    c = controller()
    command = c.step(Decision(mode, "go", speed), RobotState(t=0.0, awaiting_move=True), 0, 0.0)
    assert command is not None and command.duration is not None
    d_mode = 10.0 if mode == Mode.SLOW else 5.0
    assert command.duration == pytest.approx(min(d_mode / speed, 11.0))
    assert 4.0 <= command.duration <= 11.0


@given(st.lists(st.tuples(st.floats(0.0, 2.5), SPEEDS | st.just(1.0)), min_size=1, max_size=25))
@example([(0.0, 0.5), (2.0, 1.0)])
@example([(0.0, 0.5), (1.999, 1.0)])
def test_the_policy_holds_the_lowest_speed_of_the_last_t_buffer(steps):
    """The decision's speed is the minimum of the speeds demanded within the last t_buffer_s
    (a drop applies on the same call), computed against a brute-force model."""
    policy = PaperPolicy(PaperPolicySettings(t_buffer_s=2.0, stop_release_s=0.0))
    now, history = 0.0, []
    for dt, speed in steps:
        now += dt
        hits = [ZoneHit(PERSON, "near", Mode.NORMAL, speed)] if speed < 1.0 else []
        if speed < 1.0:
            history.append((now, speed))
        decision = policy.decide(hits, now, None)
        window = [s for t, s in history if now - t < 2.0]
        assert decision.speed == pytest.approx(min(window, default=1.0))
        assert decision.speed <= speed


@pytest.mark.parametrize("speed", [0.0, -0.5, 1.0000001, math.nan, math.inf, True, "0.5", None])
def test_a_speed_outside_zero_to_one_is_a_contract_violation(speed):
    with pytest.raises(ContractViolation):
        check_zone_hits([ZoneHit(PERSON, "near", Mode.NORMAL, speed)], [PERSON])
    with pytest.raises(ContractViolation):
        check_decision(Decision(Mode.NORMAL, "x", speed))
