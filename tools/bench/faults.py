"""Fault drill: inject each fault into a real replay and time how long STOP takes.

The scene is the shared empty-room frame replayed at 10 fps through the real model,
so the cell is empty (NORMAL) until the fault strikes. The time is measured from
the moment the injected fault first acts to the moment the robot backend receives
STOP (a STOP command or a direct halt).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import cv2

from fencekit.config import parse_config
from fencekit.pipeline import Pipeline, build_stages
from fencekit.registry import load_registry
from fencekit.types import Command, Mode

DRILLS: list[tuple[dict[str, Any], dict[str, Any]]] = [
    ({"stage": "source", "kind": "eof", "at_frame": 20}, {}),
    ({"stage": "source", "kind": "stall", "at_frame": 20, "seconds": 0.6}, {"watchdog_s": 0.3}),
    ({"stage": "source", "kind": "disconnect", "at_frame": 20}, {}),
    ({"stage": "source", "kind": "bad_shape", "at_frame": 20}, {}),
    ({"stage": "source", "kind": "bad_dtype", "at_frame": 20}, {}),
    ({"stage": "source", "kind": "empty", "at_frame": 20}, {}),
    ({"stage": "source", "kind": "stale", "at_frame": 20}, {"max_frame_age_s": 0.5}),
    ({"stage": "detector", "kind": "raise", "at_frame": 20}, {}),
    ({"stage": "detector", "kind": "nan", "at_frame": 20}, {}),
    ({"stage": "detector", "kind": "inf", "at_frame": 20}, {}),
    ({"stage": "detector", "kind": "wrong_type", "at_frame": 20}, {}),
    ({"stage": "detector", "kind": "slow", "at_frame": 20, "seconds": 0.6}, {"watchdog_s": 0.3}),
    ({"stage": "optimizer", "kind": "raise", "at_frame": 50}, {}),
    ({"stage": "optimizer", "kind": "nan", "at_frame": 50}, {}),
    ({"stage": "optimizer", "kind": "status", "at_frame": 50}, {}),
    ({"stage": "robot", "kind": "disconnect", "at_frame": 20}, {}),
    ({"stage": "robot", "kind": "raise", "at_frame": 50}, {}),
    ({"stage": "robot", "kind": "timeout", "at_frame": 50, "seconds": 0.6}, {"watchdog_s": 0.3}),
    ({"stage": "events", "kind": "disk_full", "at_frame": 20}, {}),
]


class StopClock:
    """Wraps a robot backend and notes every time it receives STOP."""

    def __init__(self, inner: Any):
        self.inner = inner
        self.stops: list[tuple[float, int | None]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def execute(self, command: Command) -> None:
        if command.mode == Mode.STOP:
            frame = command.frame_index if command.frame_index >= 0 else None
            self.stops.append((time.monotonic(), frame))
        self.inner.execute(command)

    def halt(self, reason: str) -> None:
        self.stops.append((time.monotonic(), None))
        self.inner.halt(reason)

    def first_after(self, onset: float | None) -> tuple[float, int | None] | None:
        if onset is None:
            return None
        return next(((t, f) for t, f in self.stops if t >= onset), None)


def drill(
    model: Path, empty_frame: Path, fault: dict[str, Any], safety: dict[str, Any], workdir: Path
) -> dict[str, Any]:
    config = parse_config(
        {
            "source": {"plugin": "images", "path": str(workdir / "scene"), "fps": 10},
            "detector": {"plugin": "yolov8-onnx", "model": str(model)},
            "robot": {"plugin": "log", "output": str(workdir / "robot.jsonl")},
            "telemetry": {"events": str(workdir / "events.jsonl"), "summary": False},
            "safety": safety,
            "runtime": {"capture_thread": False},
            "faults": {"inject": [fault]},
        },
        load_registry(),
    )
    stages = build_stages(config)
    clock = StopClock(stages.robot)
    stages.robot = clock
    results: list[Any] = []
    summary = Pipeline(config, stages=stages, on_frame=results.append, max_frames=80).run()
    onset = stages.frame_counter.onsets.get(f"{fault['stage']}:{fault['kind']}")
    causes = [f for r in results for f in r.faults]
    stop = clock.first_after(onset)
    return {
        "fault": f"{fault['stage']} {fault['kind']}",
        "time_to_stop_ms": None
        if onset is None or stop is None
        else round((stop[0] - onset) * 1e3, 2),
        "frames_to_stop": None if stop is None or stop[1] is None else stop[1] - fault["at_frame"],
        "cause": causes[0] if causes else summary["end"],
        "end": summary["end"],
    }


def run(model: Path, empty_frame: Path) -> list[dict[str, Any]]:
    rows = []
    for fault, safety in DRILLS:
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            (work / "scene").mkdir()
            pixels = cv2.imread(str(empty_frame))
            if pixels is None:
                raise FileNotFoundError(f"cannot read {empty_frame}")
            for i in range(80):
                cv2.imwrite(str(work / "scene" / f"{i:03d}.png"), pixels)
            rows.append(drill(model, empty_frame, fault, safety, work))
    return rows
