"""A frame's capture time, hostile, through the real Pipeline with the kalman tracker
(TRACKING.md).

A capture time that is not finite, goes backwards or jumps further than the replay's bound is
a fault and STOPs that frame; the tracker's state is left as it was, so the next frame on the
timeline is judged normally and keeps its track unless max_age_s passed. The replay clock
never goes back after a frame without a time.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from fencekit_plugins.trackers.kalman import KalmanTracker
from fencekit_plugins.zoners.polygons import PolygonsSettings, PolygonsZoner
from hostile_values import SOURCE, real_registry, tracker
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fencekit.config import parse_config
from fencekit.pipeline import Pipeline
from fencekit.types import Detection, Frame, Mode


class TimedSource:
    """A replay whose frames carry the given capture times (backwards, repeated, NaN, huge
    jumps), each with one person the detector always sees."""

    live = False
    fps = 30.0

    def __init__(self, times: list[float]):
        self.times, self.i = times, 0

    def open(self) -> None: ...
    def close(self) -> None: ...

    def read(self) -> Frame | None:
        if self.i >= len(self.times):
            return None
        self.i += 1
        return Frame(np.zeros((48, 64, 3), np.uint8), self.i - 1, self.times[self.i - 1])

    def detect(self, frame: Frame) -> list[Detection]:
        return [Detection(10.0, 10.0, 30.0, 40.0, 0.9)]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.one_of(
            st.sampled_from([0.0, 1.0, 1e9, 1e300, math.nan, math.inf, -math.inf]),
            st.floats(0, 3, allow_nan=False),
        ),
        min_size=1,
        max_size=10,
    )
)
@example([1.0, 0.5, 1.1])  # backwards, then on again (a jump from 0.5)
@example([1.0, 1.1, 1.0 + 0.1 * 4])  # a step just past the bound
@example([0.0, math.nan, 0.1])
@example([0.0, 0.0, 0.0])  # time not moving
@example([0.0, 1e300, 1e300 + 1])
def test_a_capture_time_that_is_not_finite_or_goes_backwards_stops_then_the_tracker_goes_on(
    times: list[float],
) -> None:
    """TRACKING.md: a t_capture that is not finite, goes backwards or jumps further ahead
    than the replay's bound (3 frame periods: a live camera's watchdog) is a fault and
    STOPs, and the tracker's state is left as it was: the next frame on the timeline is
    judged normally (a person in a SLOW zone: SLOW, not STOP) and keeps its track unless
    max_age_s passed. The timeline goes on from each finite stamp, jumps included."""
    results, kalman = run_times(times)
    assert len(results) == len(times)
    bound = 3 / TimedSource.fps
    previous: float | None = None
    latest, track = -math.inf, 0
    for r, t in zip(results, times, strict=True):
        jump = math.isfinite(t) and previous is not None and not 0 <= t - previous <= bound
        previous = t if math.isfinite(t) else previous
        bad = not math.isfinite(t) or jump
        if bad:
            assert r.faults and r.decision.mode == Mode.STOP, (t, latest, r.faults)
            continue
        assert not r.faults and r.decision.mode == Mode.SLOW, (t, latest, r.faults)
        (seen,) = [d.track_id for d in r.detections if d.origin == "seen"]
        # the tracker counts on the pipeline's clock, which steps one period over a jump
        if r.now - latest <= kalman.settings.max_age_s:
            assert seen == track, (r.now, latest)  # the same person, whatever came between
        else:
            assert seen == track + 1  # forgotten after max_age_s: a new track
        latest, track = r.now, seen


def run_times(times: list[float]) -> tuple[list[Any], KalmanTracker]:
    """The real Pipeline on a TimedSource, a person in a SLOW zone, the kalman tracker."""
    from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights
    from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings

    from fencekit.controller import MotionController
    from fencekit.pipeline import Stages

    config = parse_config(
        {"source": SOURCE, "telemetry": {"summary": False}, "runtime": {"capture_thread": False}},
        real_registry(),
    )
    source = TimedSource(times)
    whole = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    zoner = PolygonsZoner(
        PolygonsSettings.model_validate({"zones": {"aisle": {"level": "slow", "polygon": whole}}})
    )
    kalman = tracker()
    stages = Stages(
        source,
        source,
        zoner,
        PaperPolicy(PaperPolicySettings(t_buffer_s=0.0, stop_release_s=0.0)),
        MotionController(ClosedFormSolver(QPWeights()), config.motion),
        _Robot(),
        tracker=kalman,
    )
    results: list[Any] = []
    Pipeline(config, stages=stages, on_frame=results.append).run()
    return results, kalman


class _Robot:
    def connect(self) -> None: ...
    def close(self) -> None: ...
    def halt(self, reason: str) -> None: ...
    def execute(self, command: Any) -> None: ...

    def poll(self, now: float) -> Any:
        from fencekit.types import RobotState

        return RobotState(t=now, awaiting_move=True)


def test_the_replay_clock_never_goes_back_after_a_frame_without_a_time() -> None:
    """[NaN, -1.0, -0.9]: the NaN frame is a fault (STOP); the next frames are judged on
    their own (a person in a SLOW zone, stop_release_s 0: SLOW), not held in STOP because
    the fault was stamped at a made-up 0.0."""
    results, _ = run_times([math.nan, -1.0, -0.9])
    assert results[0].faults and results[0].decision.mode == Mode.STOP
    assert [r.decision.mode for r in results[1:]] == [Mode.SLOW, Mode.SLOW], [
        r.decision.reason for r in results
    ]
