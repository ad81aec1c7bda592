"""One zone covering the whole frame: the paper's immediate-stop baseline."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from fencekit.plugin import Detection, Mode, PluginSettings, Register, ZoneHit, Zoner, hookimpl


class WholeFrameSettings(PluginSettings):
    level: Literal["slow", "stop"] = Field("stop", description="the mode any person demands")


class WholeFrameZoner:
    """Any person anywhere in the frame demands one mode (STOP by default)."""

    def __init__(self, settings: WholeFrameSettings):
        self.level = Mode[settings.level.upper()]

    def layout(self, width: int, height: int) -> dict[str, object]:
        w, h = float(width), float(height)
        polygon = [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]
        return {"frame": {"level": str(self.level), "polygon": polygon}}

    def zones(self, detections: list[Detection], width: int, height: int) -> list[ZoneHit]:
        return [ZoneHit(det, "frame", self.level) for det in detections]


@hookimpl
def register_zoners(register: Register[Zoner]) -> None:
    register("whole-frame", WholeFrameZoner, WholeFrameSettings)
