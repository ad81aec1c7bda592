"""The duration QP solved as the paper does: scipy's SLSQP with the box as bounds."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from pydantic import Field
from scipy.optimize import minimize

from fencekit import hookimpl
from fencekit.types import DurationProblem, Solution

from .closed_form import (
    QPWeights,
    problem_fault,
    project,
    stationarity_multipliers,
)

Vector = npt.NDArray[np.float64]

ACTIVE_TOL = 1e-7
"""Relative distance at which a bound counts as active (SLSQP converges to ~1e-9 here)."""


class SlsqpSettings(QPWeights):
    """QPWeights plus SLSQP's stopping rule; the defaults agree with the closed form to ~1e-9."""

    ftol: float = Field(
        1e-10,
        gt=0,
        le=1e-4,
        allow_inf_nan=False,
        description="SLSQP precision goal on J / (alpha + beta)",
    )
    maxiter: int = Field(100, ge=1, le=10_000, description="SLSQP iteration limit")


class SlsqpSolver:
    """Duration QP solved by scipy SLSQP with bounds, as in the paper (reference, slow).

    SLSQP returns no multipliers for bounds (scipy documents that `multipliers`
    covers only general constraints), so mult_lower/mult_upper are recovered from
    stationarity at the returned d: grad J(d) - mu_lower + mu_upper = 0, mu >= 0,
    with mu nonzero only on a bound d has reached (within ACTIVE_TOL).

    SLSQP minimises J / (alpha + beta), which has the same minimiser: its `ftol` is
    absolute in the cost and its first quasi-Newton step assumes unit curvature, so
    on J itself its accuracy in d would depend on the weights (3.6e-7 at alpha = 21,
    beta = 0, against 0 scaled). The start is d_prev clipped into the box.
    """

    def __init__(self, settings: SlsqpSettings):
        self.settings = settings
        self._options = {"ftol": settings.ftol, "maxiter": settings.maxiter}

    def solve(self, problem: DurationProblem) -> Solution:
        fault = problem_fault(problem)
        if fault:
            return Solution(None, fault)
        a, b, p = self.settings.alpha, self.settings.beta, problem
        wa, wb = a / (a + b), b / (a + b)

        def cost(x: Vector) -> float:
            return float(wa * (x[0] - p.d_des) ** 2 + wb * (x[0] - p.d_prev) ** 2)

        def grad(x: Vector) -> Vector:
            return np.array([2 * wa * (x[0] - p.d_des) + 2 * wb * (x[0] - p.d_prev)])

        start = np.array([min(max(p.d_prev, p.d_min), p.d_max)])
        try:
            res = minimize(
                cost,
                start,
                jac=grad,
                method="SLSQP",
                bounds=[(p.d_min, p.d_max)],
                options=self._options,
            )
        except (ValueError, ArithmeticError) as exc:
            return Solution(None, f"slsqp failed: {type(exc).__name__}: {exc}")
        if not res.success:
            return Solution(None, f"slsqp: {res.message} (after {res.nit} iterations)")
        tol = ACTIVE_TOL * (1 + abs(p.d_min) + abs(p.d_max))
        d = project(float(res.x[0]), p, tol)
        if d is None:
            return Solution(None, f"slsqp returned d = {res.x[0]} outside [{p.d_min}, {p.d_max}]")
        return Solution(d, "optimal", *stationarity_multipliers(d, p, a, b, tol))


@hookimpl
def register_optimizers(register: Callable[..., None]) -> None:
    register("slsqp", SlsqpSolver, SlsqpSettings)
