"""A simulated day through the real pipeline: does the process's memory stay flat?

864,000 frames (24 h at 10 fps) from a scripted scene, a simulated detector, the
real zoner, policy and QP, the log robot and the audit log writing to a temporary
folder. RSS is sampled every N frames; the slope after the warm-up says whether
anything grows per frame. Also measures what RunStats keeps per 100,000 frames,
now and as it was (every sample in a list). Run:
`python -m fencekit_tools.bench.day [--frames N] [--out docs/measurements/day-DATE.md]`.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import random
import sys
import tempfile
import time
import tracemalloc
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fencekit.config import Config, parse_config
from fencekit.registry import load_registry
from fencekit.telemetry import RunStats
from fencekit.types import Mode

from .common import cpu_name
from .report import day_section, with_day_section

DAY_FRAMES = 864_000
FPS = 10.0
CROSSING_S = 60.0
STAGES = ("source", "robot_poll", "detect", "zone", "policy", "control", "robot_send", "events")


def crossing_path(duration_s: float) -> list[list[float]]:
    """A person walking across the frame and back once a minute: every mode, all day."""
    path: list[list[float]] = []
    for cycle in range(int(duration_s // CROSSING_S) + 1):
        t = cycle * CROSSING_S
        path += [[t, -200, 400], [t + 20, 1480, 400], [t + 30, 1480, 400], [t + 50, -200, 400]]
    return path


def day_config(frames: int, workdir: Path) -> Config:
    duration = frames / FPS
    data = {
        "source": {
            "plugin": "scenario",
            "people": [{"size": [200, 400], "path": crossing_path(duration)}],
            "fps": FPS,
            "duration": duration,
        },
        "detector": {"plugin": "simulated", "jitter_px": 3, "miss_rate": 0.02},
        "robot": {"plugin": "log", "output": str(workdir / "robot.jsonl")},
        "telemetry": {"events": None, "summary": False, "audit": str(workdir / "audit.jsonl")},
    }
    return parse_config(data, load_registry())


def _status_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _slope_per_100k(samples: list[tuple[int, float]]) -> float:
    """Least-squares MB per 100,000 frames."""
    import numpy as np

    if len(samples) < 2:
        return 0.0
    idx, rss = np.array(samples, dtype=float).T
    return float(np.polyfit(idx, rss, 1)[0] * 100_000)


class _EverySampleStats(RunStats):
    """RunStats that also keeps every timing as it used to: the soak must see that grow."""

    def __init__(self) -> None:
        super().__init__()
        self.every_sample: defaultdict[str, list[float]] = defaultdict(list)

    def record_frame(self, now: float, mode: Mode, timings_ms: dict[str, float]) -> None:
        super().record_frame(now, mode, timings_ms)
        for stage, ms in timings_ms.items():
            self.every_sample[stage].append(ms)


def soak(
    frames: int,
    sample_every: int,
    progress: Callable[[int], None],
    keep_every_sample: bool = False,
) -> dict[str, Any]:
    """RSS of this process while the pipeline runs `frames` frames."""
    from fencekit.pipeline import Pipeline

    samples: list[tuple[int, float]] = []

    def sample(result: Any) -> None:
        if result.frame.index % sample_every == 0:
            samples.append((result.frame.index, _status_mb("VmRSS")))
            progress(result.frame.index)

    with tempfile.TemporaryDirectory() as tmp:
        pipeline = Pipeline(day_config(frames, Path(tmp)), max_frames=frames, on_frame=sample)
        if keep_every_sample:
            pipeline.stats = _EverySampleStats()
        t0 = time.perf_counter()
        summary = pipeline.run()
        wall = time.perf_counter() - t0
        audit_kb = (Path(tmp) / "audit.jsonl").stat().st_size / 1024
    warm = samples[len(samples) // 10 :]  # the first tenth: caches, allocator arenas
    return {
        "frames": summary["frames"],
        "sample_every": sample_every,
        "wall_s": round(wall, 1),
        "fps": round(summary["frames"] / wall, 1),
        "commands": summary["commands"],
        "mode_changes": summary["mode_changes"],
        "audit_kb": round(audit_kb, 1),
        "rss_first_mb": round(samples[0][1], 1),
        "rss_after_warmup_mb": round(warm[0][1], 1),
        "rss_end_mb": round(samples[-1][1], 1),
        "rss_peak_mb": round(_status_mb("VmHWM"), 1),
        "slope_mb_per_100k_frames": round(_slope_per_100k(warm), 3) + 0.0,  # never "-0.0"
        "samples": samples,
    }


Recorder = Callable[[float, Mode, dict[str, float]], None]


def _every_sample() -> Recorder:
    """RunStats' timings as they were kept before the histograms: every value in a list."""
    timings: defaultdict[str, list[float]] = defaultdict(list)

    def record(now: float, mode: Mode, timings_ms: dict[str, float]) -> None:
        for stage, ms in timings_ms.items():
            timings[stage].append(ms)

    return record


def _histograms() -> Recorder:
    return RunStats().record_frame


def _traced_bytes(make: Callable[[], Recorder], frames: int) -> int:
    """Bytes still allocated after `frames` frames went into what make() returns."""
    rng = random.Random(0)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        record = make()
        for i in range(frames):
            record(i / FPS, Mode.NORMAL, {k: rng.lognormvariate(0, 2) for k in STAGES})
        return tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()


def runstats_bytes(frames: int = 100_000) -> dict[str, Any]:
    """Bytes RunStats keeps for `frames` frames of 8 stages, old (every sample) and new."""
    return {
        "frames": frames,
        "stages": len(STAGES),
        "every_sample_bytes": _traced_bytes(_every_sample, frames),
        "histogram_bytes": _traced_bytes(_histograms, frames),
    }


def run(
    frames: int = DAY_FRAMES,
    sample_every: int = 10_000,
    progress: Callable[[int], None] | None = None,
    runstats_frames: int = 100_000,
    control_frames: int = 300_000,
) -> dict[str, Any]:
    """The soak (reporting progress); the control, the soak with RunStats growing as it used
    to; then the old/new RunStats bytes, last because their freed lists raise the RSS."""
    result = {"soak": soak(frames, sample_every, progress or (lambda _: None))}
    if control_frames:
        result["control"] = soak(control_frames, sample_every, lambda _: None, True)
    result["runstats"] = runstats_bytes(runstats_frames)
    return result


def machine() -> dict[str, str]:
    return {
        "cpu": cpu_name(),
        "cores": str(os.cpu_count()),
        "os": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=DAY_FRAMES, help="default: a day at 10 fps")
    parser.add_argument("--sample-every", type=int, default=10_000, help="frames between samples")
    parser.add_argument(
        "--runstats-frames", type=int, default=100_000, help="for the old/new bytes"
    )
    parser.add_argument(
        "--control-frames", type=int, default=300_000, help="soak keeping every sample; 0: none"
    )
    parser.add_argument("--out", type=Path)
    parser.add_argument("--json-out", type=Path)
    args = parser.parse_args(argv)

    def progress(index: int) -> None:
        print(f"frame {index}", file=sys.stderr, flush=True)

    result = run(
        args.frames, args.sample_every, progress, args.runstats_frames, args.control_frames
    )
    machine_text = ", ".join(f"{k} {v}" for k, v in machine().items())
    command = " ".join(["python -m fencekit_tools.bench.day", *(argv or sys.argv[1:])])
    date = dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    provenance = f"Measured {date} with `{command}` on {machine_text}."
    if args.json_out:
        args.json_out.write_text(json.dumps(result, indent=2))
    if args.out is None:  # one file per run, named for the day
        args.out = Path(f"docs/measurements/day-{dt.date.today().isoformat()}.md")
    previous = args.out.read_text() if args.out.exists() else "# Memory over a simulated day\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(with_day_section(previous, "\n".join(day_section(result, provenance))))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
