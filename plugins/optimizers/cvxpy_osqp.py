"""The default duration solver: the QP built once in CVXPY, solved by OSQP.

CVXPY states the problem with d_des, d_prev, d_min, d_max as Parameters (DPP), so
it is canonicalised once. `problem.solve()` still costs about a millisecond per call
in CVXPY's Python layers, too slow to run per move against SLSQP. The fast path
therefore takes the OSQP data CVXPY produced (P, A and the affine map from the four
parameters to q, l, u), sets up one OSQP solver, and per call only updates q, l, u
and solves, warm-started from the previous answer. The plain CVXPY path stays
available (`use_fast_path: false`) and is the reference the fast path is checked
against when it is built.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import numpy as np
import numpy.typing as npt
import osqp
import scipy.sparse as sp
from pydantic import Field

from fencekit import hookimpl
from fencekit.types import DurationProblem, FencekitError, Solution

from .closed_form import (
    QPWeights,
    problem_fault,
    problem_values,
)

Vector = npt.NDArray[np.float64]

PARAMETERS = ("d_des", "d_prev", "d_min", "d_max")
MAX_MAGNITUDE = 1e9
"""Inputs whose magnitudes sum beyond this (seconds) are refused: OSQP treats 1e30
as infinity, and nothing near that is a move duration."""

INFINITY = float(osqp.constant("OSQP_INFTY"))

SELF_CHECK = ((10.0, 5.0, 4.0, 11.0), (1.0, 1.0, 4.0, 11.0), (20.0, 20.0, 4.0, 11.0))
"""Problems the fast path must answer as CVXPY does: interior, lower and upper bound active."""


class CvxpyOsqpSettings(QPWeights):
    """QPWeights plus OSQP's knobs; the defaults agree with the closed form to ~1e-14.

    Defaults come from stress runs over weights 0.01..100, degenerate problems
    (d_des on a bound) and boxes down to 1e-4 s wide: no failures, at most 50
    iterations. At eps 1e-9 ADMM stalls on degenerate problems instead; eps 1e-8
    with polishing is exact. OSQP's adaptive rho was worse here: warm starts drive
    its estimate to the floor, after which a change of active set takes thousands
    of iterations; a fixed rho = 1 fits the cost scaled by 1 / (alpha + beta).
    """

    eps_abs: float = Field(1e-8, gt=0, le=1e-3, allow_inf_nan=False, description="OSQP eps_abs")
    eps_rel: float = Field(1e-8, gt=0, le=1e-3, allow_inf_nan=False, description="OSQP eps_rel")
    max_iter: int = Field(4000, ge=10, le=1_000_000, description="OSQP iteration limit")
    polish: bool = Field(True, description="refine the ADMM answer on its active set")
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

    The cost is J / (alpha + beta): the same minimiser, but OSQP's fixed rho fits
    any weights, so the iteration count does not grow with them. The constraint
    duals are therefore the bound multipliers divided by `scale` = alpha + beta.
    """

    problem: cp.Problem
    d: cp.Variable
    params: tuple[cp.Parameter, ...]
    lower: cp.Constraint
    upper: cp.Constraint
    scale: float


def build_qp(alpha: float, beta: float) -> DurationQP:
    d = cp.Variable(name="d")
    params = tuple(cp.Parameter(name=name) for name in PARAMETERS)
    d_des, d_prev, d_min, d_max = params
    lower, upper = d >= d_min, d <= d_max
    scale = alpha + beta
    cost = alpha / scale * cp.square(d - d_des) + beta / scale * cp.square(d - d_prev)
    problem = cp.Problem(cp.Minimize(cost), [lower, upper])
    if not problem.is_dpp():
        raise FencekitError("cvxpy-osqp: the duration QP is not DPP; it would recompile per call")
    return DurationQP(problem, d, params, lower, upper, scale)


@dataclass(frozen=True)
class OsqpForm:
    """OSQP data of the CVXPY problem: min 1/2 x'Px + q'x  s.t.  l <= Ax <= u.

    `offset + gain @ theta` is the stacked [q; l; u] for theta = (d_des, d_prev,
    d_min, d_max). d is x[column]; row `bound_row` is d_min <= d <= d_max, and its
    dual y times `scale` is mu_upper - mu_lower of J (OSQP: y > 0 on the upper side).
    """

    P: sp.csc_matrix
    A: sp.csc_matrix
    offset: Vector
    gain: npt.NDArray[np.float64]
    column: int
    bound_row: int
    scale: float

    @property
    def n(self) -> int:
        return int(self.P.shape[0])

    @property
    def m(self) -> int:
        return int(self.A.shape[0])


def _csc(matrix: Any) -> sp.csc_matrix:
    """CSC with the smallest index type, as OSQP's setup wants (scipy picks int32 here)."""
    m = sp.csc_matrix(matrix)
    return sp.csc_matrix((m.data, m.indices, m.indptr), shape=m.shape)


def osqp_data(qp: DurationQP, theta: Vector) -> tuple[sp.csc_matrix, sp.csc_matrix, Vector]:
    """P, A and stacked [q; l; u] at theta, laid out as CVXPY's OSQP interface lays them."""
    for param, value in zip(qp.params, theta, strict=True):
        param.value = float(value)
    data, _, _ = qp.problem.get_problem_data(cp.OSQP)
    s = cp.settings
    n_ineq = data[s.G].shape[0]
    lower = np.concatenate([data[s.B], np.full(n_ineq, -INFINITY)])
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
    if cols.size != 1 or a[row, cols[0]] != c or lower[row] != -INFINITY:
        raise FencekitError(f"cvxpy-osqp: the {PARAMETERS[k]} row is not a bound on one variable")
    return row, int(cols[0]), c


def extract_osqp_form(qp: DurationQP) -> OsqpForm:
    """OSQP's data off CVXPY (DPP makes it affine in theta), bounds merged into one row.

    CVXPY emits d >= d_min and d <= d_max as two one-sided rows. They become the
    one row d_min <= d <= d_max, OSQP's native box: with two rows ADMM crawls when
    the box is narrow (a third of stress problems with a 1e-4 s box hit max_iter),
    with one row every stress problem solves in <= 50 iterations.
    """
    P, A_sparse, offset, gain = _affine_map(qp)
    n, m = P.shape[0], A_sparse.shape[0]
    A = A_sparse.toarray()
    if gain[: n + m, 2:].any():
        raise FencekitError("cvxpy-osqp: a bound parameter enters q or l; expected u only")
    low, col, c_low = _bound_row(A, offset[n : n + m], gain[n + m :], 2)
    up, col_up, c_up = _bound_row(A, offset[n : n + m], gain[n + m :], 3)
    if col != col_up or c_low >= 0 or c_up <= 0:
        raise FencekitError("cvxpy-osqp: the bound rows do not bound d from below and above")
    offset, gain = offset.copy(), gain.copy()
    offset[n + up], gain[n + up] = offset[n + m + low] / c_low, gain[n + m + low] / c_low
    offset[n + m + up], gain[n + m + up] = offset[n + m + up] / c_up, gain[n + m + up] / c_up
    A[up] /= c_up
    drop = [n + low, n + m + low]
    bound_row = up - (low < up)
    return OsqpForm(
        P=P,
        A=_csc(np.delete(A, low, axis=0)),
        offset=np.delete(offset, drop),
        gain=np.delete(gain, drop, axis=0),
        column=col,
        bound_row=bound_row,
        scale=qp.scale,
    )


class FastOsqp:
    """One OSQP solver over `form`; per call: update q, l, u, solve, read x and y.

    Talks to osqp-python's extension object (`OSQP._solver`) rather than the
    wrapper: the wrapper's `update` and `solve` copy every info field and look up
    constants on each call, about 15 µs per solve here, more than OSQP's own work.
    Warm starting is OSQP's `warm_starting` setting: each solve starts from the last.
    """

    def __init__(self, form: OsqpForm, settings: CvxpyOsqpSettings):
        if int(osqp.__version__.split(".")[0]) < 1:
            raise FencekitError(f"cvxpy-osqp needs osqp>=1.0, found {osqp.__version__}")
        self.form = form
        n, m = form.n, form.m
        vec = form.offset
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
        self._n, self._m = n, m
        self._q_varies = bool(form.gain[:n].any())
        self._raw = raw
        self._solved = int(osqp.SolverStatus.OSQP_SOLVED)
        self._cold = (np.zeros(n), np.zeros(m))

    def __call__(self, *theta: float) -> tuple[str, float, float, float]:
        """(OSQP status, d, mu_lower, mu_upper) for theta; status "solved" on success."""
        f, n, m = self.form, self._n, self._m
        vec = f.offset + f.gain @ np.array(theta)
        q = vec[:n] if self._q_varies else None
        raw = self._raw
        if raw.update_data_vec(q=q, l=vec[n : n + m], u=vec[n + m :]) != 0:
            return "data update rejected", math.nan, math.nan, math.nan
        raw.solve()
        info = raw.info
        if info.status_val != self._solved:
            raw.warm_start(*self._cold)
            return str(info.status), math.nan, math.nan, math.nan
        solution = raw.solution
        y = f.scale * float(solution.y[f.bound_row])
        return "solved", float(solution.x[f.column]), max(-y, 0.0), max(y, 0.0)


class CvxpyOsqpSolver:
    """Duration QP built once in CVXPY (DPP), solved by warm-started OSQP (default).

    Returns d*, the status and the bound multipliers (OSQP's constraint duals). An
    answer within tolerance of the box is clipped into it; any other failure is a
    non-optimal Solution without d. One instance is not safe to share across threads.
    """

    def __init__(self, settings: CvxpyOsqpSettings):
        self.settings = settings
        self.qp = build_qp(settings.alpha, settings.beta)
        self._options = settings.osqp_options()
        self._slack = (10 * settings.eps_abs, 10 * settings.eps_rel)
        self.fast: FastOsqp | None = None
        if settings.use_fast_path:
            self.fast = FastOsqp(extract_osqp_form(self.qp), settings)
            self._self_check()
        else:
            self._compile()

    def solve(self, problem: DurationProblem) -> Solution:
        p = problem
        # one comparison refuses NaN, infinities and huge inputs: they fail `<=`
        magnitude = abs(p.d_des) + abs(p.d_prev) + abs(p.d_min) + abs(p.d_max)
        if not magnitude <= MAX_MAGNITUDE or p.d_min > p.d_max:
            return Solution(None, problem_fault(p) or f"input beyond {MAX_MAGNITUDE:g} s: {p}")
        return self.solve_fast(p) if self.fast else self.solve_plain(p)

    def solve_fast(self, p: DurationProblem) -> Solution:
        assert self.fast is not None
        status, d, mu_lower, mu_upper = self.fast(p.d_des, p.d_prev, p.d_min, p.d_max)
        if status != "solved":
            return Solution(None, f"osqp: {status}")
        return self._answer(p, d, mu_lower, mu_upper, "osqp")

    def solve_plain(self, p: DurationProblem) -> Solution:
        """The textbook CVXPY call; CVXPY keeps its OSQP solver and warm-starts it.

        CVXPY hands OSQP d >= d_min and d <= d_max as two one-sided rows; on boxes
        narrower than ~0.1 s OSQP then often runs out of iterations (a non-optimal
        Solution, so STOP). The fast path merges them and has no such limit.
        """
        for param, value in zip(self.qp.params, problem_values(p), strict=True):
            param.value = value
        try:
            self.qp.problem.solve(solver=cp.OSQP, warm_start=True, verbose=False, **self._options)
        except cp.error.SolverError as exc:
            return Solution(None, f"cvxpy/osqp failed: {exc}")
        if self.qp.problem.status != cp.OPTIMAL:
            return Solution(None, f"cvxpy/osqp: {self.qp.problem.status}")
        qp = self.qp
        d = math.nan if qp.d.value is None else float(qp.d.value)
        mu_lower, mu_upper = qp.scale * qp.lower.dual_value, qp.scale * qp.upper.dual_value
        return self._answer(p, d, float(mu_lower), float(mu_upper), "cvxpy/osqp")

    def _answer(self, p: DurationProblem, d: float, mu_l: float, mu_u: float, who: str) -> Solution:
        lo, hi = p.d_min, p.d_max
        if not lo <= d <= hi:  # also NaN
            abs_slack, rel_slack = self._slack
            slack = abs_slack + rel_slack * (1 + abs(lo) + abs(hi))
            if not lo - slack <= d <= hi + slack:
                return Solution(None, f"{who} answer d = {d} is outside [{lo}, {hi}]")
            d = min(max(d, lo), hi)
        if not math.isfinite(mu_l + mu_u):
            return Solution(None, f"{who} returned non-finite multipliers ({mu_l}, {mu_u})")
        return Solution(d, "optimal", max(mu_l, 0.0), max(mu_u, 0.0))

    def _compile(self) -> None:
        """Canonicalise now, so the first move does not wait ~20 ms for CVXPY."""
        for param, value in zip(self.qp.params, SELF_CHECK[0], strict=True):
            param.value = value
        self.qp.problem.get_problem_data(cp.OSQP)

    def _self_check(self) -> None:
        """Fail at start-up if the extracted OSQP data do not reproduce CVXPY's answer."""
        for values in SELF_CHECK:
            p = DurationProblem(*values)
            fast, plain = self.solve_fast(p), self.solve_plain(p)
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


@hookimpl
def register_optimizers(register: Callable[..., None]) -> None:
    register("cvxpy-osqp", CvxpyOsqpSolver, CvxpyOsqpSettings)
