"""The write-ahead audit log, proven with a real process killed mid-run."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from scene_model import build_scene_model, write_scene

from fencekit.audit import read_audit, summarise
from fencekit.types import FencekitError


@pytest.fixture
def busy_run(tmp_path) -> tuple[Path, Path, Path]:
    """A realtime replay whose mode flips every other frame: a command on most frames."""
    model = build_scene_model(tmp_path / "scene.onnx")
    scene = write_scene(tmp_path / "scene", [(i // 2) % 2 == 1 for i in range(400)])
    config = tmp_path / "config.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "source": {"plugin": "images", "path": str(scene), "fps": 20},
                "detector": {"plugin": "yolov8-onnx", "model": str(model)},
                "optimizer": "closed-form",
                "policy": {"plugin": "paper", "t_buffer_s": 0, "stop_release_s": 0},
                "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
                "telemetry": {"audit": str(tmp_path / "audit.jsonl")},
            }
        )
    )
    return config, tmp_path / "robot.jsonl", tmp_path / "audit.jsonl"


def start(config: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "fencekit", "-q", "run", str(config), "--realtime"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for_lines(path: Path, count: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and len(path.read_text().splitlines()) >= count:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} never reached {count} lines")


def received(robot_log: Path) -> list[dict]:
    lines = robot_log.read_text().splitlines()
    complete = [json.loads(line) for line in lines if line.endswith("}")]
    return [r["command"] for r in complete if "command" in r]


def test_sigkill_every_received_command_is_in_the_log(busy_run):
    config, robot_log, audit_log = busy_run
    proc = start(config)
    try:
        wait_for_lines(robot_log, 12)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    records, _torn = read_audit(audit_log)
    logged = {r["command"]["seq"] for r in records if r["kind"] == "command"}
    got = received(robot_log)
    assert len(got) >= 12
    assert {c["seq"] for c in got} <= logged, "a command reached the robot without a record"
    assert records[0]["kind"] == "start" and len(records[0]["config_sha256"]) == 64
    assert not any(r["kind"] == "end" for r in records), "killed: no end record"
    assert summarise(records)["ended"].startswith("no end record")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_the_robot_flushes_and_exits_0(busy_run, sig):
    config, robot_log, audit_log = busy_run
    proc = start(config)
    wait_for_lines(robot_log, 6)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr
    last = received(robot_log)[-1]
    assert last["mode"] == "stop" and last["reason"] == f"run ended: signal {sig.name}"
    records, torn = read_audit(audit_log)
    assert not torn and records[-1]["kind"] == "end"
    assert records[-1]["reason"] == f"signal {sig.name}"


def test_torn_last_line_is_dropped_but_corruption_elsewhere_is_an_error(tmp_path):
    log = tmp_path / "audit.jsonl"
    log.write_text('{"kind":"start","config_sha256":"x"}\n{"kind":"mo')
    records, torn = read_audit(log)
    assert torn and [r["kind"] for r in records] == ["start"]
    log.write_text('{"kind":"start"}\nnot json\n{"kind":"end"}\n')
    with pytest.raises(FencekitError, match=re.escape("audit.jsonl:2: not a JSON record")):
        read_audit(log)


def test_cli_audit_summary(busy_run):
    config, robot_log, audit_log = busy_run
    proc = start(config)
    wait_for_lines(robot_log, 8)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=30)
    out = subprocess.run(
        [sys.executable, "-m", "fencekit", "audit", str(audit_log), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["runs"] == 1 and summary["ended"] == "signal SIGTERM"
    assert summary["stops"] >= 2 and summary["commands"] == len(received(robot_log))
    assert set(summary["time_per_mode_s"]) == {"normal", "stop"}
    text = subprocess.run(
        [sys.executable, "-m", "fencekit", "audit", str(audit_log)],
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout
    assert "ended: signal SIGTERM" in text and "faults: none" in text
