"""A kinematic 6-joint arm cycling A <-> B on the simulated clock.

Movement is a straight line in joint space (as URScript movej) driven by one path
coordinate x in [0, L], L = the largest joint displacement, so the path speed |dx/dt|
is the speed of the fastest joint. A move from (x0, v0) to the target taking d
seconds is a smoothed trapezoid: speed blends from v0 to a cruise speed over
`ramp_fraction * d`, cruises, and blends to 0 over the same time; each blend is a
smoothstep (3u^2 - 2u^3), so position, velocity and acceleration are continuous
within a move and a re-issue keeps position and velocity continuous. STOP
decelerates linearly at `stop_decel`. Commands take effect at the first 500 Hz
tick after `reaction_delay_s`. See docs/METRICS.md.

The arm keeps its own timeline from the first time it is told (the first poll, or a
command before any poll): tick k is at that origin + k / rate. A replay's clock is the
recording's, and a bag's stamps are Unix times (1.7e9 s): a trace from t = 0 would have
to hold every tick since 1970 before the first frame. Plans are computed on the arm's own
timeline, so they lose no precision to the size of the stamps; the trace, the effects
and the leg times are reported on the clock the arm was given.
"""

from __future__ import annotations

import math
import threading
from bisect import bisect_right
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from fencekit.plugin import (
    ArmTrace,
    Command,
    CommandEffect,
    Mode,
    PluginSettings,
    Register,
    RobotBackend,
    RobotState,
    StageFault,
    hookimpl,
)

Pose = tuple[float, float, float, float, float, float]
EPS = 1e-9
MAX_STEP_S = 3600.0
"""The longest a poll may come after the one before it: the trace holds every tick in
between (an hour is 1.8 M ticks, 29 MB), so a clock that leaps further is a fault, named,
instead of a MemoryError."""


class SimArmSettings(PluginSettings):
    a: Pose = Field(
        (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0), description="waypoint A, joint angles rad"
    )
    b: Pose = Field((1.5708, -1.0472, 1.0472, -1.5708, -1.5708, 0.0), description="waypoint B, rad")
    ramp_fraction: float = Field(
        0.2, gt=0, le=0.5, description="each speed blend lasts this fraction of the move's d"
    )
    stop_decel: float = Field(
        2.0,
        gt=0,
        allow_inf_nan=False,
        description="STOP deceleration of the fastest joint, rad/s^2",
    )
    reaction_delay_s: float = Field(
        0.002, ge=0, le=1, description="command transport delay before the next control tick"
    )
    rate_hz: float = Field(500.0, gt=0, le=10000, description="control and trace rate")
    reissue: Literal["full", "scaled"] = Field(
        "full",
        description="full: every move takes d from where the arm is (the RobotBackend contract, "
        "movej with t = d); scaled: a move takes d x the fraction of the leg left, at least "
        "ramp_fraction x d (d as a speed; a what-if)",
    )

    @model_validator(mode="after")
    def _distinct(self) -> SimArmSettings:
        if max(abs(p - q) for p, q in zip(self.a, self.b, strict=True)) < 1e-6:
            raise ValueError("waypoints a and b must differ")
        return self


@dataclass(frozen=True, slots=True)
class Segment:
    """Velocity blends from va to vb over [t0, t1]: smoothstep, or linear for a halt."""

    t0: float
    t1: float
    x0: float
    va: float
    vb: float
    smooth: bool

    def at(self, t: Any) -> tuple[Any, Any]:
        """Position and velocity at t (a float or an array)."""
        tau = self.t1 - self.t0
        u = (t - self.t0) / tau
        dv = self.vb - self.va
        if self.smooth:
            v = self.va + dv * u * u * (3 - 2 * u)
            x = self.x0 + tau * (self.va * u + dv * u**3 * (1 - u / 2))
        else:
            v = self.va + dv * u
            x = self.x0 + tau * u * (self.va + dv * u / 2)
        return x, v

    @property
    def x1(self) -> float:
        return self.x0 + (self.t1 - self.t0) * (self.va + self.vb) / 2


@dataclass(frozen=True, slots=True)
class Plan:
    """Segments back to back from `t_start`, then rest at `x_end`."""

    t_start: float
    x_start: float
    segments: tuple[Segment, ...]
    reaches_target: bool

    @property
    def t_end(self) -> float:
        return self.segments[-1].t1 if self.segments else self.t_start

    @property
    def x_end(self) -> float:
        return self.segments[-1].x1 if self.segments else self.x_start

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.full(t.shape, self.x_end)
        v = np.zeros(t.shape)
        bounds = [s.t0 for s in self.segments]
        first = max(bisect_right(bounds, float(t[0])) - 1, 0)
        for seg in self.segments[first:]:
            if seg.t0 > t[-1]:
                break
            mask = (t >= seg.t0) & (t < seg.t1)
            if mask.all():
                return seg.at(t)
            if mask.any():
                x[mask], v[mask] = seg.at(t[mask])
        return x, v

    def state(self, t: float) -> tuple[float, float]:
        for seg in self.segments:
            if seg.t0 <= t < seg.t1:
                x, v = seg.at(t)
                return float(x), float(v)
        if self.segments and t < self.segments[0].t0:
            return self.x_start, self.segments[0].va
        return self.x_end, 0.0


def plan_move(
    t0: float, x0: float, v0: float, target: float, d: float, ramp_fraction: float
) -> Plan:
    """From (x0, v0) to rest at `target` in d seconds, keeping position and velocity."""
    span = target - x0
    direction = 1.0 if span >= 0 else -1.0
    dist, w0 = abs(span), v0 * direction
    if w0 < -1e-6:
        raise StageFault(f"sim arm: moving away from its target at {v0:.4f} rad/s")
    w0 = max(w0, 0.0)
    if dist < EPS and w0 < EPS:
        return Plan(t0, target, (), True)
    ramp = ramp_fraction * d
    cruise = (dist - w0 * ramp / 2) / (d * (1 - ramp_fraction))
    if cruise < 0:  # too fast to use all of d: blend straight to rest at the target
        return Plan(t0, x0, (Segment(t0, t0 + 2 * dist / w0, x0, v0, 0.0, True),), True)
    speeds = [(w0, cruise, ramp), (cruise, cruise, d - 2 * ramp), (cruise, 0.0, ramp)]
    segments, t, x = [], t0, x0
    for wa, wb, tau in speeds:
        if tau <= EPS:
            continue
        seg = Segment(t, t + tau, x, wa * direction, wb * direction, True)
        segments.append(seg)
        t, x = seg.t1, seg.x1
    return Plan(t0, x0, tuple(segments), True)


def plan_halt(t0: float, x0: float, v0: float, target: float, decel: float) -> Plan:
    """Linear deceleration to rest; never past the leg's target (stop there, harder)."""
    direction = 1.0 if target >= x0 else -1.0
    w0, dist = v0 * direction, abs(target - x0)
    if abs(v0) < EPS:
        return Plan(t0, x0, (), False)
    if w0 > 0 and w0 * w0 / (2 * decel) > dist:
        return Plan(t0, x0, (Segment(t0, t0 + 2 * dist / w0, x0, v0, 0.0, False),), True)
    return Plan(t0, x0, (Segment(t0, t0 + abs(v0) / decel, x0, v0, 0.0, False),), False)


@dataclass(frozen=True, slots=True)
class _Pending:
    tick: int
    seq: int
    mode: Mode
    duration: float | None
    t_sent: float


class SimArm:
    """Kinematic arm moving A <-> B; records a 500 Hz trace for metrics and plots."""

    CHUNK = 1 << 15

    def __init__(self, settings: SimArmSettings):
        self.settings = settings
        self.rate = settings.rate_hz
        self.a, self.b = np.array(settings.a), np.array(settings.b)
        self.delta = self.b - self.a
        self.length = float(np.max(np.abs(self.delta)))
        self._lock = threading.Lock()
        self.closed = False
        self._reset()

    def _reset(self) -> None:
        self.origin: float | None = None
        """The clock time of tick 0: the first time the arm was told (None until then)."""
        self.t = 0.0
        """The last poll's time on the arm's own timeline (seconds since `origin`)."""
        self.legs = 0
        self.awaiting = True
        self.plan = Plan(0.0, 0.0, (), False)
        self.pending: list[_Pending] = []
        self.effects: list[CommandEffect] = []
        self.leg_times: list[float] = []
        self._x = np.empty(self.CHUNK)
        self._v = np.empty(self.CHUNK)
        self._n = 0

    @property
    def target_x(self) -> float:
        return self.length if self.legs % 2 == 0 else 0.0

    @property
    def target(self) -> str:
        return "B" if self.legs % 2 == 0 else "A"

    def connect(self) -> None:
        with self._lock:
            self.closed = False
            self._reset()

    def close(self) -> None:
        self.closed = True

    def execute(self, command: Command) -> None:
        if self.closed:
            raise StageFault(f"sim arm: {command.mode} command after close()")
        if command.mode != Mode.STOP and (
            command.duration is None or not math.isfinite(command.duration) or command.duration <= 0
        ):
            raise StageFault(f"sim arm: {command.mode} command without a valid duration")
        with self._lock:
            t_sent = command.t_decided
            local = self._since_origin(t_sent) if math.isfinite(t_sent) else self.t
            self._queue(command.seq, command.mode, command.duration, local, t_sent)
            if command.mode != Mode.STOP:
                self.awaiting = False

    def halt(self, reason: str) -> None:
        with self._lock:
            self._queue(-1, Mode.STOP, None, self.t, self._clock(self.t))

    def _since_origin(self, t: float) -> float:
        """`t` on the arm's own timeline; the first time the arm is told is its origin."""
        if self.origin is None:
            self.origin = float(t)
        return t - self.origin

    def _clock(self, local: float) -> float:
        """A time on the arm's own timeline as a time of the clock it was given."""
        return local if self.origin is None else self.origin + local

    def _queue(
        self, seq: int, mode: Mode, duration: float | None, local: float, t_sent: float
    ) -> None:
        if seq < 0 and self.pending and self.pending[-1].mode == Mode.STOP:
            return  # a halt behind a queued stop changes nothing (watchdog repeats)
        t_eff = max(local, self.t) + self.settings.reaction_delay_s
        tick = max(math.ceil(t_eff * self.rate - 1e-6), self._n - 1, 0)
        self.pending.append(_Pending(tick, seq, mode, duration, t_sent))
        self.pending.sort(key=lambda p: p.tick)

    def poll(self, now: float) -> RobotState:
        with self._lock:
            if not math.isfinite(now):
                raise StageFault(f"sim arm: polled at {now} (not a time)")
            local = self._since_origin(now)
            if local < self.t - 1e-9:
                raise StageFault(f"sim arm: time went backwards ({now} < {self._clock(self.t)})")
            if local - self.t > MAX_STEP_S:
                raise StageFault(
                    f"sim arm: polled {local - self.t:.3g} s after the poll before "
                    f"(at most {MAX_STEP_S:g} s: the trace keeps every tick)"
                )
            last = math.floor(local * self.rate + 1e-6)
            while (tick := self._next_event()) is not None and tick <= last:
                self._record(tick)
                self._apply(tick)
            self._record(last + 1)
            self.t = local
            x, v = self.plan.state(local)
            return self._state(now, local, x, v)

    def _next_event(self) -> int | None:
        """The tick of the next queued command or of arrival at the target, if any."""
        ticks = [p.tick for p in self.pending[:1]]
        if self.plan.reaches_target:
            ticks.append(math.ceil(self.plan.t_end * self.rate - 1e-6))
        return min(ticks) if ticks else None

    def _apply(self, tick: int) -> None:
        t = tick / self.rate
        if self.pending and self.pending[0].tick == tick:
            cmd = self.pending.pop(0)
            x, v = self.plan.state(t)
            if cmd.mode == Mode.STOP:
                self.plan = plan_halt(t, x, v, self.target_x, self.settings.stop_decel)
            else:
                assert cmd.duration is not None
                d = cmd.duration
                if self.settings.reissue == "scaled":
                    left = abs(self.target_x - x) / self.length
                    d *= max(left, self.settings.ramp_fraction)
                self.plan = plan_move(t, x, v, self.target_x, d, self.settings.ramp_fraction)
                self.awaiting = False
            name = "halt" if cmd.seq < 0 else str(cmd.mode)
            effect = CommandEffect(cmd.seq, name, cmd.duration, cmd.t_sent, self._clock(t))
            self.effects.append(effect)
            return
        self.legs += 1
        self.leg_times.append(self._clock(t))
        self.awaiting = True
        self.plan = Plan(t, self.length if self.legs % 2 else 0.0, (), False)

    def _record(self, end: int) -> None:
        """Samples for ticks [n, end) from the current plan."""
        if end <= self._n:
            return
        if end > self._x.size:
            size = max(end, 2 * self._x.size)
            self._x = np.resize(self._x, size)
            self._v = np.resize(self._v, size)
        ts = np.arange(self._n, end) / self.rate
        self._x[self._n : end], self._v[self._n : end] = self.plan.at(ts)
        self._n = end

    def _state(self, now: float, local: float, x: float, v: float) -> RobotState:
        q = self.a + self.delta * (x / self.length)
        qd = self.delta * (v / self.length)
        return RobotState(
            t=now,
            q=tuple(q.tolist()),
            qd=tuple(qd.tolist()),
            moving=abs(v) > EPS or local < self.plan.t_end,
            awaiting_move=self.awaiting,
            legs_completed=self.legs,
            target=self.target,
        )

    def trace(self) -> ArmTrace:
        """Joint positions and speeds at every control tick so far."""
        with self._lock:
            n = self._n
            x, v = self._x[:n].copy(), self._v[:n].copy()
            effects, legs = list(self.effects), list(self.leg_times)
            origin = self._clock(0.0)
        scale = self.delta / self.length
        return ArmTrace(
            rate_hz=self.rate,
            t=origin + np.arange(n) / self.rate,
            q=self.a + np.outer(x, scale),
            qd=np.outer(v, scale),
            effects=effects,
            legs=legs,
        )


@hookimpl
def register_robots(register: Register[RobotBackend]) -> None:
    register("sim", SimArm, SimArmSettings)
