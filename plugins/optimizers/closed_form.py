"""The duration QP solved exactly: the clipped weighted mean of d_des and d_prev.

Also home of what every duration solver shares: the weights model, the domain and its
checks, the scaled form iterative solvers work in, and the KKT helpers, so that all
solvers accept and refuse the same inputs the same way.

The domain of every built-in duration solver, stated here once:

- d_des and d_prev finite with |value| <= MAX_SECONDS (they are targets of the cost and may
  lie far outside the box, or below 0);
- 0 <= d_min <= d_max <= MAX_SECONDS (d_min = d_max pins d to that point);
- alpha in [WEIGHT_MIN, WEIGHT_MAX], beta in [0, WEIGHT_MAX] (QPWeights validates them), so
  any ratio alpha / beta from 1e-12 to 1e12, and beta = 0.

Inside it a solver answers "optimal" with KKT multipliers; outside it refuses with d = None
and a status that names the offending field.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from pydantic import Field

from fencekit.plugin import (
    DurationProblem,
    DurationSolver,
    PluginSettings,
    Register,
    Solution,
    hookimpl,
)

MAX_SECONDS = 1e9
"""Largest |d_des|, |d_prev|, d_max accepted (~31 years): beyond it no input is a duration."""
WEIGHT_MIN, WEIGHT_MAX = 1e-6, 1e6
"""alpha >= WEIGHT_MIN keeps the zone's duration in the cost (alpha = 0 would ignore the mode);
both <= WEIGHT_MAX keep the multipliers, 2 (alpha + beta) |d - d_des|, far from overflow."""
FIELDS = ("d_des", "d_prev", "d_min", "d_max")


class QPWeights(PluginSettings):
    """Weights of J(d) = alpha (d - d_des)^2 + beta (d - d_prev)^2 (the paper's 1.0 and 0.85).

    Only their ratio moves d*; every solver works with alpha / (alpha + beta).
    """

    alpha: float = Field(
        1.0,
        ge=WEIGHT_MIN,
        le=WEIGHT_MAX,
        allow_inf_nan=False,
        description="weight on d - d_des, in [1e-6, 1e6]",
    )
    beta: float = Field(
        0.85,
        ge=0,
        le=WEIGHT_MAX,
        allow_inf_nan=False,
        description="weight on d - d_prev, in [0, 1e6]; 0 = no smoothing",
    )


def problem_values(p: DurationProblem) -> tuple[float, float, float, float]:
    return (p.d_des, p.d_prev, p.d_min, p.d_max)


def problem_fault(p: DurationProblem) -> str | None:
    """Why `p` is outside the solvers' domain (module docstring), or None when it is inside."""
    inside = abs(p.d_des) <= MAX_SECONDS and abs(p.d_prev) <= MAX_SECONDS
    if inside and 0 <= p.d_min <= p.d_max <= MAX_SECONDS:  # the common case; NaN fails it
        return None
    for name, value in zip(FIELDS, problem_values(p), strict=True):
        if not math.isfinite(value):
            return f"non-finite input {name} = {value}"
        if abs(value) > MAX_SECONDS:
            return f"input {name} = {value:g} s is beyond ±{MAX_SECONDS:g} s"
    if p.d_min < 0:
        return f"negative bound d_min = {p.d_min}: a move cannot take negative time"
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


def pinned(p: DurationProblem, alpha: float, beta: float) -> Solution:
    """The exact answer when d_min = d_max: that point, both bounds active."""
    return Solution(p.d_min, "optimal", *stationarity_multipliers(p.d_min, p, alpha, beta))


SPAN_FLOOR = 1e-6
"""Seconds added to the span's width in tolerances, so a one-point span has one."""
MIN_SCALE = 1e-18
"""Seconds per unit of x at least: keeps x finite (|x| <= 1e27, below OSQP's infinity 1e30)
when the span is one point or subnormally narrow."""


class ScaledProblem(NamedTuple):
    """The QP in x = (d - center) / scale with the weights normalised to sum 1:

        min wa (x - t_des)^2 + wb (x - t_prev)^2 = x^2 - 2 c x + const
        s.t. x_min <= x <= x_max

    centered on the span, the interval d* lies in whatever the weights ([d_des, d_prev] in
    either order, clipped into the box), and scaled by its half width or by the weighted
    mean's distance from its center, whichever is larger, at least MIN_SCALE. So |c| <= 1
    and an interior d* has |x| <= 1 whatever the box, the weights or how far the targets
    lie outside, and the solvers' tolerances are relative to the span (`span`, in x): OSQP
    fixes its cost scaling at setup, and a q of 1e4 there leaves ADMM's residuals
    unresolvable. Unless d* is on a bound the box in x is at least [-1, 1], wider than the
    1e-4 below which OSQP takes the bound row for an equality and a 1000 times larger rho.
    J(d) = (alpha + beta) scale^2 (that cost), so a multiplier of J is `mult_scale` times
    one of the scaled problem. A tuple, being built once per solve on the control thread.
    """

    wa: float
    wb: float
    t_des: float
    t_prev: float
    x_min: float
    x_max: float
    center: float
    scale: float
    mult_scale: float
    span: float
    noise: float

    @classmethod
    def of(cls, p: DurationProblem, alpha: float, beta: float) -> ScaledProblem:
        d_des, d_prev, d_min, d_max = p.d_des, p.d_prev, p.d_min, p.d_max
        low, high = (d_des, d_prev) if d_des <= d_prev else (d_prev, d_des)  # the span
        low, high = min(max(low, d_min), d_max), min(max(high, d_min), d_max)
        center = 0.5 * low + 0.5 * high
        weight = alpha + beta
        wa, wb = alpha / weight, beta / weight
        off = wa * (d_des - center) + wb * (d_prev - center)  # as c is computed, so |c| <= 1
        scale = max(0.5 * high - 0.5 * low, abs(off), MIN_SCALE)
        noise = 1e-15 * (abs(d_des) + abs(d_prev) + d_min + d_max)  # ~4 ulps of the inputs
        return cls(
            wa,
            wb,
            (d_des - center) / scale,
            (d_prev - center) / scale,
            (d_min - center) / scale,
            (d_max - center) / scale,
            center,
            scale,
            weight * scale,
            (high - low + SPAN_FLOOR) / scale,
            noise / scale,
        )

    @property
    def linear(self) -> float:
        """c of x^2 - 2 c x: the cost's linear coefficient (over -2)."""
        return self.wa * self.t_des + self.wb * self.t_prev

    def answer(
        self, p: DurationProblem, x: float, y_lower: float, y_upper: float, snap: float, tol: float
    ) -> Solution | str:
        """The certified Solution for a solver's x and bound duals y >= 0 of x^2 - 2 c x, or
        why it is not a KKT point of the scaled QP to `tol`.

        x within `snap` of the bound its dual marks active is that bound exactly (the box in x
        can be narrower than `snap` when d* is on a bound and the mean far off, so nearness
        alone cannot tell which). The certificate, in x over the span, with the inputs'
        rounding as a floor: stationarity x - c + (y_upper - y_lower) / 2 = 0, and a dual
        above that noise only on its bound.
        """
        if y_upper > y_lower and x >= self.x_max - snap:
            x, d = self.x_max, p.d_max
        elif y_lower > y_upper and x <= self.x_min + snap:
            x, d = self.x_min, p.d_min
        else:
            x = min(max(x, self.x_min), self.x_max)
            d = min(max(self.center + self.scale * x, p.d_min), p.d_max)
        slack = tol * (self.span + 0.5 * (y_lower + y_upper)) + self.noise
        residual = x - self.linear + 0.5 * (y_upper - y_lower)
        if not abs(residual) <= slack:  # also NaN
            return f"stationarity residual {residual:.3g} (of the span {self.span:.3g}) at d = {d}"
        near = tol * self.span + self.noise
        if (0.5 * y_lower > slack and x - self.x_min > near) or (
            0.5 * y_upper > slack and self.x_max - x > near
        ):
            return f"a bound dual ({y_lower}, {y_upper}) off its bound at d = {d}"
        return Solution(d, "optimal", self.mult_scale * y_lower, self.mult_scale * y_upper)


def solve_closed_form(p: DurationProblem, alpha: float, beta: float) -> Solution:
    """d* = clip((alpha d_des + beta d_prev) / (alpha + beta)); multipliers from stationarity."""
    fault = problem_fault(p)
    if fault:
        return Solution(None, fault)
    unconstrained = (alpha * p.d_des + beta * p.d_prev) / (alpha + beta)
    d = min(max(unconstrained, p.d_min), p.d_max)
    return Solution(d, "optimal", *stationarity_multipliers(d, p, alpha, beta))


class ClosedFormSolver:
    """Exact closed form of the duration QP; the floor for solver benchmarks.

    Domain: the duration domain of closed_form's module docstring; exact on it (the reference
    the other solvers are held to).
    """

    def __init__(self, settings: QPWeights):
        self.settings = settings

    def solve(self, problem: DurationProblem) -> Solution:
        return solve_closed_form(problem, self.settings.alpha, self.settings.beta)


@hookimpl
def register_optimizers(register: Register[DurationSolver]) -> None:
    register("closed-form", ClosedFormSolver, QPWeights)
