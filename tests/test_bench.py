"""`fencekit bench` runs and writes its report (speed itself is never asserted in tests)."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
from conftest import modules_loaded_by
from scene_model import build_scene_model


def test_bench_quick_writes_a_report(tmp_path):
    model = build_scene_model(tmp_path / "scene.onnx")
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 180))
    for i in range(30):
        writer.write(np.full((180, 320, 3), 255 if 10 <= i < 20 else 0, np.uint8))
    writer.release()
    out, raw = tmp_path / "PERFORMANCE.md", tmp_path / "bench.json"
    out.write_text("# Performance\n\n## 8. Memory over a simulated day\n\nkept, not re-run\n")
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
    assert report.endswith("## 8. Memory over a simulated day\n\nkept, not re-run\n")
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


def test_importing_the_bench_hook_loads_no_cv2_and_no_pipeline():
    """The CLI imports it at every start (`register_commands`)."""
    heavy = {"cv2", "onnxruntime", "cvxpy", "fencekit.pipeline", "matplotlib"}
    assert not heavy & modules_loaded_by("import fencekit_tools.bench")


def test_simulated_day_writes_its_section_and_keeps_the_others(tmp_path):
    out, raw = tmp_path / "PERFORMANCE.md", tmp_path / "day.json"
    out.write_text("# Performance\n\n## 1. Throughput\n\nkept\n")
    command = [
        sys.executable,
        "-m",
        "fencekit_tools.bench.day",
        "--frames",
        "3000",
        "--sample-every",
        "500",
        "--runstats-frames",
        "2000",
        "--control-frames",
        "3000",
        "--out",
        str(out),
        "--json-out",
        str(raw),
    ]
    for _ in range(2):  # the second run replaces the section
        proc = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
    report = out.read_text()
    assert report.count("## 8. Memory over a simulated day") == 1
    assert "## 1. Throughput\n\nkept" in report and "--frames 3000" in report
    result = json.loads(raw.read_text())
    soak = result["soak"]
    assert soak["frames"] == 3000 and len(soak["samples"]) == 6 and soak["commands"] > 0
    assert result["runstats"]["every_sample_bytes"] > result["runstats"]["histogram_bytes"]
    assert result["control"]["frames"] == 3000 and "Control, to show the soak sees" in report


def test_bench_offers_the_simulated_day():
    out = subprocess.run(
        [sys.executable, "-m", "fencekit", "bench", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "--day" in out.stdout
