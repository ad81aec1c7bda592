"""RunStats keeps per-stage timings in fixed memory, within a stated error of the exact values."""

from __future__ import annotations

import gc
import math
import random
import sys
import types

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fencekit.telemetry import RunStats, TimingHistogram
from fencekit.types import Mode

H = TimingHistogram
IN_RANGE = st.floats(min_value=0.0, max_value=H.HIGH_MS, allow_nan=False)
BIN_EDGES = [H.LOW_MS * H.GAMMA**k for k in (0, 1, 700, H.BINS - 1)]


def allowed_error(exact: float) -> float:
    """The docstring's bound, plus float rounding at bin edges."""
    return H.ALPHA * abs(exact) * (1 + 1e-9) + H.LOW_MS / 2


def filled(values: list[float]) -> TimingHistogram:
    h = TimingHistogram()
    for v in values:
        h.add(v)
    return h


@settings(max_examples=300, deadline=None)
@given(st.lists(IN_RANGE, min_size=1, max_size=300), st.floats(min_value=0, max_value=100))
@example([7.5], 50.0)  # one sample
@example([3.7] * 50, 99.0)  # all equal
@example([0.0] * 10, 50.0)  # 0 ms
@example([0.0, H.HIGH_MS], 50.0)  # the whole range
@example([H.HIGH_MS * 0.999] * 3 + [1e8], 99.0)  # huge values
@example([1e-9, 4e-4, 9.9e-4], 50.0)  # below the lowest bin
@example(BIN_EDGES, 50.0)  # exactly on bin edges
@example([x * (1 + 1e-15) for x in BIN_EDGES], 99.0)  # one float past them
@example(list(range(100)), 100.0)
def test_quantiles_are_within_the_stated_bound_of_numpy(values, q):
    h = filled(values)
    for p in (q, 0.0, 50.0, 99.0, 100.0):
        exact = float(np.percentile(values, p))
        assert abs(h.quantile(p) - exact) <= allowed_error(exact), (p, exact)
    assert h.max == max(values) and h.n == len(values)
    assert h.total / h.n == pytest.approx(float(np.mean(values)), rel=1e-9, abs=1e-12)


@given(st.lists(st.floats(min_value=0.0, max_value=1e300), min_size=1, max_size=50))
@example([1e12])  # one sample above the range
@example([1e15] * 20)  # all equal, above the range
def test_above_the_range_estimates_stay_within_min_and_max(values):
    h = filled(values)
    for p in (0.0, 50.0, 99.0, 100.0):
        assert min(values) <= h.quantile(p) <= max(values)
    assert h.max == max(values)


def test_summary_keeps_the_keys_reports_read():
    stats = RunStats()
    for i in range(200):
        stats.record_frame(i / 10, Mode.NORMAL, {"detect": float(i), "zone": 0.0})
    stages = stats.summary(wall_s=20.0)["stages"]
    assert set(stages) == {"detect", "zone"}
    assert set(stages["detect"]) == {"mean_ms", "p50_ms", "p99_ms", "max_ms"}
    assert stages["detect"]["mean_ms"] == 99.5 and stages["detect"]["max_ms"] == 199.0
    assert stages["detect"]["p50_ms"] == pytest.approx(99.5, rel=H.ALPHA)
    assert stages["zone"] == {"mean_ms": 0.0, "p50_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0}


def deep_size(root: object) -> int:
    """Bytes of every object reachable from root, classes and modules excluded."""
    seen: set[int] = set()
    stack, total = [root], 0
    while stack:
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, type | types.ModuleType | types.FunctionType):
            continue
        seen.add(id(obj))
        total += sys.getsizeof(obj)
        stack.extend(gc.get_referents(obj))
    return total


def test_a_million_frames_do_not_grow_runstats():
    """Deep size rather than tracemalloc: tracing every allocation of 10^6 frames takes 30 s."""
    rng = random.Random(0)
    names = ("source", "detect", "zone", "control")
    frames = [{k: rng.lognormvariate(0, 3) for k in names} for _ in range(1000)]
    stats = RunStats()
    for i in range(10_000):  # warm-up: every stage and every value seen once
        stats.record_frame(i * 0.1, Mode.NORMAL, frames[i % 1000])
    before = deep_size(stats)
    for i in range(1_000_000):
        stats.record_frame(i * 0.1, Mode(i // 5000 % 3), frames[i % 1000])
    after = deep_size(stats)
    assert stats.frames == 1_010_000
    assert after - before < 2048, f"RunStats grew from {before} to {after} bytes"
    assert math.isfinite(stats.summary(1.0)["stages"]["detect"]["p99_ms"])
