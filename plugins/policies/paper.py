"""The paper's policy: the most restrictive zone wins, with holds before de-escalating."""

from __future__ import annotations

import math

from pydantic import Field

from fencekit import hookimpl
from fencekit.registry import PluginSettings
from fencekit.types import Decision, Mode, Policy, Register, ZoneHit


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
    before it moves again.
    """

    def __init__(self, settings: PaperPolicySettings):
        self.settings = settings
        self.last_stop = -math.inf
        self.last_slow = -math.inf

    def decide(self, hits: list[ZoneHit], now: float, fault: str | None) -> Decision:
        if not math.isfinite(now):
            raise ValueError(f"paper policy: time must be finite, got {now!r}")
        demanded = max((h.level for h in hits), default=Mode.NORMAL)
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
            return Decision(Mode.SLOW, _who(hits, Mode.SLOW))
        since_seen = now - self.last_slow
        if since_seen < self.settings.t_buffer_s:
            return Decision(
                Mode.SLOW,
                f"holding SLOW: no person for {since_seen:.2f} s of {self.settings.t_buffer_s:g} s",
            )
        return Decision(Mode.NORMAL, "no person in any zone")


def _who(hits: list[ZoneHit], level: Mode) -> str:
    at_level = [h for h in hits if h.level == level]
    zones = sorted({h.zone for h in at_level})
    best = max(h.detection.score for h in at_level)
    people = len({id(h.detection) for h in at_level})
    noun = "person" if people == 1 else f"{people} people"
    return f"{noun} in {', '.join(zones)} (best score {best:.2f})"


@hookimpl
def register_policies(register: Register[Policy]) -> None:
    register("paper", PaperPolicy, PaperPolicySettings)
