"""Mode -> robot command: when to solve for a duration, and when to tell the robot.

The optimizer runs when a move is issued: on a change of mode and whenever the arm
finishes a leg (per_move, the paper's code), or on every frame (per_frame). STOP
bypasses the solver. A failed solve or a duration outside [d_min, d_max] is a
StageFault, which the pipeline turns into STOP.
"""

from __future__ import annotations

import math

from fencekit.config import MotionConfig
from fencekit.types import (
    Command,
    Decision,
    DurationProblem,
    DurationSolver,
    Mode,
    RobotState,
    Solution,
    StageFault,
)

REISSUE_TOLERANCE_S = 1e-3
"""per_frame: re-issue a running move only when its duration changed by more than this."""
SPEED_STEP = 0.05
"""A running move is re-issued when the decision's speed fraction falls by more than this
(slowing down is immediate); a rise waits for the next move, like any de-escalation."""


class MotionController:
    def __init__(self, solver: DurationSolver, motion: MotionConfig):
        self.solver = solver
        self.motion = motion
        self.d_prev = motion.d_initial
        self.last: Command | None = None
        self.last_solution: Solution | None = None
        self.seq = 0
        self._speed = 1.0
        """The speed fraction of the last solved move."""

    def d_desired(self, mode: Mode, speed: float = 1.0) -> float:
        """The mode's duration, stretched by a speed fraction (then bounded by the solver)."""
        d = self.motion.d_slow if mode == Mode.SLOW else self.motion.d_normal
        return min(d / speed, self.motion.d_max) if 0.0 < speed < 1.0 else d

    def step(
        self, decision: Decision, robot: RobotState, frame_index: int, now: float
    ) -> Command | None:
        """The command to send this frame, or None when the robot's current one stands."""
        if decision.mode == Mode.STOP:
            if self.last is not None and self.last.mode == Mode.STOP:
                return None
            return self._issue(Mode.STOP, None, decision.reason, frame_index, now)
        changed = (
            self.last is None
            or self.last.mode != decision.mode
            or decision.speed < self._speed - SPEED_STEP
        )
        if self.motion.d_prev_update == "per_frame":
            d = self._solve(decision)
            self.d_prev = d
            drifted = (
                self.last is not None
                and self.last.duration is not None
                and (abs(self.last.duration - d) > REISSUE_TOLERANCE_S)
            )
            if changed or robot.awaiting_move or drifted:
                return self._issue(decision.mode, d, decision.reason, frame_index, now)
            return None
        if changed or robot.awaiting_move:
            d = self._solve(decision)
            self.d_prev = d
            return self._issue(decision.mode, d, decision.reason, frame_index, now)
        return None

    def force_stop(self, reason: str, frame_index: int, now: float) -> Command:
        """A STOP that is sent even if the last command was STOP (after a fault)."""
        return self._issue(Mode.STOP, None, reason, frame_index, now)

    def _solve(self, decision: Decision) -> float:
        m = self.motion
        self._speed = decision.speed
        d_des = self.d_desired(decision.mode, decision.speed)
        problem = DurationProblem(d_des, self.d_prev, m.d_min, m.d_max)
        try:
            solution = self.solver.solve(problem)
        except Exception as exc:
            raise StageFault(f"optimizer raised {type(exc).__name__}: {exc}") from exc
        self.last_solution = solution
        if not solution.ok or solution.d is None:
            raise StageFault(f"optimizer status {solution.status!r} for {problem}")
        d = float(solution.d)
        if not (math.isfinite(d) and m.d_min - 1e-9 <= d <= m.d_max + 1e-9):
            raise StageFault(f"optimizer returned d={d} outside [{m.d_min}, {m.d_max}]")
        return min(max(d, m.d_min), m.d_max)

    def _issue(
        self, mode: Mode, d: float | None, reason: str, frame_index: int, now: float
    ) -> Command:
        self.seq += 1
        command = Command(mode, d, reason, frame_index, now, self.seq)
        self.last = command
        return command
