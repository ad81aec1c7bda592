"""What the metrics port costs the control loop: the bench behind metrics-2026-12-23.md.

Runs a replay (scenario source, simulated detector, log robot) with `telemetry.metrics` on
and a scraper reading /metrics ten times a second, and times, on the control thread, every
call the loop makes into the metrics observer. Then the same replay with and without the
observer, interleaved, for the loop's own time per frame (the observer's thread competes
for the GIL). Run from the repository root:

    .venv/bin/python docs/measurements/metrics-2026-12-23.py
"""

from __future__ import annotations

import statistics
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

from fencekit.config import parse_config
from fencekit.integrations.metrics import MetricsObserver
from fencekit.pipeline import FrameResult, Pipeline
from fencekit.registry import load_registry

FRAMES = 3000
ROUNDS = 3


class TimedObserver(MetricsObserver):
    """The metrics observer, with the time of each call the control thread makes into it."""

    def __init__(self, config: Any):
        super().__init__(config)
        self.calls_ns: list[int] = []

    def observe(self, result: FrameResult) -> None:
        t0 = time.perf_counter_ns()
        super().observe(result)
        self.calls_ns.append(time.perf_counter_ns() - t0)


def config(tmp: Path, metrics: bool) -> Any:
    telemetry: dict[str, Any] = {"summary": False, "cell": "bench"}
    if metrics:
        telemetry["metrics"] = {"port": 0}
    walk = [[0.0, -60, 200], [2.0, 320, 200], [4.0, 700, 200]]
    data = {
        "source": {"plugin": "scenario", "width": 640, "height": 360, "fps": 20,
                   "duration": FRAMES / 20, "people": [{"size": [120, 300], "path": walk}]},
        "detector": "simulated",
        "policy": {"plugin": "paper", "t_buffer_s": 0.5, "stop_release_s": 0.25},
        "robot": {"plugin": "log", "output": str(tmp / "robot.jsonl")},
        "telemetry": telemetry,
    }  # fmt: skip
    return parse_config(data, load_registry())


def scraper(observer: MetricsObserver, stop: threading.Event, scrapes: list[int]) -> None:
    while not stop.wait(0.1):
        if observer.url is None:
            continue
        try:
            with urllib.request.urlopen(observer.url + "metrics", timeout=5) as reply:
                reply.read()
            scrapes.append(1)
        except OSError:  # the run ended and took the port with it
            return


def loop_ms(results: list[FrameResult]) -> list[float]:
    return [sum(ms for k, ms in r.timings_ms.items() if k != "source") for r in results]


def main() -> None:
    tmp = Path(tempfile.mkdtemp())
    observer = TimedObserver(config(tmp, True))
    stop, scrapes = threading.Event(), []
    thread = threading.Thread(target=scraper, args=(observer, stop, scrapes), daemon=True)
    thread.start()
    Pipeline(config(tmp, True), observers=[observer]).run()
    stop.set()
    calls = sorted(observer.calls_ns)
    print(f"observe calls: {len(calls)}, scrapes during the run: {len(scrapes)}")
    p50, p99 = calls[len(calls) // 2] / 1e3, calls[int(len(calls) * 0.99)] / 1e3
    print(f"observe p50 {p50:.2f} us, p99 {p99:.2f} us, max {calls[-1] / 1e3:.1f} us")
    print(f"handled {observer.handled}, dropped {observer.dropped}")
    with_, without = [], []
    for _ in range(ROUNDS):
        for on, into in ((True, with_), (False, without)):
            results: list[FrameResult] = []
            cfg = config(tmp, on)
            observers = [MetricsObserver(cfg)] if on else []
            Pipeline(cfg, observers=observers, on_frame=results.append).run()
            into.extend(loop_ms(results))
    p50_with, p50_without = statistics.median(with_), statistics.median(without)
    print(f"loop ms per frame p50: with metrics {p50_with:.4f}, without {p50_without:.4f}")


if __name__ == "__main__":
    main()
