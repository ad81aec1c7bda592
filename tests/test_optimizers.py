"""Duration solvers: KKT, agreement and monotonicity as properties; the paper's numbers as examples.

Solvers under test: closed-form, cvxpy-osqp (fast path), cvxpy-osqp-plain
(use_fast_path: false), slsqp and direct. `direct` solves the alpha = 1, beta = 0
problem (the paper's no-SQP baseline), so its KKT conditions are checked for those weights.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np
import pytest
from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights, solve_closed_form
from fencekit_plugins.optimizers.cvxpy_osqp import (
    CvxpyOsqpSettings,
    CvxpyOsqpSolver,
    build_qp,
    extract_osqp_form,
    osqp_data,
)
from fencekit_plugins.optimizers.direct import DirectSettings, DirectSolver
from fencekit_plugins.optimizers.slsqp import SlsqpSettings, SlsqpSolver
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError

from fencekit.registry import load_registry
from fencekit.types import DurationProblem, DurationSolver, FencekitError, Solution

QP_SOLVERS = ("closed-form", "cvxpy-osqp", "cvxpy-osqp-plain", "slsqp")
ALL_SOLVERS = (*QP_SOLVERS, "direct")
KKT_TOL = 1e-6
PLAIN_MIN_WIDTH = 0.1
"""The plain CVXPY path keeps CVXPY's two one-sided bound rows, on which OSQP crawls for
boxes narrower than this (see CvxpyOsqpSolver.solve_plain); the fast path has no such limit."""
MONOTONE_TOL = {"closed-form": 0.0, "direct": 0.0}
"""Exact solvers must be exactly monotone; iterative ones up to their 1e-6 accuracy."""

PAPER_BOX = (4.0, 11.0)
PAPER_SLOW = (7.7027027, 8.9444850, 9.5150337)
PAPER_BACK_TO_NORMAL = (7.0744749, 5.9531371, 5.4379279)
"""d* per move from d_prev = 5: three moves with d_des = 10, then three with d_des = 5."""

PROPERTY = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much]
)

durations = st.floats(0.1, 100.0)
alphas = st.floats(0.01, 100.0)
betas = st.one_of(st.just(0.0), st.floats(0.001, 100.0))


@st.composite
def problems(draw: st.DrawFn) -> DurationProblem:
    lo, hi = sorted((draw(durations), draw(durations)))
    assume(lo < hi)
    return DurationProblem(draw(durations), draw(durations), lo, hi)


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


def covered(kind: str, p: DurationProblem) -> bool:
    return kind != "cvxpy-osqp-plain" or p.d_max - p.d_min >= PLAIN_MIN_WIDTH


def solved(kind: str, alpha: float, beta: float, p: DurationProblem) -> Solution:
    sol = make(kind, *weights_of(kind, alpha, beta)).solve(p)
    assert sol.ok, f"{kind} failed on {p}: {sol.status}"
    assert sol.d is not None
    return sol


def assert_kkt(sol: Solution, p: DurationProblem, alpha: float, beta: float) -> None:
    assert sol.d is not None
    d, mu_l, mu_u = sol.d, sol.mult_lower, sol.mult_upper
    assert p.d_min <= d <= p.d_max, "primal feasibility"
    assert mu_l >= 0 and mu_u >= 0, "dual feasibility"
    g_des, g_prev = 2 * alpha * (d - p.d_des), 2 * beta * (d - p.d_prev)
    residual = g_des + g_prev - mu_l + mu_u
    scale = 1 + abs(g_des) + abs(g_prev) + mu_l + mu_u
    assert abs(residual) <= KKT_TOL * scale, f"stationarity residual {residual}"
    gap_l, gap_u = d - p.d_min, p.d_max - d
    assert mu_l * gap_l <= KKT_TOL * (1 + mu_l + gap_l), "complementary slackness (lower)"
    assert mu_u * gap_u <= KKT_TOL * (1 + mu_u + gap_u), "complementary slackness (upper)"


@pytest.mark.parametrize("kind", ALL_SOLVERS)
@PROPERTY
@given(alpha=alphas, beta=betas, p=problems())
def test_answer_satisfies_kkt(kind: str, alpha: float, beta: float, p: DurationProblem) -> None:
    assume(covered(kind, p))
    a, b = weights_of(kind, alpha, beta)
    assert_kkt(solved(kind, alpha, beta, p), p, a, b)


@PROPERTY
@given(alpha=alphas, beta=betas, p=problems())
def test_qp_solvers_agree(alpha: float, beta: float, p: DurationProblem) -> None:
    reference = solved("closed-form", alpha, beta, p)
    assert reference.d is not None
    for kind in (k for k in QP_SOLVERS[1:] if covered(k, p)):
        sol = solved(kind, alpha, beta, p)
        assert sol.d == pytest.approx(reference.d, abs=1e-5), kind
        for got, want in (
            (sol.mult_lower, reference.mult_lower),
            (sol.mult_upper, reference.mult_upper),
        ):
            # a multiplier is a gradient, 2 (alpha + beta) seconds per second of d
            slack = 1e-5 * (1 + abs(want) + 2 * (alpha + beta))
            assert abs(got - want) <= slack, f"{kind} multipliers {sol}"


@pytest.mark.parametrize("kind", ALL_SOLVERS)
@pytest.mark.parametrize("field", ["d_des", "d_prev"])
@PROPERTY
@given(alpha=alphas, beta=betas, p=problems(), step=st.floats(0.0, 50.0))
def test_answer_is_monotone(
    kind: str, field: str, alpha: float, beta: float, p: DurationProblem, step: float
) -> None:
    assume(covered(kind, p))
    raised = DurationProblem(**{**vars_of(p), field: getattr(p, field) + step})
    low, high = solved(kind, alpha, beta, p).d, solved(kind, alpha, beta, raised).d
    assert low is not None and high is not None
    assert low <= high + MONOTONE_TOL.get(kind, KKT_TOL) * (1 + abs(high)), (low, high)


def vars_of(p: DurationProblem) -> dict[str, float]:
    return {"d_des": p.d_des, "d_prev": p.d_prev, "d_min": p.d_min, "d_max": p.d_max}


def per_move(solver: DurationSolver, d_prev: float, wanted: list[float]) -> list[float]:
    """The pipeline's use: each move's answer is the next move's d_prev."""
    out = []
    for d_des in wanted:
        sol = solver.solve(DurationProblem(d_des, d_prev, *PAPER_BOX))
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
        DurationProblem(4.0, 4.0, 4.0, 11.0),
        DurationProblem(11.0, 11.0, 4.0, 11.0),
        DurationProblem(100.0, 100.0, 0.1, 100.0),
        DurationProblem(28.810297493830447, 53.66948551484572, 61.808770750288055, 61.8103),
    ]:
        if not covered(kind, p):
            continue
        a, b = weights_of(kind, alpha, beta)
        sol = solved(kind, alpha, beta, p)
        assert_kkt(sol, p, a, b)
        assert sol.d == pytest.approx(solve_closed_form(p, a, b).d, abs=1e-6)


@pytest.mark.parametrize("kind", ALL_SOLVERS)
def test_a_single_point_box_pins_d(kind: str) -> None:
    """d_min = d_max: d is that value; the multipliers are not unique, their difference is."""
    p = DurationProblem(10.0, 5.0, 6.0, 6.0)
    sol = solved(kind, 1.0, 0.85, p)
    a, b = weights_of(kind, 1.0, 0.85)
    assert sol.d == 6.0
    grad = 2 * a * (6.0 - p.d_des) + 2 * b * (6.0 - p.d_prev)
    assert sol.mult_lower - sol.mult_upper == pytest.approx(grad, abs=1e-6)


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
    assert (sol.d, sol.mult_lower, sol.mult_upper) == pytest.approx(want)


@pytest.mark.parametrize("kind", ALL_SOLVERS)
@pytest.mark.parametrize("field", ["d_des", "d_prev", "d_min", "d_max"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_input_is_refused(kind: str, field: str, value: float) -> None:
    p = DurationProblem(**{**vars_of(DurationProblem(10.0, 5.0, 4.0, 11.0)), field: value})
    sol = make(kind).solve(p)
    assert not sol.ok and sol.d is None
    assert "non-finite" in sol.status


@pytest.mark.parametrize("kind", ALL_SOLVERS)
def test_empty_box_is_refused(kind: str) -> None:
    sol = make(kind).solve(DurationProblem(10.0, 5.0, 11.0, 4.0))
    assert sol.d is None and "infeasible bounds" in sol.status


@pytest.mark.parametrize("kind", ["cvxpy-osqp", "cvxpy-osqp-plain"])
def test_osqp_refuses_inputs_beyond_its_range(kind: str) -> None:
    sol = make(kind).solve(DurationProblem(1e12, 5.0, 4.0, 11.0))
    assert sol.d is None and "beyond" in sol.status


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
        ["d_des", "d_prev", "d_min", "d_max"]
    )
    per_move(solver, 5.0, [10.0, 5.0])
    assert solver.qp.problem is problem
    plain = make("cvxpy-osqp-plain")
    assert isinstance(plain, CvxpyOsqpSolver) and plain.fast is None


@settings(max_examples=25, deadline=None)
@given(theta=st.tuples(durations, durations, durations, durations), beta=betas)
def test_extracted_osqp_form_is_cvxpys_with_one_bound_row(
    theta: tuple[float, float, float, float], beta: float
) -> None:
    """The fast path's data are CVXPY's, with d >= d_min and d <= d_max merged in one row."""
    qp = build_qp(1.0, beta)
    form = extract_osqp_form(qp)
    P, A, vec = osqp_data(qp, np.array(theta))
    mine = form.offset + form.gain @ np.array(theta)
    n, m, row, col = form.n, form.m, form.bound_row, form.column
    assert (P != form.P).nnz == 0
    np.testing.assert_allclose(mine[:n], vec[:n], rtol=1e-12)
    assert (mine[n + row], mine[n + m + row]) == pytest.approx((theta[2], theta[3]), rel=1e-12)
    assert form.A.toarray()[row].tolist() == [1.0 if j == col else 0.0 for j in range(n)]

    def rows(a: Any, stacked: Any, count: int, skip: set[int]) -> list[tuple[float, ...]]:
        lower, upper = stacked[n : n + count], stacked[n + count :]
        dense = a.toarray()
        return sorted((*dense[r], lower[r], upper[r]) for r in range(count) if r not in skip)

    bound_rows = {r for r in range(A.shape[0]) if A.toarray()[r, col] and vec[n + r] < -1e29}
    assert len(bound_rows) == 2 and m == A.shape[0] - 1
    np.testing.assert_allclose(rows(form.A, mine, m, {row}), rows(A, vec, A.shape[0], bound_rows))


@pytest.mark.parametrize(
    ("model", "options"),
    [
        (QPWeights, {"alpha": 0.0}),
        (QPWeights, {"alpha": -1.0}),
        (QPWeights, {"alpha": math.nan}),
        (QPWeights, {"alpha": math.inf}),
        (QPWeights, {"beta": -0.1}),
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
def test_invalid_settings_are_validation_errors(
    model: type[BaseModel], options: dict[str, Any]
) -> None:
    with pytest.raises(ValidationError):
        model.model_validate(options)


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
