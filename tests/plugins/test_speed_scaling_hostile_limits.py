"""Speed limits at the end of the chain (the paper policy, then the motion controller) under
hostile speeds (5e-324, one float below 1, exactly one SPEED_STEP below the last): the mode is
at least the strictest hit's on the same frame (escalation is never delayed), a move's speed
is at most the slowest hit's, a fall by more than SPEED_STEP re-issues the move on that frame,
and every command's duration is finite and within [d_min, d_max] (None for STOP).
"""

from __future__ import annotations

import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fencekit.types import Decision, Detection, Mode

SPEEDS = st.sampled_from(
    [1.0, math.nextafter(1.0, 0.0), 0.95, 0.9499999999999999, 0.5, 0.06, 1e-9, 5e-324]
)
LEVELS = st.sampled_from([Mode.NORMAL, Mode.NORMAL, Mode.SLOW, Mode.STOP])


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(
            st.sampled_from([0.0, 1 / 30, 0.5, 3.0, 1e6]),
            st.lists(st.tuples(LEVELS, SPEEDS), max_size=3),
            st.booleans(),
        ),
        min_size=1,
        max_size=25,
    ),
    st.sampled_from(["per_move", "per_frame"]),
    st.sampled_from([0.0, 1.0, 3.0]),
)
def test_speed_limits_apply_at_once_and_every_command_stays_in_its_bounds(
    frames: list[tuple[float, list[tuple[Mode, float]], bool]],
    update: str,
    t_buffer: float,
) -> None:
    """The paper policy and the controller under hostile speed limits (5e-324, one float
    below 1, exactly one SPEED_STEP below the last): the mode is at least the strictest
    hit's on the same frame (escalation is never delayed), a move's speed is at most the
    slowest hit's, a speed that falls by more than SPEED_STEP re-issues the move on that
    frame, and every command's duration is finite and within [d_min, d_max] (None for STOP).
    """
    from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights
    from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings

    from fencekit.config import MotionConfig
    from fencekit.contracts import check_decision
    from fencekit.controller import SPEED_STEP, MotionController
    from fencekit.types import RobotState, ZoneHit

    motion = MotionConfig(d_prev_update=update)
    policy = PaperPolicy(PaperPolicySettings(t_buffer_s=t_buffer, stop_release_s=0.0))
    controller = MotionController(ClosedFormSolver(QPWeights()), motion)
    now, solved = 0.0, 1.0
    person = Detection(0.0, 0.0, 1.0, 1.0, 0.9)
    for i, (dt, limits, awaiting) in enumerate(frames):
        now += dt
        hits = [ZoneHit(person, f"z{k}", level, speed) for k, (level, speed) in enumerate(limits)]
        decision = check_decision(policy.decide(hits, now, None))
        assert decision.mode >= max((h.level for h in hits), default=Mode.NORMAL)
        if decision.mode != Mode.STOP:
            assert decision.speed <= min((h.speed for h in hits), default=1.0)
        last = controller.last
        command = controller.step(decision, RobotState(t=now, awaiting_move=awaiting), i, now)
        if command is None:
            assert decision.mode != Mode.STOP or (last is not None and last.mode == Mode.STOP)
            continue
        if command.mode == Mode.STOP:
            assert command.duration is None
            continue
        assert command.duration is not None and math.isfinite(command.duration)
        assert motion.d_min <= command.duration <= motion.d_max
        solved = controller._speed
        assert solved == decision.speed
    # a fall by more than SPEED_STEP while moving in one mode is re-issued at once
    moving = controller.last is not None and controller.last.mode != Mode.STOP
    if moving:
        assert controller.last is not None
        mode = controller.last.mode
        low = Decision(mode, "lower", max(solved - SPEED_STEP - 1e-9, 5e-324))
        if low.speed < solved - SPEED_STEP:
            state = RobotState(t=now, awaiting_move=False)
            assert controller.step(low, state, len(frames), now) is not None
