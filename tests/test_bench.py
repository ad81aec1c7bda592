"""`fencekit bench` runs and writes its report (speed itself is never asserted in tests)."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
from scene_model import build_scene_model


def test_bench_quick_writes_a_report(tmp_path):
    model = build_scene_model(tmp_path / "scene.onnx")
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 180))
    for i in range(30):
        writer.write(np.full((180, 320, 3), 255 if 10 <= i < 20 else 0, np.uint8))
    writer.release()
    out, raw = tmp_path / "PERFORMANCE.md", tmp_path / "bench.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "fencekit",
            "-q",
            "bench",
            "--quick",
            "--frames",
            "20",
            "--model",
            str(model),
            "--video",
            str(video),
            "--out",
            str(out),
            "--json-out",
            str(raw),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = out.read_text()
    for heading in (
        "# Performance",
        "## 1. Throughput",
        "## 2. Framework overhead",
        "## 3. Latency",
        "## 4. Duration solver",
    ):
        assert heading in report
    assert "fencekit bench --quick --frames 20" in report, "the exact command is recorded"
    results = json.loads(raw.read_text())
    assert results["machine"]["cores"] and results["throughput"]["rounds"]
    assert results["overhead"]["overhead_ms"]["n"] > 0
    assert "cvxpy-osqp (fast)" in results["solver"]["solvers"]


def test_bench_names_a_missing_model(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "fencekit",
            "bench",
            "--model",
            str(tmp_path / "none.onnx"),
            "--video",
            str(tmp_path / "none.mp4"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and f"--model: {tmp_path / 'none.onnx'} not found" in proc.stderr
