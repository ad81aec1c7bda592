"""How `fencekit replay` scales on two local workers, with and without the stage workers'
spin, measured in one run so the ratios share the machine's load.

    nice -n 15 .venv/bin/python docs/measurements/replay-scaling-2026-12-23.py [--rounds 2]
        [--real-frames 20] [--only simulated|real]

Simulated detector (no inference), 4 scenario recordings x 3 configs (the manifest of
tools/bench/replay.py): `fencekit replay --serial` against `--workers 2`, each twice:
as the core is, and with `fencekit.worker.SPIN_S = 0` in every process (what the core
change proposed in docs/measurements/replay-scaling-2026-12-23.md does for a replay: a
sitecustomize in a temporary folder on PYTHONPATH sets it, in the client and in the
workers alike). Rounds alternate the four commands (A B C D A B C D ...) so that a change
of load falls on all of them. Every command's CPU (user + system, all its processes) is
counted, and `uptime` is read before and after each.

Real detector (YOLOv8n int8 from ../shared): `fencekit replay --workers 2` against the same
12 cells as plain `fencekit run`s in two lanes side by side, as tools/bench/replay.py does.

Prints one JSON line per command and a summary; nothing here is pass/fail.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from fencekit_tools.bench import replay as bench

NO_SPIN = "import fencekit.worker\nfencekit.worker.SPIN_S = 0.0\n"


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def timed(args: list[str], env: dict[str, str] | None = None) -> dict[str, Any]:
    before = uptime()
    cpu0, t0 = bench._children_cpu(), time.perf_counter()
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    wall = time.perf_counter() - t0
    return {
        "wall_s": round(wall, 2),
        "cpu_s": round(bench._children_cpu() - cpu0, 2),
        "uptime_before": before,
        "uptime_after": uptime(),
    }


def simulated(folder: Path, rounds: int) -> dict[str, Any]:
    manifest = bench.simulated_manifest(folder)
    patch = folder / "no-spin"
    patch.mkdir()
    (patch / "sitecustomize.py").write_text(NO_SPIN)
    no_spin = {**os.environ, "PYTHONPATH": str(patch)}
    variants = {
        "serial": (["--serial"], None),
        "cluster": (["--workers", "2"], None),
        "serial, no spin": (["--serial"], no_spin),
        "cluster, no spin": (["--workers", "2"], no_spin),
    }
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in variants}
    digests: dict[str, dict[str, str]] = {}
    for r in range(rounds):
        for name, (options, env) in variants.items():
            out = folder / f"{name.replace(', ', '-').replace(' ', '-')}-{r}"
            args = [bench.FENCEKIT, "-q", "replay", str(manifest), "--out", str(out)]
            one = timed([*args, "--no-figure", *options], env)
            runs[name].append(one)
            digests[f"{name} {r}"] = bench._decisions(out)
            print(json.dumps({"simulated": name, "round": r, **one}), flush=True)
    start = []
    for env in (None, no_spin):
        code = (
            "from fencekit_tools.replay import fleet, cell\n"
            "with fleet.local_cluster(2) as c: c.run(cell.environment)\n"
        )
        start.append(timed([sys.executable, "-c", code], env))
    reference = next(iter(digests.values()))
    return {
        "runs": runs,
        "cluster_start": start,
        "same": all(d == reference for d in digests.values()),
        "cells": len(reference),
        "frames": bench._frames(folder / "serial-0"),
    }


def real(folder: Path, frames: int) -> dict[str, Any]:
    bench.REAL_FRAMES = frames
    return bench.real(folder)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--real-frames", type=int, default=20)
    parser.add_argument("--only", choices=["simulated", "real"])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="fencekit-replay-scaling-") as tmp:
        if args.only in (None, "simulated"):
            (Path(tmp) / "sim").mkdir()
            sim = simulated(Path(tmp) / "sim", args.rounds)
            summary = {
                name: {
                    "wall_s": [r["wall_s"] for r in runs],
                    "cpu_s": [r["cpu_s"] for r in runs],
                }
                for name, runs in sim["runs"].items()
            }
            ratios = {}
            for r in range(args.rounds):
                for spin in ("", ", no spin"):
                    s = sim["runs"][f"serial{spin}"][r]["wall_s"]
                    c = sim["runs"][f"cluster{spin}"][r]["wall_s"]
                    ratios.setdefault(f"cluster/serial{spin}", []).append(round(c / s, 3))
                s0 = sim["runs"]["serial"][r]["wall_s"]
                c1 = sim["runs"]["cluster, no spin"][r]["wall_s"]
                ratios.setdefault("cluster no spin / serial as is", []).append(round(c1 / s0, 3))
            print(
                json.dumps(
                    {
                        "simulated_summary": summary,
                        "ratios": ratios,
                        "median_ratios": {k: statistics.median(v) for k, v in ratios.items()},
                        "cluster_start": sim["cluster_start"],
                        "same": sim["same"],
                        "cells": sim["cells"],
                        "frames": sim["frames"],
                    }
                ),
                flush=True,
            )
        if args.only in (None, "real"):
            (Path(tmp) / "real").mkdir()
            before = uptime()
            rl = real(Path(tmp) / "real", args.real_frames)
            print(json.dumps({"real": rl, "uptime_before": before, "uptime_after": uptime()}))


if __name__ == "__main__":
    main()
