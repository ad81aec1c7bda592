"""The built-in tracker `kalman`: its contract, its holds, its predictions, through the pipeline.

Properties (hypothesis) over boxes, time steps and misses, with the edges as explicit
examples; a stateful machine over people appearing, moving, being missed, jumping, leaving
and time stepping; the conformance kit's `check_tracker` on the built-in and on broken
trackers; and the real Pipeline on scenarios (a fast walker is stopped earlier; a person who
vanishes in the critical band keeps the arm stopped for max_age_s).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from conftest import modules_loaded_by, top_level
from fencekit_plugins.trackers.kalman import KalmanSettings, KalmanTracker
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from fencekit.config import ConfigError, parse_config
from fencekit.contracts import check_tracks
from fencekit.pipeline import FrameResult, Pipeline
from fencekit.testing import TrackerRules, TrackStep, check_tracker, plugin_factory, track_scripts
from fencekit.types import Detection, Frame, Mode

W, H = 1280, 720
PIXELS = np.zeros((H, W, 3), np.uint8)
FPS = 30.0
MAX_AGE = 1.0
EDGE_BOX = Detection(1200.0, 0.0, 1280.0, 720.0, 1.0)
POINT = Detection(640.0, 360.0, 640.0, 360.0, 0.5)


def tracker(**options: Any) -> KalmanTracker:
    return KalmanTracker(KalmanSettings.model_validate(options))


def frame(t: float, index: int = 0) -> Frame:
    return Frame(PIXELS, index, t)


def box(cx: float, cy: float, w: float = 100.0, h: float = 250.0, score: float = 0.9) -> Detection:
    return Detection(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2, score)


def by_origin(out: Sequence[Detection], origin: str) -> list[Detection]:
    return [d for d in out if d.origin == origin]


def contains(outer: Detection, inner: Detection) -> bool:
    return (
        outer.x1 <= inner.x1
        and outer.y1 <= inner.y1
        and outer.x2 >= inner.x2
        and outer.y2 >= inner.y2
    )


class Tracked:
    """Drive one tracker and check every answer against the contract and the hold rule."""

    def __init__(self, t: KalmanTracker):
        self.t = t
        self.last_seen: dict[int, float] = {}
        self.ids_ever: set[int] = set()

    def __call__(self, dets: list[Detection], now: float, latency: float = 0.03) -> list[Detection]:
        out = self.t.track(list(dets), frame(now), latency)
        check_tracks(out, dets)
        seen = [d.track_id for d in by_origin(out, "seen")]
        assert None not in seen or len(self.t.tracks) >= self.t.settings.max_tracks
        ids = [i for i in seen if i is not None]
        assert len(ids) == len(set(ids)), "two boxes of one frame share a track"
        new = set(ids) - self.ids_ever
        assert all(i > max(self.ids_ever, default=0) for i in new), "a new track reused an ID"
        self.ids_ever |= new
        extras = out[len(dets) :]
        origins = [d.origin for d in extras]
        assert origins == sorted(origins, key=["held", "predicted"].index), origins
        for d in extras:
            assert all(math.isfinite(v) for v in (d.x1, d.y1, d.x2, d.y2))
            assert d.x1 <= d.x2 and d.y1 <= d.y2 and d.track_id is not None
        for d in by_origin(out, "held"):
            assert d.track_id not in ids
            age = now - self.last_seen[d.track_id]
            assert age <= self.t.settings.max_age_s, f"held {age} s after last seen"
        mine = {d.track_id: d for d in out if d.origin in ("seen", "held")}
        for d in by_origin(out, "predicted"):
            assert contains(d, mine[d.track_id]), "the swept box must contain the box now"
            assert d.score == mine[d.track_id].score
        self.last_seen.update((i, now) for i in ids)
        assert len(self.t.tracks) <= self.t.settings.max_tracks
        return out


# ---------------------------------------------------------------------------- invariants
def steps(*items: tuple[float, Sequence[Detection]]) -> list[TrackStep]:
    return [TrackStep(dt, tuple(dets), 0.03, "moved") for dt, dets in items]


SIZES = st.sampled_from([(W, H), (1, 1), (3840, 2160), (640, 1)])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(SIZES.flatmap(lambda size: track_scripts(*size, gaps=[MAX_AGE])), st.booleans())
@example(steps((0.0, [POINT]), (1 / 30, [POINT]), (MAX_AGE, []), (1e-9, [])), True)  # zero size
@example(steps((0.0, [EDGE_BOX]), (0.5, [EDGE_BOX]), (MAX_AGE, []), (0.0, [POINT])), True)
@example(steps((0.0, [box(640, 360)]), (MAX_AGE, [box(641, 360)]), (MAX_AGE, [])), False)
@example(steps((0.0, []), (0.0, []), (0.0, [box(0, 0, 0, 0)])), True)  # nobody, a point at 0
def test_every_answer_keeps_the_contract_and_no_hold_outlives_max_age(
    script: list[TrackStep], predict: bool
) -> None:
    run = Tracked(tracker(max_age_s=MAX_AGE, predict=predict))
    now = 5.0
    for step in script:
        now += step.dt
        out = run(list(step.detections), now, step.latency_s)
        if not predict:
            assert not by_origin(out, "predicted")


def test_a_lost_person_is_held_up_to_and_at_max_age_and_not_a_moment_longer() -> None:
    """Exact binary times: the held box exists at exactly max_age after the last sighting
    (the `>` in _expire: flipping it to `>=` fails here), and is gone just after."""
    for cut in (math.nextafter(MAX_AGE, math.inf), MAX_AGE + 1 / 30):
        t = tracker(max_age_s=MAX_AGE)
        person = box(640, 360)
        t.track([person], frame(0.0), 0.0)
        t.track([person], frame(0.5), 0.0)
        (held,) = by_origin(t.track([], frame(0.5 + MAX_AGE), 0.0), "held")
        assert (held.x1, held.y1, held.x2, held.y2, held.score) == (
            person.x1,
            person.y1,
            person.x2,
            person.y2,
            person.score,
        )
        after = t.track([], frame(0.5 + cut), 0.0)
        assert after == [] and t.tracks == {}


def test_a_held_box_is_the_last_seen_box_unmoved_and_keeps_its_id() -> None:
    t = tracker()
    walk = [box(300 + 10 * k, 360) for k in range(5)]
    ids = {t.track([b], frame(k / FPS), 0.0)[0].track_id for k, b in enumerate(walk)}
    assert ids == {1}
    out = t.track([], frame(5 / FPS), 0.0)
    held = by_origin(out, "held")
    assert held == [replace(walk[-1], track_id=1, origin="held")]
    (ahead,) = by_origin(out, "predicted")  # the path since then, and ahead, is swept too
    assert ahead.x1 == walk[-1].x1 and ahead.x2 > walk[-1].x2 + 300 * 0.3 * 0.9


@settings(max_examples=60, deadline=None)
@given(
    vx=st.floats(-1200, 1200),
    vy=st.floats(-300, 300),
    misses=st.lists(st.booleans(), min_size=40, max_size=40),
    drops=st.lists(st.sampled_from([1, 1, 1, 2]), min_size=40, max_size=40),
)
@example(vx=1200.0, vy=300.0, misses=[False, True] * 20, drops=[2] * 40)
@example(vx=0.0, vy=0.0, misses=[False] * 40, drops=[1] * 40)
def test_a_smoothly_moving_person_keeps_one_id_through_single_misses_and_dropped_frames(
    vx: float, vy: float, misses: list[bool], drops: list[int]
) -> None:
    single = [False, False]  # a track needs two sightings; then never two misses in a row
    for m in misses[2:]:
        single.append(m and not single[-1])
    run = Tracked(tracker())
    now, x, y = 0.0, 300.0, 360.0
    ids = set()
    for missed, frames in zip(single, drops, strict=True):
        dt = frames / FPS
        now, x, y = now + dt, x + vx * dt, y + vy * dt
        out = run([] if missed else [box(x, y)], now)
        ids |= {d.track_id for d in out}
    assert ids == {1}


@settings(max_examples=80, deadline=None)
@given(
    vx=st.floats(-2000, 2000),
    vy=st.floats(-800, 800),
    latency=st.sampled_from([0.0, 0.045]) | st.floats(0, 0.2),
    stopping=st.sampled_from([0.0, 0.3]) | st.floats(0, 1),
)
@example(vx=600.0, vy=0.0, latency=0.04, stopping=0.3)
@example(vx=0.0, vy=0.0, latency=0.0, stopping=0.3)
def test_the_predicted_box_sweeps_from_the_box_now_by_v_times_the_horizon(
    vx: float, vy: float, latency: float, stopping: float
) -> None:
    t = tracker(stopping_time_s=stopping)
    horizon = latency + stopping
    out: list[Detection] = []
    for k in range(20):
        now = k / FPS
        person = box(640 + vx * now, 360 + vy * now)
        out = t.track([person], frame(now), latency)
    (ahead,) = by_origin(out, "predicted")
    assert contains(ahead, person)
    tolerance = 0.05 * math.hypot(vx, vy) * horizon + 2.0
    reach = {  # how far each side of the swept box lies beyond the box now
        "right": (ahead.x2 - person.x2, max(vx, 0.0)),
        "left": (person.x1 - ahead.x1, max(-vx, 0.0)),
        "down": (ahead.y2 - person.y2, max(vy, 0.0)),
        "up": (person.y1 - ahead.y1, max(-vy, 0.0)),
    }
    for side, (got, speed) in reach.items():
        assert got == pytest.approx(speed * horizon, abs=tolerance), side


def test_a_fixed_horizon_ignores_the_latency_and_predict_false_predicts_nothing() -> None:
    for options, latency, expected in (
        ({"horizon_s": 0.5}, 0.2, 0.5),
        ({}, 0.2, 0.5),  # auto: 0.2 + stopping_time_s 0.3
        ({"stopping_time_s": 0.0}, 0.1, 0.1),
    ):
        t = tracker(**options)
        for k in range(10):
            out = t.track([box(100 + 10 * k, 360)], frame(k * 0.1), latency)
        (ahead,) = by_origin(out, "predicted")
        assert ahead.x2 - out[0].x2 == pytest.approx(100 * expected, rel=0.05)
    t = tracker(predict=False)
    for k in range(10):
        out = t.track([box(100 + 10 * k, 360)], frame(k * 0.1), 0.1)
    assert [d.origin for d in out] == ["seen"]


def test_a_glitch_cannot_throw_a_box_far_the_speed_is_capped() -> None:
    t = tracker(max_speed_px_s=100.0, stopping_time_s=1.0)
    for k in range(10):  # 3000 px/s, but a box-width step per frame so IoU still matches
        out = t.track([box(100 + 100 * k, 360, w=400)], frame(k / FPS), 0.0)
    (ahead,) = by_origin(out, "predicted")
    assert ahead.x2 - out[0].x2 == pytest.approx(100.0, abs=1.0)


def test_only_a_track_with_two_observations_is_predicted() -> None:
    t = tracker()
    first = t.track([box(640, 360)], frame(0.0), 0.0)
    assert [d.origin for d in first] == ["seen"]
    missed = t.track([], frame(0.1), 0.0)
    assert [d.origin for d in missed] == ["held"]
    again = t.track([box(650, 360)], frame(0.2), 0.0)
    assert [d.origin for d in again] == ["seen", "predicted"]


def test_a_jump_is_a_new_person_and_the_old_one_is_held() -> None:
    t = tracker()
    for k in range(3):
        t.track([box(200 + k, 360)], frame(k / FPS), 0.0)
    out = t.track([box(1100, 360)], frame(3 / FPS), 0.0)
    assert out[0].track_id == 2
    assert [(d.origin, d.track_id) for d in out[1:]] == [("held", 1), ("predicted", 1)]


def test_people_of_another_class_are_never_merged() -> None:
    t = tracker()
    person, chair = box(640, 360), replace(box(640, 360), class_id=56, label="chair")
    t.track([person], frame(0.0), 0.0)
    out = t.track([chair], frame(1 / FPS), 0.0)
    assert out[0].track_id == 2 and by_origin(out, "held")[0].track_id == 1


@pytest.mark.parametrize(
    "t_capture", [math.nan, math.inf, -math.inf, 0.999], ids=["nan", "inf", "-inf", "backwards"]
)
def test_time_going_backwards_or_not_finite_raises_and_leaves_the_tracker_usable(
    t_capture: float,
) -> None:
    t = tracker()
    t.track([box(640, 360)], frame(1.0), 0.0)
    with pytest.raises(ValueError, match="time"):
        t.track([box(640, 360)], frame(t_capture), 0.0)
    again = t.track([box(641, 360)], frame(1.0), 0.0)  # the same instant is fine
    assert again[0].track_id == 1 and t.tracks[1].observations == 2


@pytest.mark.parametrize("latency", [math.nan, math.inf, -0.1])
def test_a_latency_that_is_not_a_finite_duration_raises(latency: float) -> None:
    with pytest.raises(ValueError, match="latency_s"):
        tracker().track([], frame(0.0), latency)


def test_memory_is_bounded_the_oldest_held_track_goes_first() -> None:
    t = tracker(max_tracks=2)
    a, b, c = box(100, 360), box(600, 360), box(1100, 360)
    t.track([a], frame(0.0), 0.0)
    t.track([b], frame(0.1), 0.0)  # a is held
    out = t.track([c], frame(0.2), 0.0)  # a (oldest held) makes room for c
    assert sorted(t.tracks) == [2, 3]
    assert [(d.origin, d.track_id) for d in out] == [("seen", 3), ("held", 2)]
    crowd = [box(100 + 250 * k, 360) for k in range(5)]  # more people in view than tracks
    out = t.track(crowd, frame(0.3), 0.0)
    check_tracks(out, crowd)
    assert len(t.tracks) == 2 and sum(d.track_id is None for d in out) == 3


def test_crowds_coming_and_going_keep_memory_bounded() -> None:
    """Random crowds of 0-11 people at random places, frame after frame: never more than
    max_tracks filters, thousands of tracks made and evicted, no exception."""
    t = tracker(max_tracks=8, max_age_s=0.5)
    rng = np.random.default_rng(0)
    untracked = 0
    for k in range(1000):
        people = [box(float(x), 360.0) for x in rng.uniform(0, W, rng.integers(0, 12))]
        out = t.track(people, frame(k / FPS), 0.05)
        untracked += sum(d.track_id is None for d in out)
        assert len(t.tracks) <= 8
    assert t._next_id > 1000 and untracked > 0


def test_settings_errors_name_the_key(registry: Any) -> None:
    base = {"source": {"plugin": "scenario", "people": [walker(1.0, 2.0, 0, 640)]}}
    bad = {
        "max_age_s": (0, "tracker.max_age_s: must be > 0"),
        "iou_min": (1.5, "tracker.iou_min: must be <= 1"),
        "horizon_s": (-1, "tracker.horizon_s: must be 'auto' or a finite number"),
        "max_speed_px_s": (math.inf, "tracker.max_speed_px_s: must be a finite number"),
        "max_tracks": (0, "tracker.max_tracks: must be >= 1"),
        "min_observations": (1, "tracker.min_observations: must be >= 2"),
        "measurment_noise_px": (1, "tracker.measurment_noise_px"),
    }
    for key, (value, message) in bad.items():
        with pytest.raises(ConfigError) as info:
            parse_config({**base, "tracker": {"plugin": "kalman", key: value}}, registry)
        assert any(e.startswith(message) for e in info.value.errors), info.value.errors
    config = parse_config({**base, "tracker": {"plugin": "kalman", "horizon_s": 0.4}}, registry)
    assert config.stages["tracker"].as_dict()["horizon_s"] == 0.4


def test_importing_the_plugin_loads_no_filterpy_or_scipy() -> None:
    """fencekit imports every plugin module at start-up; the filter waits for the factory."""
    loaded = top_level(modules_loaded_by("import fencekit_plugins.trackers.kalman"))
    assert loaded & {"filterpy", "scipy"} == set()


# ------------------------------------------------------------------------ a stateful machine
class People(RuleBasedStateMachine):
    """People appear, walk, are missed, jump, leave; time steps (frames, drops, long gaps,
    exactly max_age); every answer is checked (Tracked) and time going back must raise."""

    def __init__(self) -> None:
        super().__init__()
        self.run = Tracked(tracker(max_age_s=0.5, max_tracks=4, stopping_time_s=0.3))
        self.now = 0.0
        self.people: list[list[float]] = []  # [cx, cy, vx, vy]
        self.missed: set[int] = set()

    @initialize(t0=st.sampled_from([0.0, 1e6]))
    def start(self, t0: float) -> None:
        self.now = t0

    @rule(
        cx=st.floats(0, W),
        cy=st.floats(0, H),
        vx=st.floats(-1500, 1500),
        vy=st.floats(-500, 500),
    )
    def person_enters(self, cx: float, cy: float, vx: float, vy: float) -> None:
        if len(self.people) < 6:
            self.people.append([cx, cy, vx, vy])

    @precondition(lambda self: bool(self.people))
    @rule(data=st.data())
    def person_leaves(self, data: st.DataObject) -> None:
        self.people.pop(data.draw(st.integers(0, len(self.people) - 1)))

    @precondition(lambda self: bool(self.people))
    @rule(data=st.data(), cx=st.floats(0, W), cy=st.floats(0, H))
    def person_jumps(self, data: st.DataObject, cx: float, cy: float) -> None:
        i = data.draw(st.integers(0, len(self.people) - 1))
        self.people[i][:2] = [cx, cy]

    @rule(dt=st.sampled_from([0.0, 1 / FPS, 2 / FPS, 0.5, 0.5 + 1e-9]) | st.floats(0, 1.5))
    def time_steps(self, dt: float) -> None:
        self.now += dt
        for p in self.people:
            p[0] += p[2] * dt
            p[1] += p[3] * dt

    @rule(miss=st.lists(st.booleans(), max_size=6))
    def frame(self, miss: list[bool]) -> None:
        shown = [
            box(p[0], p[1]) for i, p in enumerate(self.people) if not (i < len(miss) and miss[i])
        ]
        self.run(shown, self.now)

    @rule(back=st.floats(1e-6, 10))
    def time_goes_backwards(self, back: float) -> None:
        if self.run.t._t is None or self.run.t._t - back == self.run.t._t:
            return
        with pytest.raises(ValueError, match="backwards"):
            self.run.t.track([], frame(self.run.t._t - back), 0.0)

    @invariant()
    def memory_is_bounded(self) -> None:
        assert len(self.run.t.tracks) <= 4


People.TestCase.settings = settings(max_examples=60, stateful_step_count=40, deadline=None)
test_people_come_and_go = People.TestCase


# --------------------------------------------------------------------- the conformance kit
@pytest.mark.parametrize(
    "options",
    [{}, {"predict": False}, {"max_age_s": 0.2, "horizon_s": 2.0}, {"max_tracks": 1}],
    ids=["defaults", "no-prediction", "short-hold-long-horizon", "one-track"],
)
def test_kalman_keeps_the_tracker_rules(options: dict[str, Any]) -> None:
    check_tracker(
        plugin_factory("tracker", "kalman", options), max_age_s=options.get("max_age_s", 1.0)
    )


class _Passing:
    """Every detection, no extras: the least a tracker may do."""

    def track(self, detections: list[Detection], frame: Frame, latency_s: float) -> list[Detection]:
        return list(detections)


class Dropping(_Passing):
    def track(self, detections: list[Detection], frame: Frame, latency_s: float) -> list[Detection]:
        return list(detections[:-1])


class Moving(_Passing):
    def track(self, detections: list[Detection], frame: Frame, latency_s: float) -> list[Detection]:
        return [replace(d, x1=d.x1 - 1) for d in detections]


class Twins(_Passing):
    def track(self, detections: list[Detection], frame: Frame, latency_s: float) -> list[Detection]:
        return [replace(d, track_id=7) for d in detections]


class Unbounded(_Passing):
    """A predicted box at infinity."""

    def track(self, detections: list[Detection], frame: Frame, latency_s: float) -> list[Detection]:
        far = [replace(d, x2=math.inf, origin="predicted") for d in detections]
        return [*detections, *far]


class Forever(_Passing):
    """Holds every person it ever saw, forever."""

    def __init__(self) -> None:
        self.last: dict[int, Detection] = {}

    def track(self, detections: list[Detection], frame: Frame, latency_s: float) -> list[Detection]:
        seen = [replace(d, track_id=i) for i, d in enumerate(detections)]
        self.last.update((d.track_id, d) for d in seen if d.track_id is not None)
        mine = {d.track_id for d in seen}
        held = [replace(d, origin="held") for i, d in self.last.items() if i not in mine]
        return [*seen, *held]


class Ghost(_Passing):
    """A held box of a track it never saw."""

    def track(self, detections: list[Detection], frame: Frame, latency_s: float) -> list[Detection]:
        return [*detections, Detection(0, 0, 10, 10, 0.5, track_id=99, origin="held")]


class Scribbler(_Passing):
    def track(self, detections: list[Detection], frame: Frame, latency_s: float) -> list[Detection]:
        out = list(detections)
        detections.clear()
        return out


@pytest.mark.parametrize(
    ("broken", "rule"),
    [
        (Dropping, "tracks hold"),
        (Moving, "seen box 0 differs"),
        (Twins, TrackerRules.DISTINCT),
        (Unbounded, "is not finite"),
        (Forever, "never held longer than max_age_s = 1 s"),
        (Ghost, TrackerRules.HELD),
        (Scribbler, TrackerRules.UNTOUCHED),
    ],
)
def test_a_broken_tracker_fails_the_kit_naming_the_rule(broken: type, rule: str) -> None:
    with pytest.raises(AssertionError) as info:
        check_tracker(broken, max_age_s=1.0, max_examples=30)
    text = str(info.value)
    assert f"tracker {broken.__qualname__} (from test_trackers) breaks the rule" in text, text
    assert rule in text, text


def test_the_least_tracker_passes_the_kit() -> None:
    check_tracker(_Passing, max_age_s=1.0)


# ------------------------------------------------------------------------------ end to end
def walker(t0: float, t1: float, x0: float, x1: float, size: Sequence[float] = (160, 440)) -> dict:
    return {"size": list(size), "path": [[t0, x0, 420], [t1, x1, 420]]}


def run_scene(
    people: list[dict], tracker_section: dict | str | None, **policy: float
) -> list[FrameResult]:
    data: dict[str, Any] = {
        "source": {"plugin": "scenario", "people": people, "duration": 6.0, "fps": FPS},
        "detector": {"plugin": "simulated", "seed": 0},
        "zoner": {"plugin": "vertical-three", "rule": "overlap"},
        "policy": {"plugin": "paper", "t_buffer_s": 3.0, "stop_release_s": 0.0, **policy},
        "optimizer": "closed-form",
        "robot": {"plugin": "sim"},
        "telemetry": {"summary": False},
        "runtime": {"capture_thread": False},
    }
    if tracker_section is not None:
        data["tracker"] = tracker_section
    from fencekit.registry import load_registry

    results: list[FrameResult] = []
    Pipeline(parse_config(data, load_registry()), on_frame=results.append).run()
    assert not any(r.faults for r in results), [r.faults for r in results if r.faults][:3]
    return results


def first_stop(results: list[FrameResult]) -> float:
    return next(r.frame.t_capture for r in results if r.decision.mode == Mode.STOP)


def test_a_fast_walker_is_stopped_earlier_with_the_tracker() -> None:
    """600 px/s from beyond the left edge to the middle: the box (160 px wide) reaches the
    critical band (x = 320) at t = 1 + 330/600 = 1.55 s; the tracker's swept box reaches it
    about stopping_time_s (0.3 s) sooner."""
    people = [walker(1.0, 2.2, -90, 630)]
    without = first_stop(run_scene(people, None))
    tracked = run_scene(people, {"plugin": "kalman"})
    with_kalman = first_stop(tracked)
    assert without == pytest.approx(47 / FPS)  # the first frame after 1.55 s
    assert without - with_kalman >= 0.25, (without, with_kalman)
    stop = next(r for r in tracked if r.decision.mode == Mode.STOP)
    assert {h.detection.origin for h in stop.hits if h.level == Mode.STOP} == {"predicted"}


def test_a_person_who_vanishes_in_the_critical_band_keeps_stop_for_max_age() -> None:
    """The path ends at t = 2 with the person standing in the middle: nobody is seen after.
    Without a tracker (and stop_release_s 0) STOP ends at the next frame; with it, the held
    box keeps STOP for max_age_s after the last sighting, then the policy's holds apply."""
    people = [walker(1.0, 2.0, 640, 640)]
    last_seen = max(r.frame.t_capture for r in run_scene(people, None) if r.frame.truth)

    def last_stop(results: list[FrameResult]) -> float:
        return max(r.frame.t_capture for r in results if r.decision.mode == Mode.STOP)

    assert last_stop(run_scene(people, None)) == pytest.approx(last_seen)
    for max_age in (0.5, 1.0):
        tracked = run_scene(people, {"plugin": "kalman", "max_age_s": max_age})
        held_until = last_stop(tracked)
        assert max_age - 1 / FPS < held_until - last_seen <= max_age
        after = [r for r in tracked if r.frame.t_capture > held_until]
        assert after and all(r.decision.mode == Mode.SLOW for r in after[:10])


def test_a_person_missed_for_half_a_second_keeps_stop_and_their_id() -> None:
    """The same person in two path pieces with a 0.5 s gap in the middle of the band."""
    people = [walker(1.0, 2.0, 640, 640), walker(2.5, 4.0, 640, 640)]
    plain = run_scene(people, None)
    gap = [r for r in plain if 2.0 < r.frame.t_capture < 2.5]
    assert gap and all(r.decision.mode == Mode.SLOW for r in gap)
    tracked = run_scene(people, {"plugin": "kalman"})
    during = [r for r in tracked if 1.0 < r.frame.t_capture < 4.0]
    assert all(r.decision.mode == Mode.STOP for r in during)
    ids = {d.track_id for r in during for d in r.detections}
    assert ids == {1}
