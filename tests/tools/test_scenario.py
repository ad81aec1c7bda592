"""The scenario source (timed paths, ground truth, a simulated delay) and simulated detector."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fencekit_plugins.detectors.simulated import SimulatedDetector, SimulatedSettings
from fencekit_plugins.sources.scenario import (
    ScenarioSettings,
    ScenarioSource,
    ScenarioSpec,
    random_people,
)
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fencekit.config import ConfigError, parse_config
from fencekit.pipeline import Pipeline, build_stages
from fencekit.results import frame_event
from fencekit.types import Detection, Frame, Source, StageFault

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "examples" / "scenarios" / "paper.yaml"


def source(**settings: object) -> ScenarioSource:
    src = ScenarioSource(ScenarioSettings.model_validate(settings))
    src.open()
    return src


def frames(src: ScenarioSource) -> list[Frame]:
    out = []
    while (frame := src.read()) is not None:
        out.append(frame)
    return out


def walker(**extra: object) -> dict[str, object]:
    return {"size": [100, 300], "path": [[1.0, 100, 360], [3.0, 500, 360]], **extra}


def test_paper_scenario_frames_timing_and_truth():
    src = source(path=str(PAPER))
    assert isinstance(src, Source) and src.live is False and src.fps == 30
    got = frames(src)
    assert len(got) == 240 * 30
    assert [f.index for f in got[:3]] == [0, 1, 2]
    assert got[301].t_capture == pytest.approx(301 / 30)
    by_t = {round(f.t_capture, 4): f for f in got}
    assert by_t[10.0].truth == ()
    (box,) = by_t[15.0].truth  # standing in the left attention zone
    assert (box.x1, box.y1, box.x2, box.y2) == pytest.approx((80, 200, 240, 640))
    (box,) = by_t[20.5].truth  # right edge reaches the critical band exactly now
    assert box.x2 == pytest.approx(320)
    (box,) = by_t[25.0].truth
    assert (box.x1 + box.x2) / 2 == pytest.approx(640)
    assert by_t[40.5].truth == () and by_t[60.0].truth == ()
    assert src.people_until == pytest.approx(40.5)


def test_frames_share_one_read_only_image_of_the_configured_size():
    got = frames(source(people=[walker()], width=640, height=360, fps=10, duration=2))
    assert len(got) == 20
    first = got[0].pixels
    assert first.shape == (360, 640, 3) and first.dtype == np.uint8
    assert all(f.pixels is first for f in got)
    assert not first.flags.writeable
    with pytest.raises(ValueError):
        first[0, 0, 0] = 1


def test_box_centre_moves_linearly_and_is_absent_outside_its_span():
    src = source(people=[walker()], duration=4)
    assert src.truth_at(0.99) == ()
    (box,) = src.truth_at(2.0)
    assert ((box.x1 + box.x2) / 2, box.x2 - box.x1, box.y2 - box.y1) == pytest.approx(
        (300, 100, 300)
    )
    assert box.score == 1.0 and box.label == "person"
    assert src.truth_at(3.01) == ()


def test_boxes_are_clipped_to_the_frame_and_vanish_when_outside():
    src = source(people=[{"size": [100, 200], "path": [[0, -100, 100], [2, 100, 100]]}])
    assert src.truth_at(0.0) == ()  # wholly left of the frame
    (box,) = src.truth_at(1.0)  # centre at x = 0: half visible
    assert (box.x1, box.x2) == pytest.approx((0.0, 50.0))


def test_inline_and_file_are_exclusive_and_errors_name_the_yaml_path(registry, tmp_path):
    with pytest.raises(ValueError, match="exactly one of"):
        ScenarioSettings.model_validate({"path": str(PAPER), "people": []})
    bad = tmp_path / "bad.yaml"
    bad.write_text("people:\n  - size: [10, 10]\n    path: [[2, 0, 0], [1, 5, 5]]\n")
    with pytest.raises(ConfigError) as err:
        parse_config({"source": {"plugin": "scenario", "path": str(bad)}}, registry)
    (line,) = [e for e in err.value.errors if e.startswith("source")]
    assert str(bad) in line and "people.0.path" in line and "non-decreasing" in line
    with pytest.raises(ConfigError, match=r"source\.people\.0\.sise: unknown key"):
        parse_config(
            {"source": {"plugin": "scenario", "people": [walker(sise=1)]}},
            registry,
        )
    with pytest.raises(ConfigError, match="scenario file not found"):
        parse_config({"source": {"plugin": "scenario", "path": "nope.yaml"}}, registry)


def test_random_people_are_seeded_and_walk_in_and_out():
    a = random_people(np.random.default_rng(7), duration=60, people=(2, 4))
    assert a == random_people(np.random.default_rng(7), duration=60, people=(2, 4))
    assert a != random_people(np.random.default_rng(8), duration=60, people=(2, 4))
    assert 2 <= len(a) <= 4
    spec = ScenarioSpec.model_validate({"people": a, "duration": 200})
    for person in spec.people:
        w = person.size[0]
        xs = [p[1] for p in person.path]
        for x in (xs[0], xs[-1]):  # enters and leaves just outside a side edge
            assert min(abs(x + w / 2), abs(x - 1280 - w / 2)) < 0.2
        assert person.path[0][0] <= 0.7 * 60
    assert ScenarioSource.random_people(7, duration=60, people=(2, 4)) == a


# --- the simulated detector ------------------------------------------------------------


def corners(boxes: Sequence[Detection] | None) -> list[tuple[float, float, float, float]]:
    return [(b.x1, b.y1, b.x2, b.y2) for b in boxes or ()]


def detect_all(settings: dict[str, object], got: list[Frame]) -> list[list[Detection]]:
    det = SimulatedDetector(SimulatedSettings.model_validate(settings))
    return [det.detect(f) for f in got]


def standing(n: int, people: int = 1) -> list[Frame]:
    crowd = [
        {"size": [100, 300], "path": [[0, 200 + 300 * k, 360], [n / 30 + 1, 200 + 300 * k, 360]]}
        for k in range(people)
    ]
    return frames(source(people=crowd, duration=n / 30))


def test_ideal_detector_returns_the_truth():
    got = standing(30, people=2)
    found = detect_all({}, got)
    assert [corners(f.truth) for f in got] == [corners(d) for d in found]
    assert {d.score for ds in found for d in ds} == {0.9}


def test_same_seed_same_output_other_seed_differs():
    got = standing(200)
    noisy = {"miss_rate": 0.2, "fp_per_frame": 0.3, "jitter_px": 4.0}
    a = detect_all({"seed": 3, **noisy}, got)
    assert a == detect_all({"seed": 3, **noisy}, got)
    assert a != detect_all({"seed": 4, **noisy}, got)


def test_miss_and_false_positive_rates_are_statistically_plausible():
    got = standing(3000)
    found = detect_all({"seed": 1, "miss_rate": 0.1}, got)
    missed = 1 - np.mean([len(d) for d in found])
    assert abs(missed - 0.1) < 4.5 * np.sqrt(0.1 * 0.9 / 3000)
    empty = frames(source(people=[], duration=100))
    fps = detect_all({"seed": 2, "fp_per_frame": 0.5}, empty)
    assert abs(np.mean([len(d) for d in fps]) - 0.5) < 4.5 * np.sqrt(0.5 / 3000)
    boxes = [b for d in fps for b in d]
    assert all(0 <= b.x1 < b.x2 <= 1280 and 0 <= b.y1 < b.y2 <= 720 for b in boxes)
    assert {b.score for b in boxes} == {0.7}


def test_jitter_has_the_configured_spread():
    got = standing(2000)
    found = detect_all({"seed": 5, "jitter_px": 3.0}, got)
    errors = [d[0].x1 - f.truth[0].x1 for d, f in zip(found, got, strict=True) if f.truth]
    assert np.std(errors) == pytest.approx(3.0, rel=0.1)
    assert abs(np.mean(errors)) < 0.3


def test_the_old_detector_latency_key_is_one_config_error_naming_its_replacement(registry):
    """`latency_frames` was a lag the frame's age did not show; it is refused, not ignored."""
    tree = {
        "source": {"plugin": "scenario", "people": [walker()]},
        "detector": {"plugin": "simulated", "latency_frames": 3},
    }
    with pytest.raises(ConfigError) as err:
        parse_config(tree, registry)
    (line,) = [e for e in err.value.errors if e.startswith("detector")]
    assert "\n" not in line
    assert "`latency_frames` was removed" in line and "`scenario` source's `latency_s`" in line


# --- a scenario's latency, through the pipeline -------------------------------------------


class LatencySpy:
    """The real kalman tracker, recording the latency the pipeline hands it with each frame."""

    def __init__(self, inner: Any):
        self.inner = inner
        self.calls: list[tuple[Frame, float]] = []

    def track(self, detections: list[Detection], frame: Frame, latency_s: float) -> Any:
        self.calls.append((frame, latency_s))
        return self.inner.track(detections, frame, latency_s)


def delayed_run(registry: Any, latency_s: float, fps: float) -> tuple[LatencySpy, list[Any]]:
    """A short walk through the whole pipeline (simulated detector, kalman tracker with
    `horizon_s: auto`, sim arm) with the scenario's delay `latency_s`."""
    tree = {
        "source": {
            "plugin": "scenario",
            "people": [walker()],
            "fps": fps,
            "duration": 0.5,
            "latency_s": latency_s,
        },
        "detector": {"plugin": "simulated"},
        "tracker": {"plugin": "kalman", "horizon_s": "auto", "stopping_time_s": 0.2},
        "telemetry": {"summary": False},
        "runtime": {"capture_thread": False},
    }
    config = parse_config(tree, registry)
    stages = build_stages(config)
    spy = LatencySpy(stages.tracker)
    stages.tracker = spy
    results: list[Any] = []
    Pipeline(config, stages=stages, on_frame=results.append).run()
    return spy, results


@settings(max_examples=6, deadline=None)
@given(
    latency_s=st.floats(0.0, 5.0, allow_nan=False, allow_infinity=False),
    fps=st.sampled_from([10.0, 30.0, 60.0]),
)
@example(latency_s=0.0, fps=30.0)
@example(latency_s=0.2, fps=60.0)  # the sweep's case
@example(latency_s=5.0, fps=10.0)  # the source's largest delay
def test_a_scenarios_latency_is_in_every_frames_age_and_in_the_auto_horizon(
    registry: Any, latency_s: float, fps: float
) -> None:
    """The delay is where a camera's is: the frame's sensor time is latency_s before its
    arrival, so the event's age, the latency handed to the tracker and `horizon_s: auto`
    all carry it (the tracker's latency is the median of past frames': from the second
    frame on, every one already includes the delay)."""
    spy, results = delayed_run(registry, latency_s, fps)
    assert len(results) == len(spy.calls) == math.ceil(0.5 * fps - 1e-9)
    for r in results:
        assert r.frame.received - r.frame.t_capture == pytest.approx(latency_s, abs=1e-9)
        assert frame_event(r)["age_s"] == pytest.approx(latency_s, abs=2e-6)
    horizon = spy.inner.settings.horizon
    for frame, latency in spy.calls[1:]:
        assert latency >= latency_s - 1e-9, (frame.index, latency)
        assert horizon(latency) >= latency_s + 0.2 - 1e-9


def test_a_frame_without_truth_is_a_stage_fault():
    det = SimulatedDetector(SimulatedSettings())
    frame = Frame(np.zeros((4, 4, 3), np.uint8), 7, 0.0, None)
    with pytest.raises(StageFault, match=r"frame 7 has no ground truth.*scenario"):
        det.detect(frame)


def test_plugins_register_under_their_names(registry):
    assert registry.get("sources", "scenario").factory is ScenarioSource
    assert registry.get("detectors", "simulated").factory is SimulatedDetector
