"""The duration QP solved exactly: the clipped weighted mean of d_des and d_prev.

Also home of what every duration solver shares: the weights model, the input
checks and the KKT helpers, so that all solvers refuse the same inputs the same way.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from pydantic import Field

from fencekit import hookimpl
from fencekit.registry import PluginSettings
from fencekit.types import DurationProblem, Solution


class QPWeights(PluginSettings):
    """Weights of J(d) = alpha (d - d_des)^2 + beta (d - d_prev)^2 (the paper's 1.0 and 0.85)."""

    alpha: float = Field(1.0, gt=0, allow_inf_nan=False, description="weight on d - d_des")
    beta: float = Field(0.85, ge=0, allow_inf_nan=False, description="weight on d - d_prev")


def problem_values(p: DurationProblem) -> tuple[float, float, float, float]:
    return (p.d_des, p.d_prev, p.d_min, p.d_max)


def problem_fault(p: DurationProblem) -> str | None:
    """Why `p` has no answer (non-finite input, empty box), or None when it is solvable."""
    values = problem_values(p)
    if not all(math.isfinite(v) for v in values):
        return f"non-finite input (d_des, d_prev, d_min, d_max) = {values}"
    if p.d_min > p.d_max:
        return f"infeasible bounds: d_min {p.d_min} > d_max {p.d_max}"
    return None


def gradient(d: float, p: DurationProblem, alpha: float, beta: float) -> float:
    return 2 * alpha * (d - p.d_des) + 2 * beta * (d - p.d_prev)


def stationarity_multipliers(
    d: float, p: DurationProblem, alpha: float, beta: float, active_tol: float = 0.0
) -> tuple[float, float]:
    """(mu_lower, mu_upper) >= 0 solving grad - mu_lower + mu_upper = 0 on the active bounds.

    For solvers that return no bound multipliers. A bound within `active_tol` of d
    counts as active; off the active set mu is 0 and stationarity holds as well as
    d is converged.
    """
    grad = gradient(d, p, alpha, beta)
    mu_lower = max(grad, 0.0) if d - p.d_min <= active_tol else 0.0
    mu_upper = max(-grad, 0.0) if p.d_max - d <= active_tol else 0.0
    return mu_lower, mu_upper


def project(d: float, p: DurationProblem, slack: float) -> float | None:
    """`d` clipped into [d_min, d_max] if it lies within `slack` of the box, else None.

    Removes an iterative solver's last ~1e-9 of bound violation, so a returned
    duration never leaves the safety box; a larger violation is a failed solve.
    """
    if not math.isfinite(d) or d < p.d_min - slack or d > p.d_max + slack:
        return None
    return min(max(d, p.d_min), p.d_max)


def solve_closed_form(p: DurationProblem, alpha: float, beta: float) -> Solution:
    """d* = clip((alpha d_des + beta d_prev) / (alpha + beta)); multipliers from stationarity."""
    fault = problem_fault(p)
    if fault:
        return Solution(None, fault)
    unconstrained = (alpha * p.d_des + beta * p.d_prev) / (alpha + beta)
    if not math.isfinite(unconstrained):
        return Solution(None, f"overflow in the weighted mean of {problem_values(p)}")
    d = min(max(unconstrained, p.d_min), p.d_max)
    return Solution(d, "optimal", *stationarity_multipliers(d, p, alpha, beta))


class ClosedFormSolver:
    """Exact closed form of the duration QP; the floor for solver benchmarks."""

    def __init__(self, settings: QPWeights):
        self.settings = settings

    def solve(self, problem: DurationProblem) -> Solution:
        return solve_closed_form(problem, self.settings.alpha, self.settings.beta)


@hookimpl
def register_optimizers(register: Callable[..., None]) -> None:
    register("closed-form", ClosedFormSolver, QPWeights)
