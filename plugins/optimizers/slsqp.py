"""The duration QP solved as the paper does: scipy's SLSQP with the box as bounds."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from pydantic import Field

from fencekit.plugin import DurationProblem, DurationSolver, Register, Solution, hookimpl

from .closed_form import (
    QPWeights,
    ScaledProblem,
    pinned,
    problem_fault,
)

Vector = npt.NDArray[np.float64]

ACTIVE_TOL = 1e-12
"""Distance in x (a fraction of closed_form.answer_span) at which a bound counts as active."""
CERTIFY_TOL = 1e-7
"""KKT tolerance (of the span, ScaledProblem.answer) an answer must meet to be optimal."""


class SlsqpSettings(QPWeights):
    """QPWeights plus SLSQP's stopping rule; the defaults agree with the closed form to 1e-12
    (of the span)."""

    ftol: float = Field(
        1e-12,
        gt=0,
        le=1e-4,
        allow_inf_nan=False,
        description="SLSQP precision goal on the scaled cost, which is O(1) on the box",
    )
    maxiter: int = Field(100, ge=1, le=10_000, description="SLSQP iteration limit")


class SlsqpSolver:
    """Duration QP solved by scipy SLSQP with bounds, as in the paper (reference, slow).

    Domain: the duration domain of closed_form's module docstring, refused outside it with
    the offending field named; d_min = d_max is answered exactly. On it the answer agrees
    with the closed form to 1e-12 of answer_span's width + 1e-6 s, beyond the inputs'
    rounding (tests/plugins/test_optimizers.py AGREEMENT), and passes a KKT certificate
    (CERTIFY_TOL) before it is "optimal"; an answer that fails it is refused.

    SLSQP's `ftol` is absolute in the cost and its first quasi-Newton step assumes unit
    curvature, so on J itself it stopped anywhere once d_des was far outside the box
    (5.0 "optimal" for d_des = 1e6 on [4, 11]). It therefore minimises closed_form's
    ScaledProblem, x^2 / 2 - c x on [x_min, x_max] with |c| <= 1: cost and gradient are
    O(1) on the answer's span for every problem in the domain, and the curvature is the
    unit one SLSQP assumes, so its first step lands on the answer. It starts from the target
    with the smaller weight, clipped into the box: at least half the span from the answer, so
    that first step is taken; from d_prev, as the paper starts, SLSQP stopped before it
    moved whenever the answer was closer than sqrt(ftol), its ftol being absolute in f.

    SLSQP returns no multipliers for bounds (scipy documents that `multipliers` covers
    only general constraints), so they are recovered from stationarity at the returned d,
    nonzero only on a bound x has reached within ACTIVE_TOL.
    """

    def __init__(self, settings: SlsqpSettings):
        from scipy.optimize import minimize

        self.settings = settings
        self._minimize = minimize
        self._options = {"ftol": settings.ftol, "maxiter": settings.maxiter}

    def solve(self, problem: DurationProblem) -> Solution:
        fault = problem_fault(problem)
        if fault:
            return Solution(None, fault)
        a, b, p = self.settings.alpha, self.settings.beta, problem
        if p.d_min == p.d_max:
            return pinned(p, a, b)
        s = ScaledProblem.of(p, a, b)
        c = s.linear

        def cost(x: Vector) -> float:
            return float((0.5 * x[0] - c) * x[0])

        def grad(x: Vector) -> Vector:
            return np.array([x[0] - c])

        lighter = s.t_des if s.wa < s.wb else s.t_prev
        start = np.array([min(max(lighter, s.x_min), s.x_max)])
        bounds = [(s.x_min, s.x_max)]
        try:
            res = self._minimize(
                cost, start, jac=grad, method="SLSQP", bounds=bounds, options=self._options
            )
        except (ValueError, ArithmeticError) as exc:
            return Solution(None, f"slsqp failed: {type(exc).__name__}: {exc}")
        if not res.success:
            return Solution(None, f"slsqp: {res.message} (after {res.nit} iterations)")
        x = float(res.x[0])
        if not s.x_min - ACTIVE_TOL <= x <= s.x_max + ACTIVE_TOL:  # also NaN
            return Solution(None, f"slsqp answer x = {x} is outside [{s.x_min}, {s.x_max}]")
        # duals of x^2 - 2 c x from stationarity at a bound x has reached, 0 elsewhere
        y_lower = max(2 * (s.x_min - c), 0.0) if x <= s.x_min + ACTIVE_TOL else 0.0
        y_upper = max(2 * (c - s.x_max), 0.0) if x >= s.x_max - ACTIVE_TOL else 0.0
        sol = s.answer(p, x, y_lower, y_upper, ACTIVE_TOL, CERTIFY_TOL)
        return (
            Solution(None, f"slsqp answer fails KKT for {p}: {sol}")
            if isinstance(sol, str)
            else sol
        )


@hookimpl
def register_optimizers(register: Register[DurationSolver]) -> None:
    register("slsqp", SlsqpSolver, SlsqpSettings)
