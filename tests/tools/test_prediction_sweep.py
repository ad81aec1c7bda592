"""`fencekit experiment --sweep-prediction`: the grid, the physical bound, its errors, the goal."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from click.testing import CliRunner, Result
from fencekit_tools.experiment import experiment_command, load_experiment
from fencekit_tools.experiment.prediction import (
    ArmNumbers,
    WalkConfig,
    arm_numbers,
    critical_edge_px,
    needed_s,
    possible,
    sweep_prediction,
    walk_people,
)

ROOT = Path(__file__).resolve().parents[2]
SWEEP = ROOT / "examples" / "prediction-sweep.yaml"
WALK = ROOT / "examples" / "scenarios" / "walk-in.yaml"
PNG = b"\x89PNG\r\n\x1a\n"


def invoke(*args: str) -> Result:
    return CliRunner().invoke(experiment_command(), list(args))


def spec(**sweep: Any) -> dict[str, Any]:
    data = yaml.safe_load(SWEEP.read_text())
    data["scenario"] = str(WALK)
    data["sweep"].update(sweep)
    return data


def write(tmp_path: Path, data: dict[str, Any]) -> Path:
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def needs_kalman(registry: Any) -> None:
    if registry.get("trackers", "kalman") is None:
        pytest.skip("the kalman tracker plugin (plugins/trackers/kalman.py) is not installed")


# --- the bound, by hand -------------------------------------------------------------------


def test_needed_time_is_frame_latency_delay_and_stop():
    arm = ArmNumbers(cruise_rad_s=0.4, stop_decel=2.0, delay_s=0.004)
    assert arm.stop_s == pytest.approx(0.2)
    # 50 fps: 20 ms + 100 ms latency + 4 ms + 200 ms stop = 324 ms
    assert needed_s(50.0, 0.1, arm) == pytest.approx(0.324)
    assert possible(0.324, needed_s(50.0, 0.1, arm))  # the exact boundary is possible
    assert not possible(0.3239, needed_s(50.0, 0.1, arm))
    assert possible(0.5, 0.324)


def test_the_examples_bound_from_the_sim_arm_and_the_scene(registry):
    exp = load_experiment(SWEEP, registry)
    arm = arm_numbers(exp.methods[0].config)
    # pi/2 rad in a 5 s leg with 20 % blends: cruise (pi/2) / (5 * 0.8); stopj(2)
    assert arm.cruise_rad_s == pytest.approx(1.5708 / 4.0)
    assert arm.stop_s == pytest.approx(1.5708 / 8.0)
    assert arm.delay_s == pytest.approx(0.002 + 0.002)  # transport + one 500 Hz tick
    walk = exp.spec.sweep.walk
    edge = critical_edge_px(exp.truth_zoner, walk)
    assert edge == pytest.approx(320.0, abs=1e-6)  # W / 4, overlap rule: the box's right edge
    v = 2.0 * exp.spec.sweep.px_per_m  # 2 m/s = 640 px/s: 500 ms from first sight to x = 320
    assert edge / v == pytest.approx(0.5, abs=1e-8)
    needed_300 = 1 / 60 + 0.3 + 0.004 + 1.5708 / 8  # 517.0 ms
    assert needed_s(60.0, 0.3, arm) == pytest.approx(needed_300)
    assert not possible(edge / v, needed_s(60.0, 0.3, arm))
    assert possible(edge / v, needed_s(60.0, 0.2, arm))
    # The latency at which 2 m/s is exactly on the boundary is still possible; a hair more is not.
    boundary = edge / v - (1 / 60 + arm.delay_s + arm.stop_s)
    assert possible(edge / v, needed_s(60.0, boundary, arm))
    assert not possible(edge / v, needed_s(60.0, boundary + 1e-9, arm))


def test_the_walk_in_scenario_is_the_sweeps_walk_at_1_6_m_s(registry):
    exp = load_experiment(SWEEP, registry)
    walk = exp.spec.sweep.walk
    people = walk_people(walk, 1.6 * exp.spec.sweep.px_per_m, 320.0)
    scene = yaml.safe_load(WALK.read_text())
    assert scene["fps"] == walk.fps and (scene["width"], scene["height"]) == (1280, 720)
    flat = [v for p in people[0]["path"] for v in p]
    assert [v for p in scene["people"][0]["path"] for v in p] == pytest.approx(flat)
    assert scene["people"][0]["size"] == list(walk.size)


def test_walk_people_enter_at_the_edge_and_reach_the_zone_at_entry_s():
    walk = WalkConfig(entry_s=3.0)
    (person,) = walk_people(walk, 400.0, 320.0)
    t0, x0, _ = person["path"][0]
    assert x0 + walk.size[0] / 2 == 0.0  # the box's right edge on the frame's left edge
    assert t0 == pytest.approx(3.0 - 320.0 / 400.0)


# --- the grid ------------------------------------------------------------------------------


def tiny(registry: Any, tmp_path: Path, **sweep: Any) -> Any:
    grid: dict[str, Any] = {
        "speeds_m_s": [2.0],
        "latencies_ms": [200],
        "miss_rates": [0.0],
        "methods": ["zone-qp", "prediction"],
    }
    data = spec(**(grid | sweep))
    data["cycles"] = 1  # ideal 10 s: the walk is over by 7.2 s
    return load_experiment(write(tmp_path, data), registry)


def test_prediction_stops_in_time_where_zone_qp_cannot(registry, tmp_path):
    """2 m/s, 200 ms latency: 500 ms available, 417 ms needed. Zone+QP reacts only after the
    (late) box is in the zone; the swept box of the tracker stops the arm before it."""
    needs_kalman(registry)
    exp = tiny(registry, tmp_path, horizon="needed")
    result = sweep_prediction(exp, 1, lambda _: None)
    near = {p["method"]: p for p in result["near_miss"]}  # stops 100 px short: a false STOP
    assert near["zone-qp"]["stop_s"] == 0 and near["prediction"]["stop_s"] > 0.5
    assert near["zone-qp"]["encounters"] == near["prediction"]["encounters"] == 0
    (bound,) = result["bounds"]
    assert bound["possible"] and bound["needed_s"] < bound["available_s"] == pytest.approx(0.5)
    at = {p["method"]: p for p in result["points"]}
    assert at["zone-qp"]["encounters"] == at["prediction"]["encounters"] == 1
    assert at["zone-qp"]["car"] == 0.0 and at["zone-qp"]["rest_margin_ms_min"] < 0
    assert at["prediction"]["car"] == 1.0 and at["prediction"]["rest_margin_ms_min"] > 0
    assert at["prediction"]["horizon_s"] == pytest.approx(bound["needed_s"] + 1 / 60, abs=1e-6)
    assert at["zone-qp"]["horizon_s"] is None


def test_the_auto_horizon_stops_in_time_with_the_latency_in_the_frames_age(registry, tmp_path):
    """The sweep's claim with `horizon_s: auto`: 200 ms of simulated detector latency, at the
    fastest walks the arm can still stop for (2 m/s: 500 ms available, 417 ms needed; 1.6 m/s
    at 300 ms: 625 / 517), the arm is at rest before the box reaches the critical zone.
    The tracker is told only what follows the latency (frame, command delay, stop, margin:
    234 ms); the latency itself it must get from the frame's age. Were the delay left out
    of the age (a detector handing back old boxes on a frame stamped now), the horizon
    would be ~234 ms and the arm at rest 100-140 ms after the entry here."""
    needs_kalman(registry)
    exp = tiny(
        registry,
        tmp_path,
        speeds_m_s=[1.6, 2.0],
        latencies_ms=[200, 300],
        methods=["prediction"],
        horizon="auto",
        walk={"near_miss_px": None},
    )
    result = sweep_prediction(exp, 1, lambda _: None)
    possible_cells = {(b["speed_m_s"], b["latency_ms"]) for b in result["bounds"] if b["possible"]}
    assert possible_cells == {(1.6, 200), (1.6, 300), (2.0, 200)}  # 2 m/s at 300 ms: 500 < 517
    for p in result["points"]:
        assert p["horizon_s"] == "auto"
        assert p["stopping_time_s"] == pytest.approx(1 / 60 + 0.004 + 1.5708 / 8 + 1 / 60, abs=1e-4)
        if (p["speed_m_s"], p["latency_ms"]) in possible_cells:
            assert p["car"] == 1.0 and p["rest_margin_ms_min"] > 0, p


def test_the_grid_is_deterministic_for_a_seed(registry, tmp_path):
    needs_kalman(registry)
    # `needed`: a horizon from the bound alone (`auto` adds this machine's compute, ~ms)
    exp = tiny(
        registry,
        tmp_path,
        miss_rates=[0.2],
        methods=["prediction"],
        walk={"near_miss_px": None},
        horizon="needed",
    )
    ticks: list[int] = []
    first = sweep_prediction(exp, 2, ticks.append)
    again = sweep_prediction(exp, 2, lambda _: None)
    assert len(ticks) == 2  # two detector seeds
    assert first["points"] == again["points"]
    assert all(p["runs"] == 2 and p["encounters"] == 2 for p in first["points"])


def test_the_command_writes_the_table_and_the_figure(registry, tmp_path):
    needs_kalman(registry)
    data = spec(speeds_m_s=[1.0, 2.0], latencies_ms=[0, 300], miss_rates=[0.0], methods=["zone-qp"])
    data["cycles"] = 1
    out = tmp_path / "out"
    result = invoke(str(write(tmp_path, data)), "--out", str(out), "--sweep-prediction")
    assert result.exit_code == 0, result.output
    assert "prediction sweep" in result.stderr  # the progress bar
    table = (out / "prediction-sweep.md").read_text()
    assert "| 2 (640) | 300 | 500 / 517 | impossible |" in table
    assert "| 1 (320) | 300 | 1000 / 517 | possible |" in table
    assert table in result.stdout
    assert "Near miss (the person stops 100 px short" in table
    assert (out / "prediction-sweep.png").read_bytes().startswith(PNG)
    sweep = json.loads((out / "results.json").read_text())["sweep_prediction"]
    assert len(sweep["points"]) == 4 and len(sweep["bounds"]) == 4
    assert sweep["wall_s"] > 0 and math.isclose(sweep["critical_edge_px"], 320.0, abs_tol=1e-6)


# --- errors ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("sweep", "expected"),
    [
        ({"speeds_m_s": [1.0, -1.0]}, "sweep.speeds_m_s[1]: must be > 0, got -1"),
        ({"speeds_m_s": [0.0]}, "sweep.speeds_m_s[0]: must be > 0, got 0"),
        ({"latencies_ms": [0, -50]}, "sweep.latencies_ms[1]: must be in [0, 5000], got -50"),
        ({"latencies_ms": [0, 6000]}, "sweep.latencies_ms[1]: must be in [0, 5000], got 6000"),
        ({"px_per_m": 0}, "sweep.px_per_m: must be > 0, got 0"),
        ({"speeds_m_s": [0.1]}, "sweep.walk.entry_s: at 0.1 m/s the person would appear before"),
        ({"walk": {"stand_x": 100}}, "sweep.walk.stand_x: the truth zoner does not put"),
        ({"horizon_scale": {"nope": 2}}, "sweep.horizon_scale.nope: unknown method id"),
        ({"horizon": "sometimes"}, "sweep.horizon:"),
        ({"walk": {"near_miss_px": 320}}, "sweep.walk.near_miss_px: must be less than"),
        ({"walk": {"fps": 0}}, "sweep.walk.fps: must be > 0"),
    ],
)
def test_config_errors_name_yaml_paths(tmp_path, sweep, expected):
    path = write(tmp_path, spec(**sweep))
    result = invoke(str(path), "--out", str(tmp_path / "out"), "--sweep-prediction")
    assert result.exit_code == 2, result.output
    assert expected in result.stderr, result.stderr
    assert "Traceback" not in result.output
