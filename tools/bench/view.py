"""Does watching the fence slow it? The control loop's per-frame overhead, views on and off.

A scripted scene (1280x720 at 30 fps, a person walking through every zone, the simulated
detector, the log robot) is paced at its frame rate, as a camera would deliver it, in
alternating rounds with the views off and on (the web server with browsers reading the
MJPEG stream and the events, and the video file). What is timed is what the control
thread does per frame: `Pipeline.step` and the hand-over to the views. The claim checked:
the mean with the views on is within 0.5 ms of the mean with them off. Run:
`python -m fencekit_tools.bench.view [--frames N] [--rounds R] [--browsers B]`.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

from fencekit.config import Config, TelemetryConfig, parse_config
from fencekit.registry import load_registry

BUDGET_MS = 0.5
WIDTH, HEIGHT, FPS = 1280, 720, 30.0


def scene_config(frames: int, workdir: Path) -> Config:
    duration = frames / FPS
    walk = [[0.0, -100, 400], [duration / 2, 1380, 400], [duration, -100, 400]]
    data = {
        "source": {
            "plugin": "scenario",
            "people": [{"size": [200, 420], "path": walk}],
            "width": WIDTH,
            "height": HEIGHT,
            "fps": FPS,
            "duration": duration,
        },
        "detector": {"plugin": "simulated", "jitter_px": 2},
        "robot": {"plugin": "log", "output": str(workdir / "robot.jsonl")},
        "telemetry": {"summary": False},
    }
    return parse_config(data, load_registry())


def control_times(config: Config, views: TelemetryConfig | None, browsers: int) -> list[float]:
    """Milliseconds the control thread spent per frame (step + publish), paced at FPS."""
    from fencekit.pipeline import Pipeline
    from fencekit.views.hub import Views

    pipeline = Pipeline(config)
    stages = pipeline.stages
    hub = Views(views, stages.zoner, stages.source) if views is not None else None
    url = hub.url if hub is not None else None
    paths = ("stream.mjpg", "events")
    readers = [_Reader(url + path) for path in paths for _ in range(browsers)] if url else []
    times: list[float] = []
    stages.source.open()
    stages.robot.connect()
    try:
        start = time.perf_counter()
        k = 0
        while (frame := stages.source.read()) is not None:
            due = start + k / FPS
            if (wait := due - time.perf_counter()) > 0:
                time.sleep(wait)
            t0 = time.perf_counter()
            result = pipeline.step(frame)
            if hub is not None:
                hub.publish(result)
            times.append((time.perf_counter() - t0) * 1e3)
            k += 1
    finally:
        stages.robot.close()
        stages.source.close()
        pipeline.events.close()
        if hub is not None:
            hub.close()
        for reader in readers:
            reader.stop()
    return times[int(FPS) :]  # the first second warms up both


class _Reader:
    """A browser stand-in: reads a stream as fast as it comes."""

    def __init__(self, url: str):
        self.bytes = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, args=(url,), daemon=True)
        self._thread.start()

    def _read(self, url: str) -> None:
        try:
            with urllib.request.urlopen(url, timeout=5) as response:
                while not self._stop.is_set() and (chunk := response.read1(65536)):
                    self.bytes += len(chunk)
        except OSError:
            pass

    def stop(self) -> None:
        self._stop.set()


def stats(times: list[float]) -> dict[str, float]:
    arr = np.asarray(times)
    return {
        "mean_ms": round(float(arr.mean()), 4),
        "p50_ms": round(float(np.percentile(arr, 50)), 4),
        "p99_ms": round(float(np.percentile(arr, 99)), 4),
        "frames": int(arr.size),
    }


def run(frames: int, rounds: int, browsers: int) -> dict[str, Any]:
    """Off and on in alternating rounds; the verdict is the median of the paired differences
    of round means, so the load other programs put on the machine cancels out."""
    off: list[float] = []
    on: list[float] = []
    differences: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        config = scene_config(frames, workdir)
        views = TelemetryConfig(video=str(workdir / "view.mp4"), web={"port": 0})
        for _ in range(rounds):
            round_off = control_times(config, None, 0)
            round_on = control_times(config, views, browsers)
            differences.append(float(np.mean(round_on) - np.mean(round_off)))
            off += round_off
            on += round_on
    delta = float(np.median(differences))
    return {
        "off": stats(off),
        "on": stats(on),
        "browsers": browsers,
        "rounds": rounds,
        "round_differences_ms": [round(d, 4) for d in differences],
        "delta_ms": round(delta, 4),
        "within_budget": delta <= BUDGET_MS,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=150, help="frames per round (30 fps)")
    parser.add_argument("--rounds", type=int, default=6, help="off/on rounds, alternating")
    parser.add_argument("--browsers", type=int, default=2, help="MJPEG + SSE readers")
    args = parser.parse_args()
    result = run(args.frames, args.rounds, args.browsers)
    print(json.dumps(result, indent=2))
    off, on = result["off"], result["on"]
    print(
        f"control thread per frame: views off {off['mean_ms']:.3f} ms (p99 {off['p99_ms']:.3f}), "
        f"on {on['mean_ms']:.3f} ms (p99 {on['p99_ms']:.3f}); median paired difference "
        f"{result['delta_ms']:+.3f} ms, budget {BUDGET_MS} ms: "
        f"{'within' if result['within_budget'] else 'OVER'}"
    )


if __name__ == "__main__":
    main()
