"""The paper's policy: the most restrictive zone wins, with holds before de-escalating."""

from __future__ import annotations

import math
from collections import deque

from pydantic import Field

from fencekit.plugin import Decision, Mode, PluginSettings, Policy, Register, ZoneHit, hookimpl


class PaperPolicySettings(PluginSettings):
    t_buffer_s: float = Field(
        3.0,
        ge=0,
        allow_inf_nan=False,
        description="NORMAL only after no person for this long (paper text 3 s; its code 2 s)",
    )
    stop_release_s: float = Field(
        1.0,
        ge=0,
        allow_inf_nan=False,
        description="leave STOP only after the critical zone is clear this long (0 = the paper)",
    )


class PaperPolicy:
    """Critical => STOP, attention => SLOW, NORMAL after T_buffer; escalation is immediate.

    A fault counts as a critical hit: the arm stops at once and the holds apply
    before it moves again. A zone's speed limit (speed and separation) applies at once
    and is held for T_buffer too: the decision carries the lowest one of that window.
    """

    def __init__(self, settings: PaperPolicySettings):
        self.settings = settings
        self.last_stop = -math.inf
        self.last_slow = -math.inf
        self._limits: deque[tuple[float, float]] = deque()
        """(time, speed) of the speed limits within the last T_buffer, rising speeds."""

    def _speed(self, hits: list[ZoneHit], now: float) -> float:
        while self._limits and now - self._limits[0][0] >= self.settings.t_buffer_s:
            self._limits.popleft()
        lowest = min((h.speed for h in hits), default=1.0)
        if lowest < 1.0:
            while self._limits and self._limits[-1][1] >= lowest:
                self._limits.pop()
            self._limits.append((now, lowest))
        return self._limits[0][1] if self._limits else 1.0

    def decide(self, hits: list[ZoneHit], now: float, fault: str | None) -> Decision:
        if not math.isfinite(now):
            raise ValueError(f"paper policy: time must be finite, got {now!r}")
        demanded = max((h.level for h in hits), default=Mode.NORMAL)
        speed = self._speed(hits, now)
        if fault is not None:
            demanded = Mode.STOP
        if demanded >= Mode.SLOW:
            self.last_slow = now
        if demanded == Mode.STOP:
            self.last_stop = now
            return Decision(Mode.STOP, f"fault: {fault}" if fault else _who(hits, Mode.STOP))
        since_stop = now - self.last_stop
        if since_stop < self.settings.stop_release_s:
            return Decision(
                Mode.STOP,
                f"holding STOP: critical clear {since_stop:.2f} s of "
                f"{self.settings.stop_release_s:g} s",
            )
        if demanded == Mode.SLOW:
            return Decision(Mode.SLOW, _who(hits, Mode.SLOW), speed)
        since_seen = now - self.last_slow
        if since_seen < self.settings.t_buffer_s:
            return Decision(
                Mode.SLOW,
                f"holding SLOW: no person for {since_seen:.2f} s of {self.settings.t_buffer_s:g} s",
                speed,
            )
        if speed < 1.0:
            return Decision(Mode.NORMAL, f"speed limited to {speed:.0%} (separation)", speed)
        return Decision(Mode.NORMAL, "no person in any zone")


def _who(hits: list[ZoneHit], level: Mode) -> str:
    at_level = [h for h in hits if h.level == level]
    zones = sorted({h.zone for h in at_level})
    best = max(h.detection.score for h in at_level)
    people = len({_person(h) for h in at_level})
    noun = "person" if people == 1 else f"{people} people"
    return f"{noun} in {', '.join(zones)} (best score {best:.2f})"


def _person(hit: ZoneHit) -> object:
    """A tracked person is one person, however many of its boxes (seen, predicted) hit."""
    d = hit.detection
    return ("track", d.track_id) if d.track_id is not None else id(d)


@hookimpl
def register_policies(register: Register[Policy]) -> None:
    register("paper", PaperPolicy, PaperPolicySettings)
