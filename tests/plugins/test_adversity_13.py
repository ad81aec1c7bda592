"""Issue #13's promises attacked from outside: the kalman tracker, the polygons and separation
zoners, `fencekit calibrate`, several cameras and speed scaling.

Each test states one guarantee as an invariant and feeds it generated adversity (hostile
config values, boxes and times at and past their edges, crowds, long runs), with the edges
as explicit examples. The real parts are used: settings through `parse_config` with the
real registry, runs through the real Pipeline, `fencekit calibrate` through its CLI.
The three core bugs it found (a plugin validator's crash, a drill on a camera's shared stage, the
replay clock after a frame without a time) are fixed; their tests are plain tests now.
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace
from typing import Any, ClassVar

import numpy as np
import pytest
from click.testing import CliRunner
from fencekit_plugins.trackers.kalman import KalmanSettings, KalmanTracker
from fencekit_plugins.zoners.polygons import PolygonsSettings, PolygonsZoner
from fencekit_plugins.zoners.separation import SeparationSettings, SeparationZoner
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from fencekit.config import ConfigError, parse_config
from fencekit.contracts import check_tracks, check_zone_hits
from fencekit.pipeline import Pipeline
from fencekit.types import Decision, Detection, Frame, Mode

W, H = 1280, 720
PIXELS = np.zeros((1, 1, 3), np.uint8)  # the tracker reads only the time of a frame
SOURCE = {"plugin": "scenario", "people": [], "duration": 1.0}
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

HOSTILE_NUMBERS: list[Any] = [
    True,
    False,
    None,
    "1",
    "",
    [],
    {},
    10**400,
    -(10**400),
    math.nan,
    math.inf,
    -math.inf,
    1e308,
    -1e308,
    5e-324,
    0,
    -0.0,
]
"""Values a YAML file can put where a number belongs (bool, null, a string, a list, a
mapping, a 400-digit integer, non-finite and extreme floats, the zeros)."""


@functools.cache
def real_registry() -> Any:
    """The installed plugins, as the `registry` fixture loads them (a function, so that
    hypothesis does not print the whole registry with every failing example)."""
    from fencekit.registry import load_registry

    return load_registry()


def config_lines(data: dict[str, Any]) -> list[str] | None:
    """The error lines parse_config gives for `data`, or None when it is accepted. Anything
    else it raises (a traceback instead of a line) fails the test."""
    try:
        parse_config(data, real_registry())
    except ConfigError as exc:
        return exc.errors
    return None


def assert_one_clear_line(lines: list[str] | None, path: str) -> None:
    assert lines is not None, f"{path}: accepted"
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"{path}:"), lines
    assert "\n" not in lines[0] and len(lines[0]) <= 400, lines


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
def tracker(**options: Any) -> KalmanTracker:
    return KalmanTracker(KalmanSettings.model_validate(options))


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


# ================================================================ separation and calibrate
FLOOR = [[-1.5, -1.0], [1.5, -1.0], [1.5, 2.0], [-1.5, 2.0]]
PIXELS_OF_FLOOR = [[368.0, 468.4], [912.0, 468.4], [818.5, 252.7], [461.5, 252.7]]
"""examples/separation.yaml's pairs: a camera 5 m behind, 3 m up, looking 30 degrees down."""


def separation(**over: Any) -> dict[str, Any]:
    out: dict[str, Any] = {
        "plugin": "separation",
        "calibration": {"pixels": PIXELS_OF_FLOOR, "floor_m": FLOOR},
        "robot": {"base_m": [0.0, 0.5], "reach_m": 0.9},
        "v_max_m_s": 1.0,
    }
    out.update(over)
    return out


SEPARATION_NUMBERS = [
    "v_max_m_s",
    "v_human_m_s",
    "reaction_time_s",
    "stopping_time_s",
    "stopping_distance_m",
    "intrusion_m",
    "position_uncertainty_m",
    "foot_error_px",
    "robot_uncertainty_m",
    "min_speed",
    "speed_step",
    "max_range_m",
    "edge_margin_px",
]


@FAST
@given(st.sampled_from(SEPARATION_NUMBERS), st.sampled_from(HOSTILE_NUMBERS))
@example("v_max_m_s", True)  # broke: accepted as 1.0 m/s
@example("min_speed", True)  # broke: accepted as 1.0
def test_a_separation_number_that_is_not_a_number_is_one_line_naming_it(
    key: str, value: Any
) -> None:
    """bool, null, strings, lists, mappings, 400-digit and non-finite numbers: one error line
    naming zoner.KEY (a number in range is the S_p tests' business)."""
    plain = isinstance(value, int | float) and not isinstance(value, bool)
    assume(not (plain and abs(value) <= 1.7e308))
    lines = config_lines({"source": SOURCE, "zoner": separation(**{key: value})})
    if key == "stopping_distance_m" and value is None:
        assert lines is None  # null: v_r T_s / 2
        return
    assert_one_clear_line(lines, f"zoner.{key}")


def scaled(points: list[list[float]], k: float) -> list[list[Any]]:
    return [[x * k, y * k] for x, y in points]


POINT_SETS = st.one_of(
    st.sampled_from([1e-300, 1e-9, 1e150, 1e200, 1e300, 1.7e308]).map(
        lambda k: ("pixels", scaled(PIXELS_OF_FLOOR, k))
    ),
    st.sampled_from([1e-300, 1e200, 1e300]).map(lambda k: ("floor_m", scaled(FLOOR, k))),
    st.lists(
        st.lists(st.sampled_from([0.0, 1.0, -1.0, 1e-12, 1e308, -1e308, 10**400, True]),
                 min_size=2, max_size=2),
        min_size=0, max_size=6,
    ).map(lambda pts: ("pixels", pts)),
    st.tuples(st.sampled_from(["pixels", "floor_m"]), st.sampled_from([
        [[0, 0], [1, 0], [2, 0.0000001], [0, 1]],  # three nearly collinear
        [[0, 0], [1, 0], [1, 0], [0, 1]],  # a duplicate point
        [[0, 0], [1, 1], [1, 0], [0, 1]],  # a bow tie
        [[0, 0], [1, 0], [1, 1]],  # three points
        [[0, 0], [1e-300, 0], [1e-300, 1e-300], [0, 1e-300]],  # a square too small to see
        [[1e308, 1e308], [-1e308, 1e308], [-1e308, -1e308], [1e308, -1e308]],
        [[True, False], [1, 0], [1, 1], [0, 1]],
        None, "0,0", [], [[0, 0, 0]] * 4,
    ])),
)  # fmt: skip


@pytest.mark.filterwarnings("error::RuntimeWarning")  # an overflow is a bug here too
def pulled_in(points: list[list[float]], eps: float) -> list[list[float]]:
    """Point 3 moved toward the line through points 2 and 4, leaving a fraction eps of its
    distance: eps 0 puts three points on a line, small eps nearly so."""
    (x2, y2), (x3, y3), (x4, y4) = points[1], points[2], points[3]
    dx, dy = x4 - x2, y4 - y2
    t = ((x3 - x2) * dx + (y3 - y2) * dy) / (dx * dx + dy * dy)
    fx, fy = x2 + t * dx, y2 + t * dy
    return [points[0], points[1], [fx + eps * (x3 - fx), fy + eps * (y3 - fy)], points[3]]


NEARLY_COLLINEAR = st.tuples(
    st.sampled_from(["pixels", "floor_m"]),
    st.one_of(st.sampled_from([0.0, 1e-12, 1e-6, 1e-3, 2e-3, 5e-3]), st.floats(0, 0.1)),
).map(lambda c: (c[0], pulled_in(PIXELS_OF_FLOOR if c[0] == "pixels" else FLOOR, c[1])))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(POINT_SETS | NEARLY_COLLINEAR)
@example(("pixels", scaled(PIXELS_OF_FLOOR, 1e200)))  # broke: OverflowError, a traceback
@example(("floor_m", scaled(FLOOR, 1e300)))
def test_a_calibration_that_cannot_be_trusted_is_one_line_or_a_sound_homography(
    case: tuple[str, Any],
) -> None:
    """Hostile calibration points (huge, tiny, bool, nearly collinear, duplicated, crossed,
    too few): `fencekit validate` gives one line per problem naming the YAML path, never a
    traceback; a set it accepts is well conditioned and maps every pixel back to its floor
    point."""
    key, points = case
    calibration = {"pixels": PIXELS_OF_FLOOR, "floor_m": FLOOR, key: points}
    lines = config_lines({"source": SOURCE, "zoner": separation(calibration=calibration)})
    if lines is None:
        z = SeparationZoner(_separation_settings(calibration))
        assert z.calibration.condition <= 1e3
        for (u, v), (x, y) in zip(calibration["pixels"], calibration["floor_m"], strict=True):
            fx, fy, w = z.map.to_floor(u, v)
            assert w > 0 and math.hypot(fx - x, fy - y) <= 1e-6 * max(1.0, abs(x), abs(y))
        return
    assert lines and all(line.startswith("zoner.calibration") for line in lines), lines
    assert all("\n" not in line and len(line) <= 400 for line in lines), lines


def _separation_settings(calibration: dict[str, Any], **over: Any) -> SeparationSettings:
    options = separation(calibration=calibration, **over)
    del options["plugin"]
    return SeparationSettings.model_validate(options)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.sampled_from(["1e200", "1e308", "nan", "inf", "-0", "1e-320", "x", "", "7" * 9999]),
        min_size=4,
        max_size=4,
    )
)
@example(["1e200", "1e200", "1e200", "1e200"])  # broke: a traceback, exit 1
@example(["7" * 9999, "1", "1", "1"])  # broke: a 10,000-character error line
def test_fencekit_calibrate_with_hostile_numbers_is_one_line_and_exit_2(
    scales: list[str],
) -> None:
    """`fencekit calibrate --pair` with numbers a hand can type: exit 2 and one `error:`
    line, or exit 0 and YAML, never a traceback."""
    from fencekit.cli import _add_commands, cli

    pairs = []
    for (u, v), (x, y), k in zip(PIXELS_OF_FLOOR, FLOOR, scales, strict=True):
        pairs += ["--pair", f"{_times(u, k)},{_times(v, k)},{x},{y}"]
    _add_commands()  # what `fencekit` does at start
    result = CliRunner().invoke(cli, ["calibrate", *pairs])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    if result.exit_code == 0:
        assert "homography:" in result.output
    else:
        assert result.exit_code == 2, result.output
        errors = [line for line in result.output.splitlines() if line.startswith("error:")]
        assert len(errors) >= 1 and "Traceback" not in result.output, result.output
        assert all(len(line) <= 420 for line in errors), result.output


def _times(value: float, k: str) -> str:
    """`value` times `k` written as text; `k` itself when it is no finite number (a word,
    nan, 9,999 digits)."""
    try:
        factor = float(k)
    except ValueError:
        return k
    return repr(value * factor) if math.isfinite(factor) else k


@pytest.mark.filterwarnings("error::RuntimeWarning")  # an overflow is a bug here too
@FAST
@given(st.sampled_from([1e-6, 1e-3, 1.0, 1e3, 1e100, 1e200, 1e300]), st.booleans())
@example(1e200, True)  # broke: OverflowError before the mirror test (and its area was nan)
def test_a_mirrored_calibration_is_refused_at_every_scale(k: float, pixels: bool) -> None:
    mirrored = [PIXELS_OF_FLOOR[i] for i in (1, 0, 3, 2)]
    calibration = {"pixels": mirrored, "floor_m": FLOOR}
    calibration["pixels" if pixels else "floor_m"] = scaled(mirrored if pixels else FLOOR, k)
    lines = config_lines({"source": SOURCE, "zoner": separation(calibration=calibration)})
    assert lines is not None and len(lines) == 1, lines
    assert lines[0].startswith("zoner.calibration"), lines


SEPARATION_OPTIONS = st.fixed_dictionaries(
    {},
    optional={
        "speed_step": st.sampled_from([0.0, 0.06, 0.5]),
        "min_speed": st.sampled_from([5e-324, 0.5, 1.0]),
        "reaction_time_s": st.sampled_from([0.0, 0.2, 10.0]),
        "stopping_time_s": st.sampled_from([0.0, 0.5]),
        "feet_cut_off": st.sampled_from(["stop", "bottom-edge"]),
        "foot_error_px": st.sampled_from([0.0, 5.0, 1000.0]),
        "max_range_m": st.sampled_from([1e-9, 20.0, 1000.0]),
        "edge_margin_px": st.sampled_from([0.0, 1.0, 100.0]),
    },
)
FRAME_SIZES = st.sampled_from([(1280, 720), (1, 1), (3840, 2160), (640, 360), (720, 1280)])
WIDE = st.one_of(
    st.floats(-3000, 5000, allow_nan=False),
    st.sampled_from([-1e308, 1e308, 0.0, 252.7, 468.4, 1e9]),
)


@st.composite
def any_boxes(draw: Any) -> Detection:
    x1, x2 = sorted((draw(WIDE), draw(WIDE)))
    y1, y2 = sorted((draw(WIDE), draw(WIDE)))
    origin = draw(st.sampled_from(["seen", "held", "predicted"]))
    return Detection(x1, y1, x2, y2, 0.9, track_id=1 if origin != "seen" else None, origin=origin)


@pytest.mark.filterwarnings("error::RuntimeWarning")  # an overflow is a bug here too
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    SEPARATION_OPTIONS,
    st.sampled_from([None, (1280, 720), (640, 360), (1, 1)]),
    FRAME_SIZES,
    st.lists(any_boxes(), max_size=6),
)
@example(  # broke: levels 0.5 and 0.0, a hit at speed 0 (a contract violation every frame)
    {"speed_step": 0.5, "min_speed": 5e-324}, None, (1280, 720), [Detection(0, 0, 0, 0, 0.9)]
)
@example({}, (1280, 720), (1280, 720), [Detection(600.0, 0.0, 700.0, 10.0, 0.9)])  # horizon
@example({}, (1280, 720), (1280, 721), [Detection(0.0, 0.0, 1.0, 1.0, 0.9)])  # aspect off
@example({"feet_cut_off": "bottom-edge"}, None, (1, 1), [Detection(-1e308, 0, 1e308, 1e308, 1)])
def test_every_person_gets_a_fail_safe_answer_whatever_the_box_or_the_frame(
    options: dict[str, Any],
    image_size: tuple[int, int] | None,
    size: tuple[int, int],
    people: list[Detection],
) -> None:
    """The separation zoner never raises for a box the contracts let through (and a tracker's
    held or predicted box far outside the frame): each person gets exactly one hit or none;
    a hit is STOP, or NORMAL with a speed in [lowest, 1); no hit only for a foot placed on
    the floor at least S_p(v_max) (+ its uncertainty) from the reach; a foot above the
    horizon, beyond max_range, cut off or in a frame of another aspect is STOP. layout()
    never raises and draws only finite polygons."""
    calibration: dict[str, Any] = {"pixels": PIXELS_OF_FLOOR, "floor_m": FLOOR}
    if image_size is not None:
        calibration["image_size"] = list(image_size)
    z = SeparationZoner(_separation_settings(calibration, **options))
    w, h = size
    hits = check_zone_hits(z.zones(people, w, h), people)
    by_person: dict[int, list[Any]] = {}
    for hit in hits:
        by_person.setdefault(id(hit.detection), []).append(hit)
    for person in people:
        mine = by_person.get(id(person), [])
        assert len(mine) <= 1
        where = z.place(person, w, h)
        if where.fault is not None:
            assert [(x.level, x.zone) for x in mine] == [(Mode.STOP, where.fault)]
            continue
        assert where.floor is not None and all(map(math.isfinite, where.floor))
        if not mine:
            assert where.distance_m - where.uncertainty_m >= z.full_m
        elif mine[0].level == Mode.NORMAL:
            assert z.lowest <= mine[0].speed < 1.0
        else:
            assert mine[0].level == Mode.STOP
    for name, zone in z.layout(w, h).items():
        polygon = zone["polygon"]  # type: ignore[index]
        assert len(polygon) >= 3 and all(math.isfinite(c) for p in polygon for c in p), name


def test_a_foot_exactly_on_the_horizon_and_just_below_it_is_stop() -> None:
    """w = 0 exactly (the horizon line through the calibration) and the pixel just below it
    (w tiny: the floor point near infinity) are both STOP, never a speed."""
    z = SeparationZoner(_separation_settings({"pixels": PIXELS_OF_FLOOR, "floor_m": FLOOR}))
    a, b, c = z.map.horizon()
    u = 640.0
    v = -(a * u + c) / b  # w(u, v) = 0
    for foot in (v, math.nextafter(v, math.inf), math.nextafter(v, -math.inf), v + 1e-9):
        person = Detection(u - 1, foot - 10, u + 1, foot, 0.9)
        hits = z.zones([person], W, H)
        assert [hit.level for hit in hits] == [Mode.STOP], (foot, hits)


HOSTILE_YAML = st.recursive(
    st.sampled_from([None, True, 0, -1, 10**400, 1.5, math.nan, math.inf, "", "x" * 10_000])
    | st.sampled_from(["pixels", "floor_m", "image_size", "calibration"]),
    lambda inner: (
        st.lists(inner, max_size=5)
        | st.dictionaries(
            st.sampled_from(["pixels", "floor_m", "image_size", "calibration", "homography", "ü"]),
            inner,
            max_size=4,
        )
    ),
    max_leaves=12,
)


def _dump(value: Any) -> str:
    import yaml

    return yaml.safe_dump(value, allow_unicode=True)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    HOSTILE_YAML,
    st.one_of(
        st.none(),
        st.sampled_from(["1280x720", "0x0", "-5x5", "1x2x3", "x", "", "١٢٨٠x٧٢٠", "9" * 5000]),
    ),
)
@example({}, "9" * 5000)  # broke: the error line echoed all 5000 characters
@example({"calibration": {"pixels": PIXELS_OF_FLOOR, "floor_m": FLOOR}}, "65537x1")
@example({"pixels": PIXELS_OF_FLOOR, "floor_m": scaled(FLOOR, 1e200)}, None)
def test_fencekit_calibrate_file_with_anything_in_it_is_yaml_out_or_one_line_and_exit_2(
    tmp_path_factory: Any, data: Any, image_size: str | None
) -> None:
    from fencekit.cli import _add_commands, cli

    path = tmp_path_factory.mktemp("cal") / "points.yaml"
    path.write_text(_dump(data), encoding="utf-8")
    args = ["calibrate", "--file", str(path)]
    if image_size is not None:
        args += ["--image-size", image_size]
    _add_commands()
    result = CliRunner().invoke(cli, args)
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        errors = [line for line in result.output.splitlines() if line.startswith("error:")]
        assert errors and all(len(line) <= 420 for line in errors), result.output


# ================================================================ polygons
SQUARE = [[0.25, 0.25], [0.75, 0.25], [0.75, 0.75], [0.25, 0.75]]


def polygons(zones: Any, **over: Any) -> dict[str, Any]:
    return {"plugin": "polygons", "zones": zones, **over}


HOSTILE_ZONES = st.one_of(
    st.sampled_from(HOSTILE_NUMBERS).map(lambda v: {"a": {"level": "stop", "polygon": v}}),
    st.sampled_from(HOSTILE_NUMBERS).map(
        lambda v: {"a": {"level": "stop", "polygon": [[v, 0.5], *SQUARE[1:]]}}
    ),
    st.sampled_from(HOSTILE_NUMBERS).map(
        lambda v: {"a": {"level": "stop", "polygon": SQUARE, "inertia": v}}
    ),
    st.sampled_from([*HOSTILE_NUMBERS, "STOP", "halt", "critical"]).map(
        lambda v: {"a": {"level": v, "polygon": SQUARE}}
    ),
    st.sampled_from(
        [1, None, True, 1.5, "", "x" * 10_000, "a\nb", "\x00", " ", "ü" * 65, ("a",)]
    ).map(lambda name: {name: {"level": "stop", "polygon": SQUARE}}),
    st.sampled_from(
        [
            [[0.1, 0.1], [0.2, 0.2], [0.3, 0.3]],  # collinear only: zero area
            [[0.1, 0.1], [0.5, 0.1], [0.5, 0.1], [0.5, 0.5]],  # a duplicate point
            [[0.1, 0.1], [0.5, 0.1], [0.3, 0.1], [0.3, 0.5]],  # folds back along an edge
            [[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]],  # a bow tie
            [[0.5, 0.5]] * 3,
            [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.0, 0.0]],  # closed by hand
            [[i / 300, 0.5 + 0.4 * (i % 2)] for i in range(257)],  # 257 points
        ]
    ).map(lambda poly: {"a": {"level": "stop", "polygon": poly}}),
    st.just({f"z{i}": {"level": "slow", "polygon": SQUARE} for i in range(65)}),
    st.just(  # 17 zones x 250 points: 4250 > 4096 in all
        {
            f"z{i}": {
                "level": "slow",
                "polygon": [
                    [0.5 + 0.4 * math.cos(k / 40), 0.5 + 0.4 * math.sin(k / 40)]
                    for k in range(250)
                ],
            }
            for i in range(17)
        }
    ),
)  # fmt: skip


@pytest.mark.filterwarnings("error::RuntimeWarning")  # an overflow is a bug here too
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    HOSTILE_ZONES,
    st.fixed_dictionaries(
        {},
        optional={
            "units": st.sampled_from(["relative", "pixels", "metres", None, True]),
            "anchor": st.sampled_from(["overlap", "feet", None, 1]),
            "frame": st.sampled_from(
                [None, {"width": 1280, "height": 720}, {"width": True, "height": 1},
                 {"width": 10**400, "height": 1}, {"width": 0, "height": 1}, [1280, 720]]
            ),
        },
    ),
)  # fmt: skip
def test_a_hostile_polygons_config_is_lines_naming_paths_never_a_traceback(
    zones: Any, over: dict[str, Any]
) -> None:
    """Every error names its YAML path (ZONES.md): whatever the zones, names, levels,
    inertia, units, anchor or frame, parse_config gives error lines under `zoner.`, each one
    line of bounded length, or accepts a config whose zoner then builds and runs."""
    lines = config_lines({"source": SOURCE, "zoner": polygons(zones, **over)})
    if lines is None:
        options = {k: v for k, v in polygons(zones, **over).items() if k != "plugin"}
        z = PolygonsZoner(PolygonsSettings.model_validate(options))
        frame = z.settings.frame
        w, h = (frame.width, frame.height) if frame else (W, H)
        z.zones([Detection(0.0, 0.0, float(w), float(h), 0.9)], w, h)
        return
    assert lines and all(line.startswith("zoner") for line in lines), lines
    assert all("\n" not in line and len(line) <= 400 for line in lines), lines


GRID = 64
"""Zone points and boxes on a 1/64 grid: every product in the geometry is exact, so an
answer can only change if the rule does."""


@st.composite
def grid_polygon(draw: Any) -> list[tuple[float, float]]:
    """A star-shaped polygon (so simple) on the grid: angles sorted around a centre."""
    n = draw(st.integers(3, 9))
    cx, cy = draw(st.integers(20, 44)), draw(st.integers(20, 44))
    angles = sorted(draw(st.lists(st.integers(0, 359), min_size=n, max_size=n, unique=True)))
    radii = draw(st.lists(st.integers(4, 19), min_size=n, max_size=n))
    points = []
    for a, r in zip(angles, radii, strict=True):
        x = cx + round(r * math.cos(math.radians(a)))
        y = cy + round(r * math.sin(math.radians(a)))
        points.append((x / GRID, y / GRID))
    from fencekit_plugins.zoners.polygons import polygon_problem

    assume(polygon_problem(np.asarray(points)) is None)
    return points


def grid_box(draw: Any) -> tuple[float, float, float, float]:
    c = st.integers(-8, GRID + 8)
    x1, x2 = sorted((draw(c), draw(c)))
    y1, y2 = sorted((draw(c), draw(c)))
    return x1 / GRID, y1 / GRID, x2 / GRID, y2 / GRID


def zoner_of(polys: list[list[tuple[float, float]]], anchor: str, **zone: Any) -> PolygonsZoner:
    zones = {f"z{i}": {"level": "stop", "polygon": p, **zone} for i, p in enumerate(polys)}
    return PolygonsZoner(PolygonsSettings.model_validate({"zones": zones, "anchor": anchor}))


def hit_set(z: PolygonsZoner, people: list[Detection], w: int, h: int) -> set[tuple[int, str]]:
    hits = check_zone_hits(z.zones(people, w, h), people)
    index = {id(d): i for i, d in enumerate(people)}
    return {(index[id(hit.detection)], hit.zone) for hit in hits}


ANCHORS = st.sampled_from(["overlap", "center", "bottom-center"])


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(grid_polygon(), min_size=1, max_size=3), ANCHORS, st.data())
def test_collinear_points_on_an_edge_and_the_frame_size_change_no_answer(
    polys: list[list[tuple[float, float]]], anchor: str, data: Any
) -> None:
    """Two metamorphic laws of a relative zone: a point added in the middle of an edge (a
    collinear run) changes no answer, and neither does the frame (1x1, 1280x720, 4K, a
    16384-wide strip), boxes scaled with it; people at vertices, on edges and on the frame's
    border included."""
    boxes_rel = [grid_box(data.draw) for _ in range(data.draw(st.integers(1, 8)))]
    corners = [p for poly in polys for p in poly][:4]  # a point exactly on a vertex
    boxes_rel += [(x, y, x, y) for x, y in corners]
    runs = [
        [q for i, p in enumerate(poly) for q in (p, _mid(p, poly[(i + 1) % len(poly)]))]
        for poly in polys
    ]
    plain, dense = zoner_of(polys, anchor), zoner_of(runs, anchor)
    answers = set()
    for w, h in [(1, 1), (1280, 720), (3840, 2160), (16384, 1)]:
        people = [Detection(x1 * w, y1 * h, x2 * w, y2 * h, 0.9) for x1, y1, x2, y2 in boxes_rel]
        a, b = hit_set(plain, people, w, h), hit_set(dense, people, w, h)
        assert a == b, (w, h, a ^ b)
        answers.add(frozenset(a))
    assert len(answers) == 1, answers


def _mid(p: tuple[float, float], q: tuple[float, float]) -> tuple[float, float]:
    return (p[0] + q[0]) / 2, (p[1] + q[1]) / 2


class InertiaMachine(RuleBasedStateMachine):
    """Tracked people walk in and out of two zones with inertia N (and an untracked one
    wanders), frames come with people missing; after every frame the inertia zoner's hits
    are a model's: geometrically in (the same zoner with inertia 0: entering is never
    delayed), or the track was in that zone, by any of its boxes, at most N frames ago
    (ZONES.md: held until outside for N consecutive frames, then released). Its state stays
    within the tracks inside in the last N + 1 frames."""

    ZONES: ClassVar[list[list[tuple[float, float]]]] = [
        [(0.25, 0.25), (0.5, 0.25), (0.5, 0.75), (0.25, 0.75)],
        [(0.5, 0.25), (0.75, 0.25), (0.75, 0.75), (0.5, 0.75)],
    ]

    @initialize(n=st.sampled_from([1, 2, 5, 300]), anchor=ANCHORS)
    def start(self, n: int, anchor: str) -> None:
        self.n = n
        self.held = zoner_of(self.ZONES, anchor, inertia=n)
        self.plain = zoner_of(self.ZONES, anchor)
        self.people: dict[int | None, Detection] = {}
        self.calls = 0
        self.last_in: dict[tuple[int, str], int] = {}

    @rule(track=st.sampled_from([1, 2, 3, None]), x=st.integers(0, 64), w=st.integers(0, 8))
    def moves(self, track: int | None, x: int, w: int) -> None:
        self.people[track] = Detection(
            x / GRID * W, 0.4 * H, (x + w) / GRID * W, 0.6 * H, 0.9, track_id=track
        )

    @rule(track=st.sampled_from([1, 2, 3, None]))
    def leaves(self, track: int | None) -> None:
        self.people.pop(track, None)

    @rule(predicted=st.booleans(), miss=st.sets(st.sampled_from([1, 2, 3])))
    def frame(self, predicted: bool, miss: set[int]) -> None:
        people = [d for t, d in self.people.items() if t not in miss]
        if predicted:  # a tracker's second box for the same track, further right
            people += [replace(d, x2=d.x2 + 40, origin="predicted") for d in people if d.track_id]
        self.calls += 1
        got = hit_set(self.held, people, W, H)
        geometric = hit_set(self.plain, people, W, H)
        assert geometric <= got, "inertia delayed entering a zone"
        expected = set(geometric)
        for i, d in enumerate(people):
            for zone in ("z0", "z1"):
                at = self.last_in.get((d.track_id, zone)) if d.track_id is not None else None
                if at is not None and self.calls - at <= self.n:
                    expected.add((i, zone))
        assert got == expected, (got ^ expected, self.calls)
        for i, zone in geometric:
            if people[i].track_id is not None:
                self.last_in[(people[i].track_id, zone)] = self.calls
        assert len(self.held.inside_at) <= 2 * 3  # (track, zone) pairs: 3 tracks, 2 zones
        assert all(self.calls - at <= self.n for at in self.held.inside_at.values())


InertiaMachine.TestCase.settings = settings(
    max_examples=40, stateful_step_count=30, deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)  # fmt: skip
test_inertia_only_delays_leaving_and_forgets_after_n_frames = InertiaMachine.TestCase


def test_ten_thousand_people_in_the_largest_config_get_the_answers_each_gets_alone() -> None:
    """64 zones x 64 points (the caps), 10,000 people (the detector contract's cap): the
    chunked pass gives every person the hits they get when judged alone."""
    rng = np.random.default_rng(13)
    zones = {}
    for i in range(64):
        cx, cy = (i % 8 + 0.5) / 8, (i // 8 + 0.5) / 8
        angle = np.sort(rng.uniform(0, 2 * np.pi, 64))
        radius = rng.uniform(0.02, 0.06, 64)
        poly = np.c_[cx + radius * np.cos(angle), cy + radius * np.sin(angle)].clip(0, 1)
        zones[f"z{i}"] = {"level": "slow" if i % 2 else "stop", "polygon": poly.tolist()}
    for anchor in ("overlap", "bottom-center"):
        z = PolygonsZoner(PolygonsSettings.model_validate({"zones": zones, "anchor": anchor}))
        x = rng.uniform(-50, W + 50, 10_000)
        y = rng.uniform(-50, H + 50, 10_000)
        people = [
            Detection(float(a), float(b), float(a) + 30, float(b) + 60, 0.9)
            for a, b in zip(x, y, strict=True)
        ]
        everyone = hit_set(z, people, W, H)
        for i in range(0, 10_000, 97):
            alone = {(i, zone) for _, zone in hit_set(z, [people[i]], W, H)}
            assert {hz for hz in everyone if hz[0] == i} == alone, i


# ================================================================ several cameras, the real run
def walker_path(data: Any, w: int, h: int) -> dict[str, Any]:
    t0 = data.draw(st.sampled_from([0.0, 0.3, 1.0]))
    x0, x1 = (data.draw(st.integers(-w // 4, w + w // 4)) for _ in range(2))
    y = data.draw(st.integers(h // 4, h))
    return {"size": [w / 8, h / 2], "path": [[t0, x0, y], [t0 + 1.5, x1, y]]}


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_two_cameras_of_other_sizes_the_strictest_camera_and_every_fault_decide(
    data: Any,
) -> None:
    """The real Pipeline with two cameras unlike each other (1280x720 with polygon zones;
    640x360 with the separation zoner calibrated at 1280x720, so rescaled), a kalman
    tracker each, faults injected on one camera: every frame with a fault is STOP, no
    frame's mode is below its strictest hit, no speed above its slowest hit's, and the run
    goes on after each fault. (Replays at different rates are refused: the test below.)"""
    people_a = [walker_path(data, 1280, 720) for _ in range(data.draw(st.integers(0, 2)))]
    people_b = [walker_path(data, 640, 360) for _ in range(data.draw(st.integers(0, 2)))]
    kind = data.draw(st.sampled_from(["raise", "nan", "inf", "wrong_type"]))
    at = data.draw(st.integers(0, 12))
    camera = data.draw(st.sampled_from(["door", "bench"]))
    config = {
        "cameras": {
            "door": {
                "source": {"plugin": "scenario", "people": people_a, "duration": 2.0, "fps": 7},
                "zoner": polygons(
                    {"cell": {"level": "stop", "polygon": SQUARE}}, anchor="bottom-center"
                ),
            },
            "bench": {
                "source": {
                    "plugin": "scenario",
                    "people": people_b,
                    "duration": 2.0,
                    "fps": 7,
                    "width": 640,
                    "height": 360,
                },
                "zoner": separation(
                    calibration={
                        "pixels": PIXELS_OF_FLOOR,
                        "floor_m": FLOOR,
                        "image_size": [1280, 720],
                    }
                ),
            },
        },
        "detector": {"plugin": "simulated", "seed": 0},
        "tracker": "kalman",
        "policy": {"plugin": "paper", "t_buffer_s": 0.0, "stop_release_s": 0.0},
        "optimizer": "closed-form",
        "robot": {"plugin": "sim"},
        "telemetry": {"summary": False},
        "runtime": {"capture_thread": False},
        "faults": {
            "inject": [
                {"stage": "detector", "kind": kind, "at_frame": at, "frames": 2, "camera": camera}
            ]
        },
    }
    results: list[Any] = []
    Pipeline(parse_config(config, real_registry()), on_frame=results.append).run()
    assert len(results) == 14  # the 7 fps camera's 2 s: the run ends with the first to end
    faulted = [r.frame.index for r in results if r.faults]
    assert faulted == [at, at + 1] if at + 1 < 14 else faulted == [at]
    for r in results:
        assert r.decision.mode == Mode.STOP or not r.faults
        for hit in r.hits:
            assert r.decision.mode >= hit.level, (r.frame.index, hit)
            assert hit.zone.startswith(("door:", "bench:"))
        if r.decision.mode != Mode.STOP:  # a STOP moves nothing: its speed is moot
            assert r.decision.speed <= min((hit.speed for hit in r.hits), default=1.0)
        if r.faults:
            assert all(f.startswith(f"camera {camera}: ") for f in r.faults), r.faults


def test_two_replays_at_different_rates_are_refused_at_start_in_one_line() -> None:
    from fencekit.errors import FencekitError

    source = {"plugin": "scenario", "people": [], "duration": 1.0}
    config = {
        "cameras": {
            "door": {"source": {**source, "fps": 30}},
            "bench": {"source": {**source, "fps": 29.97, "width": 64, "height": 48}},
        },
        "detector": {"plugin": "simulated", "seed": 0},
        "robot": {"plugin": "sim"},
        "telemetry": {"summary": False},
    }
    with pytest.raises(FencekitError) as err:
        Pipeline(parse_config(config, real_registry())).run()
    assert "\n" not in str(err.value) and "door 30 fps" in str(err.value), err.value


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


# ================================================================ core bugs for the lead
@pytest.mark.parametrize("error", [OverflowError, TypeError, ZeroDivisionError, KeyError])
def test_a_plugin_settings_validator_that_crashes_is_one_line_naming_the_section(
    error: type[Exception],
) -> None:
    """A bad config gives one clear line naming its YAML path, whichever plugin's settings
    model checks it: a third-party validator that raises something other than ValueError is
    still a line under its section, not a traceback from `fencekit validate`."""
    import copy
    import dataclasses

    from pydantic import field_validator

    from fencekit.registry import PluginSettings

    class Touchy(PluginSettings):
        limit: float = 1.0

        @field_validator("limit")
        @classmethod
        def _check(cls, value: float) -> float:
            raise error("the plugin's own arithmetic failed")

    real = real_registry()
    registry = copy.copy(real)
    registry.plugins = {kind: dict(p) for kind, p in real.plugins.items()}
    info = dataclasses.replace(
        real.get("zoners", "whole-frame"), name="touchy", settings_model=Touchy
    )
    registry.plugins["zoners"]["touchy"] = info
    data = {"source": SOURCE, "zoner": {"plugin": "touchy", "limit": 2}}
    try:
        parse_config(data, registry)
    except ConfigError as exc:
        assert_one_clear_line(exc.errors, "zoner")
    else:
        raise AssertionError("accepted")


@pytest.mark.parametrize(
    "stage, kind, at, camera",
    [
        ("robot", "disconnect", 3, None),
        ("optimizer", "raise", 0, None),
        ("detector", "raise", 3, "door"),
        ("robot", "disconnect", 3, "door"),
        ("optimizer", "raise", 0, "door"),
    ],
)
def test_a_fault_injected_on_a_camera_happens_or_the_config_says_why_not(
    tmp_path: Any, stage: str, kind: str, at: int, camera: str | None
) -> None:
    """A drill must happen: `faults.inject: [{stage, kind, camera}]` either faults its frame
    or is refused when the config is read, in one line naming its path."""
    person = {"size": [100, 300], "path": [[0, 640, 400], [2, 640, 400]]}
    source = {"plugin": "scenario", "people": [person], "duration": 1.0}
    data = {
        "cameras": {"door": {"source": source}, "bench": {"source": source}},
        "detector": {"plugin": "simulated", "seed": 0},
        "zoner": {"plugin": "whole-frame", "level": "slow"},
        "robot": {"plugin": "sim"},
        "telemetry": {"summary": False, "events": str(tmp_path / "events.jsonl")},
        "runtime": {"capture_thread": False},
        "faults": {"inject": [{"stage": stage, "kind": kind, "at_frame": at, "camera": camera}]},
    }
    lines = config_lines(data)
    if lines is not None:
        assert_one_clear_line(lines, "faults.inject.0.camera")
        return
    results: list[Any] = []
    Pipeline(parse_config(data, real_registry()), on_frame=results.append).run()
    assert results[at].faults, f"the {stage} drill on camera {camera} never happened"


# ================================================================ configs as YAML text
CAMERA_KEYS = st.sampled_from(
    ["door", "ü", "x" * 10_000, "1", "1.5", "null", "true", "[a]", "'a b'", "''", "'a:b'",
     "'\\t'", "\"\\u202e\"", "!!binary aGk=", "? [1, 2]", "&a door", "*a"]
)  # fmt: skip


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(CAMERA_KEYS, min_size=1, max_size=3))
@example(["door", "door"])  # a duplicated camera
@example(["? [1, 2]", "door"])  # a key that is a list
def test_a_hostile_camera_name_in_yaml_is_one_line_per_problem_naming_it(
    tmp_path_factory: Any, keys: list[str]
) -> None:
    """A camera name that is unicode, 10,000 characters, a number, null, a bool, a list, an
    alias or duplicated, written in YAML: `load_config` gives bounded error lines, each a
    path under cameras (or the reader's own line for a duplicate or a non-scalar key), or
    accepts a config whose every camera name is plain."""
    from fencekit.config import load_config

    source = "{source: {plugin: scenario, people: [], duration: 1.0}}"
    lines = ["cameras:"]
    for key in keys:
        sep = "\n  : " if key.startswith("?") else ": "
        lines.append(f"  {key}{sep}{source}")
    path = tmp_path_factory.mktemp("yaml") / "config.yaml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    try:
        config = load_config(path, real_registry())
    except ConfigError as exc:
        assert exc.errors and all("\n" not in e and len(e) <= 400 for e in exc.errors), exc
        return
    assert all(name.isascii() and 1 <= len(name) <= 32 for name in config.cameras), config.cameras


# ================================================================ speed scaling, end of the chain
SPEEDS = st.sampled_from(
    [1.0, math.nextafter(1.0, 0.0), 0.95, 0.9499999999999999, 0.5, 0.06, 1e-9, 5e-324]
)
LEVELS = st.sampled_from([Mode.NORMAL, Mode.NORMAL, Mode.SLOW, Mode.STOP])


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(
            st.sampled_from([0.0, 1 / 30, 0.5, 3.0, 1e6]),
            st.lists(st.tuples(LEVELS, SPEEDS), max_size=3),
            st.booleans(),
        ),
        min_size=1,
        max_size=25,
    ),
    st.sampled_from(["per_move", "per_frame"]),
    st.sampled_from([0.0, 1.0, 3.0]),
)
def test_speed_limits_apply_at_once_and_every_command_stays_in_its_bounds(
    frames: list[tuple[float, list[tuple[Mode, float]], bool]],
    update: str,
    t_buffer: float,
) -> None:
    """The paper policy and the controller under hostile speed limits (5e-324, one float
    below 1, exactly one SPEED_STEP below the last): the mode is at least the strictest
    hit's on the same frame (escalation is never delayed), a move's speed is at most the
    slowest hit's, a speed that falls by more than SPEED_STEP re-issues the move on that
    frame, and every command's duration is finite and within [d_min, d_max] (None for STOP).
    """
    from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights
    from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings

    from fencekit.config import MotionConfig
    from fencekit.contracts import check_decision
    from fencekit.controller import SPEED_STEP, MotionController
    from fencekit.types import RobotState, ZoneHit

    motion = MotionConfig(d_prev_update=update)
    policy = PaperPolicy(PaperPolicySettings(t_buffer_s=t_buffer, stop_release_s=0.0))
    controller = MotionController(ClosedFormSolver(QPWeights()), motion)
    now, solved = 0.0, 1.0
    person = Detection(0.0, 0.0, 1.0, 1.0, 0.9)
    for i, (dt, limits, awaiting) in enumerate(frames):
        now += dt
        hits = [ZoneHit(person, f"z{k}", level, speed) for k, (level, speed) in enumerate(limits)]
        decision = check_decision(policy.decide(hits, now, None))
        assert decision.mode >= max((h.level for h in hits), default=Mode.NORMAL)
        if decision.mode != Mode.STOP:
            assert decision.speed <= min((h.speed for h in hits), default=1.0)
        last = controller.last
        command = controller.step(decision, RobotState(t=now, awaiting_move=awaiting), i, now)
        if command is None:
            assert decision.mode != Mode.STOP or (last is not None and last.mode == Mode.STOP)
            continue
        if command.mode == Mode.STOP:
            assert command.duration is None
            continue
        assert command.duration is not None and math.isfinite(command.duration)
        assert motion.d_min <= command.duration <= motion.d_max
        solved = controller._speed
        assert solved == decision.speed
    # a fall by more than SPEED_STEP while moving in one mode is re-issued at once
    moving = controller.last is not None and controller.last.mode != Mode.STOP
    if moving:
        assert controller.last is not None
        mode = controller.last.mode
        low = Decision(mode, "lower", max(solved - SPEED_STEP - 1e-9, 5e-324))
        if low.speed < solved - SPEED_STEP:
            state = RobotState(t=now, awaiting_move=False)
            assert controller.step(low, state, len(frames), now) is not None


def test_the_replay_clock_never_goes_back_after_a_frame_without_a_time() -> None:
    """[NaN, -1.0, -0.9]: the NaN frame is a fault (STOP); the next frames are judged on
    their own (a person in a SLOW zone, stop_release_s 0: SLOW), not held in STOP because
    the fault was stamped at a made-up 0.0."""
    results, _ = run_times([math.nan, -1.0, -0.9])
    assert results[0].faults and results[0].decision.mode == Mode.STOP
    assert [r.decision.mode for r in results[1:]] == [Mode.SLOW, Mode.SLOW], [
        r.decision.reason for r in results
    ]


@pytest.mark.parametrize("margin", [0.0, 1.0, 2.5])
def test_feet_exactly_at_the_cut_off_line_are_stop_and_just_above_it_are_placed(
    margin: float,
) -> None:
    """`feet_cut_off: stop`: a box whose bottom is at height - edge_margin_px exactly (or
    below) hides the feet: STOP; one float above it is placed on the floor like anyone
    (guards `det.y2 >= height - edge_margin_px`; mutated to `>`, the first assert fails)."""
    z = SeparationZoner(
        _separation_settings({"pixels": PIXELS_OF_FLOOR, "floor_m": FLOOR}, edge_margin_px=margin)
    )
    line = H - margin
    at = Detection(600.0, line - 100, 680.0, line, 0.9)
    assert z.place(at, W, H).fault == z.cut_zone
    above = replace(at, y2=math.nextafter(line, 0.0))
    assert z.place(above, W, H).fault is None
