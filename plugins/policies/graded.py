"""Speed limits that are only as strict, and held only as long, as the arm needs.

Why: a zone's speed limit says how fast the arm may be moving *now* for a STOP at the
next frame to be in time. A re-issued move does not slow the arm at once: it blends from
the old speed to the new one over the move's ramp (`ramp_fraction x d`). So this policy
keeps an upper bound on the arm's speed from its own decisions, and STOPs whenever that
bound is above the limit (a STOP is the fastest way down), releasing as soon as the arm is
at rest and the limit allows a move. It holds STOP `stop_release_s` after the last STOP hit
and a speed limit `limit_hold_s` after it was last demanded: both only to ride out detector
misses (0 with an ideal detector or a tracker holding lost people).

The bound (fraction of full speed, motion.d_normal): a move decided at speed s is at most
s once it has blended (`blend_s / s` after the decision, +`command_delay_s`), and at most
the earlier bound before; a rise counts at once. After a STOP the bound falls to 0 once
the stop from it is done (`stopping_time_s` x bound). This holds for the `direct`
optimizer (d = d_normal / speed, the controller re-issues every drop of more than its
SPEED_STEP, which `speed_step` keeps every change above); a smoothing optimizer lags d
and so the arm's speed: do not pair it with one. Speeds below `min_speed` are STOP.
"""

from __future__ import annotations

import math
from collections import deque

from pydantic import Field, field_validator

from fencekit.controller import SPEED_STEP
from fencekit.plugin import Decision, Mode, PluginSettings, Policy, Register, ZoneHit, hookimpl


class GradedPolicySettings(PluginSettings):
    stop_release_s: float = Field(
        0.0,
        ge=0,
        le=60,
        allow_inf_nan=False,
        description="leave STOP only after no STOP hit for this long (rides out detector "
        "misses; 0 with an ideal detector or a tracker that holds lost people)",
    )
    limit_hold_s: float = Field(
        0.0,
        ge=0,
        le=60,
        allow_inf_nan=False,
        description="a speed limit (or SLOW) is kept this long after it was last demanded",
    )
    stopping_time_s: float = Field(
        0.2,
        gt=0,
        le=10,
        allow_inf_nan=False,
        description="the arm's stop from full speed, s (the sim arm: 0.196)",
    )
    blend_s: float = Field(
        1.0,
        ge=0,
        le=60,
        allow_inf_nan=False,
        description="how long a move at full speed takes to blend to its speed, s "
        "(ramp_fraction x d_normal: 0.2 x 5 for the sim arm); at speed s it is blend_s / s",
    )
    command_delay_s: float = Field(
        0.01,
        ge=0,
        le=1,
        allow_inf_nan=False,
        description="from the decision to the arm acting on it, s (compute, transport, a tick)",
    )
    min_speed: float = Field(
        0.46,
        gt=0,
        le=1,
        allow_inf_nan=False,
        description="a limit below this is STOP; keep it >= d_normal / d_max",
    )
    speed_step: float = Field(
        0.06,
        ge=0,
        le=0.5,
        allow_inf_nan=False,
        description=f"decided speeds are rounded down to 1 - k x step (> {SPEED_STEP}: the "
        "controller re-issues every drop); 0: unrounded, only with motion.d_prev_update "
        "per_frame (which re-issues every change of d)",
    )

    @field_validator("speed_step")
    @classmethod
    def _re_issues(cls, step: float) -> float:
        if 0 < step <= SPEED_STEP:
            raise ValueError(f"must be 0 or > {SPEED_STEP}, got {step:g}")
        return step

    settle_s: float = Field(
        0.0,
        ge=0,
        le=10,
        allow_inf_nan=False,
        description="after a STOP, move again only once the limit has not risen for this "
        "long (a person walking away: start at the speed they settle at, not the first one "
        "allowed, which the controller would keep for the rest of the leg)",
    )
    limited_mode: str = Field(
        "slow",
        pattern="^(slow|normal)$",
        description="the mode of a limited move: slow (leaving the limit is a mode change, "
        "so the controller re-issues at once; set motion.d_slow = d_normal) or normal (the "
        "rise waits for the next leg)",
    )


class GradedPolicy:
    """STOP on a STOP hit or while the arm may be faster than the limit; else move at the
    limit, as SLOW (or NORMAL) with that speed, and NORMAL at full speed with no limit."""

    def __init__(self, settings: GradedPolicySettings):
        self.settings = settings
        self.last_stop_hit = -math.inf
        self.last_limited = -math.inf
        self._limits: deque[tuple[float, float]] = deque()
        """(time, speed) of the limits within the last limit_hold_s, rising speeds."""
        self._level = 0.0
        """The speed the arm heads for (0 once STOP is decided)."""
        self._high = 0.0
        self._high_until = -math.inf
        """The arm may still be as fast as `_high` until `_high_until`."""
        self._stopped_at = -math.inf
        self._last_now = -math.inf
        self._previous_limit = 1.0
        self._limit_rose_at = -math.inf

    # ------------------------------------------------------------------ the arm's speed
    def bound(self, now: float) -> float:
        """An upper bound on the arm's speed fraction at `now`."""
        return max(self._level, self._high) if now < self._high_until else self._level

    def _moving_at(self, speed: float, now: float) -> None:
        current = self.bound(now)
        if speed >= current:
            self._high, self._high_until = speed, now
        elif speed < self._level:
            s = self.settings
            self._high = current
            self._high_until = now + s.command_delay_s + s.blend_s / speed
        self._level = speed

    def _stopping(self, now: float) -> None:
        if self._level == 0.0:
            return  # stopping or at rest already: the STOP under way stands
        s = self.settings
        current = self.bound(now)
        self._high = current
        self._high_until = max(
            self._high_until, now + s.command_delay_s + current * s.stopping_time_s
        )
        self._level = 0.0
        self._stopped_at = self._high_until

    # ------------------------------------------------------------------------ deciding
    def _quantised(self, speed: float) -> float:
        s = self.settings
        if speed >= 1.0:
            return 1.0
        if s.speed_step == 0:
            return speed
        k = math.ceil((1.0 - speed) / s.speed_step - 1e-9)
        return round(1.0 - k * s.speed_step, 9)

    def _limit(self, hits: list[ZoneHit], now: float) -> float:
        while (
            self._limits
            and now - self._limits[0][0] >= self.settings.limit_hold_s
            and now > self._limits[0][0]  # a limit holds at least for the instant it came
        ):
            self._limits.popleft()
        lowest = min((h.speed for h in hits), default=1.0)
        if lowest < 1.0:
            while self._limits and self._limits[-1][1] >= lowest:
                self._limits.pop()
            self._limits.append((now, lowest))
        held = self._limits[0][1] if self._limits else 1.0
        return self._quantised(min(lowest, held))

    def decide(self, hits: list[ZoneHit], now: float, fault: str | None) -> Decision:
        if not math.isfinite(now):
            raise ValueError(f"graded policy: time must be finite, got {now!r}")
        now = max(now, self._last_now)
        self._last_now = now
        s = self.settings
        demanded = max((h.level for h in hits), default=Mode.NORMAL)
        limit = self._limit(hits, now)
        if limit > self._previous_limit:
            self._limit_rose_at = now
        self._previous_limit = 0.0 if demanded == Mode.STOP or fault is not None else limit
        if fault is not None or demanded == Mode.STOP:
            self.last_stop_hit = now
            self._stopping(now)
            return Decision(Mode.STOP, f"fault: {fault}" if fault else _who(hits, Mode.STOP))
        if demanded == Mode.SLOW or limit < 1.0:
            self.last_limited = now
        since = now - self.last_stop_hit
        if since < s.stop_release_s or since <= 0.0:  # never released within the instant
            self._stopping(now)
            return Decision(
                Mode.STOP, f"holding STOP: clear {since:.2f} s of {s.stop_release_s:g} s"
            )
        if limit < s.min_speed:
            self._stopping(now)
            return Decision(Mode.STOP, f"speed limit {limit:.0%} below {s.min_speed:.0%}")
        if now < self._stopped_at:
            return Decision(Mode.STOP, "finishing the STOP before moving again")
        rising = now - self._limit_rose_at < s.settle_s
        if self._level == 0.0 and limit < 1.0 and rising:
            return Decision(Mode.STOP, f"waiting for the limit to settle (now {limit:.0%})")
        arm = self.bound(now)
        if arm > limit + 1e-9:
            self._stopping(now)
            return Decision(
                Mode.STOP, f"the arm may still be at {arm:.0%}, above the limit {limit:.0%}"
            )
        self._moving_at(limit, now)
        held = now - self.last_limited < s.limit_hold_s or now <= self.last_limited
        limited = demanded == Mode.SLOW or held or limit < 1
        if not limited:
            return Decision(Mode.NORMAL, "no person near the critical band")
        mode = Mode.SLOW if demanded == Mode.SLOW or s.limited_mode == "slow" else Mode.NORMAL
        return Decision(mode, f"speed limited to {limit:.0%} ({_who(hits, None)})", limit)


def _who(hits: list[ZoneHit], level: Mode | None) -> str:
    at = [h for h in hits if level is None or h.level == level]
    if not at:
        return "held limit"
    zones = sorted({h.zone for h in at})
    return f"{len(at)} box{'es' * (len(at) != 1)} in {', '.join(zones)}"


@hookimpl
def register_policies(register: Register[Policy]) -> None:
    register("graded", GradedPolicy, GradedPolicySettings)
