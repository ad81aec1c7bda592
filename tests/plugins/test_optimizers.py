"""Duration solvers: the conformance kit on every built-in, KKT, agreement and monotonicity as
properties on the whole domain, the paper's numbers and inputs that once failed as examples.

Solvers under test: closed-form, cvxpy-osqp (fast path), cvxpy-osqp-plain
(use_fast_path: false), slsqp and direct. `direct` solves the alpha = 1, beta = 0
problem (the paper's no-SQP baseline), so its KKT conditions are checked for those weights.

Budget: FENCEKIT_MAX_EXAMPLES examples per property (the kit's variable; default 40, the file
runs in well under a minute); e.g. FENCEKIT_MAX_EXAMPLES=2000 for a thorough run.
"""

from __future__ import annotations

import math
import os
from dataclasses import replace
from functools import lru_cache
from typing import Any

import numpy as np
import pytest
from conftest import modules_loaded_by, top_level
from fencekit_plugins.optimizers.closed_form import (
    MAX_SECONDS,
    WEIGHT_MAX,
    WEIGHT_MIN,
    ClosedFormSolver,
    QPWeights,
    ScaledProblem,
    solve_closed_form,
)
from fencekit_plugins.optimizers.cvxpy_osqp import (
    PLAIN_MIN_WIDTH,
    CvxpyOsqpSettings,
    CvxpyOsqpSolver,
    build_qp,
    extract_osqp_form,
    osqp_data,
)
from fencekit_plugins.optimizers.direct import DirectSettings, DirectSolver
from fencekit_plugins.optimizers.slsqp import SlsqpSettings, SlsqpSolver
from hypothesis import example, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError

from fencekit.registry import load_registry
from fencekit.testing.duration import (
    EDGE_WEIGHTS,
    assert_agrees,
    assert_contract,
    assert_kkt,
    check_duration_solver,
    check_refusals,
    closed_form,
    duration_problems,
    qp_weights,
)
from fencekit.types import DurationProblem, DurationSolver, FencekitError, Solution

EXAMPLES = int(os.environ.get("FENCEKIT_MAX_EXAMPLES", "").strip() or 40)
PROPERTY = settings(max_examples=EXAMPLES, deadline=None)

QP_SOLVERS = ("closed-form", "cvxpy-osqp", "cvxpy-osqp-plain", "slsqp")
ALL_SOLVERS = (*QP_SOLVERS, "direct")
AGREEMENT = {
    "closed-form": 0.0,
    "direct": 0.0,
    "cvxpy-osqp": 1e-9,
    "cvxpy-osqp-plain": 1e-9,
    "slsqp": 1e-12,
}
"""|d - d*| / (width of answer_span + 1e-6 s), beyond 4 ulps of the inputs
(fencekit.testing.duration.agreement_tolerance); the measured worst cases are 40x smaller."""
KKT_TOL = 1e-7
"""The KKT tolerance of the kit's assert_kkt; the iterative solvers certify to it."""
MONOTONE_TOL = {"closed-form": 0.0, "direct": 0.0}
"""Exact solvers must be exactly monotone; iterative ones up to their agreement."""

PAPER_BOX = (4.0, 11.0)
PAPER_SLOW = (7.7027027, 8.9444850, 9.5150337)
PAPER_BACK_TO_NORMAL = (7.0744749, 5.9531371, 5.4379279)
"""d* per move from d_prev = 5: three moves with d_des = 10, then three with d_des = 5."""


@lru_cache(maxsize=256)
def make(kind: str, alpha: float = 1.0, beta: float = 0.85) -> DurationSolver:
    weights: dict[str, Any] = {"alpha": alpha, "beta": beta}
    if kind == "closed-form":
        return ClosedFormSolver(QPWeights(**weights))
    if kind == "cvxpy-osqp":
        return CvxpyOsqpSolver(CvxpyOsqpSettings(**weights))
    if kind == "cvxpy-osqp-plain":
        return CvxpyOsqpSolver(CvxpyOsqpSettings(**weights, use_fast_path=False))
    if kind == "slsqp":
        return SlsqpSolver(SlsqpSettings(**weights))
    assert kind == "direct"
    return DirectSolver(DirectSettings())


def weights_of(kind: str, alpha: float, beta: float) -> tuple[float, float]:
    return (1.0, 0.0) if kind == "direct" else (alpha, beta)


def accepts(kind: str, p: DurationProblem, alpha: float, beta: float) -> bool:
    """The plain path refuses a box narrower than PLAIN_MIN_WIDTH in the scaled x."""
    if kind != "cvxpy-osqp-plain" or p.d_min == p.d_max:
        return True
    s = ScaledProblem.of(p, alpha, beta)
    return s.x_max - s.x_min >= PLAIN_MIN_WIDTH


def solved(kind: str, alpha: float, beta: float, p: DurationProblem) -> Solution:
    a, b = weights_of(kind, alpha, beta)
    sol = make(kind, a, b).solve(p)
    assert sol.ok and sol.d is not None, f"{kind} failed on {p} (alpha={a}, beta={b}): {sol}"
    return sol


# --- the kit on every built-in --------------------------------------------------------------


@pytest.mark.parametrize("kind", ALL_SOLVERS)
def test_builtin_solvers_pass_the_conformance_kit(kind: str) -> None:
    fixed = kind == "direct"
    check_duration_solver(
        lambda alpha, beta: make(kind, *weights_of(kind, alpha, beta)),
        rtol=AGREEMENT[kind],
        kkt_tol=KKT_TOL,
        weights=st.just((1.0, 0.0)) if fixed else None,
        edge_weights=[(1.0, 0.0)] if fixed else EDGE_WEIGHTS,
        accepts=lambda p, a, b: accepts(kind, p, a, b),
        max_examples=EXAMPLES,
        label=kind,
    )


class RateLimited:
    """A solver of another objective: d_des, moved at most `step` from d_prev, in the box."""

    def __init__(self, step: float):
        self.step = step

    def solve(self, p: DurationProblem) -> Solution:
        values = {"d_des": p.d_des, "d_prev": p.d_prev, "d_min": p.d_min, "d_max": p.d_max}
        for name, value in values.items():
            if not math.isfinite(value):
                return Solution(None, f"non-finite {name}")
        if p.d_min > p.d_max:
            return Solution(None, f"d_min {p.d_min} > d_max {p.d_max}")
        d = min(max(p.d_des, p.d_prev - self.step), p.d_prev + self.step)
        return Solution(min(max(d, p.d_min), p.d_max), "optimal")


def test_the_kit_serves_a_solver_of_another_objective() -> None:
    check_duration_solver(
        lambda alpha, beta: RateLimited(0.5), qp=False, domain_edges=False, max_examples=EXAMPLES
    )


class StopsEarly:
    """The old slsqp on far targets: an "optimal" answer that is not the optimum."""

    def solve(self, p: DurationProblem) -> Solution:
        sol = solve_closed_form(p, 1.0, 0.85)
        if sol.d is not None and abs(p.d_des) > 1e5:
            return Solution(min(max(p.d_prev, p.d_min), p.d_max), "optimal")
        return sol


class LeavesTheBox:
    def solve(self, p: DurationProblem) -> Solution:
        return Solution(p.d_max + 1e-6, "optimal")


class OptimalWithoutField:
    def solve(self, p: DurationProblem) -> Solution:
        return Solution(None, "cannot")


class MultipliersOnInactiveBounds:
    """Stationary (the two cancel) but not complementary."""

    def solve(self, p: DurationProblem) -> Solution:
        sol = solve_closed_form(p, 1.0, 0.85)
        return replace(sol, mult_lower=sol.mult_lower + 1.0, mult_upper=sol.mult_upper + 1.0)


class SlightlyOff:
    """0.1 µs off inside the box: a KKT point to 1e-6, not the optimum to 1e-9."""

    def solve(self, p: DurationProblem) -> Solution:
        sol = solve_closed_form(p, 1.0, 0.85)
        if sol.d is None or not p.d_min < sol.d < sol.d + 1e-7 < p.d_max:
            return sol
        return replace(sol, d=sol.d + 1e-7)


@pytest.mark.parametrize(
    ("solver", "qp", "message"),
    [
        (StopsEarly(), True, "stationarity.*at d = 5.0"),
        (MultipliersOnInactiveBounds(), True, "complementary slackness: mu_(lower|upper)"),
        (SlightlyOff(), True, "closed form 7.70270270"),
        (LeavesTheBox(), False, "outside \\[4.0, 11.0\\]"),
        (OptimalWithoutField(), False, "does not name d_des"),
    ],
)
def test_the_kit_catches_broken_solvers(solver: Any, qp: bool, message: str) -> None:
    with pytest.raises(AssertionError, match=message) as info:
        check_duration_solver(
            lambda alpha, beta: solver,
            qp=qp,
            rtol=1e-9,
            weights=st.just((1.0, 0.85)),
            edge_weights=[(1.0, 0.85)],
            domain_edges=False,
            max_examples=5,
        )
    assert "on DurationProblem(" in str(info.value), "the message names the problem"


# --- inputs that once failed, kept as examples --------------------------------------------------


@pytest.mark.parametrize(
    ("d_des", "d_prev", "want"),
    [(1e6, 5.0, 11.0), (-1e7, 11.0, 4.0), (3000.0, 5.0, 11.0), (4000.0, 4.0, 11.0)],
)
@pytest.mark.parametrize("kind", QP_SOLVERS)
def test_far_targets_reach_the_bound(kind: str, d_des: float, d_prev: float, want: float) -> None:
    """slsqp returned 5.0 "optimal" for d_des = 1e6 and 11.0 for -1e7, and was ~3e-6 off a few
    thousand seconds outside: SLSQP's ftol is absolute in the cost, now scaled to O(1)."""
    p = DurationProblem(d_des, d_prev, *PAPER_BOX)
    if not accepts(kind, p, 1.0, 0.85):
        assert make(kind).solve(p).d is None
        return
    sol = solved(kind, 1.0, 0.85, p)
    assert sol.d == want
    assert_kkt(sol, p, 1.0, 0.85, KKT_TOL, kind)


@pytest.mark.parametrize("kind", ["cvxpy-osqp", "cvxpy-osqp-plain"])
def test_osqp_solves_beta_zero_with_a_far_d_prev(kind: str) -> None:
    """With beta = 0 the old CVXPY form kept a variable without curvature and hit max_iter."""
    p = DurationProblem(7.5, -1000.0, *PAPER_BOX)
    sol = solved(kind, 1.0, 0.0, p)
    assert_agrees(sol, p, 1.0, 0.0, AGREEMENT[kind], kind)
    assert_kkt(sol, p, 1.0, 0.0, KKT_TOL, kind)


# --- properties ------------------------------------------------------------------------------


@PROPERTY
@given(pair=qp_weights(), p=duration_problems())
@example(pair=(1.0, 0.85), p=DurationProblem(1e6, 5.0, *PAPER_BOX))
@example(pair=(1.0, 0.0), p=DurationProblem(7.5, -1000.0, *PAPER_BOX))
@example(pair=(1.0, 0.85), p=DurationProblem(10.0, 5.0, 6.0, 6.0))
@example(pair=(WEIGHT_MIN, WEIGHT_MAX), p=DurationProblem(MAX_SECONDS, 5.0, *PAPER_BOX))
@example(pair=(WEIGHT_MAX, WEIGHT_MIN), p=DurationProblem(-MAX_SECONDS, 5.0, *PAPER_BOX))
@example(  # the weighted mean's offset (2e-11 s) below an ulp of d_prev (found by the kit)
    pair=(WEIGHT_MIN, WEIGHT_MAX),
    p=DurationProblem(15925115.141858842, 15925135.141858842, 15925135.141858842, 31850270.28),
)
def test_qp_solvers_agree(pair: tuple[float, float], p: DurationProblem) -> None:
    """Every QP solver is a KKT point within its AGREEMENT of the kit's closed form, and
    its multipliers agree with the exact ones: they are unique unless d_min = d_max."""
    alpha, beta = pair
    reference = solved("closed-form", alpha, beta, p)
    assert reference.d == closed_form(p, alpha, beta)
    for kind in QP_SOLVERS[1:]:
        if not accepts(kind, p, alpha, beta):
            continue
        sol = solved(kind, alpha, beta, p)
        assert_agrees(sol, p, alpha, beta, AGREEMENT[kind], kind)
        assert_kkt(sol, p, alpha, beta, KKT_TOL, kind)
        if p.d_min < p.d_max:
            scale = 2 * (alpha + beta) * (1 + abs(sol.d) + abs(p.d_des) + abs(p.d_prev))
            for got, want in zip(
                (sol.mult_lower, sol.mult_upper),
                (reference.mult_lower, reference.mult_upper),
                strict=True,
            ):
                assert abs(got - want) <= 1e-6 * scale, f"{kind} multipliers {sol} on {p}"


@pytest.mark.parametrize("kind", ALL_SOLVERS)
@pytest.mark.parametrize("field", ["d_des", "d_prev"])
@PROPERTY
@given(pair=qp_weights(), p=duration_problems(), step=st.floats(0.0, 50.0))
def test_answer_is_monotone(
    kind: str, field: str, pair: tuple[float, float], p: DurationProblem, step: float
) -> None:
    raised = replace(p, **{field: min(getattr(p, field) + step, MAX_SECONDS)})
    if not (accepts(kind, p, *pair) and accepts(kind, raised, *pair)):
        return
    low, high = solved(kind, *pair, p).d, solved(kind, *pair, raised).d
    assert low is not None and high is not None
    tol = MONOTONE_TOL.get(kind, AGREEMENT[kind]) * (p.d_max - p.d_min + 1e-6)
    assert low <= high + tol, f"{kind} on {p} -> {low}, raised {field} by {step} -> {high}"


def per_move(solver: DurationSolver, d_prev: float, wanted: list[float]) -> list[float]:
    """The pipeline's use: each move's answer is the next move's d_prev."""
    out = []
    for d_des in wanted:
        p = DurationProblem(d_des, d_prev, *PAPER_BOX)
        sol = solver.solve(p)
        assert_contract(sol, p)
        assert sol.ok and sol.d is not None, sol.status
        out.append(sol.d)
        d_prev = sol.d
    return out


@pytest.mark.parametrize("kind", QP_SOLVERS)
def test_paper_sequence(kind: str) -> None:
    got = per_move(make(kind), 5.0, [10.0] * 3 + [5.0] * 3)
    assert got == pytest.approx(PAPER_SLOW + PAPER_BACK_TO_NORMAL, abs=1e-6)


@pytest.mark.parametrize("kind", ALL_SOLVERS)
@pytest.mark.parametrize(("alpha", "beta"), [(5.0, 0.0), (1.0, 0.85), (80.0, 0.01)])
def test_degenerate_problems_solve(kind: str, alpha: float, beta: float) -> None:
    """Degenerate (the unconstrained optimum on a bound, e.g. d_normal = d_min) and narrow boxes.

    Hypothesis found OSQP giving up on the first (eps 1e-9, adaptive rho) and the last
    (two one-sided bound rows) with earlier versions of the fast path.
    """
    for p in [
        DurationProblem(6.0, 1.0, 6.0, 48.73995733913815),
        DurationProblem(4.0, 4.0, 4.0, 11.0),
        DurationProblem(11.0, 11.0, 4.0, 11.0),
        DurationProblem(100.0, 100.0, 0.1, 100.0),
        DurationProblem(28.810297493830447, 53.66948551484572, 61.808770750288055, 61.8103),
    ]:
        a, b = weights_of(kind, alpha, beta)
        if not accepts(kind, p, a, b):
            continue
        sol = solved(kind, alpha, beta, p)
        assert_kkt(sol, p, a, b, KKT_TOL, kind)
        assert_agrees(sol, p, a, b, AGREEMENT[kind], kind)


@pytest.mark.parametrize("kind", ALL_SOLVERS)
def test_a_single_point_box_pins_d(kind: str) -> None:
    """d_min = d_max: d is that value; the multipliers are not unique, their difference is."""
    p = DurationProblem(10.0, 5.0, 6.0, 6.0)
    sol = solved(kind, 1.0, 0.85, p)
    a, b = weights_of(kind, 1.0, 0.85)
    assert sol.d == 6.0
    grad = 2 * a * (6.0 - p.d_des) + 2 * b * (6.0 - p.d_prev)
    assert sol.mult_lower - sol.mult_upper == pytest.approx(grad, abs=1e-12)


def test_direct_jumps_without_smoothing() -> None:
    assert per_move(make("direct"), 5.0, [10.0] * 3 + [5.0] * 3) == [10, 10, 10, 5, 5, 5]
    assert make("direct").solve(DurationProblem(20.0, 5.0, 4.0, 11.0)).d == 11.0


@pytest.mark.parametrize("kind", ["cvxpy-osqp", "cvxpy-osqp-plain"])
@pytest.mark.parametrize(
    ("d_des", "d_prev", "want"),
    [
        (10.0, 5.0, (7.7027027027, 0.0, 0.0)),
        (1.0, 1.0, (4.0, 11.1, 0.0)),  # mu_lower = 2 (1 + 0.85) (4 - 1)
        (20.0, 20.0, (11.0, 0.0, 33.3)),  # mu_upper = 2 (1 + 0.85) (20 - 11)
    ],
)
def test_osqp_duals_are_the_bound_multipliers(
    kind: str, d_des: float, d_prev: float, want: tuple[float, float, float]
) -> None:
    sol = make(kind).solve(DurationProblem(d_des, d_prev, 4.0, 11.0))
    assert sol.ok
    assert (sol.d, sol.mult_lower, sol.mult_upper) == pytest.approx(want, rel=1e-8, abs=1e-9)


@pytest.mark.parametrize("kind", ALL_SOLVERS)
def test_bad_input_is_refused_naming_the_field(kind: str) -> None:
    """Non-finite, beyond ±MAX_SECONDS, a negative d_min, an empty box (the kit's refusals)."""
    check_refusals(make(kind), MAX_SECONDS)


def test_the_plain_path_refuses_boxes_it_cannot_resolve() -> None:
    p = DurationProblem(1e9, 5.0, 4.0, 4.0 + 1e-6)
    assert make("cvxpy-osqp-plain").solve(p).status.startswith("cvxpy/osqp: the box is too narrow")
    assert make("cvxpy-osqp").solve(p).d == p.d_max


def test_an_osqp_answer_that_fails_kkt_is_refused() -> None:
    """The certificate: an answer OSQP calls solved but is not a KKT point is never optimal."""
    solver = make("cvxpy-osqp")
    assert isinstance(solver, CvxpyOsqpSolver)
    p = DurationProblem(10.0, 5.0, *PAPER_BOX)
    s = ScaledProblem.of(p, 1.0, 0.85)
    off_by_a_millisecond = ("solved", s.linear + 1e-3 / s.scale, 0.0, 0.0)
    sol = solver._answer(p, s, off_by_a_millisecond, "osqp")
    assert sol.d is None and "fails KKT" in sol.status and "stationarity" in sol.status
    on_the_wrong_bound = ("solved", s.x_max, 0.0, 1.0)
    sol = solver._answer(p, s, on_the_wrong_bound, "osqp")
    assert sol.d is None and "fails KKT" in sol.status
    for y_lower, y_upper in ((1.0, 1.0), (1.0, 0.0), (0.0, 1.0)):  # stationary, not slack
        x = s.linear + 0.5 * (y_lower - y_upper)
        sol = solver._answer(p, s, ("solved", x, y_lower, y_upper), "osqp")
        assert sol.d is None and "off its bound" in sol.status, (y_lower, y_upper)


def test_the_scaled_answer_never_leaves_the_box_by_rounding() -> None:
    """center + scale * x_min is 4.523406786561232 here, 3 ulps below d_min."""
    p = DurationProblem(
        d_des=182.00320293980795,
        d_prev=106.8395936521448,
        d_min=4.523406786561235,
        d_max=33.21670862601958,
    )
    s = ScaledProblem.of(p, 1.0, 0.85)
    assert s.center + s.scale * s.x_min < p.d_min
    sol = s.answer(p, s.x_min, 0.0, 0.0, 1e-9, tol=1e12)  # the clip alone, not the KKT
    assert isinstance(sol, Solution) and sol.d == p.d_min


@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")
def test_plain_path_solves_again_cold_when_the_warm_start_stalls() -> None:
    """Found by the kit: after a far-off problem, CVXPY's warm start left ADMM at max_iter."""
    solver = CvxpyOsqpSolver(CvxpyOsqpSettings(alpha=1e-6, beta=1e6, use_fast_path=False))
    assert solver.solve(DurationProblem(5.03e8, 1.43e7, 4.0, 4.93e7)).ok
    p = DurationProblem(74.0078757879918, 0.9999999999999994, 74.0077827138054, 74.0154663738)
    assert_agrees(solver.solve(p), p, 1e-6, 1e6, AGREEMENT["cvxpy-osqp-plain"])


@pytest.mark.parametrize("kind", ["slsqp", "cvxpy-osqp"])
def test_a_single_point_box_is_answered_without_the_solver(kind: str) -> None:
    """d_min = d_max is solved exactly: the point, multipliers from stationarity."""
    solver: Any = SlsqpSolver(SlsqpSettings()) if kind == "slsqp" else make(kind)
    untouched = ("_minimize",) if kind == "slsqp" else ("fast", "qp")
    saved = {name: getattr(solver, name) for name in untouched}
    try:
        for name in untouched:
            setattr(solver, name, None)
        sol = solver.solve(DurationProblem(10.0, 5.0, 6.0, 6.0))
    finally:
        for name, value in saved.items():
            setattr(solver, name, value)
    assert (sol.d, sol.mult_lower, sol.mult_upper) == pytest.approx((6.0, 0.0, 6.3), abs=1e-12)


def test_an_slsqp_answer_that_fails_kkt_is_refused() -> None:
    """SLSQP stopping short, as it did on far targets, is refused rather than "optimal"."""
    solver = SlsqpSolver(SlsqpSettings())

    def stops_at_the_start(cost: Any, start: Any, **_: Any) -> Any:
        return type("Result", (), {"success": True, "x": start, "nit": 1, "message": ""})()

    solver._minimize = stops_at_the_start
    sol = solver.solve(DurationProblem(1e6, 5.0, *PAPER_BOX))
    assert sol.d is None and "fails KKT" in sol.status


@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")
def test_plain_path_reports_osqp_giving_up() -> None:
    solver = CvxpyOsqpSolver(CvxpyOsqpSettings(max_iter=10, use_fast_path=False))
    sol = solver.solve(DurationProblem(10.0, 5.0, 4.0, 11.0))
    assert sol.d is None and sol.status.startswith("cvxpy/osqp")


@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")
def test_fast_path_refuses_settings_that_cannot_solve_at_start_up() -> None:
    with pytest.raises(FencekitError, match="raise max_iter"):
        CvxpyOsqpSolver(CvxpyOsqpSettings(max_iter=10))


def test_qp_is_dpp_and_built_once() -> None:
    solver = make("cvxpy-osqp")
    assert isinstance(solver, CvxpyOsqpSolver) and solver.fast is not None
    problem = solver.qp.problem
    assert problem.is_dpp()
    assert sorted(p.name() for p in problem.parameters()) == sorted(
        ["t_des", "t_prev", "x_min", "x_max"]
    )
    assert problem.variables() == [solver.qp.x], "one variable: no curvature-free helpers"
    per_move(solver, 5.0, [10.0, 5.0])
    assert solver.qp.problem is problem
    plain = make("cvxpy-osqp-plain")
    assert isinstance(plain, CvxpyOsqpSolver) and plain.fast is None


@settings(max_examples=25, deadline=None)
@given(
    theta=st.tuples(*[st.floats(-10.0, 10.0)] * 4),
    pair=qp_weights(),
)
def test_extracted_osqp_form_is_cvxpys_with_one_bound_row(
    theta: tuple[float, float, float, float], pair: tuple[float, float]
) -> None:
    """The fast path's data are CVXPY's, with x >= x_min and x <= x_max merged in one row."""
    qp = build_qp(*pair)
    form = extract_osqp_form(qp)
    P, A, vec = osqp_data(qp, np.array(theta))
    mine = form.offset + form.gain @ np.array(theta)
    n, m, row, col = form.n, form.m, form.bound_row, form.column
    assert n == 1 and (P != form.P).nnz == 0
    np.testing.assert_allclose(mine[:n], vec[:n], rtol=1e-12, atol=1e-300)
    assert (mine[n + row], mine[n + m + row]) == pytest.approx((theta[2], theta[3]), rel=1e-12)
    assert form.A.toarray()[row].tolist() == [1.0 if j == col else 0.0 for j in range(n)]
    assert m == A.shape[0] - 1 == 1


def test_plugin_modules_import_no_heavy_library() -> None:
    """The registry imports every plugin module at start-up; cvxpy, osqp and scipy wait for
    the solver to be built, so `fencekit validate` answers quickly."""
    code = (
        "import fencekit_plugins.optimizers.closed_form, fencekit_plugins.optimizers.cvxpy_osqp\n"
        "import fencekit_plugins.optimizers.slsqp, fencekit_plugins.optimizers.direct\n"
    )
    assert top_level(modules_loaded_by(code)) & {"cvxpy", "osqp", "scipy"} == set()


@pytest.mark.parametrize(
    ("model", "options"),
    [
        (QPWeights, {"alpha": 0.0}),
        (QPWeights, {"alpha": -1.0}),
        (QPWeights, {"alpha": 1e-7}),
        (QPWeights, {"alpha": 2e6}),
        (QPWeights, {"alpha": math.nan}),
        (QPWeights, {"alpha": math.inf}),
        (QPWeights, {"beta": -0.1}),
        (QPWeights, {"beta": 2e6}),
        (QPWeights, {"beta": math.nan}),
        (QPWeights, {"gamma": 1.0}),
        (CvxpyOsqpSettings, {"alpha": 0.0}),
        (CvxpyOsqpSettings, {"beta": math.nan}),
        (CvxpyOsqpSettings, {"eps_abs": 0.0}),
        (CvxpyOsqpSettings, {"eps_rel": math.nan}),
        (CvxpyOsqpSettings, {"max_iter": 0}),
        (CvxpyOsqpSettings, {"relaxation": 2.0}),
        (CvxpyOsqpSettings, {"eps": 1e-6}),
        (SlsqpSettings, {"beta": -1.0}),
        (SlsqpSettings, {"ftol": 0.0}),
        (SlsqpSettings, {"maxiter": 0}),
        (DirectSettings, {"alpha": 1.0}),
    ],
)
def test_invalid_settings_are_validation_errors_naming_the_field(
    model: type[BaseModel], options: dict[str, Any]
) -> None:
    with pytest.raises(ValidationError) as info:
        model.model_validate(options)
    assert next(iter(options)) in str(info.value)


def test_paper_weights_are_the_defaults() -> None:
    for model in (QPWeights, CvxpyOsqpSettings, SlsqpSettings):
        weights = model.model_validate({})
        assert (weights.alpha, weights.beta) == (1.0, 0.85)


@pytest.mark.parametrize(
    ("name", "cls", "first"),
    [
        ("cvxpy-osqp", CvxpyOsqpSolver, 7.7027027),
        ("closed-form", ClosedFormSolver, 7.7027027),
        ("slsqp", SlsqpSolver, 7.7027027),
        ("direct", DirectSolver, 10.0),
    ],
)
def test_plugins_load_through_the_registry(name: str, cls: type, first: float) -> None:
    info = load_registry().get("optimizers", name)
    assert info is not None, f"{name} is not registered"
    assert info.factory is cls
    assert info.description == (cls.__doc__ or "").strip().splitlines()[0]
    assert info.module == cls.__module__
    solver = info.build(info.settings_model.model_validate({}))
    assert isinstance(solver, DurationSolver)
    assert per_move(solver, 5.0, [10.0]) == pytest.approx([first])
