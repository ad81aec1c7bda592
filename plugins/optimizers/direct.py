"""The paper's "zone-based without SQP" configuration: the zone's duration, only clipped."""

from __future__ import annotations

from fencekit.plugin import (
    DurationProblem,
    DurationSolver,
    PluginSettings,
    Register,
    Solution,
    hookimpl,
)

from .closed_form import problem_fault, stationarity_multipliers


class DirectSettings(PluginSettings):
    """No options: the direct method has no weights and no tolerances."""


class DirectSolver:
    """Zone-based without the optimizer: d = clip(d_des, d_min, d_max), no smoothing.

    The paper's no-SQP baseline (higher efficiency, jerky mode changes). It solves
    min (d - d_des)^2 on the box, i.e. the QP with alpha = 1, beta = 0, and its
    multipliers come from that problem's stationarity; d_prev is ignored. Domain: the
    duration domain of closed_form's module docstring (d_prev must be in it too, as for every
    solver); exact on it, refused outside it with the offending field named.
    """

    def __init__(self, settings: DirectSettings):
        self.settings = settings

    def solve(self, problem: DurationProblem) -> Solution:
        fault = problem_fault(problem)
        if fault:
            return Solution(None, fault)
        d = min(max(problem.d_des, problem.d_min), problem.d_max)
        mu_lower, mu_upper = stationarity_multipliers(d, problem, 1.0, 0.0)
        return Solution(d, "optimal", mu_lower, mu_upper)


@hookimpl
def register_optimizers(register: Register[DurationSolver]) -> None:
    register("direct", DirectSolver, DirectSettings)
