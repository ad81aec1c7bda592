"""`fencekit run` against the loop an application writes without fencekit, per runtime.

The floor is that loop on the same video and detector: read a frame (one FFmpeg thread, as the
video source), letterbox, run, decode the boxes, in one thread. fencekit is `Pipeline.run` on
the same replay as `fencekit run` makes it (decoding inline, every stage, per-frame events
written). The two alternate in short rounds, each starting with the other one than the round
before, because a shared 2-core VM drifts within seconds; every figure is a ratio to the floor
of its own round, and the median of the rounds is reported, with the load average beside each.

Beside the ratio, each fencekit run says where its CPU went: every thread's CPU ms per frame
(/proc/self/task, named by Python's threading where it is a Python thread), so a thread that
takes cores from the runtime shows. Then the overhead per 1280x720 frame: the pipeline stepped
one frame at a time, everything but decode and inference, split into the letterbox (the
detector's `prepare`, which the floor does as well) and the rest (hand-offs, checks, zoning,
policy, control, the command and the event).

Trees: with `--tree NAME=DIR` (more than one), each round runs every tree in its own process,
in a rotating order, with DIR's `fencekit` and `plugins` put first on the path (this module
stays the caller's), so code before and after a change is measured in the same run:

    python -m fencekit_tools.bench.pipeline --rounds 6 --frames 40 \\
        --tree before=/tmp/base --tree after=. --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .common import cpu_name

SETTINGS = ("onnxruntime int8", "openvino f32")
"""The runtimes the throughput goal names: the default model on onnxruntime, and the float
model on OpenVINO."""
ROUNDS, FRAMES, STEPPED = 6, 40, 40
"""Rounds, frames per throughput run, frames stepped for the overhead (each after a warm-up)."""
WARM = 3
_TICK = os.sysconf("SC_CLK_TCK")


def load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def thread_cpu_s() -> dict[int, float]:
    """CPU seconds of every thread of this process, by native thread id."""
    out: dict[int, float] = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            stat = Path(f"/proc/self/task/{tid}/stat").read_text()
        except OSError:
            continue  # ended between the listing and the read
        fields = stat[stat.rindex(")") + 2 :].split()
        out[int(tid)] = (int(fields[11]) + int(fields[12])) / _TICK
    return out


def thread_names() -> dict[int, str]:
    return {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}


def per_thread(
    before: dict[int, float], after: dict[int, float], names: dict[int, str], frames: int
) -> dict[str, float]:
    """CPU ms per frame of each thread between two snapshots, busiest first; threads that are
    not Python's (the runtime's pools, FFmpeg) are `native`, numbered by how busy they were."""
    spent = {tid: after[tid] - before.get(tid, 0.0) for tid in after}
    out: dict[str, float] = {}
    native = 0
    for tid, seconds in sorted(spent.items(), key=lambda kv: -kv[1]):
        if seconds <= 0:
            continue
        name = names.get(tid)
        if name is None:
            native += 1
            name = f"native {native}"
        key = name if name not in out else f"{name} ({tid})"
        out[key] = round(seconds / frames * 1e3, 2)
    return out


class Runner:
    """One setting of bench.runtimes: the floor loop, the pipeline and the stepped overhead."""

    def __init__(self, setting_name: str, shared: Path, workdir: Path):
        from . import runtimes

        self.setting = next(s for s in runtimes.SETTINGS if s.name == setting_name)
        self.e2e = runtimes.EndToEnd(self.setting, shared, workdir)
        self.shared = shared
        self.video = str(shared / "video" / runtimes.VIDEO)

    def floor(self, frames: int) -> dict[str, Any]:
        """The application's own loop: frames per second and the median inference."""
        import cv2

        from fencekit.pipeline import build_stages

        det: Any = build_stages(self.e2e.config()).detector
        runs: list[float] = []
        done: list[float] = []
        cap = cv2.VideoCapture(self.video, cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
        try:
            while len(done) < frames + WARM + 1:
                ok, px = cap.read()
                if not ok:
                    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                det.infer(det.preprocess(px), px)
                done.append(time.perf_counter())
                if len(done) == WARM + 1:
                    det.on_inference = lambda t0, t1: runs.append(t1 - t0)
        finally:
            cap.release()
        timed = done[WARM:]
        return {
            "fps": (len(timed) - 1) / (timed[-1] - timed[0]),
            "inference_ms": statistics.median(runs) * 1e3,
        }

    def fencekit(self, frames: int) -> dict[str, Any]:
        """`fencekit run` on the same replay: frames per second from the first timed frame's
        result to the last, the median inference, and every thread's CPU ms per frame."""
        from fencekit.pipeline import Pipeline
        from fencekit.types import Frame

        marks: dict[str, Any] = {}
        runs: list[float] = []
        pipeline = Pipeline(self.e2e.config(False), max_frames=frames + WARM + 1)
        det: Any = pipeline.stages.detector
        det.detect(Frame(self._pixels(), 0, 0.0))  # warmed up, as the floor is

        def on_frame(result: Any) -> None:
            index = result.frame.index
            if index == WARM:
                det.on_inference = lambda t0, t1: runs.append(t1 - t0)
                marks["t0"], marks["cpu0"] = time.perf_counter(), thread_cpu_s()
            elif index == frames + WARM:
                marks["t1"], marks["cpu1"] = time.perf_counter(), thread_cpu_s()
                marks["names"] = thread_names()  # the stage threads end with the run

        pipeline.on_frame = on_frame
        pipeline.run()
        return {
            "fps": frames / (marks["t1"] - marks["t0"]),
            "inference_ms": statistics.median(runs) * 1e3,
            "thread_cpu_ms": per_thread(marks["cpu0"], marks["cpu1"], marks["names"], frames),
        }

    def overhead(self, frames: int) -> dict[str, Any]:
        """Per 1280x720 frame, the pipeline stepped one frame at a time: the letterbox (the
        detector's `prepare`, timed alone) and the step minus inference."""
        from fencekit.pipeline import Pipeline
        from fencekit.types import Frame

        from . import runtimes

        pixels = runtimes.read_frames(self.shared, frames + WARM, runtimes.HD)
        pipeline = Pipeline(self.e2e.config(), max_frames=10**9)
        det: Any = pipeline.stages.detector
        runs: list[float] = []
        det.on_inference = lambda t0, t1: runs.append(t1 - t0)
        pipeline.stages.robot.connect()
        letterbox, rest = [], []
        try:
            for i, px in enumerate(pixels):
                t0 = time.perf_counter()
                frame = Frame(px, i, i / 30.0, prepared=det.prepare(px))
                t1 = time.perf_counter()
                before = len(runs)
                pipeline.step(frame)
                t2 = time.perf_counter()
                if i >= WARM:
                    letterbox.append(t1 - t0)
                    rest.append(t2 - t1 - sum(runs[before:]))
        finally:
            pipeline.stages.robot.close()
            pipeline.events.close()
        both = [a + b for a, b in zip(letterbox, rest, strict=True)]
        return {
            "overhead_ms": _quantiles(both),
            "letterbox_ms": _quantiles(letterbox),
            "pipeline_ms": _quantiles(rest),
        }

    def _pixels(self) -> Any:
        from . import runtimes

        return runtimes.read_frames(self.shared, 1, start=0)[0]


def _quantiles(seconds: list[float]) -> dict[str, float]:
    arr = np.asarray(seconds, float) * 1e3
    return {
        "p50": round(float(np.percentile(arr, 50)), 3),
        "p99": round(float(np.percentile(arr, 99)), 3),
        "n": int(arr.size),
    }


def one_round(
    settings: tuple[str, ...], shared: Path, frames: int, stepped: int, floor_first: bool
) -> dict[str, Any]:
    """Every setting once: floor and fencekit (in the order given), then the overhead."""
    out: dict[str, Any] = {"load_start": load()}
    with tempfile.TemporaryDirectory() as tmp:
        for name in settings:
            runner = Runner(name, shared, Path(tmp))
            modes: list[tuple[str, Callable[[int], dict[str, Any]]]] = [
                ("floor", runner.floor),
                ("fencekit", runner.fencekit),
            ]
            row: dict[str, Any] = {}
            for mode, run in modes if floor_first else modes[::-1]:
                row[mode] = run(frames)
            row["ratio"] = round(row["fencekit"]["fps"] / row["floor"]["fps"], 3)
            if stepped:
                row.update(runner.overhead(stepped))
            out[name] = row
    out["load_end"] = load()
    return out


def _child_path(tree: Path, folder: Path) -> str:
    """`folder`, made to hold `tree`'s fencekit and fencekit_plugins (this module stays ours)."""
    folder.mkdir()
    (folder / "fencekit").symlink_to(tree.resolve() / "fencekit")
    (folder / "fencekit_plugins").symlink_to(tree.resolve() / "plugins")
    return str(folder)


def run_trees(
    trees: dict[str, Path],
    settings: tuple[str, ...],
    shared: Path,
    rounds: int,
    frames: int,
    stepped: int,
    progress: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Rounds of every tree, each in its own process, in a rotating order."""
    with tempfile.TemporaryDirectory(prefix="fencekit-trees-") as tmp:
        paths = {
            name: _child_path(tree, Path(tmp) / str(i))
            for i, (name, tree) in enumerate(trees.items())
        }
        return _rounds(paths, settings, shared, rounds, frames, stepped, progress) | {
            "trees": {n: str(t) for n, t in trees.items()}
        }


def _rounds(
    paths: dict[str, str],
    settings: tuple[str, ...],
    shared: Path,
    rounds: int,
    frames: int,
    stepped: int,
    progress: Callable[[str], None],
) -> dict[str, Any]:
    names = list(paths)
    results: dict[str, list[dict[str, Any]]] = {name: [] for name in names}
    for r in range(rounds):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            env = dict(os.environ)
            env["PYTHONPATH"] = os.pathsep.join(filter(None, [paths[name], env.get("PYTHONPATH")]))
            args = [sys.executable, "-m", "fencekit_tools.bench.pipeline", "--child"]
            args += ["--shared", str(shared), "--frames", str(frames), "--stepped", str(stepped)]
            args += ["--settings", *settings, *([] if r % 2 == 0 else ["--fencekit-first"])]
            done = subprocess.run(args, env=env, capture_output=True, text=True, check=False)
            if done.returncode != 0:
                raise RuntimeError(f"tree {name}: {done.stderr.strip()[-2000:]}")
            result = json.loads(done.stdout.strip().splitlines()[-1])
            results[name].append(result)
            progress(f"round {r + 1} {name}: {_brief(result, settings)}")
    return {"rounds": results}


def _brief(result: dict[str, Any], settings: tuple[str, ...]) -> str:
    parts = [f"load {result['load_start'][0]}"]
    for s in settings:
        row = result[s]
        over = row.get("overhead_ms", {}).get("p50")
        parts.append(f"{s}: ratio {row['ratio']}, overhead p50 {over} ms")
    return "; ".join(parts)


def summary(rounds: list[dict[str, Any]], settings: tuple[str, ...]) -> dict[str, Any]:
    """Medians over the rounds of each setting's ratio, fps, inference and overhead."""
    out: dict[str, Any] = {}
    for s in settings:
        rows = [r[s] for r in rounds]

        def med(get: Callable[[dict[str, Any]], float], rows: list[dict[str, Any]] = rows) -> float:
            return round(statistics.median(get(row) for row in rows), 3)

        threads: dict[str, list[float]] = {}
        for row in rows:
            for name, ms in row["fencekit"]["thread_cpu_ms"].items():
                threads.setdefault(name, []).append(ms)
        out[s] = {
            "ratio_median": med(lambda row: row["ratio"]),
            "ratios": [row["ratio"] for row in rows],
            "floor_fps_median": med(lambda row: row["floor"]["fps"]),
            "fencekit_fps_median": med(lambda row: row["fencekit"]["fps"]),
            "floor_inference_ms_median": med(lambda row: row["floor"]["inference_ms"]),
            "fencekit_inference_ms_median": med(lambda row: row["fencekit"]["inference_ms"]),
            "thread_cpu_ms_median": {
                n: round(statistics.median(v), 2) for n, v in threads.items() if len(v) == len(rows)
            },
        }
        if "overhead_ms" in rows[0]:
            for key in ("overhead_ms", "letterbox_ms", "pipeline_ms"):
                for q in ("p50", "p99"):
                    values = [row[key][q] for row in rows]
                    out[s][f"{key[:-3]}_{q}_ms_median"] = round(statistics.median(values), 3)
    out["load"] = [r["load_start"][0] for r in rounds]
    return out


def markdown(result: dict[str, Any], settings: tuple[str, ...]) -> str:
    """A row per tree and setting: the ratio to the floor (median and every round), fps,
    inference in each, overhead p50 / p99 and its parts, and the load of each round."""
    lines = [
        "| tree | setting | fencekit / floor, median (rounds) | fps floor / fencekit | "
        "inference p50 floor / fencekit ms | overhead p50 / p99 ms | letterbox p50 ms | "
        "rest of the pipeline p50 ms | load (1 min) at each round |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for tree, rounds in result["rounds"].items():
        summ = summary(rounds, settings)
        for s in settings:
            m = summ[s]
            lines.append(
                f"| {tree} | {s} | **{m['ratio_median']}** ({', '.join(map(str, m['ratios']))}) | "
                f"{m['floor_fps_median']} / {m['fencekit_fps_median']} | "
                f"{m['floor_inference_ms_median']} / {m['fencekit_inference_ms_median']} | "
                f"{m.get('overhead_p50_ms_median')} / {m.get('overhead_p99_ms_median')} | "
                f"{m.get('letterbox_p50_ms_median')} | {m.get('pipeline_p50_ms_median')} | "
                f"{', '.join(map(str, summ['load']))} |"
            )
    lines += ["", "CPU ms per frame of each thread inside fencekit (median of the rounds):", ""]
    lines += ["| tree | setting | threads |", "|---|---|---|"]
    for tree, rounds in result["rounds"].items():
        summ = summary(rounds, settings)
        for s in settings:
            cells = ", ".join(f"{n} {ms}" for n, ms in summ[s]["thread_cpu_ms_median"].items())
            lines.append(f"| {tree} | {s} | {cells} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from . import runtimes

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=runtimes.default_shared())
    parser.add_argument("--rounds", type=runtimes.positive, default=ROUNDS)
    parser.add_argument("--frames", type=runtimes.positive, default=FRAMES)
    parser.add_argument(
        "--stepped", type=int, default=STEPPED, help="frames stepped for the overhead (0: none)"
    )
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), metavar="NAME")
    parser.add_argument(
        "--tree",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="a checkout to measure (repeat for before / after); default: this one, in-process",
    )
    parser.add_argument("--json", type=Path, help="also write the raw results here")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--fencekit-first", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    settings = tuple(args.settings)
    known = {s.name for s in runtimes.SETTINGS}
    if unknown := sorted(set(settings) - known):
        parser.error(f"unknown settings {unknown}; known: {sorted(known)}")
    if args.child:
        one = one_round(settings, args.shared, args.frames, args.stepped, not args.fencekit_first)
        print(json.dumps(one))
        return
    trees: dict[str, Path] = {}
    for item in args.tree:
        name, sep, folder = item.partition("=")
        if not sep or not (Path(folder) / "fencekit").is_dir():
            parser.error(f"--tree {item!r}: expected NAME=DIR with DIR/fencekit in it")
        trees[name] = Path(folder)
    if not trees:
        trees = {"this": Path(__file__).resolve().parents[2]}
    header = {"cpu": cpu_name(), "cores": os.cpu_count(), "load_start": load()}
    print(f"{header}", file=sys.stderr)
    result = run_trees(
        trees,
        settings,
        args.shared,
        args.rounds,
        args.frames,
        args.stepped,
        lambda line: print(line, file=sys.stderr, flush=True),
    )
    result["machine"] = {**header, "load_end": load()}
    result["summary"] = {tree: summary(r, settings) for tree, r in result["rounds"].items()}
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    print(markdown(result, settings))


if __name__ == "__main__":
    main()
