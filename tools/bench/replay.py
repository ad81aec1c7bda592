"""How `fencekit replay` scales: serial vs a 2-worker LocalCluster, and against plain runs.

Two measurements, each the wall time of whole commands as a user runs them (process
start, cluster start, model loads and all):

1. Simulated detector (no inference): 4 scenario recordings x 3 configs, `fencekit
   replay --serial` against `fencekit replay --workers 2`. With two cores the floor is
   0.5 (perfect halving); the target is <= 0.6.
2. The real detector (YOLOv8n int8 from ../shared): 4 clips of the shared video x 3
   configs, `fencekit replay --workers 2` against the same 12 (recording, config) runs as
   plain `fencekit run`s in two lanes side by side (6 runs one after another in each).
   Inference already fills both cores, so two runs side by side are the floor here; the
   target is <= 1.1x their time.

    python -m fencekit_tools.bench.replay [--out docs/measurements/replay-2026-12-23.md]

Appends a dated section to the report, with the CPU named; nothing here is pass/fail.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from .common import cpu_name

ROOT = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("FENCEKIT_SHARED") or ROOT.parent / "shared")
FENCEKIT = str(Path(sys.executable).parent / "fencekit")
DEFAULT_OUT = ROOT / "docs" / "measurements" / f"replay-{dt.date.today().isoformat()}.md"
SIM_SECONDS = 480.0
"""Each simulated recording's length (15 fps): long enough that a cell, not the start of
the cluster, is what is timed."""
REAL_FRAMES = 40
"""Frames of each real-detector clip."""


def _walker(t0: float, x0: float, x1: float) -> dict[str, Any]:
    mid = (x0 + x1) / 2
    path = [[t0, x0, 420], [t0 + 4, mid, 420], [t0 + 8, mid, 420], [t0 + 12, x1, 420]]
    return {"size": [160, 440], "path": path}


def simulated_manifest(folder: Path, seconds: float = SIM_SECONDS) -> Path:
    scene = {"plugin": "scenario", "fps": 15, "duration": seconds}
    walkers = [
        [_walker(10 + 40 * k, -80, 1360) for k in range(int(seconds // 40))],
        [_walker(20 + 40 * k, 1360, -80) for k in range(int(seconds // 40))],
        [_walker(5 + 30 * k, -80, 900) for k in range(int(seconds // 30))],
        [],
    ]
    tree = {
        "name": "bench-simulated",
        "recordings": [
            {"id": f"scene-{i}", "source": {**scene, "people": people}}
            for i, people in enumerate(walkers)
        ],
        "configs": [
            {"id": "paper", "detector": {"plugin": "simulated"}},
            {"id": "whole-frame", "detector": {"plugin": "simulated"}, "zoner": "whole-frame"},
            {
                "id": "misses",
                "detector": {"plugin": "simulated", "miss_rate": 0.1, "seed": 2},
                "policy": {"stop_release_s": 0.0},
            },
        ],
    }
    path = folder / "simulated.yaml"
    path.write_text(yaml.safe_dump(tree, sort_keys=False))
    return path


def real_manifest(folder: Path, frames: int = REAL_FRAMES) -> Path:
    video = SHARED / "video" / "one-by-one-person-detection.mp4"
    model = SHARED / "models" / "yolov8n_int8.onnx"
    for needed in (video, model):
        if not needed.exists():
            raise SystemExit(f"bench replay: needs {needed} (the shared data; FENCEKIT_SHARED)")
    detector = {"plugin": "yolov8-onnx", "model": str(model)}
    tree = {
        "name": "bench-real",
        "max_frames": frames,
        "recordings": [
            {"id": f"clip-{k}", "source": {"plugin": "video", "path": str(video), "start_s": 8 * k}}
            for k in range(4)
        ],
        "configs": [
            {"id": "paper", "detector": detector},
            {"id": "whole-frame", "detector": detector, "zoner": "whole-frame"},
            {"id": "tau-0.5", "detector": {**detector, "tau": 0.5}},
        ],
    }
    path = folder / "real.yaml"
    path.write_text(yaml.safe_dump(tree, sort_keys=False))
    return path


CPU_S: dict[str, float] = {}
"""CPU seconds (user + system) of each timed command and every process it waited for."""


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _timed(args: list[str], label: str | None = None) -> float:
    cpu0, t0 = _children_cpu(), time.perf_counter()
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    if label:
        CPU_S[label] = _children_cpu() - cpu0
    return wall


def _replay(manifest: Path, out: Path, label: str, *options: str) -> float:
    return _timed(
        [FENCEKIT, "-q", "replay", str(manifest), "--out", str(out), "--no-figure", *options],
        label,
    )


def _decisions(out: Path) -> dict[str, str]:
    from fencekit_tools.replay import store

    return {
        f"{p.parent.name}/{p.stem}": r.decisions_sha256
        for p in sorted((out / "cells").glob("*/*.jsonl"))
        if (r := store.read_result(p)) is not None
    }


def cluster_start_s() -> float:
    """The fixed cost: a 2-worker LocalCluster started, its workers' fencekit imported, and
    closed, with no cell."""
    code = (
        "from fencekit_tools.replay import fleet, cell\n"
        "with fleet.local_cluster(2) as c: c.run(cell.environment)\n"
    )
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
    return time.perf_counter() - t0


def simulated(folder: Path) -> dict[str, Any]:
    manifest = simulated_manifest(folder)
    serial = _replay(manifest, folder / "serial", "sim-serial", "--serial")
    cluster = _replay(manifest, folder / "cluster", "sim-cluster", "--workers", "2")
    same = _decisions(folder / "serial") == _decisions(folder / "cluster")
    frames = _frames(folder / "serial")
    return {
        "serial_s": serial,
        "cluster_s": cluster,
        "ratio": cluster / serial,
        "same": same,
        "frames": frames,
        "cells": len(_decisions(folder / "serial")),
        "cluster_start_s": cluster_start_s(),
        "serial_cpu_s": CPU_S["sim-serial"],
        "cluster_cpu_s": CPU_S["sim-cluster"],
    }


def _frames(out: Path) -> int:
    from fencekit_tools.replay import store

    return sum(
        r.summary["frames"]
        for p in (out / "cells").glob("*/*.jsonl")
        if (r := store.read_result(p)) is not None
    )


def real(folder: Path) -> dict[str, Any]:
    from fencekit_tools.replay.manifest import load_manifest

    from fencekit.registry import load_registry

    manifest = real_manifest(folder)
    plan = load_manifest(manifest, load_registry())
    runs = []
    for cell in plan.cells():
        config = folder / f"run-{cell.recording.id}-{cell.config.id}.yaml"
        config.write_text(yaml.safe_dump(cell.task()["tree"], sort_keys=False))
        runs.append([FENCEKIT, "-q", "run", str(config), "--max-frames", str(REAL_FRAMES)])
    lanes = [" && ".join(" ".join(a) for a in runs[k::2]) for k in (0, 1)]
    side_by_side = _timed(["bash", "-c", f"({lanes[0]}) & ({lanes[1]}); wait"], "side-by-side")
    cluster = _replay(manifest, folder / "cluster", "real-cluster", "--workers", "2")
    one_lane = _timed(["bash", "-c", lanes[0]], "one-lane")
    return {
        "side_by_side_s": side_by_side,
        "one_lane_s": one_lane,
        "cluster_s": cluster,
        "ratio": cluster / side_by_side,
        "frames": _frames(folder / "cluster"),
        "cells": len(runs),
        "side_by_side_cpu_s": CPU_S["side-by-side"],
        "one_lane_cpu_s": CPU_S["one-lane"],
        "cluster_cpu_s": CPU_S["real-cluster"],
    }


def markdown(sim: dict[str, Any] | None, rl: dict[str, Any] | None, command: str) -> str:
    now = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    load = " / ".join(f"{x:.1f}" for x in os.getloadavg())
    lines = [
        f"## {now}",
        "",
        f"CPU: {cpu_name()}, {os.cpu_count()} cores, shared with other work while measured "
        f"(load average {load} at the end). Command: `{command}`. Wall time of whole commands, "
        "process and cluster start included.",
        "",
    ]
    if sim:
        lines += [
            f"Simulated detector (no inference), {sim['cells']} cells, {sim['frames']} frames:",
            "",
            "| run | wall s | ratio to serial | CPU s (all processes) |",
            "| --- | --- | --- | --- |",
            f"| `fencekit replay --serial` | {sim['serial_s']:.1f} | 1.00 | "
            f"{sim['serial_cpu_s']:.1f} |",
            f"| `fencekit replay --workers 2` | {sim['cluster_s']:.1f} | {sim['ratio']:.2f} | "
            f"{sim['cluster_cpu_s']:.1f} |",
            "",
            f"Of the cluster's time, {sim['cluster_start_s']:.1f} s is fixed: starting a 2-worker "
            "LocalCluster, importing fencekit in its workers and closing it, with no cell.",
            "",
            f"Target <= 0.6 (floor 0.5 on two cores); decisions identical to the serial run: "
            f"{'yes' if sim['same'] else 'NO'}.",
            "",
        ]
    if rl:
        lines += [
            f"YOLOv8n int8 (onnxruntime), {rl['cells']} cells, {rl['frames']} frames:",
            "",
            "| run | wall s | ratio to two runs side by side | CPU s (all processes) |",
            "| --- | --- | --- | --- |",
            f"| 6 of the 12 as plain `fencekit run`s, one after another | {rl['one_lane_s']:.1f} | "
            f"{rl['one_lane_s'] / rl['side_by_side_s']:.2f} (half the work) | "
            f"{rl['one_lane_cpu_s']:.1f} |",
            f"| the 12 as plain `fencekit run`s, two lanes of 6 side by side | "
            f"{rl['side_by_side_s']:.1f} | 1.00 | {rl['side_by_side_cpu_s']:.1f} |",
            f"| `fencekit replay --workers 2` | {rl['cluster_s']:.1f} | {rl['ratio']:.2f} | "
            f"{rl['cluster_cpu_s']:.1f} |",
            "",
            "Target <= 1.1 (inference fills both cores: two runs side by side are the floor).",
            "",
        ]
    return "\n".join(lines)


def write(text: str, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    if not out.exists():
        head = (
            "# `fencekit replay` scaling\n\n"
            "Written by `python -m fencekit_tools.bench.replay` (tools/bench/replay.py); each "
            "section one run. See docs/FLEET.md for what is measured and why.\n\n"
        )
        out.write_text(head, encoding="utf-8")
    with out.open("a", encoding="utf-8") as f:
        f.write(text + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--only", choices=["simulated", "real"])
    args = parser.parse_args(argv)
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="fencekit-bench-replay-") as tmp:
        folder = Path(tmp)
        if args.only in (None, "simulated"):
            (folder / "sim").mkdir()
            results["simulated"] = simulated(folder / "sim")
            print(json.dumps({"simulated": results["simulated"]}), flush=True)
        if args.only in (None, "real"):
            (folder / "real").mkdir()
            results["real"] = real(folder / "real")
            print(json.dumps({"real": results["real"]}), flush=True)
    command = "python -m fencekit_tools.bench.replay" + (
        f" --only {args.only}" if args.only else ""
    )
    write(markdown(results.get("simulated"), results.get("real"), command), args.out)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
