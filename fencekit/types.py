"""Every type that crosses a stage boundary, in one place.

Data flows one way: Frame -> Detection -> (tracked Detection) -> ZoneHit -> Decision ->
Command -> robot. The stage interfaces (Source, Detector, Tracker, Zoner, Policy,
DurationSolver, RobotBackend)
are Protocols, so a plugin needs no base class from fencekit to satisfy them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum
from typing import TYPE_CHECKING, Protocol, TypeVar, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from pydantic import BaseModel

from fencekit.errors import FencekitError as FencekitError
from fencekit.errors import StageFault as StageFault


class Mode(IntEnum):
    """Robot mode; a larger value is more restrictive, so `max` is the safety rule."""

    NORMAL = 0
    SLOW = 1
    STOP = 2

    def __str__(self) -> str:
        return self.name.lower()


ORIGINS = ("seen", "held", "predicted")
"""Where a box comes from: the detector saw it this frame; a tracker held a person it lost
(the last box, for the track's max age); a tracker extrapolated where a person will be."""


@dataclass(frozen=True, slots=True)
class Detection:
    """A person (or other class) box in frame pixels.

    `track_id` is set by a tracker (None without one); `origin` is one of ORIGINS.
    """

    x1: float
    y1: float
    x2: float
    y2: float
    score: float
    class_id: int = 0
    label: str = "person"
    track_id: int | None = None
    origin: str = "seen"

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "box": [round(self.x1, 1), round(self.y1, 1), round(self.x2, 1), round(self.y2, 1)],
            "score": round(self.score, 4),
            "class_id": self.class_id,
            "label": self.label,
        }
        if self.track_id is not None:
            out["track"] = self.track_id
        if self.origin != "seen":
            out["origin"] = self.origin
        return out


@dataclass(frozen=True, slots=True)
class Frame:
    """One image from a source.

    `t_capture` is when the picture was taken, on the pipeline's clock: for a live source
    the sensor's (or stream's) own time of the exposure mapped onto `time.monotonic()`,
    less the camera's configured `latency_s` (the glass-to-sensor-time delay no clock
    shows); for a replay, the file's timeline. Every frame age (the send-time bound, the
    watchdog's freshness, the latency a tracker's horizon uses) counts from it, so a
    frame a camera, decoder or network held is as old as it really is.
    `t_received` is when fencekit got the frame (`time.monotonic()` after the read, for a
    live source; for a simulation, the simulated now at which a delayed picture arrives);
    None means "the same as t_capture" (a replay, or a source that does not say).
    `truth` carries ground-truth boxes when the source knows them (a scenario), for
    simulated detectors and metrics: the boxes at `t_capture`.
    `prepared` is what the detector's optional `prepare(pixels)` made of the pixels
    in the capture thread (e.g. its input tensor), or the exception it raised; None
    when it did not run. `item` names where the frame came from (an image's file name,
    a video's), for events and views.
    """

    pixels: np.ndarray
    index: int
    t_capture: float
    truth: tuple[Detection, ...] | None = None
    prepared: object | None = None
    item: str | None = None
    t_received: float | None = None

    @property
    def received(self) -> float:
        """When fencekit got the frame: `t_received`, else `t_capture`."""
        return self.t_capture if self.t_received is None else self.t_received

    @property
    def width(self) -> int:
        return int(self.pixels.shape[1])

    @property
    def height(self) -> int:
        return int(self.pixels.shape[0])


@dataclass(frozen=True, slots=True)
class ZoneHit:
    """A detection that lies in a named zone, and the mode that zone demands.

    `speed` is the largest fraction of full speed the zone allows, in (0, 1]: a zoner that
    scales speed continuously (speed and separation) says so here; 1.0 limits nothing
    beyond `level`.
    """

    detection: Detection
    zone: str
    level: Mode
    speed: float = 1.0


@dataclass(frozen=True, slots=True)
class Decision:
    """The policy's verdict for one frame, with the reason a person can read.

    `speed` in (0, 1] scales a NORMAL/SLOW move: the controller asks the optimizer for
    the mode's duration divided by it (then [d_min, d_max] bounds it as always).
    """

    mode: Mode
    reason: str
    speed: float = 1.0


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
    """Produces frames, one at a time, on the pipeline's clock.

    Contract:
    - `open()` before the first `read()`; `close()` always, also after a failure.
    - `read()` returns the next `Frame`, or None at the end of a finite source (never None
      for a live one: a live source that cannot deliver raises, and is reopened).
    - `Frame.pixels` is an HxWx3 uint8 BGR array with H, W >= 1; anything else is a fault.
    - `Frame.index` increases; `Frame.t_capture` is on the pipeline's clock: for a `live`
      source, when the picture was taken, on `time.monotonic()`: the sensor's or stream's
      own time of the exposure where the camera has a clock (an RTSP stream's RTP time
      through its RTCP sender reports, a V4L2 driver's buffer time), else the time of the
      read, and in both cases less the configured `latency_s`; for a replay, the recording's
      timeline (seconds from the start for a video, the recorded `header.stamp` for a
      bag). `Frame.t_received` is when fencekit got it (`time.monotonic()` after the read).
      A frame older than `safety.max_frame_age_s` when its command would be sent is a fault,
      and so is one stamped in the future, before the last one, or (live) with the last
      one's stamp; in a replay, a stamp before the last one or further after it than the
      watchdog bound is a fault too.
    - A sensor time that makes an age negative or implausibly large (a camera whose clock is
      not synchronised) is never passed on as a fresh frame: `read()` raises, naming the
      camera and the offset.
    - After a loss (a read that raised), nothing the source held from before the loss may
      come back as if fresh: it is dropped, or it carries its true sensor time.
    - optional `status() -> dict`: a live source's `online` flag and why it is offline, for
      events, `/status` and `/metrics`.
    - `fps` is the nominal rate (> 0), used for the watchdog default and `--realtime`.
    """

    fps: float
    live: bool

    def open(self) -> None: ...
    def read(self) -> Frame | None: ...
    def close(self) -> None: ...


@runtime_checkable
class Detector(Protocol):
    """Finds people (or other classes) in one frame.

    Contract (checked on every frame by `fencekit.contracts.check_detections`; any breach is a
    fault, so the arm stops):
    - returns a `list` of `Detection`, empty when nobody is there. None, a tuple, an array or
      anything else is a fault, never "nobody".
    - every coordinate and the score are finite real numbers (not bool, not str);
      `x1 <= x2`, `y1 <= y2`, in frame pixels, and the box intersects the frame;
      `0 <= score <= 1`; `class_id` is an int and `label` a str.
    - it may raise: that is a fault too. It may be slow: the watchdog stops the arm meanwhile,
      and a result that arrives after its frame is too old is discarded.
    - `detect` runs on its camera's worker thread (always the same one, never two at once).
    - optional `prepare(pixels)`: work that needs only the pixels (resizing, the input
      tensor), which the capture thread runs for the next frame while `detect` works on
      this one; its result arrives as `frame.prepared`. `detect` must still work when it is
      None. If `prepare` raises, the frame's detection is a fault with that error.
    """

    def detect(self, frame: Frame) -> list[Detection]: ...


@runtime_checkable
class Tracker(Protocol):
    """Follows people across frames: stable IDs, held tracks, predicted boxes.

    Optional (the `tracker` section): without one, detections go straight to the zoner.

    Contract (checked by `fencekit.contracts.check_tracks`; a breach is a fault):
    - returns a `list` of `Detection`: every given detection once, in the given order, its
      box, score, class and label unchanged (a tracker may add a `track_id`, never drop or
      move a person the detector saw), then any extra boxes with `origin` "held" (a track
      missed this frame, for at most its max age) or "predicted" (where a track will be
      within the horizon).
    - extra boxes are finite with x1 <= x2, y1 <= y2; they may reach past the frame.
    - `frame.t_capture` is the time the boxes were seen; `latency_s` the pipeline's
      measured capture-to-command latency (median of recent frames), for a horizon.
    - `track` runs on its camera's worker thread, between detector and zoner; keep it fast.
    """

    def track(
        self, detections: list[Detection], frame: Frame, latency_s: float
    ) -> list[Detection]: ...


@runtime_checkable
class Zoner(Protocol):
    """Places detections in named zones, each zone demanding a mode.

    Contract:
    - `zones()` returns a `list` of `ZoneHit`; each hit's `detection` is one of the given
      detections (the same object), `zone` a str, `level` a `Mode`. A detection may be in
      several zones; the policy applies the most restrictive.
    - a detection in no zone demands NORMAL; a zoner that wants "anywhere in view is
      critical" says so with a zone (see `whole-frame`).
    - the hits agree with `layout()`: a detection whose box centre and foot point both lie
      inside a zone's polygon (by more than FLOOR_MARGIN_PX, inside the frame) has a hit
      there at that zone's level or stricter (checked every frame: a zoner that leaves such
      a person out would lower the floor, and that is a fault).
    - `layout()` gives the zone geometry in frame pixels, in one format, so views draw any
      zoner's zones: `{zone name: {"level": "normal" | "slow" | "stop", "polygon": [[x, y],
      ...]}}`, one entry for every zone `zones()` can name, each polygon at least 3 points
      (it may reach past the frame). JSON-serialisable and the same on every call.
    - pure (the same input gives the same hits), except for state that only delays leaving a
      zone, never entering one (`polygons`' inertia). `zones` runs on its camera's worker
      thread, after the detector and the tracker.
    """

    def zones(self, detections: list[Detection], width: int, height: int) -> list[ZoneHit]: ...

    def layout(self, width: int, height: int) -> dict[str, object]:
        """The zones in pixels, `{name: {"level": ..., "polygon": [[x, y], ...]}}`."""
        ...


@runtime_checkable
class Policy(Protocol):
    """Turns zone hits over time into a mode.

    Contract:
    - returns a `Decision` whose `mode` is a `Mode` and `reason` a str a person can read.
    - `fault` is not None when any stage failed this frame (or the watchdog tripped): the
      answer must then be STOP; anything else is itself treated as a fault.
    - escalation is immediate: a hit demanding SLOW or STOP gives at least that mode on the
      same call. Only de-escalation may wait (the paper's `t_buffer_s`, `stop_release_s`).
      The core enforces this floor on every decision: a mode below the strictest hit's
      level, or a speed above the slowest hit's, is a fault (STOP) naming the policy.
    - `now` never goes backwards within a run (seconds on the pipeline clock, always finite).
    - `decide` runs on a worker thread of its own, abandoned if it does not answer in time.
    """

    def decide(self, hits: list[ZoneHit], now: float, fault: str | None) -> Decision: ...


@runtime_checkable
class DurationSolver(Protocol):
    """Picks the next move's duration d.

    The paper's problem: min alpha (d - d_des)^2 + beta (d - d_prev)^2 s.t. d_min <= d <= d_max,
    with `d_prev` the duration of the last move issued (`motion.d_prev_update: per_move`) or
    the last solve (`per_frame`), and `d_des` the mode's `motion.d_normal` / `d_slow`.

    Contract:
    - returns a `Solution`. The controller uses it only when `status` is exactly "optimal"
      and `d` is finite and within [d_min, d_max] (1e-9 slack, then clipped); anything else is
      a fault, so the arm stops. A solver that cannot answer says so in `status`.
    - `mult_lower`, `mult_upper` are the KKT multipliers of the two bounds (>= 0, zero for an
      inactive bound): grad - mult_lower + mult_upper = 0 at d. A solver of another objective
      (e.g. rate limits) may leave them 0; it must still respect the bounds.
    - called once per issued move (or per frame), on a worker thread of its own: keep it fast.
      A slow answer is refused at sending (its decision is then too old).
    - refuse what it cannot solve with a status that names the field; `fencekit.testing`'s
      `check_duration_solver` proves all of this for a plugin.
    """

    def solve(self, problem: DurationProblem) -> Solution: ...


@runtime_checkable
class RobotBackend(Protocol):
    """Executes commands on an arm that cycles between waypoints A and B.

    Contract:
    - `connect()` before the first command; `close()` at the end, after which `execute`
      must raise (never silently drop a command).
    - `execute` with NORMAL/SLOW moves toward the current target taking `duration` seconds
      from where the arm is now (interrupting any running move); with STOP it halts. Every
      command is in the audit log before `execute` is called. The last command of every run
      is a STOP with `frame_index` -1.
    - `halt(reason)` stops the arm and must be safe to call from another thread at any time
      (the watchdog and the stop thread call it), also while `execute` or `poll` is running.
    - `poll(now)` returns the current `RobotState` (simulated arms advance to `now`); a
      backend that cannot be trusted (disconnected, protective stop) sets `fault`.
    """

    def connect(self) -> None: ...
    def execute(self, command: Command) -> None: ...
    def halt(self, reason: str) -> None: ...
    def poll(self, now: float) -> RobotState: ...
    def close(self) -> None: ...


StageT_contra = TypeVar("StageT_contra", contravariant=True)
SettingsT = TypeVar("SettingsT", bound="BaseModel")


class Register(Protocol[StageT_contra]):
    """The callable a `register_*` hook receives; `Register[Zoner]` registers zoners.

    `register(name, factory, settings_model, description=None)`: `factory(settings)` builds
    the stage from a validated, frozen instance of `settings_model` (a `PluginSettings`
    subclass: unknown keys are errors) and must return an object satisfying the kind's
    Protocol. `description` defaults to the first line of the factory's docstring; `name` is
    what a config's `plugin:` key selects and must be unique within the kind.
    """

    def __call__(
        self,
        name: str,
        factory: Callable[[SettingsT], StageT_contra],
        settings_model: type[SettingsT],
        description: str | None = None,
    ) -> None: ...
