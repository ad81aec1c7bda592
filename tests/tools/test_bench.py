"""`fencekit bench` runs and writes its report (speed itself is never asserted in tests)."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from conftest import modules_loaded_by, shared_path
from hypothesis import example, given
from hypothesis import strategies as st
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
        "# `fencekit bench` (",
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


def _runtime_result() -> dict:
    """A made-up section 9 result: the shape `bench.runtimes.speed` returns."""

    def stats(p50: float) -> dict:
        return {"p50": p50, "p99": p50 * 2, "n": 55}

    def lat(inference: float, checked: int = 0) -> dict:
        return {
            "overhead_ms": stats(0.9),
            "capture_to_command_ms": stats(inference + 2),
            "prepare_ms": stats(1.1),
            "inference_ms": stats(inference),
            "checked_frames": checked,
        }

    rows = {"onnxruntime f32": 47.0, "openvino f32": 38.6, "openvino bf16 + f32 check": 15.9}
    ratio = {
        "ratio_median": 1.0,
        "ratio_min": 0.9,
        "ratio_max": 1.1,
        "extra_cpu_ms_median": 0.5,
        "run_ms_median": 16.0,
        "gap_ms_median": 0.8,
    }
    return {
        "machine": {"cpu": "Test CPU", "cores": 2, "onnxruntime": "1", "openvino": "2"},
        "inference": {
            "rows": {
                n: {"ms": ms, "round_min_ms": ms, "round_max_ms": ms, "rounds": 15}
                for n, ms in rows.items()
            }
        },
        "latency": {
            "onnxruntime f32": lat(47.0),
            "openvino f32": lat(38.6),
            "openvino bf16 + f32 check": lat(16.0, checked=2),
        },
        "end_to_end": {
            "openvino bf16 + f32 check": {
                "throughput": {
                    "bare_fps_median": 60.0,
                    "video_fps_median": 57.0,
                    **dict.fromkeys(
                        ["video", "thread", "inline", "thread_vs_video", "inline_vs_video"], ratio
                    ),
                }
            }
        },
        "lost": {"onnxruntime f32": 0, "openvino f32": 0, "openvino bf16 + f32 check": 0},
        "accurate": ["onnxruntime f32", "openvino bf16 + f32 check", "openvino f32"],
        "fastest_accurate": "openvino bf16 + f32 check",
        "fastest": "openvino bf16 + f32 check",
        "load_average": {"start": [0.5, 0.4, 0.3], "end": [1.0, 0.6, 0.4]},
    }


def test_runtimes_section_is_every_setting_side_by_side_with_machine_and_load():
    from fencekit_tools.bench.report import SECTION_RUNTIMES, runtimes_section

    text = "\n".join(runtimes_section(_runtime_result(), "Measured now."))
    assert text.startswith(SECTION_RUNTIMES) and "Measured now." in text
    assert "Test CPU, 2 cores" in text and "[0.5, 0.4, 0.3] at the start" in text
    rows = [line for line in text.splitlines() if line.startswith("| openvino")]
    assert rows[0].startswith("| openvino bf16 + f32 check | 15.9 (15.9–15.9) | 0 | 16.0 ms")
    assert "**18.0** / 36.0 ms | 2 of 60 |" in rows[0]
    assert "below the paper's 31.4 ms (Jetson Orin Nano GPU) in this run: " in text
    assert "in this run: openvino bf16 + f32 check." in text.replace("\n", " ")


def test_runtimes_section_names_the_settings_this_cpu_cannot_run_and_the_extra_cpu():
    from fencekit_tools.bench.report import runtimes_section

    result = _runtime_result()
    result["inference"]["skipped"] = ["openvino bf16", "openvino f16"]
    result["machine"]["openvino_cpu"] = ["FP32", "INT8"]
    e2e = result["end_to_end"]["openvino bf16 + f32 check"]["throughput"]
    e2e["video"] = {**e2e["video"], "extra_cpu_ms_median": 1.5}
    e2e["thread"] = {**e2e["thread"], "extra_cpu_ms_median": 2.5}
    e2e["inline"] = {**e2e["inline"], "extra_cpu_ms_median": 3.5}
    e2e["thread_vs_video"] = {**e2e["thread"], "ratio_median": 0.97}
    text = "\n".join(runtimes_section(result))
    assert (
        "Not run: openvino bf16, openvino f16 (this CPU's OpenVINO capabilities: FP32, INT8)"
        in text
    )
    (row,) = [
        line for line in text.splitlines() if line.startswith("| openvino bf16 + f32 check | 60.0")
    ]
    assert row == (
        "| openvino bf16 + f32 check | 60.0 / 57.0 | 1.0 (0.9–1.1) | 1.0 (0.9–1.1); 1.0 (0.9–1.1) "
        "| 0.97 (0.9–1.1); 1.0 (0.9–1.1) | 1.5; 2.5; 3.5 | 16.0; 0.8 ms (5.0%); 16.0; 0.8 ms |"
    )


def test_throughput_rounds_time_every_mode_and_the_gap_between_inferences(tmp_path):
    """A real (tiny) run of the section 9 throughput: four modes a round, each round starting
    one mode later, and the pipeline's serial gap measured between real inferences."""
    pytest.importorskip("openvino", reason="needs the openvino extra (CI installs it)")
    shared = shared_path("models", "yolov8n_f32.onnx").parents[1]
    shared_path("video", "one-by-one-person-detection.mp4")
    from fencekit_tools.bench import runtimes

    setting = next(s for s in runtimes.SETTINGS if s.name == "openvino f32 224x384")
    t = runtimes.EndToEnd(setting, shared, tmp_path).throughput(rounds=2, frames=12)
    assert list(t["rounds"][0])[:2] == ["bare_fps", "bare_cpu_ms"]
    assert list(t["rounds"][1])[:2] == ["video_fps", "video_cpu_ms"]  # the next mode first
    for r in t["rounds"]:
        assert all(r[f"{m}_fps"] > 0 for m in ("bare", "video", "inline", "thread"))
        for mode in ("inline", "thread"):
            assert 0 < r[f"{mode}_gap_ms"] < r[f"{mode}_run_ms"]
    (row,) = runtimes.throughput_markdown({setting.name: {"throughput": t}})[2:]
    assert row.startswith(f"| {setting.name} | {t['bare_fps_median']} / ")


# --- bench.pipeline: `fencekit run` against the application's own loop ---

thread_seconds = st.dictionaries(
    st.integers(1, 50), st.floats(0, 100, allow_nan=False, allow_infinity=False), max_size=8
)


@given(before=thread_seconds, after=thread_seconds, frames=st.integers(1, 500))
@example(before={1: 2.0}, after={1: 2.0, 2: 0.5}, frames=10)  # a thread born in between
def test_per_thread_cpu_counts_every_busy_thread_once(before, after, frames):
    """Each thread that used CPU between the snapshots is in the table once, busiest first;
    Python threads by name, the others as `native N`."""
    from fencekit_tools.bench.pipeline import per_thread

    names = {tid: "MainThread" if tid == 1 else f"py-{tid}" for tid in after if tid % 2}
    table = per_thread(before, after, names, frames)
    busy = {tid: after[tid] - before.get(tid, 0.0) for tid in after}
    busy = {tid: s for tid, s in busy.items() if s > 0}
    assert len(table) == len(busy)
    assert list(table.values()) == sorted(table.values(), reverse=True)
    natives = [k for k in table if k.startswith("native ")]
    assert natives == [f"native {i}" for i in range(1, len(natives) + 1)]
    assert len(natives) == sum(tid not in names for tid in busy)


def _pipeline_round(load: float, ratio: float) -> dict:
    row = {
        "floor": {"fps": 10.0, "inference_ms": 80.0},
        "fencekit": {
            "fps": 10.0 * ratio,
            "inference_ms": 81.0,
            "thread_cpu_ms": {"fencekit-perception": 80.0, "MainThread": 2.0},
        },
        "ratio": ratio,
        "overhead_ms": {"p50": 1.5, "p99": 3.0, "n": 40},
        "letterbox_ms": {"p50": 0.7, "p99": 1.0, "n": 40},
        "pipeline_ms": {"p50": 0.8, "p99": 2.0, "n": 40},
    }
    return {"load_start": [load, 1.0, 1.0], "load_end": [load, 1.0, 1.0], "onnxruntime int8": row}


def test_pipeline_table_gives_each_tree_its_median_ratio_rounds_and_load():
    from fencekit_tools.bench.pipeline import markdown, summary

    rounds = [_pipeline_round(1.5, 0.9), _pipeline_round(2.5, 1.0), _pipeline_round(3.5, 0.98)]
    result = {"rounds": {"before": rounds, "after": rounds[::-1]}}
    settings = ("onnxruntime int8",)
    s = summary(rounds, settings)["onnxruntime int8"]
    assert s["ratio_median"] == 0.98 and s["ratios"] == [0.9, 1.0, 0.98]
    assert s["overhead_p50_ms_median"] == 1.5 and s["letterbox_p50_ms_median"] == 0.7
    text = markdown(result, settings)
    assert "| before | onnxruntime int8 | **0.98** (0.9, 1.0, 0.98) |" in text
    assert "| after | onnxruntime int8 | **0.98** (0.98, 1.0, 0.9) |" in text
    assert "1.5, 2.5, 3.5 |" in text, "the load of every round is beside the figures"
    assert "fencekit-perception 80.0, MainThread 2.0" in text


def test_a_tree_whose_run_fails_is_named(tmp_path):
    from fencekit_tools.bench.pipeline import run_trees

    broken = tmp_path / "broken"
    (broken / "fencekit").mkdir(parents=True)  # an empty package: nothing to import
    (broken / "plugins").mkdir()
    with pytest.raises(RuntimeError, match="tree broken:"):
        run_trees({"broken": broken}, ("onnxruntime int8",), tmp_path, 1, 2, 0)


def test_baseline_is_only_for_the_pipeline_comparison(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "fencekit", "-q", "bench", "--baseline", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "--baseline: only with --pipeline-only" in proc.stderr


def test_a_pipeline_round_times_the_floor_fencekit_and_the_overhead(tmp_path):
    """A real (tiny) round on the shared model and video: both modes, the ratio of their
    frame rates, every thread's CPU inside fencekit and the overhead split in two."""
    shared = shared_path("models", "yolov8n_int8.onnx").parents[1]
    shared_path("video", "one-by-one-person-detection.mp4")
    from fencekit_tools.bench.pipeline import one_round

    out = one_round(("onnxruntime int8",), shared, 4, 4, floor_first=False)
    row = out["onnxruntime int8"]
    assert list(row)[:2] == ["fencekit", "floor"], "the order asked for"
    assert row["ratio"] == round(row["fencekit"]["fps"] / row["floor"]["fps"], 3) > 0
    # the thread that runs inference always shows; a thread under one clock tick (10 ms) of
    # CPU in 4 frames, as the main thread can be, is left out
    threads = row["fencekit"]["thread_cpu_ms"]
    assert "fencekit-perception" in threads and all(ms > 0 for ms in threads.values()), threads
    assert row["overhead_ms"]["n"] == row["letterbox_ms"]["n"] == row["pipeline_ms"]["n"] == 4
    assert len(out["load_start"]) == len(out["load_end"]) == 3


def test_the_replay_bench_times_serial_its_floor_and_the_cluster_on_the_same_cells(tmp_path):
    """One tiny round of `python -m fencekit_tools.bench.replay --only simulated`: the floor's
    two halves hold every cell of the manifest once, and the report says whether the three
    commands decided alike (the comparison, not the speed, is what is asserted)."""
    from fencekit_tools.bench.replay import half_manifests, simulated_manifest

    manifest = simulated_manifest(tmp_path, 40.0)
    tree = yaml_load(manifest)
    halves = [yaml_load(h) for h in half_manifests(manifest)]
    assert [r["id"] for h in halves for r in h["recordings"]] == [
        r["id"] for r in tree["recordings"]
    ]
    assert all(h["configs"] == tree["configs"] for h in halves)

    report = tmp_path / "replay.md"
    bench = [sys.executable, "-m", "fencekit_tools.bench.replay", "--only", "simulated"]
    proc = subprocess.run(
        [*bench, "--rounds", "1", "--seconds", "40", "--out", str(report)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = report.read_text()
    assert "--rounds 1 --seconds 40" in text and "12 cells of 40 s clips, 7200 frames" in text
    row = next(line for line in text.splitlines() if line.startswith("| 0 |"))
    assert row.split("|")[7].strip() == "yes", row


def yaml_load(path):
    import yaml

    return yaml.safe_load(path.read_text())
