"""The default duration solver: the QP built once in CVXPY, solved by OSQP.

CVXPY states the problem in the scaled form of closed_form.ScaledProblem, with the
targets and the box as Parameters (DPP), so it is canonicalised once. `problem.solve()`
still costs about a millisecond per call in CVXPY's Python layers, too slow to run per
move against SLSQP. The fast path therefore takes the OSQP data CVXPY produced (P, A
and the affine map from the four parameters to q, l, u), sets up one OSQP solver, and
per call only updates q, l, u and solves, warm-started from the previous answer. The
plain CVXPY path stays available (`use_fast_path: false`) and is the reference the fast
path is checked against when it is built.

cvxpy, osqp and scipy are imported when a solver is built, not with this module: the
registry imports every plugin module at start-up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from pydantic import Field

from fencekit.plugin import (
    DurationProblem,
    DurationSolver,
    FencekitError,
    Register,
    Solution,
    hookimpl,
)

from .closed_form import QPWeights, ScaledProblem, pinned, problem_fault

if TYPE_CHECKING:
    import cvxpy as cp
    import scipy.sparse as sp

Vector = npt.NDArray[np.float64]

PARAMETERS = ("t_des", "t_prev", "x_min", "x_max")
"""ScaledProblem's targets and box, the parameters of the CVXPY problem."""

SELF_CHECK = ((10.0, 5.0, 4.0, 11.0), (1.0, 1.0, 4.0, 11.0), (20.0, 20.0, 4.0, 11.0))
"""Problems the fast path must answer as CVXPY does: interior, lower and upper bound active."""

SETUP_THETA = (1.0, 0.0, -1.0, 1.0)
"""The scaled problem OSQP is set up with: at theta = 0 the box is x = 0, an equality, for
which OSQP picks a 1000 times larger rho that updating the bounds does not undo."""

PLAIN_MIN_WIDTH = 1e-4
"""Least box width in the scaled x (closed_form.ScaledProblem) the plain path accepts: on
CVXPY's two one-sided bound rows ADMM stalls below ~1e-5 (a box narrower than 1e-10 s, or a
weighted mean ~1e4 box widths outside the box); the fast path's one row has no such limit."""

CERTIFY_TOL = 1e-7
"""KKT tolerance (of the span, ScaledProblem.answer) an answer must meet to be optimal."""


class CvxpyOsqpSettings(QPWeights):
    """QPWeights plus OSQP's knobs; the defaults agree with the closed form to 1e-9 (of the span).

    OSQP works on closed_form.ScaledProblem: the box is [-1, 1] and the cost x^2 - 2 c x
    whatever the weights, the box or d_des, so one fixed rho = 1 fits every problem in the
    domain. Adaptive rho was worse: warm starts drive its estimate to the floor, after which
    a change of active set takes thousands of iterations. Polishing is off: OSQP prints
    "Polishing not needed" to stdout for every interior answer whatever `verbose` says
    (stdout may carry the events), and in one dimension the solver's snap of x onto the
    bound its dual marks active does polishing's job.
    """

    eps_abs: float = Field(1e-10, gt=0, le=1e-3, allow_inf_nan=False, description="OSQP eps_abs")
    eps_rel: float = Field(1e-10, gt=0, le=1e-3, allow_inf_nan=False, description="OSQP eps_rel")
    max_iter: int = Field(4000, ge=10, le=1_000_000, description="OSQP iteration limit")
    polish: bool = Field(
        False,
        description="refine the ADMM answer on its active set (OSQP then prints a line to "
        "stdout for every interior answer)",
    )
    rho: float = Field(1.0, gt=0, le=1e6, allow_inf_nan=False, description="OSQP step size rho")
    adaptive_rho: bool = Field(False, description="let OSQP adapt rho during a solve")
    relaxation: float = Field(1.2, gt=0, lt=2, description="OSQP relaxation parameter alpha")
    check_termination: int = Field(10, ge=1, le=1000, description="OSQP checks every n steps")
    use_fast_path: bool = Field(
        True, description="update OSQP's vectors directly instead of calling problem.solve()"
    )

    def osqp_options(self) -> dict[str, Any]:
        return {
            "eps_abs": self.eps_abs,
            "eps_rel": self.eps_rel,
            "max_iter": self.max_iter,
            "polishing": self.polish,
            "rho": self.rho,
            "adaptive_rho": self.adaptive_rho,
            "alpha": self.relaxation,
            "check_termination": self.check_termination,
        }


@dataclass(frozen=True)
class DurationQP:
    """The CVXPY problem and the handles a solve reads and writes.

    The cost is ScaledProblem's x^2 - 2 (wa t_des + wb t_prev) x, J expanded, divided by
    (alpha + beta) scale^2 and without its constant. CVXPY's form of the sum of two squares
    adds one variable per square; with beta = 0 the second has no curvature and ADMM crawls
    on it (max_iter for d_prev = -1000). The constraint duals times ScaledProblem.mult_scale
    are the bound multipliers of J.
    """

    problem: cp.Problem
    x: cp.Variable
    params: tuple[cp.Parameter, ...]
    lower: cp.Constraint
    upper: cp.Constraint


def build_qp(alpha: float, beta: float) -> DurationQP:
    import cvxpy as cp

    x = cp.Variable(name="x")
    params = tuple(cp.Parameter(name=name) for name in PARAMETERS)
    t_des, t_prev, x_min, x_max = params
    wa, wb = alpha / (alpha + beta), beta / (alpha + beta)
    lower, upper = x >= x_min, x <= x_max
    cost = cp.square(x) - 2 * (wa * t_des + wb * t_prev) * x
    problem = cp.Problem(cp.Minimize(cost), [lower, upper])
    if not problem.is_dpp():
        raise FencekitError("cvxpy-osqp: the duration QP is not DPP; it would recompile per call")
    return DurationQP(problem, x, params, lower, upper)


def theta_of(s: ScaledProblem) -> tuple[float, float, float, float]:
    return (s.t_des, s.t_prev, s.x_min, s.x_max)


@dataclass(frozen=True)
class OsqpForm:
    """OSQP data of the CVXPY problem: min 1/2 x'Px + q'x  s.t.  l <= Ax <= u.

    `offset + gain @ theta` is the stacked [q; l; u] for theta = (t_des, t_prev, x_min,
    x_max). The variable is x[column]; row `bound_row` is x_min <= x <= x_max, and its
    dual y is mu_upper - mu_lower of the scaled cost (OSQP: y > 0 on the upper side).
    """

    P: sp.csc_matrix
    A: sp.csc_matrix
    offset: Vector
    gain: npt.NDArray[np.float64]
    column: int
    bound_row: int

    @property
    def n(self) -> int:
        return int(self.P.shape[0])

    @property
    def m(self) -> int:
        return int(self.A.shape[0])


def _csc(matrix: Any) -> sp.csc_matrix:
    """CSC with the smallest index type, as OSQP's setup wants (scipy picks int32 here)."""
    import scipy.sparse as sp

    m = sp.csc_matrix(matrix)
    return sp.csc_matrix((m.data, m.indices, m.indptr), shape=m.shape)


def _osqp_infinity() -> float:
    import osqp

    return float(osqp.constant("OSQP_INFTY"))


def osqp_data(qp: DurationQP, theta: Vector) -> tuple[sp.csc_matrix, sp.csc_matrix, Vector]:
    """P, A and stacked [q; l; u] at theta, laid out as CVXPY's OSQP interface lays them."""
    import cvxpy as cp
    import scipy.sparse as sp

    for param, value in zip(qp.params, theta, strict=True):
        param.value = float(value)
    data, _, _ = qp.problem.get_problem_data(cp.OSQP)
    s = cp.settings
    n_ineq = data[s.G].shape[0]
    lower = np.concatenate([data[s.B], np.full(n_ineq, -_osqp_infinity())])
    upper = np.concatenate([data[s.B], data[s.G]])
    a = sp.vstack([data[s.A], data[s.F]])
    return _csc(sp.triu(data[s.P])), _csc(a), np.concatenate([data[s.Q], lower, upper])


def _affine_map(qp: DurationQP) -> tuple[sp.csc_matrix, sp.csc_matrix, Vector, Vector]:
    """P, A and [q; l; u] = offset + gain @ theta, probed at 0 and the unit vectors."""
    P, A, offset = osqp_data(qp, np.zeros(4))
    columns = []
    for k in range(4):
        Pk, Ak, vec = osqp_data(qp, np.eye(4)[k])
        if (Pk != P).nnz or (Ak != A).nnz:
            raise FencekitError(f"cvxpy-osqp: OSQP's P or A depends on {PARAMETERS[k]}")
        columns.append(vec - offset)
    return P, A, offset, np.column_stack(columns)


def _bound_row(a: Vector, lower: Vector, u_gain: Vector, k: int) -> tuple[int, int, float]:
    """(row, column, c) of the one-sided row c * x[column] <= c * theta[k] + const."""
    rows = np.flatnonzero(u_gain[:, k])
    if rows.size != 1:
        raise FencekitError(f"cvxpy-osqp: {PARAMETERS[k]} enters {rows.size} OSQP rows, not 1")
    row = int(rows[0])
    cols = np.flatnonzero(a[row])
    c = float(u_gain[row, k])
    if cols.size != 1 or a[row, cols[0]] != c or lower[row] != -_osqp_infinity():
        raise FencekitError(f"cvxpy-osqp: the {PARAMETERS[k]} row is not a bound on one variable")
    return row, int(cols[0]), c


def extract_osqp_form(qp: DurationQP) -> OsqpForm:
    """OSQP's data off CVXPY (DPP makes it affine in theta), bounds merged into one row.

    CVXPY emits x >= x_min and x <= x_max as two one-sided rows. They become the one
    row x_min <= x <= x_max, OSQP's native box, on which ADMM needs fewer iterations.
    """
    P, A_sparse, offset, gain = _affine_map(qp)
    n, m = P.shape[0], A_sparse.shape[0]
    A = A_sparse.toarray()
    if gain[: n + m, 2:].any():
        raise FencekitError("cvxpy-osqp: a bound parameter enters q or l; expected u only")
    low, col, c_low = _bound_row(A, offset[n : n + m], gain[n + m :], 2)
    up, col_up, c_up = _bound_row(A, offset[n : n + m], gain[n + m :], 3)
    if col != col_up or c_low >= 0 or c_up <= 0:
        raise FencekitError("cvxpy-osqp: the bound rows do not bound x from below and above")
    offset, gain = offset.copy(), gain.copy()
    offset[n + up], gain[n + up] = offset[n + m + low] / c_low, gain[n + m + low] / c_low
    offset[n + m + up], gain[n + m + up] = offset[n + m + up] / c_up, gain[n + m + up] / c_up
    A[up] /= c_up
    drop = [n + low, n + m + low]
    return OsqpForm(
        P=P,
        A=_csc(np.delete(A, low, axis=0)),
        offset=np.delete(offset, drop),
        gain=np.delete(gain, drop, axis=0),
        column=col,
        bound_row=up - (low < up),
    )


Raw = tuple[str, float, float, float]
"""(status, x, y_lower, y_upper) of one scaled solve; status "solved" on success."""


class FastOsqp:
    """One OSQP solver over `form`; per call: update q, l, u, solve, read x and y.

    Talks to osqp-python's extension object (`OSQP._solver`) rather than the
    wrapper: the wrapper's `update` and `solve` copy every info field and look up
    constants on each call, about 15 µs per solve here, more than OSQP's own work.
    Warm starting is OSQP's `warm_starting` setting: each solve starts from the last.
    """

    def __init__(self, form: OsqpForm, settings: CvxpyOsqpSettings):
        import osqp

        if int(osqp.__version__.split(".")[0]) < 1:
            raise FencekitError(f"cvxpy-osqp needs osqp>=1.0, found {osqp.__version__}")
        self.form = form
        n, m = form.n, form.m
        vec = form.offset + form.gain @ np.array(SETUP_THETA)
        solver = osqp.OSQP()
        solver.setup(
            form.P,
            vec[:n],
            form.A,
            vec[n : n + m],
            vec[n + m :],
            verbose=False,
            warm_starting=True,
            **settings.osqp_options(),
        )
        raw: Any = getattr(solver, "_solver", None)
        if not all(hasattr(raw, a) for a in ("update_data_vec", "solve", "info", "solution")):
            raise FencekitError(
                f"cvxpy-osqp fast path does not know osqp {osqp.__version__}'s solver object; "
                "set use_fast_path: false"
            )
        self._wrapper = solver  # owns the extension object
        self._rows = [
            (o, *g) for o, g in zip(form.offset.tolist(), form.gain.tolist(), strict=True)
        ]
        self._vec = np.empty(n + 2 * m)
        self._q, self._l, self._u = self._vec[:n], self._vec[n : n + m], self._vec[n + m :]
        self._raw = raw
        self._solved = int(osqp.SolverStatus.OSQP_SOLVED)
        self._cold = (np.zeros(n), np.zeros(m))

    def __call__(self, theta: tuple[float, float, float, float]) -> Raw:
        t0, t1, t2, t3 = theta
        vec = self._vec  # [q; l; u] = offset + gain @ theta, in place: q, l, u are its views
        for i, (o, g0, g1, g2, g3) in enumerate(self._rows):
            vec[i] = o + g0 * t0 + g1 * t1 + g2 * t2 + g3 * t3
        raw, f = self._raw, self.form
        if raw.update_data_vec(q=self._q, l=self._l, u=self._u) != 0:
            return "data update rejected", math.nan, math.nan, math.nan
        raw.solve()
        info = raw.info
        if info.status_val != self._solved:
            self.cold_start()
            return str(info.status), math.nan, math.nan, math.nan
        solution = raw.solution
        y = float(solution.y[f.bound_row])
        return "solved", float(solution.x[f.column]), max(0.0, -y), max(0.0, y)

    def cold_start(self) -> None:
        """Forget the last answer: the next solve starts from x = 0, y = 0."""
        self._raw.warm_start(*self._cold)


class CvxpyOsqpSolver:
    """Duration QP built once in CVXPY (DPP), solved by warm-started OSQP (default).

    Domain: the duration domain of closed_form's module docstring, refused outside it with
    the offending field named; d_min = d_max is answered exactly. On it the answer agrees
    with the closed form to 1e-9 of answer_span's width + 1e-6 s, beyond the inputs' rounding
    (closed_form.rounding; tests/plugins/test_optimizers.py AGREEMENT) and
    passes a KKT certificate (CERTIFY_TOL) before it is "optimal"; an answer that fails it
    is refused. Returns OSQP's constraint duals as the bound multipliers. One instance is
    not safe to share across threads.
    """

    def __init__(self, settings: CvxpyOsqpSettings):
        self.settings = settings
        self.qp = build_qp(settings.alpha, settings.beta)
        self._options = settings.osqp_options()
        self.fast: FastOsqp | None = None
        if settings.use_fast_path:
            self.fast = FastOsqp(extract_osqp_form(self.qp), settings)
            self._self_check()
        else:
            self._compile()

    def solve(self, problem: DurationProblem) -> Solution:
        return self._solve(problem, self.fast)

    def solve_plain(self, problem: DurationProblem) -> Solution:
        """The textbook CVXPY call; CVXPY keeps its OSQP solver and warm-starts it.

        Refuses a box narrower than PLAIN_MIN_WIDTH in x, on which it would stall.
        """
        return self._solve(problem, None)

    def _solve(self, p: DurationProblem, fast: FastOsqp | None) -> Solution:
        fault = problem_fault(p)
        if fault:
            return Solution(None, fault)
        a, b = self.settings.alpha, self.settings.beta
        if p.d_min == p.d_max:
            return pinned(p, a, b)
        s = ScaledProblem.of(p, a, b)
        if not fast and s.x_max - s.x_min < PLAIN_MIN_WIDTH:
            return Solution(None, f"cvxpy/osqp: the box is too narrow for the plain path: {p}")
        who = "osqp" if fast else "cvxpy/osqp"
        return self._answer(p, s, fast(theta_of(s)) if fast else self._plain(s), who)

    def _plain(self, s: ScaledProblem) -> Raw:
        import cvxpy as cp

        qp = self.qp
        for param, value in zip(qp.params, theta_of(s), strict=True):
            param.value = value
        for warm_start in (True, False):  # a warm start far from the answer can stall ADMM
            try:
                qp.problem.solve(
                    solver=cp.OSQP, warm_start=warm_start, verbose=False, **self._options
                )
            except cp.error.SolverError as exc:
                return f"failed: {exc}", math.nan, math.nan, math.nan
            if qp.problem.status == cp.OPTIMAL and qp.x.value is not None:
                break
        else:
            return str(qp.problem.status), math.nan, math.nan, math.nan
        y = float(qp.upper.dual_value) - float(qp.lower.dual_value)
        return "solved", float(qp.x.value), max(0.0, -y), max(0.0, y)

    def _answer(self, p: DurationProblem, s: ScaledProblem, raw: Raw, who: str) -> Solution:
        status, x, y_lower, y_upper = raw
        if status != "solved":
            return Solution(None, f"{who}: {status}")
        snap = 10 * self.settings.eps_abs
        if not s.x_min - snap <= x <= s.x_max + snap:  # also NaN
            return Solution(None, f"{who} answer x = {x} is outside [{s.x_min}, {s.x_max}]")
        sol = s.answer(p, x, y_lower, y_upper, snap, CERTIFY_TOL)
        return (
            Solution(None, f"{who} answer fails KKT for {p}: {sol}")
            if isinstance(sol, str)
            else sol
        )

    def _compile(self) -> None:
        """Canonicalise now, so the first move does not wait ~20 ms for CVXPY."""
        import cvxpy as cp

        for param, value in zip(self.qp.params, (1.0, 0.0, -1.0, 1.0), strict=True):
            param.value = value
        self.qp.problem.get_problem_data(cp.OSQP)

    def _self_check(self) -> None:
        """Fail at start-up if the extracted OSQP data do not reproduce CVXPY's answer."""
        for values in SELF_CHECK:
            p = DurationProblem(*values)
            fast, plain = self.solve(p), self.solve_plain(p)
            if fast.d is None or plain.d is None:
                raise FencekitError(
                    f"cvxpy-osqp cannot solve the reference problem {values} with these settings "
                    f"(fast path: {fast.status}; CVXPY: {plain.status}); raise max_iter or eps"
                )
            got = (fast.d, fast.mult_lower, fast.mult_upper)
            want = (plain.d, plain.mult_lower, plain.mult_upper)
            if not np.allclose(got, want, rtol=1e-6, atol=1e-6):
                raise FencekitError(
                    f"cvxpy-osqp fast path disagrees with CVXPY on {values}: {got} vs {want}; "
                    "set use_fast_path: false"
                )
        assert self.fast is not None
        self.fast.cold_start()


@hookimpl
def register_optimizers(register: Register[DurationSolver]) -> None:
    register("cvxpy-osqp", CvxpyOsqpSolver, CvxpyOsqpSettings)
