"""How `fencekit replay` scales: serial vs a 2-worker LocalCluster, and against plain runs.

Two measurements, each the wall time of whole commands as a user runs them (process
start, cluster start, model loads and all):

1. Simulated detector (no inference): 4 scenario recordings x 3 configs. In each round,
   one after another: `fencekit replay --serial`; the floor, two `--serial` replays side by
   side, each of half the recordings (what two processes on this machine do with the
   same cells, no Dask); and `fencekit replay --workers 2`. Rounds alternate so a change
   in the machine's speed (a shared VM's) moves all three alike; the report gives every
   round and the medians of the ratios. On two cores the ideal is 0.5; the target is
   <= 0.6.
2. The real detector (YOLOv8n int8 from ../shared): 4 clips of the shared video x 3
   configs, `fencekit replay --workers 2` against the same 12 (recording, config) runs as
   plain `fencekit run`s in two lanes side by side (6 runs one after another in each).
   Inference already fills both cores, so two runs side by side are the floor here; the
   target is <= 1.1x their time.

    python -m fencekit_tools.bench.replay [--only simulated] [--rounds 3] [--seconds 1920]

Appends a dated section to docs/measurements/replay-DATE.md, with the CPU named; nothing
here is pass/fail.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import resource
import statistics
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
SIM_SECONDS = 1920.0
"""Each simulated recording's length (15 fps, 28 800 frames): 32 minutes, a recorder's
segment. A cluster's start and close take about 1.5 s more than a serial run's start (two
interpreters importing Dask, the scheduler, the close); against 480 s clips (the
earlier default, 12 cells of about 1.6 s) that fixed cost was a tenth of the cluster's
time, and the bench measured the start more than the scaling. `--seconds` sets it."""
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


def _replay_args(manifest: Path, out: Path, *options: str) -> list[str]:
    return [FENCEKIT, "-q", "replay", str(manifest), "--out", str(out), "--no-figure", *options]


def _replay(manifest: Path, out: Path, label: str, *options: str) -> float:
    return _timed(_replay_args(manifest, out, *options), label)


def _lanes(lanes: list[list[list[str]]], label: str) -> float:
    """Lanes side by side, each its commands one after another; the time until all end.
    A command that fails ends its lane, and the whole raises once every lane has ended."""
    chains = [" && ".join(" ".join(command) for command in lane) for lane in lanes]
    started = " ".join(f"({chain}) & pids+=($!);" for chain in chains)
    waits = 'rc=0; for p in "${pids[@]}"; do wait "$p" || rc=1; done; exit $rc'
    script = f"pids=(); {started} {waits}"
    return _timed(["bash", "-c", script], label)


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


def half_manifests(manifest: Path) -> list[Path]:
    """The manifest's recordings in two halves, each with every config: the floor's input."""
    tree = yaml.safe_load(manifest.read_text())
    recordings = tree["recordings"]
    middle = len(recordings) // 2
    paths = []
    for k, part in enumerate((recordings[:middle], recordings[middle:])):
        path = manifest.with_name(f"{manifest.stem}-half-{k}.yaml")
        half = {**tree, "name": f"{tree['name']}-half-{k}", "recordings": part}
        path.write_text(yaml.safe_dump(half, sort_keys=False))
        paths.append(path)
    return paths


def simulated(folder: Path, seconds: float = SIM_SECONDS, rounds: int = 3) -> dict[str, Any]:
    manifest = simulated_manifest(folder, seconds)
    halves = half_manifests(manifest)
    rows = []
    for r in range(rounds):
        load = os.getloadavg()[0]
        serial_out, cluster_out = folder / f"serial-{r}", folder / f"cluster-{r}"
        half_outs = [folder / f"half-{k}-{r}" for k in range(len(halves))]
        serial = _replay(manifest, serial_out, "sim-serial", "--serial")
        pair = _lanes(
            [[_replay_args(h, o, "--serial")] for h, o in zip(halves, half_outs, strict=True)],
            "sim-pair",
        )
        cluster = _replay(manifest, cluster_out, "sim-cluster", "--workers", "2")
        decided = _decisions(serial_out)
        halves_decided = {k: v for o in half_outs for k, v in _decisions(o).items()}
        rows.append(
            {
                "serial_s": serial,
                "pair_s": pair,
                "cluster_s": cluster,
                "serial_cpu_s": CPU_S["sim-serial"],
                "pair_cpu_s": CPU_S["sim-pair"],
                "cluster_cpu_s": CPU_S["sim-cluster"],
                "same": decided == _decisions(cluster_out) == halves_decided,
                "load": load,
            }
        )
        print(json.dumps({"round": r, **rows[-1]}), flush=True)
    return {
        "rows": rows,
        "seconds": seconds,
        "frames": _frames(folder / "serial-0"),
        "cells": len(_decisions(folder / "serial-0")),
        "ratio": statistics.median(row["cluster_s"] / row["serial_s"] for row in rows),
        "pair_ratio": statistics.median(row["pair_s"] / row["serial_s"] for row in rows),
        "over_pair": statistics.median(row["cluster_s"] / row["pair_s"] for row in rows),
        "cluster_start_s": cluster_start_s(),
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
    lanes = [runs[0::2], runs[1::2]]
    side_by_side = _lanes(lanes, "side-by-side")
    cluster = _replay(manifest, folder / "cluster", "real-cluster", "--workers", "2")
    one_lane = _lanes(lanes[:1], "one-lane")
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
        f"CPU: {cpu_name()}, {os.cpu_count()} cores; load average {load} at the end (the "
        f"bench's own processes count in it; more is other work). Command: `{command}`. Wall "
        "time of whole commands, process and cluster start included.",
        "",
    ]
    if sim:
        lines += [
            f"Simulated detector (no inference): {sim['cells']} cells of {sim['seconds']:g} s "
            f"clips, {sim['frames']} frames; {len(sim['rows'])} rounds, each the three commands "
            "one after another (the floor: two `--serial` replays side by side, each of half "
            "the recordings):",
            "",
            "| round | `--serial` s | floor s (/ serial) | `--workers 2` s (/ serial) | "
            "cluster / floor | CPU s: serial, floor, cluster | decisions identical | "
            "load before |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for r, row in enumerate(sim["rows"]):
            lines.append(
                f"| {r} | {row['serial_s']:.1f} | {row['pair_s']:.1f} "
                f"({row['pair_s'] / row['serial_s']:.3f}) | {row['cluster_s']:.1f} "
                f"({row['cluster_s'] / row['serial_s']:.3f}) | "
                f"{row['cluster_s'] / row['pair_s']:.3f} | {row['serial_cpu_s']:.1f}, "
                f"{row['pair_cpu_s']:.1f}, {row['cluster_cpu_s']:.1f} | "
                f"{'yes' if row['same'] else 'NO'} | {row['load']:.2f} |"
            )
        lines += [
            "",
            f"Medians: the cluster **{sim['ratio']:.3f}** of the serial time (target <= 0.6, "
            f"ideal 0.5); the floor {sim['pair_ratio']:.3f}; the cluster "
            f"{sim['over_pair']:.3f} of the floor (what Dask adds). A 2-worker LocalCluster "
            f"started, its workers' fencekit imported and closed, with no cell: "
            f"{sim['cluster_start_s']:.1f} s.",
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
    parser.add_argument("--rounds", type=int, default=3, help="simulated: rounds (default 3)")
    parser.add_argument(
        "--seconds", type=float, default=SIM_SECONDS, help="simulated: each clip's length"
    )
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.seconds < 40:
        parser.error("--rounds must be >= 1 and --seconds >= 40 (one walker's pass)")
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="fencekit-bench-replay-") as tmp:
        folder = Path(tmp)
        if args.only in (None, "simulated"):
            (folder / "sim").mkdir()
            results["simulated"] = simulated(folder / "sim", args.seconds, args.rounds)
            print(json.dumps({"simulated": results["simulated"]}), flush=True)
        if args.only in (None, "real"):
            (folder / "real").mkdir()
            results["real"] = real(folder / "real")
            print(json.dumps({"real": results["real"]}), flush=True)
    command = "python -m fencekit_tools.bench.replay" + (
        f" --only {args.only}" if args.only else ""
    )
    if args.only != "real":
        command += f" --rounds {args.rounds} --seconds {args.seconds:g}"
    write(markdown(results.get("simulated"), results.get("real"), command), args.out)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
