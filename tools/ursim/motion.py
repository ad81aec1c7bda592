"""Kinematics of the emulated arm: time-parameterised movej, stopj, speed scaling.

A movej moves all six joints along the straight line in joint space from the start
position to the target. The leading joint (largest travel D) follows a trapezoidal
speed profile: change speed from the current speed v0 to a cruise speed vc at the
acceleration a, cruise, then decelerate to zero at a, so that the move takes t
seconds when the speed fraction is 1. Every other joint is the leading joint scaled,
so all joints start and arrive together. A running move that is re-issued keeps the
component of the current velocity along the new line (v0), so a re-issue toward the
same target does not jerk. stopj(a) decelerates every joint along its current
velocity, the leading joint at a, to standstill. A speed fraction k (speed slider x
speed scaling) stretches the trajectory's time: the path advances at k x real time.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

Vector = tuple[float, float, float, float, float, float]

ZERO: Vector = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def vec(values: Iterable[Any]) -> Vector:
    """Six finite floats, or ValueError."""
    items = [float(v) for v in values]
    if len(items) != 6 or not all(math.isfinite(v) for v in items):
        raise ValueError(f"expected 6 finite numbers, got {values!r}")
    return (items[0], items[1], items[2], items[3], items[4], items[5])


def lead(v: Vector) -> float:
    """The infinity norm: the leading joint's magnitude."""
    return max(abs(x) for x in v)


@dataclass(frozen=True)
class Profile:
    """Path speed over trajectory time tau for a leading-joint travel `distance`."""

    distance: float
    v0: float
    vc: float
    t1: float
    a1: float
    tc: float
    t3: float
    a3: float

    @property
    def duration(self) -> float:
        return self.t1 + self.tc + self.t3

    def at(self, tau: float) -> tuple[float, float]:
        """(path position s, path speed ds/dtau) at trajectory time tau."""
        tau = min(max(tau, 0.0), self.duration)
        if tau <= self.t1:
            return self.v0 * tau + 0.5 * self.a1 * tau * tau, self.v0 + self.a1 * tau
        s1 = self.v0 * self.t1 + 0.5 * self.a1 * self.t1 * self.t1
        if tau <= self.t1 + self.tc:
            return s1 + self.vc * (tau - self.t1), self.vc
        u = tau - self.t1 - self.tc
        s2 = s1 + self.vc * self.tc
        return min(s2 + self.vc * u - 0.5 * self.a3 * u * u, self.distance), self.vc - self.a3 * u


def plan(distance: float, duration: float, accel: float, v0: float = 0.0) -> Profile:
    """The trapezoid that covers `distance` in `duration`, or the fastest one when it can't.

    With v0 > 0 the arm is already moving along the line. When `duration` is too short
    for `accel` the result takes longer (the minimum-time triangle), as a controller
    that honours its acceleration must; when the arm cannot stop within `distance` at
    `accel` it brakes harder, exactly to the target.
    """
    if distance <= 0.0:
        return Profile(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    v0 = max(v0, 0.0)
    if v0 * v0 / (2 * accel) >= distance:
        a = v0 * v0 / (2 * distance)
        return Profile(distance, v0, v0, 0.0, 0.0, 0.0, v0 / a, a)
    coast = v0 * duration - v0 * v0 / (2 * accel)
    if distance <= coast and duration > v0 / accel:
        vc = (distance - v0 * v0 / (2 * accel)) / (duration - v0 / accel)
        t1 = (v0 - vc) / accel
        return Profile(distance, v0, vc, t1, -accel, duration - t1 - vc / accel, vc / accel, accel)
    b = accel * duration + v0
    disc = b * b - 4 * (v0 * v0 / 2 + accel * distance)
    if disc < 0:
        vp = math.sqrt(accel * distance + v0 * v0 / 2)
        return Profile(distance, v0, vp, (vp - v0) / accel, accel, 0.0, vp / accel, accel)
    vc = (b - math.sqrt(disc)) / 2
    t1 = (vc - v0) / accel
    t3 = vc / accel
    return Profile(distance, v0, vc, t1, accel, max(duration - t1 - t3, 0.0), t3, accel)


@dataclass
class MoveSegment:
    """A movej in progress: the line q0 -> target and its profile."""

    q0: Vector
    target: Vector
    direction: Vector
    profile: Profile
    tau: float = 0.0

    @property
    def done(self) -> bool:
        return self.tau >= self.profile.duration

    def state(self) -> tuple[Vector, Vector]:
        if self.done:
            return self.target, ZERO
        s, ds = self.profile.at(self.tau)
        q = tuple(a + d * s for a, d in zip(self.q0, self.direction, strict=True))
        qd = tuple(d * ds for d in self.direction)
        return vec(q), vec(qd)


@dataclass
class StopSegment:
    """A deceleration to standstill along the velocity at its start."""

    q0: Vector
    v0: Vector
    decel: float
    elapsed: float = 0.0

    @property
    def duration(self) -> float:
        return lead(self.v0) / self.decel if self.decel > 0 else 0.0

    @property
    def done(self) -> bool:
        return self.elapsed >= self.duration

    def state(self) -> tuple[Vector, Vector]:
        t = min(self.elapsed, self.duration)
        total = self.duration
        if total <= 0.0:
            return self.q0, ZERO
        frac_v = 1.0 - t / total
        pos = t - 0.5 * t * t / total
        q = tuple(q + v * pos for q, v in zip(self.q0, self.v0, strict=True))
        qd = tuple(v * frac_v for v in self.v0)
        return vec(q), vec(qd)


class JointModel:
    """Six joints integrated in fixed ticks; not thread-safe (the controller locks it)."""

    def __init__(self, q0: Vector):
        self.q: Vector = q0
        self.qd: Vector = ZERO
        self.segment: MoveSegment | StopSegment | None = None

    @property
    def moving(self) -> bool:
        return self.segment is not None

    def movej(self, target: Vector, accel: float, duration: float | None, speed: float) -> None:
        delta = tuple(t - q for t, q in zip(target, self.q, strict=True))
        distance = lead(vec(delta))
        if distance <= 1e-12:
            self.segment = StopSegment(self.q, self.qd, accel) if lead(self.qd) > 0 else None
            return
        direction = vec(tuple(d / distance for d in delta))
        v0 = max(sum(v * d for v, d in zip(self.qd, direction, strict=True)) / _sq(direction), 0.0)
        if duration is None or duration <= 0:
            duration = _time_for_speed(distance, speed, accel, v0)
        profile = plan(distance, duration, accel, v0)
        self.segment = MoveSegment(self.q, target, direction, profile)

    def stopj(self, decel: float) -> None:
        if lead(self.qd) <= 0.0:
            self.segment = None
            return
        self.segment = StopSegment(self.q, self.qd, decel)

    def step(self, dt: float, fraction: float) -> bool:
        """Advance dt seconds; returns True when a segment finished during this step."""
        seg = self.segment
        if seg is None:
            return False
        if isinstance(seg, MoveSegment):
            seg.tau += dt * max(fraction, 0.0)
            q, qd = seg.state()
            self.q, self.qd = q, vec(tuple(v * fraction for v in qd))
        else:
            seg.elapsed += dt
            self.q, self.qd = seg.state()
        if seg.done:
            self.qd = ZERO
            self.segment = None
            return True
        return False


def _sq(v: Vector) -> float:
    """|v|^2 of a direction normalised by its infinity norm (>= 1)."""
    return sum(x * x for x in v)


def _time_for_speed(distance: float, speed: float, accel: float, v0: float) -> float:
    """Duration of a trapezoid limited by `speed` (movej without t)."""
    vc = max(speed, 1e-6)
    if distance <= vc * vc / accel:
        return 2 * math.sqrt(distance / accel)
    return distance / vc + vc / accel
