"""`fencekit run` and `fencekit view` with the views: progress on a terminal, the live page,
and events that name their source item."""

from __future__ import annotations

import json
import os
import pty
import select
import subprocess
import sys
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

IMAGES = 6


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    pytest.importorskip("onnx", reason="the fixture model is built with onnx (the test extra)")
    from onnx_fixture import FakeBox, build_model

    folder = tmp_path_factory.mktemp("onnx")
    return build_model(folder / "person.onnx", [FakeBox(320, 320, 100, 200)])


def config_file(tmp_path: Path, model: Path, images: int = IMAGES, **telemetry) -> Path:
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(images):
        cv2.imwrite(str(folder / f"shot-{k:02d}.png"), np.full((360, 640, 3), 10 * k, np.uint8))
    config = {
        "source": {"plugin": "images", "path": str(folder), "fps": 5},
        "detector": {"plugin": "yolov8-onnx", "model": str(model)},
        "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
        "telemetry": {"events": str(tmp_path / "events.jsonl"), **telemetry},
    }
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def fencekit(*args: str, **options) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "fencekit", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, **options)


def on_a_terminal(*args: str) -> str:
    """Run fencekit with stdout and stderr on a pseudo-terminal; everything it wrote."""
    leader, follower = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "fencekit", *args], stdout=follower, stderr=follower, close_fds=True
    )
    os.close(follower)
    chunks = []
    while True:
        ready, _, _ = select.select([leader], [], [], 60)
        try:
            chunk = os.read(leader, 65536) if ready else b""
        except OSError:  # the terminal closed: the process is gone
            break
        if not chunk:
            break
        chunks.append(chunk)
    os.close(leader)
    assert proc.wait(60) == 0
    return b"".join(chunks).decode(errors="replace")


def test_each_frames_event_names_its_image(tmp_path, model):
    config = config_file(tmp_path, model)
    proc = fencekit("run", str(config))
    assert proc.returncode == 0, proc.stderr[-2000:]
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert [e["item"] for e in events] == [f"shot-{k:02d}.png" for k in range(IMAGES)]
    assert "\r" not in proc.stderr, "no progress line when not on a terminal"
    assert json.loads(proc.stdout)["summary"]["frames"] == IMAGES


def test_a_terminal_shows_progress_and_quiet_does_not(tmp_path, model):
    config = config_file(tmp_path, model)
    shown = on_a_terminal("run", str(config), "--realtime")
    assert f"/{IMAGES} frames" in shown and "fps" in shown and "ETA" in shown, shown
    assert "STOP" in shown, "the mode is on the line"
    quiet = on_a_terminal("-q", "run", str(config))
    assert "frames" not in quiet.split('"summary"')[0], quiet


def test_run_web_serves_the_live_page_while_it_runs(tmp_path, model):
    config = config_file(tmp_path, model, images=10, web={"port": 0})
    proc = subprocess.Popen(
        [sys.executable, "-m", "fencekit", "view", str(config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        url = None
        while url is None:
            line = proc.stderr.readline()
            assert line, "the run ended without saying where the page is"
            if line.startswith("live view: "):
                url = line.split("live view: ", 1)[1].strip()
        status = {"frame": None}
        while status["frame"] is None:  # the page is up before the first frame
            with urllib.request.urlopen(url + "status", timeout=5) as response:
                status = json.loads(response.read())
        assert status["item"].startswith("shot-") and status["mode"] == "stop"
    finally:
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-2000:]
