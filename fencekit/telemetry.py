"""Events (one JSON line per frame or per change) and the run summary."""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import IO, Any

import numpy as np

from fencekit.types import Mode


class EventSink:
    """Writes JSON lines to a file or stdout; `every='change'` keeps only mode changes,
    commands and faults."""

    def __init__(self, target: str | None, every: str = "frame"):
        self.every = every
        self._owned = False
        self._out: IO[str] | None = None
        if target == "-":
            self._out = sys.stdout
        elif target:
            Path(target).parent.mkdir(parents=True, exist_ok=True)
            self._out = open(target, "w", encoding="utf-8")  # noqa: SIM115 - closed in close()
            self._owned = True

    def emit(self, event: dict[str, Any], changed: bool) -> None:
        if self._out is None or (self.every == "change" and not changed):
            return
        self._out.write(json.dumps(event, separators=(",", ":")) + "\n")

    def close(self) -> None:
        if self._out is not None:
            self._out.flush()
            if self._owned:
                self._out.close()
            self._out = None


class RunStats:
    """Per-stage timings (ms) and the time spent in each mode on the pipeline clock."""

    def __init__(self) -> None:
        self.timings: dict[str, list[float]] = defaultdict(list)
        self.mode_time: dict[str, float] = {str(m): 0.0 for m in Mode}
        self.frames = 0
        self.commands = 0
        self.faults: dict[str, int] = defaultdict(int)
        self.mode_changes = 0
        self._last: tuple[float, Mode] | None = None

    def record_frame(self, now: float, mode: Mode, timings_ms: dict[str, float]) -> None:
        self.frames += 1
        for stage, ms in timings_ms.items():
            self.timings[stage].append(ms)
        if self._last is not None:
            t_prev, mode_prev = self._last
            self.mode_time[str(mode_prev)] += max(0.0, now - t_prev)
            if mode != mode_prev:
                self.mode_changes += 1
        self._last = (now, mode)

    def summary(self, wall_s: float) -> dict[str, Any]:
        stages = {}
        for stage, values in self.timings.items():
            arr = np.asarray(values)
            stages[stage] = {
                "mean_ms": round(float(arr.mean()), 3),
                "p50_ms": round(float(np.percentile(arr, 50)), 3),
                "p99_ms": round(float(np.percentile(arr, 99)), 3),
            }
        return {
            "frames": self.frames,
            "wall_s": round(wall_s, 3),
            "fps": round(self.frames / wall_s, 2) if wall_s > 0 else None,
            "time_per_mode_s": {k: round(v, 3) for k, v in self.mode_time.items()},
            "mode_changes": self.mode_changes,
            "commands": self.commands,
            "faults": dict(self.faults),
            "stages": stages,
        }
