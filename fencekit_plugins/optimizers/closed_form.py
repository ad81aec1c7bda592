"""The duration QP solved exactly: the clipped weighted mean of d_des and d_prev."""

from __future__ import annotations

import math

from pydantic import Field

from fencekit import hookimpl
from fencekit.registry import PluginSettings
from fencekit.types import DurationProblem, Solution


class QPWeights(PluginSettings):
    """Weights of J(d) = alpha (d - d_des)^2 + beta (d - d_prev)^2 (the paper's 1.0 and 0.85)."""

    alpha: float = Field(1.0, gt=0, allow_inf_nan=False)
    beta: float = Field(0.85, ge=0, allow_inf_nan=False)


def solve_closed_form(p: DurationProblem, alpha: float, beta: float) -> Solution:
    """d* = clip((alpha d_des + beta d_prev) / (alpha + beta)); multipliers from stationarity."""
    values = (p.d_des, p.d_prev, p.d_min, p.d_max)
    if not all(math.isfinite(v) for v in values):
        return Solution(None, f"non-finite input {values}")
    unconstrained = (alpha * p.d_des + beta * p.d_prev) / (alpha + beta)
    d = min(max(unconstrained, p.d_min), p.d_max)
    grad = 2 * alpha * (d - p.d_des) + 2 * beta * (d - p.d_prev)
    # grad - mu_lower + mu_upper = 0 with mu >= 0 and complementary slackness
    mu_lower = max(grad, 0.0) if d == p.d_min else 0.0
    mu_upper = max(-grad, 0.0) if d == p.d_max else 0.0
    return Solution(d, "optimal", mu_lower, mu_upper)


class ClosedFormSolver:
    """Exact closed form of the duration QP; the floor for solver benchmarks."""

    def __init__(self, settings: QPWeights):
        self.settings = settings

    def solve(self, problem: DurationProblem) -> Solution:
        return solve_closed_form(problem, self.settings.alpha, self.settings.beta)


@hookimpl
def register_optimizers(register):
    register("closed-form", ClosedFormSolver, QPWeights)
