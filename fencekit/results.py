"""One frame's outcome, and the JSON event people and tools read of it.

The pipeline makes a FrameResult after every frame; observers (the live view, the video
file, recorders, publishers) and `on_frame` callbacks get it, and `frame_event` turns it into
the line written to the event stream. Kept apart from the pipeline so that what reads
results never imports the loop.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from fencekit.types import Command, Decision, Detection, Frame, RobotState, ZoneHit


@dataclass
class FrameResult:
    frame: Frame
    now: float
    detections: list[Detection]
    hits: list[ZoneHit]
    decision: Decision
    command: Command | None
    robot: RobotState
    faults: list[str]
    timings_ms: dict[str, float] = field(default_factory=dict)
    cameras: dict[str, Frame] = field(default_factory=dict)
    """Every camera's frame, when there are several (`frame` is the first camera's)."""
    camera_of: list[str] = field(default_factory=list)
    """The camera of each detection, when there are several."""


def frame_event(r: FrameResult, timings_ms: dict[str, float] | None = None) -> dict[str, Any]:
    """The frame's JSON event; `timings_ms` stands for r.timings_ms when given."""
    timings_ms = r.timings_ms if timings_ms is None else timings_ms
    index = {id(d): i for i, d in enumerate(r.detections)}
    detections = [d.as_dict() for d in r.detections]
    for d, camera in zip(detections, r.camera_of, strict=False):
        d["camera"] = camera
    event: dict[str, Any] = {
        "frame": r.frame.index,
        "item": r.frame.item,
        "t": round(r.now, 6),
        "mode": str(r.decision.mode),
        "reason": r.decision.reason,
        **({"speed": round(r.decision.speed, 4)} if r.decision.speed < 1.0 else {}),
        "detections": detections,
        "zones": [_hit_event(h, index) for h in r.hits],
        "command": r.command.as_dict() if r.command else None,
        "robot": r.robot.as_dict(),
        "faults": r.faults,
        "timings_ms": {k: round(v, 3) for k, v in timings_ms.items()},
    }
    if r.cameras:
        event["cameras"] = {
            name: {"frame": f.index, "item": f.item, "t_capture": round(f.t_capture, 6)}
            for name, f in r.cameras.items()
        }
    return event


def _hit_event(hit: ZoneHit, index: dict[int, int]) -> dict[str, Any]:
    out: dict[str, Any] = {
        "det": index.get(id(hit.detection)),
        "zone": hit.zone,
        "level": str(hit.level),
    }
    if hit.speed < 1.0:
        out["speed"] = round(hit.speed, 4)
    return out
