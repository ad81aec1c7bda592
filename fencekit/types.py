"""Every type that crosses a stage boundary, in one place.

Data flows one way: Frame -> Detection -> ZoneHit -> Decision -> Command -> robot.
The stage interfaces (Source, Detector, Zoner, Policy, DurationSolver, RobotBackend)
are Protocols, so a plugin needs no base class from fencekit to satisfy them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Protocol, runtime_checkable

import numpy as np

from fencekit.errors import FencekitError as FencekitError
from fencekit.errors import StageFault as StageFault


class Mode(IntEnum):
    """Robot mode; a larger value is more restrictive, so `max` is the safety rule."""

    NORMAL = 0
    SLOW = 1
    STOP = 2

    def __str__(self) -> str:
        return self.name.lower()


@dataclass(frozen=True, slots=True)
class Detection:
    """A person (or other class) box in frame pixels."""

    x1: float
    y1: float
    x2: float
    y2: float
    score: float
    class_id: int = 0
    label: str = "person"

    def as_dict(self) -> dict[str, object]:
        return {
            "box": [round(self.x1, 1), round(self.y1, 1), round(self.x2, 1), round(self.y2, 1)],
            "score": round(self.score, 4),
            "class_id": self.class_id,
            "label": self.label,
        }


@dataclass(frozen=True, slots=True)
class Frame:
    """One image from a source.

    `t_capture` is on the pipeline's clock (wall-monotonic for live sources, the
    file's timeline for replays). `truth` carries ground-truth boxes when the
    source knows them (a scenario), for simulated detectors and metrics.
    """

    pixels: np.ndarray
    index: int
    t_capture: float
    truth: tuple[Detection, ...] | None = None

    @property
    def width(self) -> int:
        return int(self.pixels.shape[1])

    @property
    def height(self) -> int:
        return int(self.pixels.shape[0])


@dataclass(frozen=True, slots=True)
class ZoneHit:
    """A detection that lies in a named zone, and the mode that zone demands."""

    detection: Detection
    zone: str
    level: Mode


@dataclass(frozen=True, slots=True)
class Decision:
    """The policy's verdict for one frame, with the reason a person can read."""

    mode: Mode
    reason: str


@dataclass(frozen=True, slots=True)
class Solution:
    """A duration solver's answer. `d` is None when the solve failed."""

    d: float | None
    status: str
    mult_lower: float = 0.0
    mult_upper: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "optimal" and self.d is not None and bool(np.isfinite(self.d))


@dataclass(frozen=True, slots=True)
class DurationProblem:
    """min alpha (d - d_des)^2 + beta (d - d_prev)^2  s.t.  d_min <= d <= d_max."""

    d_des: float
    d_prev: float
    d_min: float
    d_max: float


@dataclass(frozen=True, slots=True)
class Command:
    """What the robot is told. `duration` is None exactly when mode is STOP."""

    mode: Mode
    duration: float | None
    reason: str
    frame_index: int
    t_decided: float
    seq: int = 0

    def as_dict(self) -> dict[str, object]:
        return {
            "seq": self.seq,
            "mode": str(self.mode),
            "d": self.duration,
            "reason": self.reason,
            "frame": self.frame_index,
            "t": round(self.t_decided, 6),
        }


@dataclass(slots=True)
class RobotState:
    """What a backend reports back each frame.

    `awaiting_move` is True when the arm reached its target and waits for the
    duration of the next leg (the optimizer runs once per issued move).
    `fault` is a human-readable cause whenever the backend cannot be trusted to
    execute commands (disconnected, protective stop, ...); the pipeline then STOPs.
    """

    t: float
    q: tuple[float, ...] = ()
    qd: tuple[float, ...] = ()
    moving: bool = False
    awaiting_move: bool = False
    legs_completed: int = 0
    target: str = ""
    fault: str | None = None
    extra: dict[str, object] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "moving": self.moving,
            "legs": self.legs_completed,
            "target": self.target,
        }
        if self.q:
            out["q"] = [round(v, 5) for v in self.q]
        if self.qd:
            out["qd"] = [round(v, 5) for v in self.qd]
        if self.fault:
            out["fault"] = self.fault
        out.update(self.extra)
        return out


@dataclass(frozen=True, slots=True)
class CommandEffect:
    """When a command (or a halt, seq -1) reached the arm's control loop."""

    seq: int
    mode: str
    duration: float | None
    t_sent: float
    t_effect: float


@dataclass(frozen=True)
class ArmTrace:
    """Joint positions (rad) and velocities (rad/s) at every control tick."""

    rate_hz: float
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    effects: list[CommandEffect] = field(default_factory=list)
    legs: list[float] = field(default_factory=list)
    """Times at which each leg (A -> B or B -> A) completed."""

    @property
    def speed(self) -> np.ndarray:
        """The fastest joint's speed |qd| at each tick."""
        return np.abs(self.qd).max(axis=1) if self.qd.size else np.zeros(0)


@runtime_checkable
class Source(Protocol):
    """Produces frames. `read` returns None at the end of a finite source."""

    fps: float
    live: bool

    def open(self) -> None: ...
    def read(self) -> Frame | None: ...
    def close(self) -> None: ...


@runtime_checkable
class Detector(Protocol):
    def detect(self, frame: Frame) -> list[Detection]: ...


@runtime_checkable
class Zoner(Protocol):
    def zones(self, detections: list[Detection], width: int, height: int) -> list[ZoneHit]: ...

    def layout(self, width: int, height: int) -> dict[str, object]:
        """The zone geometry in pixels, for events and drawings."""
        ...


@runtime_checkable
class Policy(Protocol):
    def decide(self, hits: list[ZoneHit], now: float, fault: str | None) -> Decision: ...


@runtime_checkable
class DurationSolver(Protocol):
    def solve(self, problem: DurationProblem) -> Solution: ...


@runtime_checkable
class RobotBackend(Protocol):
    """Executes commands on an arm that cycles between waypoints A and B.

    `execute` with NORMAL/SLOW moves toward the current target taking `duration`
    seconds from where the arm is now (interrupting any running move); with STOP
    it halts. `halt` must be safe to call from another thread (the watchdog).
    `poll(now)` advances simulated arms to `now` and returns the current state.
    """

    def connect(self) -> None: ...
    def execute(self, command: Command) -> None: ...
    def halt(self, reason: str) -> None: ...
    def poll(self, now: float) -> RobotState: ...
    def close(self) -> None: ...
