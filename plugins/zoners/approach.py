"""Graded slowing by how soon a person could reach the critical band (time to contact).

Why: the paper's zones are all or nothing, SLOW at half speed anywhere in an attention zone
and STOP in the critical band, so a person standing a step from the band costs half the
arm's speed however near or far they stand, and an arm at full speed cannot stop in the
0.2 s a walking person needs for that step. Here each person's gap to the critical band
(the vertical band of `vertical-three`, boxes overlapping it are in it) is turned into the
fastest speed from which the arm can still be at rest before the person could touch the
band, if a STOP were sent at the next frame:

    gap / v_human >= reaction_time_s + speed x stopping_time_s

`reaction_time_s` is one frame period + the detector's latency + the command delay (the
next frame's STOP is what this frame defers to), `stopping_time_s` the stop from full speed
(a linear deceleration: the stop time scales with the speed). The speed is rounded down to
1 - k x `speed_step` (each drop re-issues the move); below `min_speed` the hit is STOP.

The zoner says what speed is safe, not that the arm already moves at it: an arm slows over
its move's blend, not at once. The `graded` policy keeps a bound on the arm's speed and
STOPs while that bound is above the limit (docs/EXPERIMENT.md, "The productivity
frontier"). A person faster than `v_human_m_s` needs a predicting tracker (its swept box
is judged like any box). NOT a rated speed and separation function (docs/SSM.md).
"""

from __future__ import annotations

import math

from pydantic import Field, model_validator

from fencekit.controller import SPEED_STEP
from fencekit.plugin import Detection, Mode, PluginSettings, Register, ZoneHit, Zoner, hookimpl


class ApproachSettings(PluginSettings):
    critical_left: float = Field(
        0.25, ge=0, le=1, description="left edge of the critical band, fraction of W"
    )
    critical_right: float = Field(
        0.75, ge=0, le=1, description="right edge of the critical band, fraction of W"
    )
    px_per_m: float = Field(
        320.0,
        gt=0,
        le=1e6,
        allow_inf_nan=False,
        description="image scale along the floor near the band, px per metre (for a "
        "perspective view the largest scale over the watched floor: gaps then never come "
        "out longer than they are)",
    )
    v_human_m_s: float = Field(
        2.0,
        gt=0,
        le=20,
        allow_inf_nan=False,
        description="the fastest a person may close the gap, m/s (ISO 13855: 2.0 near the "
        "hazard, 1.6 farther away)",
    )
    reaction_time_s: float = Field(
        0.05,
        ge=0,
        le=10,
        allow_inf_nan=False,
        description="one frame period + detector latency + command delay, s",
    )
    stopping_time_s: float = Field(
        0.2,
        gt=0,
        le=10,
        allow_inf_nan=False,
        description="the arm's stop from full speed (motion.d_normal), s; the sim arm: "
        "cruise speed / stop_decel = 0.196 s",
    )
    min_speed: float = Field(
        0.46,
        gt=0,
        le=1,
        allow_inf_nan=False,
        description="below this fraction of full speed the hit is STOP; keep it >= "
        "d_normal / d_max (5 / 11), the slowest move the duration bound allows",
    )
    speed_step: float = Field(
        0.06,
        ge=0,
        le=0.5,
        allow_inf_nan=False,
        description=f"speeds are rounded down to 1 - k x step (> {SPEED_STEP}, the "
        "controller's re-issue threshold, so each drop re-issues the running move); 0: "
        "unrounded (with motion.d_prev_update per_frame, which re-issues every change)",
    )

    @model_validator(mode="after")
    def _ordered(self) -> ApproachSettings:
        if self.critical_left >= self.critical_right:
            raise ValueError("critical_left must be < critical_right")
        if 0 < self.speed_step <= SPEED_STEP:
            raise ValueError(f"speed_step must be 0 or > {SPEED_STEP}, got {self.speed_step:g}")
        return self


class ApproachZoner:
    """The critical band is STOP; beside it a speed limit that falls with the gap."""

    def __init__(self, settings: ApproachSettings):
        self.settings = s = settings
        if s.speed_step > 0:
            count = math.floor((1 - s.min_speed) / s.speed_step + 1e-9)
            self.levels = [round(1 - k * s.speed_step, 9) for k in range(1, count + 1)]
        else:
            self.levels = [] if s.min_speed >= 1 else [s.min_speed]
        """The speeds a rounded limit can take, falling (unrounded: just the lowest); empty
        when min_speed is 1 (STOP or nothing)."""
        self.full_px = self.gap_px(1.0)
        """From this gap on nothing is limited."""
        self.stop_px = self.gap_px(self.levels[-1]) if self.levels else self.full_px
        """Below this gap: STOP."""
        self.critical_zone = "critical"
        self.stop_zone = f"approach stop < {self.stop_px:.0f} px"
        self.limit_zone = f"approach limit < {self.full_px:.0f} px"

    def gap_px(self, speed: float) -> float:
        """The smallest gap from which an arm at `speed` can stop before contact, px."""
        s = self.settings
        seconds = s.reaction_time_s + speed * s.stopping_time_s
        return seconds * s.v_human_m_s * s.px_per_m

    def speed_for(self, gap_px: float) -> float:
        """The fastest allowed speed fraction at this gap: 1, a level, or 0 (STOP)."""
        if not gap_px > 0:
            return 0.0
        if gap_px >= self.full_px:
            return 1.0
        if self.settings.speed_step == 0 and self.levels:
            st = self.settings
            exact = (
                gap_px / (st.v_human_m_s * st.px_per_m) - st.reaction_time_s
            ) / st.stopping_time_s
            return min(exact, math.nextafter(1.0, 0.0)) if exact >= self.levels[-1] else 0.0
        for level in self.levels:
            if gap_px >= self.gap_px(level):
                return level
        return 0.0

    def band(self, width: int) -> tuple[float, float]:
        return self.settings.critical_left * width, self.settings.critical_right * width

    def zones(self, detections: list[Detection], width: int, height: int) -> list[ZoneHit]:
        left, right = self.band(width)
        hits: list[ZoneHit] = []
        lowest = self.levels[-1] if self.levels else 1.0
        for det in detections:
            if det.x2 >= left and det.x1 <= right:
                hits.append(ZoneHit(det, self.critical_zone, Mode.STOP, lowest))
                continue
            gap = left - det.x2 if det.x2 < left else det.x1 - right
            speed = self.speed_for(gap)
            if speed >= 1.0:
                continue
            if speed < lowest or not self.levels:
                hits.append(ZoneHit(det, self.stop_zone, Mode.STOP, lowest))
            else:
                hits.append(ZoneHit(det, self.limit_zone, Mode.NORMAL, speed))
        return hits

    def layout(self, width: int, height: int) -> dict[str, object]:
        left, right = self.band(width)
        h = float(height)

        def strips(reach: float) -> list[list[float]]:
            """The band widened by `reach` px each side (one polygon, the band inside)."""
            return [
                [left - reach, 0.0],
                [right + reach, 0.0],
                [right + reach, h],
                [left - reach, h],
            ]

        critical = [[left, 0.0], [right, 0.0], [right, h], [left, h]]
        out: dict[str, object] = {}
        if self.levels:
            out[self.limit_zone] = {"level": "normal", "polygon": strips(self.full_px)}
        out[self.stop_zone] = {"level": "stop", "polygon": strips(self.stop_px)}
        out[self.critical_zone] = {"level": "stop", "polygon": critical}
        return out


@hookimpl
def register_zoners(register: Register[Zoner]) -> None:
    register("approach", ApproachZoner, ApproachSettings)
