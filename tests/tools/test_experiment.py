"""`fencekit experiment`: the paper's experiment in simulation, its metrics, its errors."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

import pytest
import yaml
from click.testing import CliRunner, Result
from fencekit_tools.experiment import experiment_command, load_experiment, monte_carlo, run_method

from fencekit.types import Mode

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "examples" / "paper-experiment.yaml"
SCENE = ROOT / "examples" / "scenarios" / "paper.yaml"
PNG = b"\x89PNG\r\n\x1a\n"


def qp(d_des: float, d_prev: float) -> float:
    return (1.0 * d_des + 0.85 * d_prev) / 1.85


def invoke(*args: str) -> Result:
    return CliRunner().invoke(experiment_command(), list(args))


@pytest.fixture(scope="module")
def paper(tmp_path_factory: pytest.TempPathFactory) -> tuple[Result, Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("paper")
    result = invoke(str(PAPER), "--out", str(out))
    assert result.exit_code == 0, result.output
    data = json.loads((out / "results.json").read_text())
    return result, out, {m["id"]: m for m in data["methods"]}


def test_prints_the_table_beside_the_papers_and_names_the_folder(paper):
    result, out, _ = paper
    for text in ("Immediate stop", "Zone-based + QP", "61.8 %", "66.7 %", "64.5 %", "31.4"):
        assert text in result.stdout
    assert f"results and figures: {out}" in result.stdout


def test_writes_results_and_figures(paper):
    _, out, methods = paper
    assert set(methods) == {"immediate-stop", "zone", "zone-qp"}
    for name in ("speed.png", "pair-zone-vs-zone-qp.png", "modes.png"):
        data = (out / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000
    assert methods["zone-qp"]["config"]["optimizer"]["plugin"] == "cvxpy-osqp"
    assert methods["zone"]["config"]["optimizer"]["plugin"] == "direct"
    assert methods["immediate-stop"]["config"]["zoner"]["plugin"] == "whole-frame"


def test_qp_durations_follow_the_papers_sequence(paper):
    _, _, methods = paper
    cmds = methods["zone-qp"]["commands"]
    slow = [c["d"] for c in cmds if c["mode"] == "slow"]
    assert slow[:3] == pytest.approx([7.702703, 8.944485, 9.515034], abs=1e-5)
    for prev, d in itertools.pairwise(slow):
        assert d == pytest.approx(qp(10.0, prev), abs=1e-6)
    after = [c["d"] for c in cmds if c["mode"] == "normal" and c["t"] > 40.5]
    assert after[0] == pytest.approx(qp(5.0, slow[-1]), abs=1e-6)
    for prev, d in itertools.pairwise(after):
        assert d == pytest.approx(qp(5.0, prev), abs=1e-6)
    assert {c["d"] for c in methods["zone"]["commands"] if c["d"] is not None} == {5.0, 10.0}


def test_zone_based_beats_immediate_stop_and_every_method_finishes(paper):
    _, _, m = paper
    oe = {k: v["oe"]["oe"] for k, v in m.items()}
    assert all(v["oe"]["completed"] for v in m.values())
    assert oe["zone"] > oe["immediate-stop"] and oe["zone-qp"] > oe["immediate-stop"]
    assert 0.55 < oe["immediate-stop"] < 0.70  # stopped ~33 s of the 60
    assert m["immediate-stop"]["stops"]["total_s"] == pytest.approx(33.0, abs=0.2)
    assert m["zone"]["stops"]["total_s"] == pytest.approx(11.0, abs=0.1)  # 10 s + release


def test_ideal_detector_avoids_every_encounter(paper):
    _, _, m = paper
    for method in m.values():
        car = method["car"]
        assert (car["car"], car["encounters"], car["restarts"]) == (1.0, 1, 0)
        (enc,) = car["detail"]
        assert (enc["start"], enc["end"]) == pytest.approx((20.5, 30.5), abs=1e-3)


def test_latency_is_decomposed_by_stage(paper):
    _, _, m = paper
    zone = m["zone-qp"]["latency"]
    assert [e["level"] for e in zone["events"]] == ["slow", "stop"]
    for e in zone["events"]:
        assert e["detection_frames"] == 0 and e["decision_frames"] == 0
        assert 0 <= e["sampling_ms"] <= 1000 / 30 + 1e-6
        assert 2.0 <= e["arm_ms"] <= 4.0  # 2 ms transport + the next 500 Hz tick
        assert {"detect", "zone", "policy", "control", "robot_send"} <= set(e["stages_ms"])
        parts = e["sampling_ms"] + e["wait_ms"] + e["compute_ms"] + e["arm_ms"]
        assert e["sl_ms"] == pytest.approx(parts, abs=1e-2)
    stop = m["immediate-stop"]["latency"]
    assert (len(stop["events"]), stop["preempted"]) == (1, 1)  # already stopped at critical


def test_the_briefs_sequence_when_the_slow_leg_outlasts_the_buffer(registry, tmp_path):
    """7.0745 -> 5.9531 -> 5.4379 needs d_prev = 9.5150 when NORMAL returns."""
    spec = yaml.safe_load(PAPER.read_text())
    people = yaml.safe_load(SCENE.read_text())["people"]
    people[0]["path"] = [*people[0]["path"][:8], [34.0, 160, 420], [34.6, -80, 420]]
    spec.pop("scenario")
    spec["source"] = {"plugin": "scenario", "people": people, "duration": 200}
    spec["methods"] = [m for m in spec["methods"] if m["id"] == "zone-qp"]
    spec["pairs"] = []
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(spec))
    exp = load_experiment(path, registry)
    d = run_method(exp, exp.methods[0]).metrics["d_sequence"]
    assert d[:9] == pytest.approx(
        [5, 5, 5, 7.7027, 8.9445, 9.5150, 7.0745, 5.9531, 5.4379], abs=1e-4
    )


def write(tmp_path: Path, spec: dict[str, Any]) -> str:
    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump(spec))
    return str(path)


def base_spec() -> dict[str, Any]:
    spec = yaml.safe_load(PAPER.read_text())
    spec["scenario"] = str(SCENE)
    return spec


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda s: s["methods"][1].update(optimizer={"beta": -1}), "methods[1].optimizer.beta:"),
        (lambda s: s["methods"][0].update(zoner={"plugin": "nope"}), "methods[0].zoner.plugin:"),
        (lambda s: s["methods"][2].update(optimiser="direct"), "methods[2].optimiser: unknown"),
        (lambda s: s["methods"][0].update(motion={"d_slow": 12}), "methods[0].motion:"),
        (lambda s: s["methods"][1].pop("name"), "methods[1].name: required"),
        (lambda s: s["base"]["policy"].update(t_buffer_s=-1), "base.policy.t_buffer_s:"),
        (lambda s: s.update(cycels=6), "cycels: unknown key"),
        (lambda s: s.update(scenario="missing.yaml"), "scenario: scenario file not found"),
        (lambda s: s.update(pairs=[["zone", "qp"]]), "pairs[0]: unknown method id 'qp'"),
        (lambda s: s["methods"][2].update(id="zone"), "methods: id 'zone' is used twice"),
    ],
)
def test_config_errors_name_yaml_paths(tmp_path, edit, expected):
    spec = base_spec()
    edit(spec)
    result = invoke(write(tmp_path, spec), "--out", str(tmp_path / "out"))
    assert result.exit_code == 2
    assert expected in result.stderr, result.stderr
    assert "Traceback" not in result.output


def small(tmp_path: Path, **extra: Any) -> dict[str, Any]:
    spec = base_spec()
    spec["cycles"] = 1
    spec["time_limit_s"] = 200
    spec["monte_carlo"] = {"duration_s": 15, "people": [1, 2], "miss_rate": [0.0, 0.1]}
    spec.update(extra)
    return spec


def test_monte_carlo_reports_mean_and_spread_and_is_seeded(registry, tmp_path):
    out = tmp_path / "mc"
    result = invoke(write(tmp_path, small(tmp_path)), "--out", str(out), "--runs", "3")
    assert result.exit_code == 0, result.output
    assert "Monte-Carlo" in result.stderr  # the progress bar
    assert "Monte-Carlo: 3 random scenes" in result.stdout
    mc = json.loads((out / "results.json").read_text())["monte_carlo"]
    for stats in mc["methods"].values():
        assert stats["oe"]["n"] == 3 and stats["oe"]["std"] >= 0
        assert stats["oe"]["min"] <= stats["oe"]["mean"] <= stats["oe"]["max"]
    assert (out / "monte-carlo.png").read_bytes().startswith(PNG)
    exp = load_experiment(tmp_path / "exp.yaml", registry)

    def simulated(per_run: dict[str, list[dict[str, Any]]]) -> dict[str, list[dict[str, Any]]]:
        """Everything but SL, which adds this machine's measured compute time."""
        return {
            k: [{m: v for m, v in r.items() if m != "sl_ms"} for r in rows]
            for k, rows in per_run.items()
        }

    again = monte_carlo(exp, 3, 1, lambda _: None)
    assert simulated(again["per_run"]) == simulated(mc["per_run"])
    other = monte_carlo(exp, 3, 2, lambda _: None)
    assert simulated(other["per_run"]) != simulated(mc["per_run"])


def test_miss_rate_sweep_with_and_without_stop_release(tmp_path):
    spec = small(tmp_path)
    spec["sweep"] = {"miss_rates": [0.0, 0.4], "stop_release_s": [0.0, 1.0], "methods": ["zone"]}
    out = tmp_path / "sweep"
    result = invoke(write(tmp_path, spec), "--out", str(out), "--sweep-miss", "--no-figures")
    assert result.exit_code == 0, result.output
    points = json.loads((out / "results.json").read_text())["sweep_miss"]["points"]
    car = {(p["stop_release_s"], p["miss_rate"]): p["car"] for p in points}
    assert car[(0.0, 0.0)] == car[(1.0, 0.0)] == 1.0
    assert car[(1.0, 0.4)] >= car[(0.0, 0.4)]
    assert "CAR vs miss rate" in result.stdout


def test_video_experiment_needs_no_truth_and_reports_na(registry, monkeypatch, tmp_path):
    from conftest import shared_path
    from shared_workdir import workdir_beside_shared

    shared_path("video", "one-by-one-person-detection.mp4")
    shared_path("models", "yolov8n_int8.onnx")
    if registry.get("detectors", "yolov8-onnx") is None:
        pytest.skip("the yolov8-onnx detector plugin is not installed")
    monkeypatch.chdir(workdir_beside_shared(tmp_path))  # its ../shared is what was checked
    exp = load_experiment(ROOT / "examples" / "video-experiment.yaml", registry)
    exp.spec = exp.spec.model_copy(update={"time_limit_s": 1.0})
    run = run_method(exp, exp.methods[2])
    m = run.metrics
    assert m["car"]["car"] is None and m["latency"]["sl_ms"] is None
    assert m["oe"]["oe"] is None and not m["oe"]["completed"]  # 1 s is not six cycles
    assert m["frames"] >= 10 and m["compute_ms"]["mean"] > 0
    assert m["commands"][0]["mode"] in (str(Mode.NORMAL), str(Mode.SLOW), str(Mode.STOP))


@pytest.mark.parametrize("latency_s", [0.1, 0.3])
def test_the_true_level_is_where_people_are_now_not_where_a_delayed_frame_shows_them(latency_s):
    """A scenario's `latency_s` delays what the frames show, not the world: a delayed frame's
    `truth` is the scene at its capture, and CAR judged by that would give the arm the delay
    for free. The critical entry the metrics find is the same with and without the delay."""
    from fencekit_plugins.sources.scenario import ScenarioSettings, ScenarioSource
    from fencekit_plugins.zoners.vertical_three import VerticalThreeSettings, VerticalThreeZoner
    from fencekit_tools.experiment.metrics import FrameLog, truth_intervals

    from fencekit.types import Decision

    walker = {"size": [160, 440], "path": [[0.0, -80, 420], [2.0, 640, 420]]}
    zoner = VerticalThreeZoner(VerticalThreeSettings(rule="overlap"))

    def critical(delay: float) -> list[Any]:
        src = ScenarioSource(
            ScenarioSettings(people=[walker], fps=60.0, duration=2.5, latency_s=delay)
        )
        src.open()
        log = FrameLog(zoner, src.truth_at)
        while (frame := src.read()) is not None:
            decision = Decision(Mode.NORMAL, "test")
            log(_Step(frame, frame.received, decision))
        return truth_intervals(log, src.truth_at, Mode.STOP)

    (prompt,) = critical(0.0)
    (delayed,) = critical(latency_s)
    assert prompt.start == pytest.approx(320 / 360, abs=1e-3)  # right edge at x = 320
    assert delayed.start == pytest.approx(prompt.start, abs=1e-3)
    assert delayed.end == pytest.approx(prompt.end, abs=1e-3)


class _Step:
    """The parts of a pipeline FrameResult that FrameLog reads."""

    def __init__(self, frame: Any, now: float, decision: Any):
        self.frame, self.now, self.decision = frame, now, decision
        self.detections: list[Any] = []
        self.timings_ms: dict[str, float] = {}
        self.command = None
