"""Several cameras in the real Pipeline.

Cameras unlike each other (other sizes, a polygons zoner on one, a rescaled separation zoner
on the other, a kalman tracker each) with faults injected on one: every frame with a fault is
STOP, no frame's mode is below its strictest hit or its speed above its slowest hit's, and the
run goes on. Replays at different rates are refused at start in one line. A fault drill aimed
at one camera happens on its frame or is refused when the config is read, in one line naming
its path.
"""

from __future__ import annotations

from typing import Any

import pytest
from hostile_values import (
    FLOOR,
    PIXELS_OF_FLOOR,
    SQUARE,
    assert_one_clear_line,
    config_lines,
    polygons,
    real_registry,
    separation,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fencekit.config import parse_config
from fencekit.pipeline import Pipeline
from fencekit.types import Mode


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
