"""What makes a frame unusable on arrival (fencekit/frame_checks.py), at and past each edge.

Invariants:
- a frame exactly `max_age` old is used; one a hair older is refused as stale;
- a live frame stamped up to FUTURE_TOLERANCE_S ahead of now is used; a hair more is refused;
- a live camera's capture times must strictly increase: a repeat and a step back are refused
  and do not move the camera's last capture time, so the next good frame is judged against
  the last good one;
- whatever is not a Frame with a whole-number index, a finite time and HxWx3 uint8 pixels
  is refused, with a line saying what it was.
"""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fencekit.frame_checks import FUTURE_TOLERANCE_S, CaptureOrder, frame_problem, usable
from fencekit.step import latency_quantile
from fencekit.types import Frame

PIXELS = np.zeros((4, 4, 3), np.uint8)
times = st.floats(-1e9, 1e9, allow_nan=False)
ages = st.floats(1e-6, 1e3, allow_nan=False)


@settings(deadline=None)  # a loaded machine: order and values, not time
@given(now=times, max_age=ages)
@example(now=1.0, max_age=0.5)  # exactly max_age old, exactly representable
@example(now=1.0, max_age=1.0)  # the frame stamped 0.0
@example(now=10.0, max_age=0.2)
@example(now=0.0, max_age=1e-6)
def test_a_frame_exactly_max_age_old_is_used_and_a_hair_older_is_stale(now, max_age):
    t = now - max_age
    # float rounding: step (by the spacing of the largest number involved, so each step
    # moves the difference) to a time within the bound, then to the first one past it
    step = math.ulp(max(abs(now), abs(t), max_age))
    while now - t > max_age:
        t += step
    assert frame_problem(Frame(PIXELS, 1, t), now, max_age, now, None) is None
    older = t - step
    while now - older <= max_age:
        older -= step
    problem = frame_problem(Frame(PIXELS, 1, older), now, max_age, now, None)
    assert problem is not None and problem.startswith("source: stale frame 1:"), problem


@settings(deadline=None)  # a loaded machine: order and values, not time
@given(now=times)
@example(now=0.0)
@example(now=1.0)
def test_a_live_frame_up_to_the_tolerance_ahead_is_used_and_a_hair_more_is_refused(now):
    edge = now + FUTURE_TOLERANCE_S  # the latest stamp a live frame may carry
    assert frame_problem(Frame(PIXELS, 1, edge), now, None, now, CaptureOrder()) is None
    further = math.nextafter(edge, math.inf)
    problem = frame_problem(Frame(PIXELS, 1, further), now, None, now, CaptureOrder())
    assert problem is not None and "in the future" in problem


@settings(deadline=None)  # a loaded machine: order and values, not time
@given(st.lists(st.floats(0, 100, allow_nan=False), min_size=1, max_size=30))
@example([1.0, 1.0])  # a repeat
@example([2.0, 1.0, 3.0])  # a step back, then a good one
def test_a_live_camera_s_capture_times_must_strictly_increase(stamps):
    order = CaptureOrder()
    last_good = -math.inf
    for i, t in enumerate(stamps):
        problem = frame_problem(Frame(PIXELS, i, t), 1e3, None, 1e3, order)
        if t > last_good:
            assert problem is None
            last_good = t
        elif t == last_good:
            assert problem is not None and "repeats the last frame's capture time" in problem
        else:
            assert problem is not None and "out of order" in problem
        assert order.last == last_good  # a refused frame does not move it


def test_a_replay_has_no_live_order_or_future_check():
    """A replay's stamps are the file's timeline (the replay clock checks them)."""
    assert frame_problem(Frame(PIXELS, 1, 50.0), 1.0, None, 1.0, None) is None


@pytest.mark.parametrize(
    ("frame", "says"),
    [
        (None, "source returned NoneType, not a Frame"),
        ("frame", "source returned str, not a Frame"),
        (Frame(PIXELS, 1.5, 0.0), "bad index or capture time"),  # type: ignore[arg-type]
        (Frame(PIXELS, True, 0.0), "bad index or capture time"),
        (Frame(PIXELS, 1, math.nan), "bad index or capture time"),
        (Frame(PIXELS, 1, math.inf), "bad index or capture time"),
        (Frame(np.zeros((4, 4), np.uint8), 1, 0.0), "expected HxWx3 uint8"),
        (Frame(np.zeros((4, 4, 3), np.float32), 1, 0.0), "expected HxWx3 uint8"),
        (Frame(np.zeros((0, 4, 3), np.uint8), 1, 0.0), "empty frame 1"),
        (Frame([[0]], 1, 0.0), "expected HxWx3 uint8"),  # type: ignore[arg-type]
    ],
)
def test_whatever_is_not_a_usable_frame_is_refused_saying_what_it_was(frame, says):
    problem = frame_problem(frame, 0.0, None, 0.0, CaptureOrder())
    assert problem is not None and says in problem, problem
    assert usable(frame, 0.0).index in (-1, getattr(frame, "index", None))


@settings(deadline=None)  # a loaded machine: order and values, not time
@given(
    st.lists(st.floats(0, 10, allow_nan=False), min_size=1, max_size=31),
    st.floats(0.5, 1.0),
)
@example([0.1, 0.3], 0.5)  # an even count: the mean of the two middle ones
@example([0.1, 0.2, 0.9], 1.0)
def test_the_latency_handed_to_a_tracker_is_the_chosen_quantile(latencies, q):
    """At 0.5 exactly the median the core always handed over; higher never less; 1 the worst."""
    handed = latency_quantile(latencies, q)
    assert min(latencies) <= handed <= max(latencies)
    assert handed >= statistics.median(latencies) or math.isclose(
        handed, statistics.median(latencies), abs_tol=1e-12
    )
    assert latency_quantile(latencies, 0.5) == statistics.median(latencies)
    assert latency_quantile(latencies, 1.0) == max(latencies)
    assert latency_quantile([], q) == 0.0


class _Replay:
    """Frames that arrive ever later after they were taken: frame i is 10 ms x i old."""

    live = False
    fps = 10.0

    def __init__(self, n: int):
        self.n, self.i = n, 0

    def open(self) -> None: ...
    def close(self) -> None: ...

    def read(self) -> Frame | None:
        if self.i >= self.n:
            return None
        self.i += 1
        arrived = self.i / self.fps
        return Frame(PIXELS, self.i, arrived - 0.01 * self.i, t_received=arrived)


class _Tracker:
    """Holds every detection as it is; notes the latency it is handed."""

    def __init__(self) -> None:
        self.handed: list[float] = []

    def track(self, detections, frame, latency_s):
        self.handed.append(latency_s)
        return list(detections)


@pytest.mark.parametrize("q", [0.5, 1.0])
def test_safety_latency_quantile_is_what_the_tracker_is_handed(tmp_path, registry, q):
    from loop_doubles import Detector, pipeline

    from fencekit.pipeline import Pipeline

    run, _, _ = pipeline(tmp_path, registry, Detector(), _Replay(31), latency_quantile=q)
    tracker = _Tracker()
    run.audit.close()  # this test builds a second pipeline on the same log
    run.stages.tracker = tracker
    again = Pipeline(run.config, stages=run.stages, max_frames=31)
    again.run()
    last = tracker.handed[-1]  # the ages before it: 10 ms .. 300 ms, plus a few ms of work
    expected = 0.3 if q == 1.0 else 0.155
    assert expected <= last < expected + 0.05, tracker.handed
