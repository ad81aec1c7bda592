"""`fencekit bench`: is the detector, not the framework, what sets the latency?

Every ratio is measured in the same run on the same frames. Results go to a
Markdown report (docs/measurements/bench-DATE.md by default; docs/PERFORMANCE.md says what
each figure means) with the machine, the date and
the exact command; nothing here is a pass/fail test.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import gc
import itertools
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
import numpy as np

from fencekit import hookimpl
from fencekit.config import parse_config
from fencekit.registry import load_registry
from fencekit.types import FencekitError, Frame

from .common import cpu_name

if TYPE_CHECKING:  # the CLI imports this module at every start: cv2 and the pipeline wait
    from fencekit.config import Config
    from fencekit.pipeline import Pipeline

SHARED = Path(os.environ.get("FENCEKIT_SHARED") or Path(__file__).resolve().parents[3] / "shared")
"""../shared beside the checkout (tools/bench/ is three levels down), or $FENCEKIT_SHARED."""
HD = (720, 1280)


def _ms(values: list[float] | np.ndarray) -> dict[str, float]:
    arr = np.asarray(values, dtype=float)
    return {
        "mean": round(float(arr.mean()), 3),
        "p50": round(float(np.percentile(arr, 50)), 3),
        "p99": round(float(np.percentile(arr, 99)), 3),
        "n": int(arr.size),
    }


def machine() -> dict[str, str]:
    import cv2
    import onnxruntime as ort

    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return {
        "cpu": cpu_name(),
        "cores": str(os.cpu_count()),
        "memory": f"{mem:.1f} GiB",
        "os": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "onnxruntime": ort.__version__,
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "openvino": _openvino_version(),
    }


def _openvino_version() -> str:
    from fencekit_plugins.detectors._runtimes import import_openvino

    try:
        return str(import_openvino().__version__)
    except FencekitError:
        return "not installed"


def read_frames(video: Path, count: int, size: tuple[int, int] | None = None) -> list[np.ndarray]:
    import cv2

    cap = cv2.VideoCapture(str(video))
    frames: list[np.ndarray] = []
    while len(frames) < count:
        ok, px = cap.read()
        if not ok:
            if not frames:
                raise FencekitError(f"bench: cannot read {video}")
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            continue
        frames.append(cv2.resize(px, (size[1], size[0])) if size else px)
    cap.release()
    return frames


@dataclass
class Bench:
    model: Path
    video: Path
    frames: int
    workdir: Path

    def config(self, **overrides: Any) -> Config:
        detector = {"plugin": "yolov8-onnx", "model": str(self.model)}
        detector.update(overrides.pop("detector", {}))
        data = {
            "source": {"plugin": "video", "path": str(self.video), "loop": True},
            "detector": detector,
            "robot": {"plugin": "log", "output": str(self.workdir / "robot.jsonl")},
            "telemetry": {"events": str(self.workdir / "events.jsonl"), "summary": False},
        }
        data.update(overrides)
        return parse_config(data, load_registry())

    def ceiling(self, frames: int) -> dict[str, Any]:
        """The raw runtime loop on pre-made tensors of the same frames."""
        from fencekit.pipeline import build_stages

        det: Any = build_stages(self.config()).detector
        tensors = [det.preprocess(px).copy() for px in read_frames(self.video, frames)]
        det.run(tensors[0])
        runs = []
        t0 = time.perf_counter()
        for tensor in tensors:
            t1 = time.perf_counter()
            det.run(tensor)
            runs.append((time.perf_counter() - t1) * 1e3)
        wall = time.perf_counter() - t0
        return {"fps": len(tensors) / wall, "session_run_ms": runs}

    def end_to_end(self, frames: int) -> dict[str, Any]:
        """`fencekit run` on the same frames, as fast as it goes (decode in its own thread)."""
        from fencekit.pipeline import Pipeline

        pipeline = Pipeline(self.config(), max_frames=frames)
        runs = _time_session(pipeline)
        pipeline.stages.detector.detect(Frame(read_frames(self.video, 1)[0], 0, 0.0))
        runs.clear()  # warmed up, as the ceiling is
        t0 = time.perf_counter()
        summary = pipeline.run()
        wall = time.perf_counter() - t0
        return {
            "fps": summary["frames"] / wall,
            "stages": summary["stages"],
            "runs": runs,
            "run_share": sum(runs) / 1e3 / wall,
        }

    def throughput(self, rounds: int) -> dict[str, Any]:
        """Ceiling and end to end in alternating rounds, so both see the same machine."""
        per_round = max(10, self.frames // rounds)
        rows, ceiling_runs, stages = [], [], {}
        for _ in range(rounds):
            c = self.ceiling(per_round)
            e = self.end_to_end(per_round)
            ceiling_runs += c["session_run_ms"]
            stages = e["stages"]
            rows.append(
                {
                    "ceiling_fps": round(c["fps"], 2),
                    "fencekit_fps": round(e["fps"], 2),
                    "ratio": round(e["fps"] / c["fps"], 3),
                    "run_share": round(e["run_share"], 3),
                    "pipeline_session_run_p50_ms": round(float(np.median(e["runs"])), 2),
                }
            )
        ratios = [r["ratio"] for r in rows]
        return {
            "rounds": rows,
            "frames_per_round": per_round,
            "run_share_median": round(float(np.median([r["run_share"] for r in rows])), 3),
            "ratio_median": round(float(np.median(ratios)), 3),
            "ratio_min": min(ratios),
            "ratio_max": max(ratios),
            "ceiling_session_run_ms": _ms(ceiling_runs),
            "stages": stages,
        }

    def overhead(self) -> dict[str, Any]:
        """Per 1280x720 frame: everything but decode and session.run."""
        from fencekit.pipeline import Pipeline

        pipeline = Pipeline(self.config(), max_frames=self.frames)
        runs = _time_session(pipeline)
        frames = read_frames(self.video, self.frames, HD)
        stages = pipeline.stages
        stages.robot.connect()
        totals, latencies = [], []
        try:
            for i, px in enumerate(frames):
                before = len(runs)
                t0 = time.perf_counter()
                result = pipeline.step(Frame(px, i, i / 30.0))
                total = (time.perf_counter() - t0) * 1e3
                totals.append(total - sum(runs[before:]))
                latencies.append(total)
                del result
        finally:
            stages.robot.close()
            pipeline.events.close()
        warm = slice(min(5, len(totals) - 1), None)
        return {
            "overhead_ms": _ms(totals[warm]),
            "capture_to_command_ms": _ms(latencies[warm]),
            "session_run_ms": _ms(runs[warm]),
        }

    def sweep(self) -> dict[str, Any]:
        """onnxruntime settings for this machine's cores, timed on whole frames.

        One pass over every combination, then the four fastest again in alternating
        rounds, because this machine drifts more than the settings differ.
        """
        frames = read_frames(self.video, min(self.frames, 40), HD)
        grid = [
            {
                "intra_op_threads": t,
                "execution_mode": m,
                "graph_optimization": g,
                "allow_spinning": spin,
            }
            for t, m, g, spin in itertools.product(
                (1, 2, 4), ("sequential", "parallel"), ("basic", "all"), (True, False)
            )
        ]
        first = sorted(
            (self._time_settings(o, frames) for o in grid), key=lambda r: r["frame"]["p50"]
        )
        finalists = [{k: r[k] for k in grid[0]} for r in first[:4]]
        rounds: list[list[float]] = [[] for _ in finalists]
        for _ in range(3):
            for options, times in zip(finalists, rounds, strict=True):
                times.append(self._time_settings(options, frames)["frame"]["p50"])
        confirmed = [
            {**o, "p50_rounds": t, "p50_median": float(np.median(t))}
            for o, t in zip(finalists, rounds, strict=True)
        ]
        return {"first_pass": first, "confirmed": sorted(confirmed, key=lambda r: r["p50_median"])}

    def _time_settings(self, options: dict[str, Any], frames: list[np.ndarray]) -> dict[str, Any]:
        from fencekit.pipeline import build_stages

        det: Any = build_stages(self.config(detector=options)).detector
        det.detect(Frame(frames[0], 0, 0.0))
        runs = _time_detector(det)
        totals = []
        for i, px in enumerate(frames):
            t0 = time.perf_counter()
            det.detect(Frame(px, i, 0.0))
            totals.append((time.perf_counter() - t0) * 1e3)
        del det
        gc.collect()
        return {**options, "frame": _ms(totals), "session_run": _ms(runs)}

    def memory(self, minutes: float, progress: Callable[[int], None]) -> dict[str, Any]:
        """Peak RSS and RSS slope over a long looped replay."""
        import cv2

        from fencekit.pipeline import Pipeline

        cfg = self.config(telemetry={"events": None, "summary": False})
        fps = cv2.VideoCapture(str(self.video)).get(cv2.CAP_PROP_FPS) or 10.0
        total = int(minutes * 60 * fps)
        samples: list[tuple[int, float]] = []

        def sample(result: Any) -> None:
            if result.frame.index % 100 == 0:
                samples.append((result.frame.index, _rss_mb()))
                progress(100)

        _reset_peak_rss()
        Pipeline(cfg, max_frames=total, on_frame=sample).run()
        idx = np.array([s[0] for s in samples], float)
        rss = np.array([s[1] for s in samples])
        half = len(idx) // 2
        slope = float(np.polyfit(idx[half:], rss[half:], 1)[0] * 1000) if half >= 2 else 0.0
        return {
            "frames": total,
            "replay_minutes": minutes,
            "rss_start_mb": round(float(rss[0]), 1) if rss.size else None,
            "rss_end_mb": round(float(rss[-1]), 1) if rss.size else None,
            "peak_rss_mb": round(_status_mb("VmHWM"), 1),
            "slope_mb_per_1000_frames_second_half": round(slope, 3),
        }


def _status_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _rss_mb() -> float:
    return _status_mb("VmRSS")


def _reset_peak_rss() -> None:
    """Start the peak (VmHWM) afresh, so the soak's peak excludes the sections before it."""
    with contextlib.suppress(OSError):
        Path("/proc/self/clear_refs").write_text("5")


def _time_session(pipeline: Pipeline) -> list[float]:
    """Time the detector's session.run calls from inside the pipeline."""
    return _time_detector(pipeline.stages.detector)


def _time_detector(det: Any) -> list[float]:
    """Every inference's milliseconds, through the detector's `on_inference` hook."""
    runs: list[float] = []
    det.on_inference = lambda t0, t1: runs.append((t1 - t0) * 1e3)
    return runs


def _optional(name: str, run: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    try:
        return run()
    except Exception as exc:
        return {"skipped": f"{name}: {type(exc).__name__}: {exc}"}


def _solver_bench(steps: int) -> dict[str, Any]:
    from . import solver

    return solver.run(steps)


def _ur_bench() -> dict[str, Any]:
    from . import ur

    return ur.run()


def _day_bench(progress: Callable[[int], None]) -> dict[str, Any]:
    from . import day

    return day.run(progress=progress)


def _runtimes_bench() -> dict[str, Any]:
    import os as _os

    from . import runtimes

    start = [round(v, 2) for v in _os.getloadavg()]
    result = runtimes.speed(
        runtimes.default_shared(), runtimes.ROUNDS, set(runtimes.ACCURATE), runtimes.FRAMES
    )
    result["load_average"] = {"start": start, "end": [round(v, 2) for v in _os.getloadavg()]}
    return result


def _sections(
    b: Bench, quick: bool, memory_minutes: float, simulated_day: bool
) -> Iterator[tuple[str, Any]]:
    yield "throughput", b.throughput(rounds=2 if quick else 5)
    yield "overhead", b.overhead()
    yield "solver", _optional("solver", lambda: _solver_bench(1000 if quick else 10_000))
    if not quick:
        yield "ort_sweep", b.sweep()
        yield "ur", _optional("ur", _ur_bench)
        yield "runtimes", _optional("runtimes", _runtimes_bench)
    if memory_minutes > 0:
        with click.progressbar(
            length=int(memory_minutes * 60 * 10), label="memory soak", file=sys.stderr
        ) as bar:
            yield "memory", b.memory(memory_minutes, bar.update)
    if simulated_day:
        with click.progressbar(length=864_000, label="simulated day", file=sys.stderr) as bar:
            yield "day", _day_bench(lambda index: bar.update(index - bar.pos))


@click.command("bench")
@click.option(
    "--model",
    type=click.Path(dir_okay=False, path_type=Path),
    default=lambda: os.environ.get("FENCEKIT_MODEL", str(SHARED / "models" / "yolov8n_int8.onnx")),
    show_default="$FENCEKIT_MODEL or ../shared/models/yolov8n_int8.onnx",
)
@click.option(
    "--video",
    type=click.Path(dir_okay=False, path_type=Path),
    default=str(SHARED / "video" / "one-by-one-person-detection.mp4"),
    show_default="../shared/video/one-by-one-person-detection.mp4",
)
@click.option("--frames", type=click.IntRange(min=10), default=300, show_default=True)
@click.option(
    "--memory-minutes",
    type=click.FloatRange(min=0),
    default=0.0,
    show_default=True,
    help="Loop the video for this many minutes of frames to measure RSS (10 = issue).",
)
@click.option(
    "--day",
    "simulated_day",
    is_flag=True,
    help="Also run 864,000 frames (24 h at 10 fps) of a simulated scene for flat RSS.",
)
@click.option(
    "--quick", is_flag=True, help="Skip the settings sweep, the UR emulator and the runtimes."
)
@click.option(
    "--runtimes-only",
    is_flag=True,
    help="Only compare the detector runtimes (section 9; ../shared models) and keep the rest "
    "of the report.",
)
@click.option(
    "--pipeline-only",
    is_flag=True,
    help="Only `fencekit run` against the application's own loop (the floor) on onnxruntime "
    "int8 and OpenVINO f32, in alternating rounds, with the overhead per frame; printed, and "
    "with --json-out written as JSON (the report is left alone).",
)
@click.option(
    "--baseline",
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    help="With --pipeline-only: also measure this checkout's fencekit and plugins, in the same "
    "rounds (before / after a change).",
)
@click.option(
    "--rounds",
    type=click.IntRange(min=1),
    default=6,
    show_default=True,
    help="With --pipeline-only: rounds of each checkout.",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    help="default: docs/measurements/bench-DATE.md (runtimes-DATE.md with --runtimes-only)",
)
@click.option(
    "--json-out",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Also write the raw results as JSON.",
)
def bench_command(
    model: Path,
    video: Path,
    frames: int,
    memory_minutes: float,
    simulated_day: bool,
    quick: bool,
    runtimes_only: bool,
    pipeline_only: bool,
    baseline: Path | None,
    rounds: int,
    out: Path | None,
    json_out: Path | None,
) -> None:
    """Benchmark the pipeline against the raw onnxruntime loop and write a report.

    Measures: the session.run ceiling, end-to-end replay throughput (goal >= 0.95x
    the ceiling), framework overhead per 1280x720 frame (goal median <= 2 ms, p99
    <= 4 ms), capture -> command latency, the duration solvers, onnxruntime
    settings, the UR emulator round trip, memory over a long replay, and with --day
    RSS over a simulated day through the whole pipeline.
    """
    for path, what in ((model, "model"), (video, "video")):
        if not path.is_file():
            raise click.UsageError(f"--{what}: {path} not found")
    args = sys.argv[sys.argv.index("bench") + 1 :] if "bench" in sys.argv else []
    command = " ".join(["fencekit bench", *args])
    if out is None:  # one file per run, named for what it measures and the day
        topic = "runtimes" if runtimes_only else "bench"
        out = Path(f"docs/measurements/{topic}-{dt.date.today().isoformat()}.md")
    if runtimes_only:
        _runtimes_only(command, out, json_out)
        return
    if pipeline_only:
        _pipeline_only(command, baseline, rounds, frames, json_out)
        return
    if baseline is not None:
        raise click.UsageError("--baseline: only with --pipeline-only")
    with tempfile.TemporaryDirectory() as tmp:
        b = Bench(model, video, frames, Path(tmp))
        results: dict[str, Any] = {
            "machine": machine(),
            "command": command,
            "date": dt.datetime.now().strftime("%Y-%m-%d %H:%M"),
        }
        for name, value in _sections(b, quick, memory_minutes, simulated_day):
            click.echo(f"{name}: {json.dumps(value)[:300]}", err=True)
            results[name] = value
    if json_out:
        json_out.write_text(json.dumps(results, indent=2))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render(results, model, video, out.read_text() if out.exists() else ""))
    click.echo(f"wrote {out}")


def _runtimes_only(command: str, out: Path, json_out: Path | None) -> None:
    """Section 9 alone, spliced into the existing report with its own date and command."""
    from .report import SECTION_RUNTIMES, runtimes_section, with_section

    result = _runtimes_bench()
    if "skipped" in result:
        raise click.ClickException(result["skipped"])
    if json_out:
        json_out.write_text(json.dumps({"runtimes": result}, indent=2))
    when = dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    provenance = f"Measured {when} with `{command}`."
    section = "\n".join(runtimes_section(result, provenance))
    title = f"# Runtimes side by side: onnxruntime and OpenVINO ({when[:10]})\n"
    previous = out.read_text() if out.exists() else title
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(with_section(previous, SECTION_RUNTIMES, section))
    click.echo(f"wrote {out}")


def _pipeline_only(
    command: str, baseline: Path | None, rounds: int, frames: int, json_out: Path | None
) -> None:
    """`fencekit run` against the floor per runtime (bench.pipeline), this checkout and, with
    `baseline`, that one too, in the same rounds."""
    from . import pipeline, runtimes

    here = Path(__file__).resolve().parents[2]
    if baseline is not None and not (baseline / "fencekit").is_dir():
        raise click.UsageError(f"--baseline: {baseline} has no fencekit/ folder")
    trees = {"before": baseline, "after": here} if baseline is not None else {"this": here}
    shared = runtimes.default_shared()
    for name in {s.model for s in runtimes.SETTINGS if s.name in pipeline.SETTINGS}:
        if not (shared / "models" / name).is_file():
            raise click.ClickException(f"--pipeline-only needs {shared / 'models' / name}")
    source = click.get_current_context().get_parameter_source("frames")
    per_run = pipeline.FRAMES if source == click.core.ParameterSource.DEFAULT else frames
    start = pipeline.load()
    result = pipeline.run_trees(
        {k: v for k, v in trees.items() if v is not None},
        pipeline.SETTINGS,
        shared,
        rounds,
        per_run,
        pipeline.STEPPED,
        lambda line: click.echo(line, err=True),
    )
    result["machine"] = {"cpu": cpu_name(), "cores": os.cpu_count(), "load_start": start}
    result["machine"]["load_end"] = pipeline.load()
    result["command"] = command
    if json_out:
        json_out.write_text(json.dumps(result, indent=1) + "\n")
    click.echo(pipeline.markdown(result, pipeline.SETTINGS))


def render(r: dict[str, Any], model: Path, video: Path, previous: str = "") -> str:
    """The report; the simulated-day and runtimes sections of the previous one are kept
    unless re-run."""
    from .report import KEPT_SECTIONS, render_report, section_of, with_section

    text = render_report(r, model, video)
    for key, heading in KEPT_SECTIONS.items():
        kept = None if key in r else section_of(previous, heading)
        if kept:
            text = with_section(text, heading, kept)
    return text


@hookimpl
def register_commands(cli: click.Group) -> None:
    cli.add_command(bench_command)
