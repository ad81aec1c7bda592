"""The paper's three vertical zones: attention | critical | attention."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from fencekit.plugin import Detection, Mode, PluginSettings, Register, ZoneHit, Zoner, hookimpl

Rule = Literal["overlap", "center", "bottom-center"]


class VerticalThreeSettings(PluginSettings):
    critical_left: float = Field(
        0.25, ge=0, le=1, description="left edge of critical, fraction of W"
    )
    critical_right: float = Field(
        0.75, ge=0, le=1, description="right edge of critical, fraction of W"
    )
    rule: Rule = Field(
        "overlap",
        description="overlap: any horizontal overlap with the critical band (conservative); "
        "center: the box centre (the paper's code); bottom-center: the foot point (Frigate)",
    )

    @model_validator(mode="after")
    def _ordered(self) -> VerticalThreeSettings:
        if self.critical_left >= self.critical_right:
            raise ValueError("critical_left must be < critical_right")
        return self


class VerticalThreeZoner:
    """Three vertical bands: a person in the middle means STOP, at the sides SLOW."""

    def __init__(self, settings: VerticalThreeSettings):
        self.settings = settings

    def band(self, width: int) -> tuple[float, float]:
        return self.settings.critical_left * width, self.settings.critical_right * width

    def layout(self, width: int, height: int) -> dict[str, object]:
        left, right = self.band(width)
        h = float(height)
        bands = (
            ("attention-left", "slow", 0.0, left),
            ("critical", "stop", left, right),
            ("attention-right", "slow", right, float(width)),
        )
        return {
            name: {"level": level, "polygon": [[x0, 0.0], [x1, 0.0], [x1, h], [x0, h]]}
            for name, level, x0, x1 in bands
        }

    def zones(self, detections: list[Detection], width: int, height: int) -> list[ZoneHit]:
        left, right = self.band(width)
        hits: list[ZoneHit] = []
        for det in detections:
            hits.extend(ZoneHit(det, z, lvl) for z, lvl in self._place(det, left, right))
        return hits

    def _place(self, det: Detection, left: float, right: float) -> list[tuple[str, Mode]]:
        if self.settings.rule == "overlap":
            lo, hi = det.x1, det.x2
        else:  # the centre and the foot point share x for vertical bands
            lo = hi = (det.x1 + det.x2) / 2
        placed = []
        if lo < left:
            placed.append(("attention-left", Mode.SLOW))
        if hi >= left and lo <= right:
            placed.append(("critical", Mode.STOP))
        if hi > right:
            placed.append(("attention-right", Mode.SLOW))
        return placed


@hookimpl
def register_zoners(register: Register[Zoner]) -> None:
    register("vertical-three", VerticalThreeZoner, VerticalThreeSettings)
