"""Does recording a run slow the fence? The control loop's per-frame cost of the MCAP recorder.

The view benchmark's scene (1280x720 at 30 fps, a person walking through every zone, the
simulated detector, the log robot) is paced at its frame rate, as a camera would deliver it,
in alternating rounds without and with the recorder (`telemetry.mcap`, its defaults: JPEG
quality 80, zstd). Timed on the control thread, per frame: `observe()` (the hand-over the
recorder costs the loop) and the loop's own work, `Pipeline.step` plus the hand-over. The
recorder's thread meanwhile encodes and writes every frame on the same two cores, so the loop
time also shows what that competition costs. The claim checked: the p50 of the recorder's
per-frame cost to the loop (observe() p50, and the median of the paired differences of the
rounds' p50 loop times) is at most 0.2 ms. Run:
`python -m fencekit_tools.bench.recorder [--frames N] [--rounds R]`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from fencekit_tools.bench.view import FPS, HEIGHT, WIDTH, scene_config, stats

from fencekit.config import Config
from fencekit.integrations.mcap import McapConfig, McapRecorder
from fencekit.observers import RunContext

BUDGET_MS = 0.2
SHARED_VIDEO = (
    Path(__file__).resolve().parents[2].parent / "shared/video/one-by-one-person-detection.mp4"
)
FOOTAGE_FRAMES = 30


def footage(video: Path | None) -> list[np.ndarray]:
    """FOOTAGE_FRAMES frames of the video at WIDTHxHEIGHT (none without a video)."""
    if video is None or not video.exists():
        return []
    import cv2

    capture = cv2.VideoCapture(str(video))
    frames: list[np.ndarray] = []
    try:
        while len(frames) < FOOTAGE_FRAMES:
            ok, pixels = capture.read()
            if not ok:
                break
            frames.append(cv2.resize(pixels, (WIDTH, HEIGHT)))
    finally:
        capture.release()
    return frames


def control_times(
    config: Config, recording: McapConfig | None, pictures: list[np.ndarray]
) -> tuple[list[float], list[float], dict[str, int]]:
    """Per frame, paced at FPS: the loop's milliseconds (step + observe) and observe()'s."""
    from fencekit.pipeline import Pipeline

    recorder = McapRecorder(recording) if recording is not None else None
    pipeline = Pipeline(config, observers=[recorder] if recorder is not None else [])
    stages = pipeline.stages
    loop: list[float] = []
    observe: list[float] = []
    stages.source.open()
    stages.robot.connect()
    pipeline.observers.start(RunContext(config, stages.source, stages.zoner, pipeline.hold_stop))
    try:
        start = time.perf_counter()
        k = 0
        while (frame := stages.source.read()) is not None:
            if pictures:
                frame = dataclasses.replace(frame, pixels=pictures[k % len(pictures)])
            due = start + k / FPS
            if (wait := due - time.perf_counter()) > 0:
                time.sleep(wait)
            t0 = time.perf_counter()
            result = pipeline.step(frame)
            t1 = time.perf_counter()
            pipeline.observers.observe(result)
            t2 = time.perf_counter()
            loop.append((t2 - t0) * 1e3)
            observe.append((t2 - t1) * 1e3)
            k += 1
    finally:
        stages.robot.close()
        stages.source.close()
        pipeline.events.close()
        pipeline.observers.close()
    counts = {
        "handled": recorder.handled if recorder else 0,
        "dropped": recorder.dropped if recorder else 0,
        "off": int(bool(pipeline.observers.off) or bool(recorder and recorder.failed)),
    }
    warm = int(FPS)  # the first second warms up both
    return loop[warm:], observe[warm:], counts


def run(frames: int, rounds: int, video: Path | None, compression: str = "zstd") -> dict[str, Any]:
    """Without and with in alternating rounds; the loop's verdict is the median of the paired
    differences of round p50s, so the load other programs put on the machine cancels out."""
    without: list[float] = []
    with_loop: list[float] = []
    observe: list[float] = []
    differences: list[float] = []
    written = dropped = failures = 0
    size = 0
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        config = scene_config(frames, workdir)
        recording = McapConfig(path=str(workdir / "run.mcap"), compression=compression)
        pictures = footage(video)
        for _ in range(rounds):
            round_off, _, _ = control_times(config, None, pictures)
            round_on, round_observe, counts = control_times(config, recording, pictures)
            size = (workdir / "run.mcap").stat().st_size
            differences.append(float(np.percentile(round_on, 50) - np.percentile(round_off, 50)))
            without += round_off
            with_loop += round_on
            observe += round_observe
            written += counts["handled"]
            dropped += counts["dropped"]
            failures += counts["off"]
    delta = float(np.median(differences))
    observe_p50 = float(np.percentile(observe, 50))
    return {
        "without": stats(without),
        "with": stats(with_loop),
        "observe": stats(observe),
        "rounds": rounds,
        "round_p50_differences_ms": [round(d, 4) for d in differences],
        "delta_p50_ms": round(delta, 4),
        "frames_written": written,
        "frames_dropped": dropped,
        "recorder_failures": failures,
        "file_bytes_per_round": size,
        "compression": compression,
        "pixels": f"{video.name} at {WIDTH}x{HEIGHT}" if pictures and video else "the scene's",
        "within_budget": observe_p50 <= BUDGET_MS and delta <= BUDGET_MS,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=150, help="frames per round (30 fps)")
    parser.add_argument("--rounds", type=int, default=6, help="without/with rounds, alternating")
    parser.add_argument(
        "--video", type=Path, default=SHARED_VIDEO, help="footage whose frames are recorded"
    )
    parser.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"])
    args = parser.parse_args()
    result = run(args.frames, args.rounds, args.video, args.compression)
    print(json.dumps(result, indent=2))
    off, on, obs = result["without"], result["with"], result["observe"]
    print(
        f"control thread per frame: without {off['p50_ms']:.3f} ms p50 (p99 {off['p99_ms']:.3f}), "
        f"with {on['p50_ms']:.3f} ms p50 (p99 {on['p99_ms']:.3f}); observe() p50 "
        f"{obs['p50_ms']:.4f} ms; median paired p50 difference {result['delta_p50_ms']:+.3f} ms; "
        f"budget {BUDGET_MS} ms: {'within' if result['within_budget'] else 'OVER'}"
    )


if __name__ == "__main__":
    main()
