"""A fencekit zoner plugin: polygon zones in normalised image coordinates.

Install it with `pip install ./examples/fencekit-polygon-zoner`; then

    zoner:
      plugin: polygon
      zones:
        - {name: cell, level: stop, points: [[0.3, 0.2], [0.7, 0.2], [0.7, 1.0], [0.3, 1.0]]}
        - {name: aisle, level: slow, points: [[0, 0], [1, 0], [1, 1], [0, 1]]}
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from fencekit import hookimpl
from fencekit.registry import PluginSettings
from fencekit.types import Detection, Mode, ZoneHit


class PolygonZone(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str
    level: Literal["normal", "slow", "stop"]
    points: list[tuple[float, float]] = Field(min_length=3)


class PolygonSettings(PluginSettings):
    zones: list[PolygonZone] = Field(min_length=1)
    anchor: Literal["bottom-center", "center"] = Field(
        "bottom-center", description="the point of a box that must lie inside a zone"
    )


class PolygonZoner:
    """Zones as polygons (fractions of W and H); a box is in a zone when its anchor is."""

    def __init__(self, settings: PolygonSettings):
        self.settings = settings

    def _polygon(self, zone: PolygonZone, width: int, height: int) -> np.ndarray:
        return np.array([(x * width, y * height) for x, y in zone.points], dtype=np.float32)

    def layout(self, width: int, height: int) -> dict[str, object]:
        """The zones in fencekit's layout format, so its views draw them."""
        return {
            z.name: {"level": z.level, "polygon": self._polygon(z, width, height).tolist()}
            for z in self.settings.zones
        }

    def _anchor(self, det: Detection, width: int, height: int) -> tuple[float, float]:
        """The anchor point, kept inside the frame: a box may reach past an edge (a person
        close to the camera, feet out of view) and must still land where it is seen."""
        x = (det.x1 + det.x2) / 2
        y = det.y2 if self.settings.anchor == "bottom-center" else (det.y1 + det.y2) / 2
        return min(max(x, 0.0), float(width)), min(max(y, 0.0), float(height))

    def zones(self, detections: list[Detection], width: int, height: int) -> list[ZoneHit]:
        hits = []
        for det in detections:
            x, y = self._anchor(det, width, height)
            for zone in self.settings.zones:
                inside = cv2.pointPolygonTest(self._polygon(zone, width, height), (x, y), False)
                if inside >= 0:
                    hits.append(ZoneHit(det, zone.name, Mode[zone.level.upper()]))
        return hits


@hookimpl
def register_zoners(register):
    register("polygon", PolygonZoner, PolygonSettings)
