"""`fencekit run` on the shared office footage with the real model and the log robot."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import yaml
from conftest import shared_path

FRAMES = 420  # the first visitor walks to the middle table, stands, and leaves (10 fps)
T_BUFFER = 3.0


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    video = shared_path("video", "one-by-one-person-detection.mp4")
    model = shared_path("models", "yolov8n_int8.onnx")
    tmp = tmp_path_factory.mktemp("e2e")
    config = tmp / "config.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "source": {"plugin": "video", "path": str(video)},
                "detector": {"plugin": "yolov8-onnx", "model": str(model)},
                "robot": {"plugin": "log", "output": str(tmp / "robot.jsonl")},
                "telemetry": {
                    "events": str(tmp / "events.jsonl"),
                    "audit": str(tmp / "audit.jsonl"),
                },
            }
        )
    )
    proc = subprocess.run(
        [sys.executable, "-m", "fencekit", "run", str(config), "--max-frames", str(FRAMES)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    events = [json.loads(line) for line in (tmp / "events.jsonl").read_text().splitlines()]
    robot = [json.loads(line) for line in (tmp / "robot.jsonl").read_text().splitlines()]
    summary = json.loads(proc.stdout)["summary"]
    return events, robot, summary


def test_every_frame_has_an_event_and_the_summary_adds_up(replay):
    events, _, summary = replay
    assert [e["frame"] for e in events] == list(range(FRAMES))
    assert summary["frames"] == FRAMES and summary["end"] == f"max_frames {FRAMES} reached"
    assert sum(summary["time_per_mode_s"].values()) == pytest.approx((FRAMES - 1) / 10, abs=0.01)
    assert {"detect", "zone", "policy", "control"} <= set(summary["stages"])


def test_empty_room_is_normal_and_the_visitor_at_the_table_stops_the_arm(replay):
    events, _, _ = replay
    assert events[0]["detections"] == [] and events[0]["mode"] == "normal"
    in_critical = [e for e in events if any(z["zone"] == "critical" for z in e["zones"])]
    assert len(in_critical) > 50, "the visitor stands at the middle table for several seconds"
    assert all(e["mode"] == "stop" for e in in_critical), "STOP in every such frame"
    assert events[300]["mode"] == "stop"  # SOURCES.md: frame 300 has one person, mid


def test_normal_again_only_t_buffer_after_the_last_person(replay):
    events, _, _ = replay
    last_seen = None
    for e in events:
        if e["detections"]:
            last_seen = e["t"]
        if e["mode"] == "normal" and last_seen is not None:
            assert e["t"] - last_seen >= T_BUFFER - 1e-9, e["frame"]
    stop_frames = [e["frame"] for e in events if e["mode"] == "stop"]
    after = events[stop_frames[-1] + 1 :] if stop_frames else []
    normal = [e for e in after if e["mode"] == "normal"]
    if normal:  # the visitor left within the replay: NORMAL exactly T_buffer after them
        first = normal[0]
        last_detection = max(e["t"] for e in events[: first["frame"]] if e["detections"])
        assert first["t"] - last_detection == pytest.approx(T_BUFFER, abs=0.11)


def test_events_agree_with_zones_and_the_robot_log(replay):
    events, robot, _ = replay
    for e in events:
        for z in e["zones"]:
            x1, _, x2, _ = e["detections"][z["det"]]["box"]
            if z["zone"] == "critical":
                assert x2 >= 768 / 4 - 0.1 and x1 <= 3 * 768 / 4 + 0.1
        commanded = e["command"]
        if commanded:
            assert commanded["mode"] == e["mode"]
    sent = [r["command"] for r in robot if "command" in r]
    in_events = [e["command"] for e in events if e["command"]]
    assert sent[: len(in_events)] == in_events
    assert sent[-1]["mode"] == "stop", "the run ends with the arm stopped"
