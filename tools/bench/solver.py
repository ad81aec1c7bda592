"""Per-solve time and accuracy of the duration solvers on one 10,000-step sequence.

Half the steps replay the paper's run per move (normal, then a person in attention,
critical and attention zones, then gone; d_prev is the last answer), half are random
(d_des, d_prev) around the box, so bounds are active too. Every solver gets the same
problems, built through the plugin registry as the pipeline builds them; the
garbage collector is paused while a solver runs, as timeit does. The solver modules
import cvxpy, osqp and scipy only when a solver is built; that one-off cost is timed
first (`lazy_import_ms`), so `build_ms` is the build alone.

    python -m fencekit_tools.bench.solver --steps 10000 --out bench_solver.json

`fencekit bench` runs it too.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import json
import platform
import random
import statistics
import time
from collections.abc import Callable
from importlib import metadata
from typing import Any

from fencekit.registry import load_registry
from fencekit.types import DurationProblem, Solution

D_MIN, D_MAX = 4.0, 11.0
D_NORMAL, D_SLOW = 5.0, 10.0
ALPHA, BETA = 1.0, 0.85
PAPER_MOVES = (D_NORMAL,) * 2 + (D_SLOW,) * 2 + (None,) * 2 + (D_SLOW,) * 2 + (D_NORMAL,) * 6
"""One replay of the experiment per move: d_des per leg, None while stopped (no solve)."""

SOLVERS: dict[str, tuple[str, dict[str, Any]]] = {
    "closed-form": ("closed-form", {}),
    "cvxpy-osqp (fast)": ("cvxpy-osqp", {}),
    "cvxpy-osqp (plain)": ("cvxpy-osqp", {"use_fast_path": False}),
    "slsqp": ("slsqp", {}),
}


def problems(steps: int, seed: int = 0) -> list[DurationProblem]:
    """The realistic per-move sequence for the first half, random values for the rest."""
    out: list[DurationProblem] = []
    d_prev = D_NORMAL
    while len(out) < steps // 2:
        for d_des in PAPER_MOVES:
            if d_des is None:
                continue
            out.append(DurationProblem(d_des, d_prev, D_MIN, D_MAX))
            d_prev = _exact(out[-1])
    del out[steps // 2 :]
    rng = random.Random(seed)
    while len(out) < steps:
        out.append(DurationProblem(rng.uniform(0, 15), rng.uniform(0, 15), D_MIN, D_MAX))
    return out


def _exact(p: DurationProblem) -> float:
    """DESIGN.md's closed form, written out here as an independent reference."""
    return min(max((ALPHA * p.d_des + BETA * p.d_prev) / (ALPHA + BETA), p.d_min), p.d_max)


def _timed(
    solve: Callable[[DurationProblem], Solution], seq: list[DurationProblem]
) -> tuple[list[float], list[Solution]]:
    times, answers = [], []
    gc.disable()
    try:
        for p in seq:
            t0 = time.perf_counter_ns()
            answers.append(solve(p))
            times.append((time.perf_counter_ns() - t0) / 1e3)
    finally:
        gc.enable()
    return times, answers


def _percentile(values: list[float], q: float) -> float:
    return statistics.quantiles(values, n=100, method="inclusive")[int(q) - 1]


def run(steps: int = 10_000, seed: int = 0) -> dict[str, Any]:
    """Time every solver on the same sequence; returns the numbers printed by `main`."""
    registry = load_registry()
    t0 = time.perf_counter()
    for module in ("cvxpy", "osqp", "scipy.optimize"):
        importlib.import_module(module)
    lazy_import_ms = (time.perf_counter() - t0) * 1e3
    seq = problems(steps, seed)
    exact = [_exact(p) for p in seq]
    results: dict[str, dict[str, float]] = {}
    for label, (name, options) in SOLVERS.items():
        info = registry.get("optimizers", name)
        if info is None:
            raise SystemExit(f"optimizer {name!r} is not registered: {registry.errors}")
        t0 = time.perf_counter()
        solver = info.build(info.settings_model.model_validate(options))
        build_ms = (time.perf_counter() - t0) * 1e3
        times, answers = _timed(solver.solve, seq)
        errors = [abs(a.d - e) for a, e in zip(answers, exact, strict=True) if a.d is not None]
        results[label] = {
            "build_ms": build_ms,
            "median_us": statistics.median(times),
            "p99_us": _percentile(times, 99),
            "mean_us": statistics.fmean(times),
            "max_abs_err_vs_closed_form": max(errors, default=float("nan")),
            "failures": sum(not a.ok for a in answers),
        }
    slsqp = results["slsqp"]["median_us"]
    for row in results.values():
        row["speedup_vs_slsqp"] = slsqp / row["median_us"]
    return {
        "steps": steps,
        "seed": seed,
        "environment": _environment(),
        "lazy_import_ms": lazy_import_ms,
        "solvers": results,
    }


def _environment() -> dict[str, str]:
    env = {"python": platform.python_version(), "machine": platform.machine()}
    for dist in ("cvxpy", "osqp", "scipy", "numpy"):
        env[dist] = metadata.version(dist)
    return env


def _print(report: dict[str, Any]) -> None:
    print(f"{report['steps']} solves per solver; {report['environment']}")
    print(f"importing cvxpy, osqp, scipy.optimize (first build): {report['lazy_import_ms']:.0f} ms")
    head = f"{'solver':<20}{'median µs':>11}{'p99 µs':>10}{'vs SLSQP':>10}{'max |d-cf|':>12}"
    print(head + f"{'failures':>10}{'build ms':>10}")
    for label, r in report["solvers"].items():
        print(
            f"{label:<20}{r['median_us']:>11.1f}{r['p99_us']:>10.1f}"
            f"{r['speedup_vs_slsqp']:>9.1f}x{r['max_abs_err_vs_closed_form']:>12.1e}"
            f"{r['failures']:>10d}{r['build_ms']:>10.1f}"
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000, help="solves per solver")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random half")
    parser.add_argument("--out", help="also write the numbers to this JSON file")
    args = parser.parse_args(argv)
    if args.steps < 2:
        parser.error("--steps must be at least 2")
    report = run(args.steps, args.seed)
    _print(report)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump(report, fh, indent=2)


if __name__ == "__main__":
    main()
