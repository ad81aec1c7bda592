"""Config: every bad value is one error naming its YAML path; the CLI exits 2, no traceback."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from fencekit.config import ConfigError, json_schema, load_config, parse_config

DETECTOR = {"plugin": "yolov8-onnx", "model": __file__}
SCENE = {"plugin": "scenario", "duration": 1.0, "people": []}
VIDEO_FREE = {"source": SCENE, "detector": DETECTOR}


def errors_of(data, registry) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config(data, registry)
    return info.value.errors


def test_defaults_are_the_papers(registry):
    config = parse_config(VIDEO_FREE, registry)
    assert config.motion.d_normal == 5.0 and config.motion.d_slow == 10.0
    assert (config.motion.d_min, config.motion.d_max) == (4.0, 11.0)
    assert config.motion.d_prev_update == "per_move"
    stages = {name: choice.plugin.name for name, choice in config.stages.items()}
    assert stages == {
        "source": "scenario",
        "detector": "yolov8-onnx",
        "zoner": "vertical-three",
        "policy": "paper",
        "optimizer": "cvxpy-osqp",
        "robot": "log",
    }
    assert config.stages["detector"].settings.tau == 0.65
    assert config.stages["optimizer"].settings.alpha == 1.0
    assert config.stages["optimizer"].settings.beta == 0.85
    assert config.stages["policy"].settings.t_buffer_s == 3.0


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        ({"zoner": {"plugin": "vertical-three", "rule": "middle"}}, "zoner.rule: input should be"),
        ({"zoner": {"plugin": "vertical-three", "bogus": 1}}, "zoner.bogus: unknown key"),
        ({"zoner": {"plugin": "nope"}}, "zoner.plugin: unknown zoner 'nope'; installed: "),
        ({"optimizer": {"plugin": "closed-form", "alpha": 0}}, "optimizer.alpha: must be >"),
        ({"optimizer": {"plugin": "closed-form", "beta": -1}}, "optimizer.beta: must be >= 0"),
        ({"optimizer": {"plugin": "closed-form", "alpha": ".nan"}}, "optimizer.alpha:"),
        ({"motion": {"d_min": 11, "d_max": 4}}, "motion: d_min (11.0) must be < d_max (4.0)"),
        ({"motion": {"d_slow": 20}}, "motion: d_slow (20.0) must lie in [d_min, d_max]"),
        ({"motion": {"d_max": float("inf")}}, "motion.d_max: must be a finite number"),
        ({"policy": {"plugin": "paper", "t_buffer_s": -1}}, "policy.t_buffer_s: must be >= 0"),
        ({"telemetry": {"events_every": "sometimes"}}, "telemetry.events_every:"),
        ({"robots": {"plugin": "log"}}, "robots: unknown section"),
        ({"robot": {"speed": 3}}, "robot.plugin: required"),
    ],
)
def test_bad_values_name_their_path(registry, data, expected):
    errors = errors_of(VIDEO_FREE | data, registry)
    assert any(e.startswith(expected) for e in errors), errors


def test_every_problem_is_reported_at_once(registry):
    errors = errors_of(
        {
            "detector": DETECTOR,
            "zoner": {"plugin": "vertical-three", "rule": "x"},
            "optimizer": {"plugin": "closed-form", "alpha": -1},
            "motion": {"d_min": 12},
        },
        registry,
    )
    paths = [e.split(":")[0] for e in errors]
    assert paths == ["source", "zoner.rule", "optimizer.alpha", "motion"]


def test_missing_model_file_is_a_config_error(registry, tmp_path, monkeypatch):
    monkeypatch.delenv("FENCEKIT_MODEL", raising=False)
    errors = errors_of(
        VIDEO_FREE | {"detector": {"plugin": "yolov8-onnx", "model": str(tmp_path / "no.onnx")}},
        registry,
    )
    assert len(errors) == 1 and errors[0].startswith("detector.model:"), errors


def test_not_a_mapping(registry):
    assert errors_of([1, 2], registry) == [
        "(top level): the config must be a mapping of sections, got a list"
    ]


def test_yaml_syntax_error_names_line(tmp_path, registry):
    bad = tmp_path / "bad.yaml"
    bad.write_text("source:\n  plugin: video\n path: x\n")
    with pytest.raises(ConfigError) as info:
        load_config(bad, registry)
    assert "invalid YAML (line 3" in info.value.errors[0]


def test_hash_is_stable_and_sensitive(registry):
    one = parse_config(VIDEO_FREE, registry)
    two = parse_config(dict(VIDEO_FREE), registry)
    three = parse_config(VIDEO_FREE | {"motion": {"d_slow": 9}}, registry)
    assert one.sha256 == two.sha256 != three.sha256


def test_schema_covers_plugins(registry):
    schema = json_schema(registry)
    text = json.dumps(schema)
    assert schema["title"] == "fencekit configuration"
    for name in ("vertical-three", "whole-frame", "closed-form", "images", "log"):
        assert f'"const": "{name}"' in text
    assert {"required": ["source"]} in schema["oneOf"]  # one camera, or several
    assert {"required": ["cameras"]} in schema["oneOf"]
    camera = schema["$defs"]["Camera"]
    assert camera["required"] == ["source"] and "tracker" in camera["properties"]


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fencekit", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=120,
    )


def test_cli_validate_errors_one_line_each_exit_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        yaml.safe_dump(
            {
                "source": SCENE,
                "detector": {"plugin": "yolov8-onnx", "model": __file__, "tau": 1.7},
                "zoner": {"plugin": "nope"},
            }
        )
    )
    proc = run_cli("validate", str(bad))
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert "error: detector.tau: must be <= 1, got 1.7" in errors
    assert any(e.startswith("error: zoner.plugin: unknown zoner 'nope'") for e in errors)
    assert "Traceback" not in proc.stderr


def test_cli_validate_ok_and_print(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text(
        yaml.safe_dump(
            {
                "source": SCENE,
                "detector": {"plugin": "yolov8-onnx", "model": __file__},
            }
        )
    )
    proc = run_cli("validate", "--print", str(good))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1].startswith(f"# OK {good}")
    shown = yaml.safe_load(proc.stdout)
    assert shown["policy"] == {"plugin": "paper", "t_buffer_s": 3.0, "stop_release_s": 1.0}


def test_the_printed_config_validates_to_the_same_digest(tmp_path):
    """`validate --print` is a config: saved and validated again, the same sha256 (one
    camera and several)."""
    one = {"source": SCENE, "detector": {"plugin": "yolov8-onnx", "model": __file__}}
    several = {"cameras": {"a": {"source": SCENE}, "b": {"source": SCENE, "tracker": "kalman"}}}
    for data in (one, {**several, "detector": one["detector"]}):
        first = tmp_path / "first.yaml"
        first.write_text(yaml.safe_dump(data))
        printed = run_cli("validate", "--print", str(first))
        assert printed.returncode == 0, printed.stderr
        again = tmp_path / "again.yaml"
        again.write_text(printed.stdout)
        check = run_cli("validate", str(again))
        assert check.returncode == 0, check.stderr
        digest = printed.stdout.strip().splitlines()[-1].split("sha256 ")[1]
        assert check.stdout.strip().endswith(f"(sha256 {digest}")


def test_cli_run_validates_before_opening(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("source: {plugin: camera, device: 0}\nmotion: {d_min: 0}\n")
    proc = run_cli("run", str(bad))
    assert proc.returncode == 2
    assert "error: motion.d_min: must be > 0" in proc.stderr
    assert "camera" not in proc.stderr.split("error:")[0]


def test_anchors_aliases_and_merge_keys_are_not_duplicates(tmp_path, registry):
    config = tmp_path / "merge.yaml"
    config.write_text(
        "x-source: &scene {plugin: scenario, duration: 1.0, people: []}\n"
        "source: {<<: *scene, duration: 2.0}\n"
        f"detector: {{plugin: yolov8-onnx, model: {__file__}}}\n"
    )
    with pytest.raises(ConfigError) as info:
        load_config(config, registry)
    assert info.value.errors[0].startswith("x-source: unknown section")
    config.write_text(config.read_text().replace("x-source: &scene", "source: &scene", 1))
    with pytest.raises(ConfigError, match=r"source: duplicate key \(lines 1 and 2\)"):
        load_config(config, registry)


def test_duplicate_key_names_the_path_and_both_lines(tmp_path, registry):
    config = tmp_path / "dup.yaml"
    config.write_text(
        "source: {plugin: scenario, duration: 1.0, people: []}\n"
        "safety:\n  watchdog_s: 0.1\n  max_frame_age_s: 0.2\n  watchdog_s: 30\n"
    )
    with pytest.raises(ConfigError) as info:
        load_config(config, registry)
    assert info.value.errors == ["safety.watchdog_s: duplicate key (lines 3 and 5)"]


def bomb(levels: int = 9) -> list:
    """A billion-laughs tree as plain Python: 9^levels leaves, a few hundred objects."""
    value: list = ["lol"] * 9
    for _ in range(levels - 1):
        value = [value] * 9
    return value


def test_an_error_never_renders_a_whole_value(registry):
    import time

    start = time.perf_counter()
    errors = errors_of(VIDEO_FREE | {"detector": DETECTOR | {"tau": bomb()}}, registry)
    assert time.perf_counter() - start < 1.0
    assert len(errors) == 1 and errors[0].startswith("detector.tau: "), errors
    assert len(errors[0]) < 160, errors


def test_a_long_key_or_value_is_shown_short(registry):
    errors = errors_of(
        VIDEO_FREE | {"safety": {"k" * 10_000: 1, "watchdog_s": "9" * 10_000}}, registry
    )
    assert all(len(line) < 200 for line in errors), errors
    assert any(line.startswith("safety.kkkk") and "unknown key" in line for line in errors), errors


@pytest.mark.parametrize(
    ("tree", "expected"),
    [
        ({1: {}}, "1: unknown section;"),
        (
            {"source": {"plugin": "scenario", "people": [], "duration": 1, 1: 2}},
            "source.1: option names are strings",
        ),
        ({"source": {"plugin": "x" * 5000}}, "source.plugin: unknown source 'xxx"),
    ],
)
def test_non_string_keys_and_huge_names_are_one_bounded_line(registry, tree, expected):
    with pytest.raises(ConfigError) as info:
        parse_config(
            {"source": {"plugin": "scenario", "people": [], "duration": 1}, **tree}, registry
        )
    (line,) = [e for e in info.value.errors if e.startswith(expected[:8])]
    assert line.startswith(expected) and len(line) <= 400
