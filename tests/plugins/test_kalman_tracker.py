"""The kalman tracker under hostile settings, boxes and times (TRACKING.md).

Every number in its settings is checked when the config is read: anything but a number in
range (a bool, null, a string, a 400-digit or non-finite number) is one line naming the key,
and `predict` is a YAML bool. Over any run, with boxes at and past the float range, time steps
from none to 1e300 s, crowds and week-long runs, it keeps its promises: it never raises for a
forward, finite time; every detection comes back once, in order, unchanged; a held box is a
track's last box, at most max_age_s old (to the bit); every confirmed track has a finite
predicted box containing its box now; a person standing still keeps one track; a crowd is
associated as well in overlap groups as in one dense problem, in bounded memory; tracks never
exceed max_tracks.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hostile_values import (
    FAST,
    HOSTILE_NUMBERS,
    SOURCE,
    W,
    assert_one_clear_line,
    config_lines,
    tracker,
)
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from fencekit.contracts import check_tracks
from fencekit.types import Detection, Frame

PIXELS = np.zeros((1, 1, 3), np.uint8)  # the tracker reads only the time of a frame


# ================================================================ kalman: the config
KALMAN_NUMBERS = {
    "iou_min": (0.0, 1.0),
    "max_age_s": (0.0, math.inf),
    "stopping_time_s": (0.0, math.inf),
    "max_speed_px_s": (0.0, math.inf),
    "accel_noise_px_s2": (0.0, math.inf),
    "size_noise_px_s2": (0.0, math.inf),
    "measurement_noise_px": (0.0, math.inf),
    "horizon_s": (0.0, math.inf),
    "min_observations": (2, 1000),
    "max_tracks": (1, 100_000),
}


@FAST
@given(st.sampled_from(sorted(KALMAN_NUMBERS)), st.sampled_from(HOSTILE_NUMBERS))
@example("horizon_s", 10**400)  # broke: OverflowError from float(), a traceback
@example("max_age_s", True)  # broke: accepted as 1.0
@example("max_tracks", True)  # broke: accepted as 1
@example("v", 1)
def test_a_kalman_setting_that_is_not_a_number_in_range_is_one_line_naming_it(
    key: str, value: Any
) -> None:
    """Every number is checked when the config is read, naming the key (TRACKING.md): bool,
    null, strings and numbers out of range or not finite are one error line each."""
    assume(key in KALMAN_NUMBERS)
    lo, hi = KALMAN_NUMBERS[key]
    lines = config_lines({"source": SOURCE, "tracker": {"plugin": "kalman", key: value}})
    plain = isinstance(value, int | float) and not isinstance(value, bool)
    if plain and abs(value) <= 1.7e308 and lo < value <= hi:
        return  # a number in range: its acceptance is the tracker tests' business
    if plain and key in ("stopping_time_s", "horizon_s") and value == 0:
        assert lines is None  # >= 0
        return
    if key == "horizon_s" and value == 0:
        return
    assert_one_clear_line(lines, f"tracker.{key}")


@FAST
@given(st.sampled_from(["predict"]), st.sampled_from([1, 0, "yes", "true", None, 1.0, []]))
def test_predict_is_a_yaml_bool_not_a_number_or_a_word(key: str, value: Any) -> None:
    lines = config_lines({"source": SOURCE, "tracker": {"plugin": "kalman", key: value}})
    assert_one_clear_line(lines, "tracker.predict")


# ================================================================ kalman: the runs
COORD = st.one_of(
    st.floats(-2000, 6000, allow_nan=False),
    st.sampled_from([0.0, -1e308, 1e308, 1e307, -1e-300, 5e-324, 3840.0, 16384.0]),
)


@st.composite
def boxes(draw: Any) -> Detection:
    x1, x2 = sorted((draw(COORD), draw(COORD)))
    y1, y2 = sorted((draw(COORD), draw(COORD)))
    score = draw(st.sampled_from([0.0, 0.5, 1.0]))
    return Detection(x1, y1, x2, y2, score, draw(st.sampled_from([0, 0, 1])))


STEP = st.one_of(
    st.sampled_from([0.0, 5e-324, 1 / 30, 1.0, 1e3, 1e9, 1e150, 1e300]),
    st.floats(0, 5, allow_nan=False),
)
"""Time steps: none, the smallest, a frame, long stalls, a week of seconds and beyond."""


def frames_of(n: int = 8) -> Any:
    return st.lists(
        st.tuples(STEP, st.lists(boxes(), max_size=4), st.sampled_from([0.0, 0.03, 1e308])),
        min_size=1,
        max_size=n,
    )


TRACKER_OPTIONS = st.fixed_dictionaries(
    {},
    optional={
        "max_age_s": st.sampled_from([1e-9, 0.5, 1.0, 1e9, 1e308]),
        "horizon_s": st.sampled_from(["auto", 0.0, 1.0, 1e9, 1e308]),
        "max_speed_px_s": st.sampled_from([1e-300, 1.0, 5000.0, 1e308]),
        "stopping_time_s": st.sampled_from([0.0, 0.3, 1e308]),
        "max_tracks": st.sampled_from([1, 2, 256]),
        "iou_min": st.sampled_from([1e-9, 0.1, 1.0]),
        "predict": st.booleans(),
    },
)

BIG = (0.0, [Detection(0.0, 0.0, 100.0, 100.0, 0.9)], 0.03)


class Checked:
    """One tracker whose every answer is checked against its promises (TRACKING.md): it never
    raises for a forward, finite time; every detection comes back once, in order, unchanged;
    a held box is the last seen box of a track missed now, at most max_age_s old; every track
    past min_observations gets a finite predicted box that contains its box now (a huge
    horizon or gap cannot make it vanish); memory is bounded."""

    def __init__(self, options: dict[str, Any]):
        self.t = tracker(**options)
        self.now = 0.0
        self.i = 0
        self.last_box: dict[int, tuple[float, Detection]] = {}

    def step(self, dt: float, dets: list[Detection], latency: float = 0.03) -> None:
        t, s = self.t, self.t.settings
        if not math.isfinite(self.now + dt):
            return
        self.now += dt
        out = t.track(list(dets), Frame(PIXELS, self.i, self.now), latency)
        self.i += 1
        check_tracks(out, dets)
        seen = [d for d in out if d.origin == "seen"]
        ids = [d.track_id for d in seen if d.track_id is not None]
        assert len(ids) == len(set(ids))
        for d in (d for d in out if d.origin == "held"):
            assert d.track_id not in ids
            when, last = self.last_box[d.track_id]
            assert self.now - when <= s.max_age_s
            assert d == replace(last, origin="held")
        self.last_box.update((d.track_id, (self.now, d)) for d in seen if d.track_id is not None)
        now_boxes = {d.track_id: d for d in out if d.origin in ("seen", "held")}
        predicted = {d.track_id: d for d in out if d.origin == "predicted"}
        for tid, tr in t.tracks.items():
            if s.predict and tr.observations >= s.min_observations:
                assert tid in predicted, f"track {tid} lost its prediction at t={self.now}"
                p, b = predicted[tid], now_boxes[tid]
                assert p.x1 <= b.x1 and p.y1 <= b.y1 and p.x2 >= b.x2 and p.y2 >= b.y2
        assert len(t.tracks) <= s.max_tracks


def drive(options: dict[str, Any], script: list[tuple[float, list[Detection], float]]) -> None:
    checked = Checked(options)
    for dt, dets, latency in script:
        checked.step(dt, dets, latency)


@pytest.mark.filterwarnings("error::RuntimeWarning")  # an overflow is a bug here too
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(TRACKER_OPTIONS, frames_of())
@example({"max_age_s": 1e308}, [BIG, (0.1, [BIG[1][0]], 0.03), (1e300, [], 0.03)])  # broke
@example({"horizon_s": 1e308}, [BIG, (0.1, list(BIG[1]), 0.03)])  # broke: no prediction
@example({"max_age_s": 1e9}, [BIG, (0.1, list(BIG[1]), 0.03), (1e6, [], 0.03)])  # broke
@example({}, [(0.0, [Detection(1e307, 1e307, 1e308, 1e308, 0.9)], 0.03)] * 3)
@example({}, [(0.0, [Detection(0.0, 0.0, 0.0, 0.0, 0.9)], 0.03)] * 3)
def test_the_tracker_keeps_every_promise_whatever_the_boxes_and_the_time(
    options: dict[str, Any], script: list[tuple[float, list[Detection], float]]
) -> None:
    drive(options, script)


@FAST
@given(st.sampled_from([1e-9, 0.5, 1.0, 3.0, 1e6]), st.sampled_from([0.0, 1 / 30, 0.25]))
@example(1.0, 0.0)
@example(1.0, 1 / 30)
def test_a_held_track_lasts_exactly_max_age_and_not_a_moment_longer(
    max_age: float, t0: float
) -> None:
    """Held at now - last_seen == max_age_s (to the bit), gone at the next float after it.
    Guards `now - tr.last_seen > limit` in _expire (mutated to >=: this fails)."""
    t = tracker(max_age_s=max_age, predict=False)
    person = Detection(100.0, 100.0, 200.0, 400.0, 0.9)
    t.track([person], Frame(PIXELS, 0, t0), 0.0)
    at_limit = t0 + max_age
    assume(at_limit - t0 == max_age)  # the limit itself is representable
    held = t.track([], Frame(PIXELS, 1, at_limit), 0.0)
    assert [d.origin for d in held] == ["held"]
    after = t.track([], Frame(PIXELS, 2, math.nextafter(at_limit, math.inf)), 0.0)
    assert after == [] and not t.tracks


@pytest.mark.filterwarnings("error::RuntimeWarning")  # an overflow is a bug here too
@FAST
@given(boxes(), st.sampled_from([0.0, 1 / 30, 0.5]))
@example(Detection(1e307, 1e307, 1e308, 1e308, 0.9), 1 / 30)  # broke: a new ID every frame
@example(Detection(-1e308, -1e308, 0.0, 0.0, 0.9), 1 / 30)  # broke: the same
@example(Detection(0.0, 0.0, 0.0, 0.0, 0.9), 0.0)
def test_a_person_standing_still_keeps_one_track_whatever_the_box(
    person: Detection, dt: float
) -> None:
    """The same box frame after frame is one person (IoU 1 with its own track): one ID, held
    never, for every box whose width and height are finite numbers."""
    assume(math.isfinite(person.x2 - person.x1) and math.isfinite(person.y2 - person.y1))
    t = tracker()
    ids = set()
    for i in range(4):
        out = t.track([person], Frame(PIXELS, i, i * dt), 0.03)
        ids.add(out[0].track_id)
        assert not [d for d in out if d.origin == "held"]
    assert ids == {1}


@pytest.mark.parametrize("chunk", ["dense", "groups"])
def test_at_iou_min_1_the_same_box_still_continues_its_track(chunk: str) -> None:
    """The gate is `IoU >= iou_min`: at iou_min 1 a box that stays exactly put (IoU exactly
    1) is the same person, in the dense problem and in the overlap groups alike (mutated to
    `>`, either gate makes a new track every frame and this fails)."""
    import fencekit_plugins.trackers.kalman as kalman

    saved = kalman.CHUNK
    kalman.CHUNK = saved if chunk == "dense" else 0
    try:
        t = tracker(iou_min=1.0)
        person = Detection(100.0, 100.0, 164.0, 228.0, 0.9)  # sides of powers of two: exact
        for i in range(5):
            out = t.track([person], Frame(PIXELS, i, 0.0), 0.03)
            assert out[0].track_id == 1, i
    finally:
        kalman.CHUNK = saved


def test_a_tracker_fed_the_same_box_10000_times_keeps_one_track_and_bounded_state() -> None:
    """Time not moving for 5,000 frames, then moving for 5,000: one ID, one track, one held
    state, a finite filter, and the box comes back unchanged every time."""
    t = tracker()
    person = Detection(5.0, 5.0, 50.0, 100.0, 0.9)
    for i in range(10_000):
        now = 0.0 if i < 5_000 else (i - 5_000) / 30
        out = t.track([person], Frame(PIXELS, i, now), 0.03)
        assert out[0] == Detection(5.0, 5.0, 50.0, 100.0, 0.9, track_id=1)
    assert list(t.tracks) == [1]
    kf = t.tracks[1].kf
    assert np.all(np.isfinite(kf.x)) and np.all(np.isfinite(kf.P))
    predicted = out[-1]
    assert predicted.origin == "predicted"
    assert predicted.x2 - predicted.x1 < 60  # a still person's sweep stays near the box


def test_a_week_long_run_of_people_coming_and_going_keeps_memory_bounded() -> None:
    """A week of scene time (frames a minute apart with bursts of 30 fps), people appearing,
    walking and leaving: tracks never exceed max_tracks, IDs keep growing (never reused), the
    shared motion cache holds one step."""
    rng = np.random.default_rng(13)
    t = tracker(max_tracks=16)
    now, seen_ids = 0.0, set()
    week = 7 * 24 * 3600.0
    i = 0
    while now < week:
        now += 60.0 if i % 50 else 3600.0
        for _ in range(10):  # a burst at 30 fps
            now += 1 / 30
            n = int(rng.integers(0, 30))
            xs = rng.uniform(0, W - 100, n)
            dets = [Detection(float(x), 100.0, float(x) + 100.0, 400.0, 0.9) for x in xs]
            out = t.track(dets, Frame(PIXELS, i, now), 0.03)
            check_tracks(out, dets)
            seen_ids |= {d.track_id for d in out if d.track_id is not None}
            assert len(t.tracks) <= 16
            i += 1
    assert len(seen_ids) > 16 and t._next_id > max(seen_ids)
    assert t._motion_cache is not None and len(t._motion_cache) == 3


@st.composite
def crowds(draw: Any) -> list[Detection]:
    """Up to 12 people on a small stage (so that boxes overlap in chains), two classes."""
    people = []
    for _ in range(draw(st.integers(1, 12))):
        x, y = draw(st.integers(0, 300)), draw(st.integers(0, 100))
        w, h = draw(st.integers(0, 80)), draw(st.integers(0, 120))
        people.append(Detection(x, y, x + w, y + h, 0.9, draw(st.sampled_from([0, 0, 2**63]))))
    return people


@FAST
@given(crowds(), crowds(), st.floats(0, 0.2))
def test_a_crowd_is_associated_as_well_in_groups_as_in_one_dense_problem(
    before: list[Detection], now: list[Detection], dt: float
) -> None:
    """The association of a crowd past CHUNK pairs (overlap groups solved one by one) finds
    the same total IoU as the dense tracks x detections problem: forced here by a CHUNK of
    0 pairs. iou_min is tiny so that every overlapping pair counts."""
    import fencekit_plugins.trackers.kalman as kalman

    totals = []
    for chunk in (kalman.CHUNK, 0):
        t = tracker(iou_min=1e-12)
        t.track(before, Frame(PIXELS, 0, 0.0), 0.03)
        for tr in t.tracks.values():
            t._predict_to(tr, dt)
        saved, kalman.CHUNK = kalman.CHUNK, chunk
        try:
            matches = t._associate(now)
        finally:
            kalman.CHUNK = saved
        boxes = {tid: kalman._box_of(tr.kf.x) for tid, tr in t.tracks.items()}
        total = sum(
            float(kalman._iou(np.array([boxes[tid]]), np.array([_xyxy(now[d])]))[0, 0])
            for d, tid in matches.items()
        )
        assert all(t.tracks[tid].last.class_id == now[d].class_id for d, tid in matches.items())
        assert len(set(matches.values())) == len(matches)  # one detection per track
        totals.append(total)
    assert totals[0] == pytest.approx(totals[1], abs=1e-9)


def _xyxy(d: Detection) -> tuple[float, float, float, float]:
    return d.x1, d.y1, d.x2, d.y2


def test_a_crowd_of_10000_against_256_tracks_takes_bounded_memory() -> None:
    """The detector contract's 10,000 people against the default 256 tracks: one frame's
    association allocates a few tens of MB, not a dense 256 x 10,000 problem and its
    temporaries (145 MB before the overlap groups)."""
    import tracemalloc

    rng = np.random.default_rng(13)

    def crowd() -> list[Detection]:
        xs, ys = rng.uniform(0, 3840, 10_000), rng.uniform(0, 2160, 10_000)
        return [
            Detection(float(x), float(y), float(x) + 20, float(y) + 40, 0.9)
            for x, y in zip(xs, ys, strict=True)
        ]

    t = tracker()
    t.track(crowd(), Frame(PIXELS, 0, 0.0), 0.03)
    people = crowd()
    tracemalloc.start()
    try:
        out = t.track(people, Frame(PIXELS, 1, 1 / 30), 0.03)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    check_tracks(out, people)
    assert len(t.tracks) <= 256
    assert peak < 60e6, f"{peak / 1e6:.0f} MB"


class TrackerMachine(RuleBasedStateMachine):
    """People appear, move, vanish; time stalls, jumps, stands still; the tracker keeps
    its promises after every frame (Checked)."""

    @initialize(options=TRACKER_OPTIONS)
    def start(self, options: dict[str, Any]) -> None:
        self.checked = Checked(options)
        self.people: list[Detection] = []

    @rule(person=boxes())
    def enters(self, person: Detection) -> None:
        self.people.append(person)

    @rule(data=st.data())
    def leaves(self, data: Any) -> None:
        if self.people:
            self.people.pop(data.draw(st.integers(0, len(self.people) - 1)))

    @rule(dx=st.sampled_from([0.0, 3.0, -40.0, 500.0, 1e300]))
    def everyone_moves(self, dx: float) -> None:
        moved = [replace(d, x1=d.x1 + dx, x2=d.x2 + dx) for d in self.people]
        self.people = [d for d in moved if math.isfinite(d.x1) and d.x1 <= d.x2]

    @rule(dt=STEP, miss=st.booleans())
    def frame(self, dt: float, miss: bool) -> None:
        self.checked.step(dt, [] if miss else list(self.people))

    @invariant()
    def memory_is_bounded(self) -> None:
        assert len(self.checked.t.tracks) <= self.checked.t.settings.max_tracks


TrackerMachine.TestCase.settings = settings(
    max_examples=30, stateful_step_count=20, deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)  # fmt: skip
test_the_tracker_keeps_its_promises_over_sequences = TrackerMachine.TestCase
