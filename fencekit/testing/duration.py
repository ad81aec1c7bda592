"""Conformance kit for duration solvers: hypothesis strategies and `check_duration_solver`.

A plugin author proves a solver from their own test::

    from fencekit.testing.duration import check_duration_solver

    def test_my_solver_conforms():
        check_duration_solver(lambda alpha, beta: MySolver(MySettings(alpha=alpha, beta=beta)))

For a solver of another objective (rate limits, ...) pass ``qp=False``: the checks of the
paper's QP (KKT with the returned multipliers, agreement with the closed form, answering
every problem) are then off, the contract checks (finite, within the bounds, status exactly
"optimal" or a refusal, refusal of bad input) stay on.

The reference is this module's own closed form, d* = clip((alpha d_des + beta d_prev) /
(alpha + beta)), written independently of the built-in solvers. Tolerances are relative to
`answer_span`, the interval d* lies in whatever the weights, plus the rounding of the inputs.
Call the checks from a plain test, not from inside another `@given` test.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable
from dataclasses import fields, replace

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fencekit.types import DurationProblem, DurationSolver, Solution

__all__ = [
    "EDGE_PROBLEMS",
    "EDGE_WEIGHTS",
    "MAX_SECONDS",
    "MIN_SPAN",
    "PAPER_BOX",
    "PAPER_WEIGHTS",
    "WEIGHT_MAX",
    "WEIGHT_MIN",
    "Build",
    "agreement_tolerance",
    "answer_span",
    "assert_agrees",
    "assert_contract",
    "assert_kkt",
    "check_duration_solver",
    "check_refusals",
    "closed_form",
    "duration_problems",
    "qp_weights",
    "rounding",
]

MAX_SECONDS = 1e9
"""The built-in solvers' bound on |d_des|, |d_prev| and d_max; strategies draw up to it."""
WEIGHT_MIN, WEIGHT_MAX = 1e-6, 1e6
"""The built-in solvers' weights: alpha in [WEIGHT_MIN, WEIGHT_MAX], beta in [0, WEIGHT_MAX]."""
MIN_SPAN = 1e-6
"""Seconds added to answer_span's width in tolerances, so a one-point span has one."""
FIELDS = tuple(f.name for f in fields(DurationProblem))
PAPER_BOX = (4.0, 11.0)
PAPER_WEIGHTS = (1.0, 0.85)

Build = Callable[[float, float], DurationSolver]
"""Makes the solver under test for weights (alpha, beta); a non-QP solver may ignore them."""


# --- reference -------------------------------------------------------------------------------


def closed_form(p: DurationProblem, alpha: float, beta: float) -> float:
    """d* of the paper's QP: the weighted mean of d_des and d_prev, clipped into the box."""
    mean = (alpha * p.d_des + beta * p.d_prev) / (alpha + beta)
    return min(max(mean, p.d_min), p.d_max)


def answer_span(p: DurationProblem) -> tuple[float, float]:
    """The interval d* lies in for every weight: between d_des and d_prev, clipped."""
    low, high = sorted((p.d_des, p.d_prev))
    return min(max(low, p.d_min), p.d_max), min(max(high, p.d_min), p.d_max)


def rounding(p: DurationProblem) -> float:
    """Seconds of rounding no solver avoids: ~4 ulps of the inputs."""
    return 1e-15 * sum(abs(v) for v in (p.d_des, p.d_prev, p.d_min, p.d_max))


def agreement_tolerance(p: DurationProblem, rtol: float) -> float:
    """|d - d*| allowed: rtol of (answer_span's width + MIN_SPAN), plus rounding(p)."""
    low, high = answer_span(p)
    return rtol * (high - low + MIN_SPAN) + rounding(p)


# --- strategies ------------------------------------------------------------------------------


def qp_weights(
    min_weight: float = WEIGHT_MIN, max_weight: float = WEIGHT_MAX, beta_zero: bool = True
) -> st.SearchStrategy[tuple[float, float]]:
    """(alpha, beta): the paper's, log-uniform in [min_weight, max_weight], extreme ratios, 0."""
    low, high = math.log10(min_weight), math.log10(max_weight)
    weight = st.floats(low, high).map(lambda e: 10.0**e)
    edges = [PAPER_WEIGHTS, (min_weight, max_weight), (max_weight, min_weight), (1.0, 1.0)]
    betas = st.one_of(st.just(0.0), weight) if beta_zero else weight
    if beta_zero:
        edges += [(1.0, 0.0), (min_weight, 0.0), (max_weight, 0.0)]
    return st.one_of(st.sampled_from(edges), st.tuples(weight, betas))


@st.composite
def _box(draw: st.DrawFn, max_seconds: float) -> tuple[float, float]:
    far = st.floats(-6.0, math.log10(max_seconds)).map(lambda e: 10.0**e)
    low = draw(st.one_of(st.sampled_from([0.0, PAPER_BOX[0]]), st.floats(0.0, 100.0), far))
    width = draw(
        st.one_of(
            st.sampled_from([0.0, PAPER_BOX[1] - PAPER_BOX[0]]),  # d_min = d_max; the paper's
            st.floats(0.0, 20.0),
            st.floats(-12.0, math.log10(max_seconds)).map(lambda e: 10.0**e),  # narrow to huge
        )
    )
    return low, min(low + width, max_seconds)


@st.composite
def _target(draw: st.DrawFn, d_min: float, d_max: float, max_seconds: float) -> float:
    """A d_des or d_prev: in the box, on a bound, near it, or far outside (either sign)."""
    far = st.floats(-2.0, math.log10(max_seconds)).map(lambda e: 10.0**e)
    return draw(
        st.one_of(
            st.floats(d_min, d_max),
            st.sampled_from([d_min, d_max, 0.0, max_seconds, -max_seconds]),
            st.floats(max(-max_seconds, d_min - 20.0), min(max_seconds, d_max + 20.0)),
            st.tuples(st.sampled_from([-1.0, 1.0]), far).map(lambda sv: sv[0] * sv[1]),
        )
    )


@st.composite
def duration_problems(
    draw: st.DrawFn, max_seconds: float = MAX_SECONDS, prev_in_box: bool | None = None
) -> DurationProblem:
    """Problems of the solvers' domain, edges included.

    Boxes from one point (d_min = d_max) through 1e-12 s wide to `max_seconds`; d_des and
    d_prev inside, on a bound, just outside or far outside it (so either bound active), up to
    ±max_seconds. `prev_in_box=True` keeps d_prev in the box, as the pipeline's last issued
    duration is; None draws both kinds.
    """
    d_min, d_max = draw(_box(max_seconds))
    d_des = draw(_target(d_min, d_max, max_seconds))
    inside = draw(st.booleans()) if prev_in_box is None else prev_in_box
    d_prev = draw(st.floats(d_min, d_max) if inside else _target(d_min, d_max, max_seconds))
    return DurationProblem(d_des, d_prev, d_min, d_max)


EDGE_PROBLEMS = (
    DurationProblem(10.0, 5.0, *PAPER_BOX),  # interior, the paper's first slow move
    DurationProblem(1.0, 1.0, *PAPER_BOX),  # lower bound active
    DurationProblem(20.0, 20.0, *PAPER_BOX),  # upper bound active
    DurationProblem(4.0, 4.0, *PAPER_BOX),  # optimum exactly on a bound (degenerate)
    DurationProblem(1e6, 5.0, *PAPER_BOX),  # d_des far above: d* = 11
    DurationProblem(-1e7, 11.0, *PAPER_BOX),  # d_des far below: d* = 4
    DurationProblem(3000.0, 5.0, *PAPER_BOX),  # a few thousand seconds outside
    DurationProblem(7.5, -1000.0, *PAPER_BOX),  # d_prev far below; with beta = 0 d* = 7.5
    DurationProblem(MAX_SECONDS, -MAX_SECONDS, *PAPER_BOX),  # both at the domain's edge
    DurationProblem(10.0, 5.0, 6.0, 6.0),  # d_min = d_max
    DurationProblem(6.0, 6.0, 6.0, 6.0),  # d_min = d_max = both targets: no gradient at all
    DurationProblem(28.8, 53.7, 61.80877, 61.8103),  # a 1.5 ms box above both targets
    DurationProblem(5.0, 5.0 + 1e-9, 0.0, MAX_SECONDS),  # a 1 ns span in a huge box
)
"""Problems every check tries first, with every weight pair of EDGE_WEIGHTS."""
EDGE_WEIGHTS = (PAPER_WEIGHTS, (1.0, 0.0), (WEIGHT_MIN, WEIGHT_MAX), (WEIGHT_MAX, WEIGHT_MIN))


# --- single-solution assertions ---------------------------------------------------------------


def _where(p: DurationProblem, alpha: float, beta: float, label: str) -> str:
    return f"{label} on {p} with alpha={alpha!r}, beta={beta!r}"


def assert_contract(sol: object, p: DurationProblem, where: str = "solver") -> None:
    """The interface contract: a Solution that is "optimal" with finite d in the box and finite
    multipliers >= 0, or a refusal: d None, a status other than "optimal" that says why."""
    assert isinstance(sol, Solution), f"{where}: returned {sol!r}, not a Solution"
    if sol.d is None:
        assert sol.status != "optimal", f"{where}: status 'optimal' without d"
        assert sol.status.strip(), f"{where}: a refusal with an empty status"
        return
    assert sol.status == "optimal", f"{where}: d = {sol.d} with status {sol.status!r}"
    assert isinstance(sol.d, float | int) and math.isfinite(sol.d), f"{where}: d = {sol.d!r}"
    assert p.d_min <= sol.d <= p.d_max, f"{where}: d = {sol.d!r} outside [{p.d_min}, {p.d_max}]"
    for name in ("mult_lower", "mult_upper"):
        value = getattr(sol, name)
        assert math.isfinite(value) and value >= 0, f"{where}: {name} = {value!r}"


def assert_kkt(
    sol: Solution, p: DurationProblem, alpha: float, beta: float, tol: float, where: str = "solver"
) -> None:
    """KKT of the paper's QP at sol.d with sol's multipliers, in seconds (grad / 2(alpha+beta)).

    Primal (d in the box) and dual (mu >= 0) feasibility exactly; stationarity
    grad - mu_lower + mu_upper = 0 to tol of (answer_span + the multipliers + MIN_SPAN)
    plus rounding; complementary slackness: a multiplier above that noise only on a bound
    within tol of (answer_span + MIN_SPAN) plus rounding.
    """
    assert sol.d is not None, f"{where}: no d ({sol.status})"
    d, two_w = sol.d, 2 * (alpha + beta)
    assert p.d_min <= d <= p.d_max, f"{where}: primal feasibility: d = {d!r}"
    assert sol.mult_lower >= 0 and sol.mult_upper >= 0, f"{where}: dual feasibility: {sol}"
    m_l, m_u = sol.mult_lower / two_w, sol.mult_upper / two_w
    low, high = answer_span(p)
    slack = tol * (high - low + m_l + m_u + MIN_SPAN) + rounding(p)
    grad = (alpha * (d - p.d_des) + beta * (d - p.d_prev)) / (alpha + beta)
    residual = grad - m_l + m_u
    assert abs(residual) <= slack, (
        f"{where}: stationarity: grad/2(alpha+beta) - mu_lower + mu_upper = {residual:.3g} s "
        f"at d = {d!r} (mu = {sol.mult_lower!r}, {sol.mult_upper!r}; allowed {slack:.3g})"
    )
    near = tol * (high - low + MIN_SPAN) + rounding(p)
    for name, m, gap in (("lower", m_l, d - p.d_min), ("upper", m_u, p.d_max - d)):
        assert m <= slack or gap <= near, (
            f"{where}: complementary slackness: mu_{name} = {m * two_w!r} but d = {d!r} is "
            f"{gap:.3g} s from that bound (allowed {near:.3g})"
        )


def assert_agrees(
    sol: Solution, p: DurationProblem, alpha: float, beta: float, rtol: float, where: str = "solver"
) -> None:
    """|d - d*| <= agreement_tolerance(p, rtol) against this module's closed form."""
    want = closed_form(p, alpha, beta)
    allowed = agreement_tolerance(p, rtol)
    assert sol.d is not None and abs(sol.d - want) <= allowed, (
        f"{where}: d = {sol.d!r}, closed form {want!r}, "
        f"difference {abs((math.nan if sol.d is None else sol.d) - want):.3g} s > {allowed:.3g} s"
    )


# --- the check --------------------------------------------------------------------------------


def _outside_domain(max_seconds: float) -> Iterable[tuple[str, DurationProblem]]:
    base = DurationProblem(10.0, 5.0, *PAPER_BOX)
    for name in FIELDS:
        for value in (math.nan, math.inf, -math.inf):
            yield name, replace(base, **{name: value})
    yield "d_min", DurationProblem(10.0, 5.0, 11.0, 4.0)  # empty box
    for name in ("d_des", "d_prev"):
        yield name, replace(base, **{name: 10 * max_seconds})
        yield name, replace(base, **{name: -10 * max_seconds})
    yield "d_max", replace(base, d_max=10 * max_seconds)
    yield "d_min", DurationProblem(10.0, 5.0, -1.0, 11.0)


def check_refusals(
    solver: DurationSolver, max_seconds: float = MAX_SECONDS, domain_edges: bool = True
) -> None:
    """Non-finite input in any field and an empty box are refused, the status naming the field.

    With `domain_edges`, so are |d_des|, |d_prev|, d_max beyond `max_seconds` and a negative
    d_min (no such number is a move duration).
    """
    cases = list(_outside_domain(max_seconds))
    for name, p in cases if domain_edges else cases[: 3 * len(FIELDS) + 1]:
        sol = solver.solve(p)
        where = f"{type(solver).__name__} on {p}"
        assert_contract(sol, p, where)
        assert sol.d is None, f"{where}: answered d = {sol.d!r} instead of refusing"
        assert name in sol.status, f"{where}: the refusal {sol.status!r} does not name {name}"


def check_duration_solver(
    build: Build,
    *,
    qp: bool = True,
    rtol: float = 1e-6,
    kkt_tol: float = 1e-6,
    max_seconds: float = MAX_SECONDS,
    weights: st.SearchStrategy[tuple[float, float]] | None = None,
    problems: st.SearchStrategy[DurationProblem] | None = None,
    domain_edges: bool = True,
    edge_weights: Iterable[tuple[float, float]] = EDGE_WEIGHTS,
    accepts: Callable[[DurationProblem, float, float], bool] | None = None,
    max_examples: int | None = None,
    label: str | None = None,
) -> None:
    """Prove a duration solver: refusals, the contract on every drawn problem, and for a solver
    of the paper's QP (`qp`) an answer to every problem, KKT to `kkt_tol` with its own
    multipliers and agreement with the closed form to `rtol` (agreement_tolerance).

    `build(alpha, beta)` makes the solver for weights drawn from `weights` (default
    qp_weights()); solvers are built once per weight pair. `problems` defaults to
    duration_problems(max_seconds). EDGE_PROBLEMS x EDGE_WEIGHTS run first, as explicit
    examples (pass `edge_weights=[]` for a solver built for fixed weights). Sequences of
    moves, each answer the next d_prev as in the pipeline, check a stateful solver (warm
    starts, rate limits). `max_examples` (default: $FENCEKIT_MAX_EXAMPLES, the kit's budget
    variable, else 40) sets the budget of each of the two properties. `domain_edges=False`
    skips the refusal of finite inputs beyond `max_seconds`. `accepts(p, alpha, beta)` is a
    QP solver's documented domain when it is narrower than the drawn one: outside it the
    solver must refuse, inside it answer.
    """
    built: dict[tuple[float, float], DurationSolver] = {}

    def solver_for(alpha: float, beta: float) -> DurationSolver:
        if (alpha, beta) not in built:
            built[(alpha, beta)] = build(alpha, beta)
        return built[(alpha, beta)]

    first = solver_for(*PAPER_WEIGHTS)
    name = label or type(first).__name__
    assert isinstance(first, DurationSolver), f"{name}: {first!r} has no solve(problem)"
    check_refusals(first, max_seconds, domain_edges)

    def solved(pair: tuple[float, float], p: DurationProblem) -> Solution:
        alpha, beta = pair
        where = _where(p, alpha, beta, name)
        sol = solver_for(alpha, beta).solve(p)
        assert_contract(sol, p, where)
        if accepts is not None and not accepts(p, alpha, beta):
            assert sol.d is None, f"{where}: answered d = {sol.d!r} outside its domain"
        elif qp:
            assert sol.d is not None, f"{where}: refused a problem of its domain: {sol.status!r}"
            assert_kkt(sol, p, alpha, beta, kkt_tol, where)
            assert_agrees(sol, p, alpha, beta, rtol, where)
        return sol

    def check_one(pair: tuple[float, float], p: DurationProblem) -> None:
        solved(pair, p)

    def check_moves(
        pair: tuple[float, float], box: tuple[float, float], wanted: list[float]
    ) -> None:
        d_prev = box[0]
        for d_des in wanted:
            answer = solved(pair, DurationProblem(d_des, d_prev, *box)).d
            d_prev = d_prev if answer is None else answer

    budget = max_examples or int(os.environ.get("FENCEKIT_MAX_EXAMPLES", "").strip() or 40)
    config = settings(
        max_examples=budget,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    )
    pairs = qp_weights() if weights is None else weights
    drawn = duration_problems(max_seconds) if problems is None else problems
    run = given(pair=pairs, p=drawn)(check_one)
    for p in EDGE_PROBLEMS:
        if max(abs(p.d_des), abs(p.d_prev), p.d_max) <= max_seconds:
            for pair in edge_weights:
                run = example(pair=pair, p=p)(run)
    config(run)()
    moves = st.lists(st.one_of(st.sampled_from([5.0, 10.0]), st.floats(0.0, 20.0)), max_size=12)
    boxes = st.one_of(st.just(PAPER_BOX), _box(max_seconds))
    config(given(pair=pairs, box=boxes, wanted=moves)(check_moves))()
