"""One cell of a replay: a whole recording through one config, on whichever process runs it.

This is the function a Dask worker is sent (and the serial run calls): plain data in,
plain data out, and it never raises. The config is validated again here, in the worker's
own environment, and its digest compared with the one the manifest was checked with: a
worker whose plugins differ would run another config, so that is the cell's error. A clip
is never split: the pipeline keeps state from frame to frame (the policy's holds, the
tracker, the arm), so the cell is the unit of work.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

from fencekit.contracts import what

RESULT_FORMAT = 1
"""The result file's layout; a file of another format is run again."""


def bounded(text: object, limit: int) -> str:
    """Text as one line of at most `limit` characters (a plugin may write anything)."""
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


@functools.cache
def _registry() -> Any:
    from fencekit.registry import load_registry

    return load_registry()


def environment() -> dict[str, Any]:
    """What a process runs fencekit with: compared between the client and every worker."""
    import sys

    import fencekit

    registry = _registry()
    return {
        "fencekit": fencekit.__version__,
        "python": f"{sys.version_info.major}.{sys.version_info.minor}",
        "plugins": sorted(f"{p.kind}/{p.name} {p.version}" for p in registry.all()),
    }


class Recorder:
    """The per-frame results of one clip, run-length encoded as they come.

    A segment is a run of frames with the same mode, speed and zones occupied; a fault
    run, frames with the same causes. `from` counts frames as the pipeline saw them
    (0, 1, ...), `frame` is the source's index of the first, `t` the clip's time.
    """

    def __init__(self) -> None:
        self.frames = 0
        self.segments: list[dict[str, Any]] = []
        self.faults: list[dict[str, Any]] = []
        self.zone_frames: dict[str, int] = {}
        self.t_last: float | None = None
        self._key: tuple[Any, ...] | None = None
        self._causes: tuple[str, ...] = ()

    def __call__(self, result: Any) -> None:
        k = self.frames
        self.frames += 1
        t = round(float(result.now), 6)
        self.t_last = t
        mode = str(result.decision.mode)
        speed = round(float(result.decision.speed), 4)
        zones = tuple(sorted({str(h.zone) for h in result.hits}))
        for zone in zones:
            self.zone_frames[zone] = self.zone_frames.get(zone, 0) + 1
        key = (mode, speed, zones)
        if key != self._key:
            segment: dict[str, Any] = {
                "kind": "segment",
                "from": k,
                "frames": 0,
                "frame": result.frame.index,
                "t": t,
                "mode": mode,
                "zones": list(zones),
                "reason": bounded(result.decision.reason, 200),
            }
            if speed < 1.0:
                segment["speed"] = speed
            self.segments.append(segment)
            self._key = key
        self.segments[-1]["frames"] += 1
        causes = tuple(bounded(c, 300) for c in result.faults)
        if causes and causes == self._causes:
            self.faults[-1]["frames"] += 1
        elif causes:
            self.faults.append(
                {"kind": "faults", "from": k, "frames": 1, "t": t, "causes": list(causes)}
            )
        self._causes = causes


def run_cell(task: dict[str, Any]) -> dict[str, Any]:
    """Run one cell; every failure is the cell's result (`status: error`), never a raise."""
    started = time.perf_counter()
    recorder = Recorder()
    summary: dict[str, Any] = {}
    error: str | None = None
    try:
        summary = _run(task, recorder)
    except Exception as exc:  # a fault of this cell, recorded in it: the replay goes on
        error = bounded(what(exc), 400)
    wall = time.perf_counter() - started
    outcome: dict[str, Any] = {
        "kind": "summary",
        "status": "error" if error else "ok",
        "frames": recorder.frames,
        "t_last": recorder.t_last,
        "end": error or summary.get("end"),
        "time_per_mode_s": summary.get("time_per_mode_s", {}),
        "mode_changes": summary.get("mode_changes", 0),
        "commands": summary.get("commands", 0),
        "faults": summary.get("faults", {}),
        "fault_frames": sum(f["frames"] for f in recorder.faults),
        "zone_frames": dict(sorted(recorder.zone_frames.items())),
    }
    if error:
        outcome["error"] = error
    timings = {
        "kind": "timings",
        "wall_s": round(wall, 3),
        "fps": round(recorder.frames / wall, 2) if wall > 0 else None,
        "stages": summary.get("stages", {}),
        "host": socket.gethostname(),
        "pid": os.getpid(),
    }
    return {
        "segments": recorder.segments,
        "faults": recorder.faults,
        "summary": outcome,
        "timings": timings,
    }


def _run(task: dict[str, Any], recorder: Recorder) -> dict[str, Any]:
    from fencekit.config import parse_config
    from fencekit.pipeline import Pipeline
    from fencekit.types import FencekitError

    from .manifest import config_sha256

    config = parse_config(task["tree"], _registry())
    if (digest := config_sha256(config)) != task["config_sha256"]:
        raise FencekitError(
            f"this worker reads config {task['config']!r} as sha256 {digest[:12]}, the manifest "
            f"as {task['config_sha256'][:12]}: its fencekit or plugins differ from the client's"
        )
    pipeline = Pipeline(config, max_frames=task.get("max_frames"), on_frame=recorder)
    limit = task.get("time_limit_s")
    timer = None
    if limit:
        timer = threading.Timer(limit, pipeline.request_stop, [f"cell time limit {limit:g} s"])
        timer.daemon = True
        timer.start()
    try:
        with _quiet():
            summary: dict[str, Any] = pipeline.run()
    finally:
        if timer is not None:
            timer.cancel()
    return summary


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """The pipeline logs each mode change; a replay records them in the result instead."""
    logger = logging.getLogger("fencekit")
    previous = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(previous)
