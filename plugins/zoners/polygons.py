"""Named polygon zones, each demanding a mode; see docs/ZONES.md.

The geometry is float64 numpy, vectorised over the people in a frame: cv2.pointPolygonTest
rounds to float32 and takes one point per call, and OpenCV's overlap test is for convex
polygons only. The boundary belongs to the zone (fail safe): a point on an edge is inside, a
box that touches an edge overlaps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from fencekit.errors import FencekitError
from fencekit.plugin import Detection, Mode, PluginSettings, Register, ZoneHit, Zoner, hookimpl

MAX_ZONES = 64
MAX_POINTS = 256
MAX_TOTAL_POINTS = 4096
"""Caps so that a hostile config cannot make every frame slow: every edge is tested for every
person on every frame (docs/ZONES.md has the time at the caps)."""
MAX_INERTIA = 300
"""Frames; also bounds the tracks remembered (those inside a zone in the last N frames)."""
MAX_SIDE = 16384
TOUCH_PX = 1e-6
"""A point this close to an edge is on it (float rounding): on the boundary means inside."""

Units = Literal["relative", "pixels"]
Anchor = Literal["overlap", "center", "bottom-center"]
Coordinate = Annotated[float, Field(strict=True, allow_inf_nan=False)]
ZoneName = Annotated[
    str, StringConstraints(min_length=1, max_length=64, pattern=r"^[^\x00-\x1f]+$")
]


class PolygonZone(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    level: Literal["normal", "slow", "stop"] = Field(description="the mode a person in it demands")
    polygon: list[tuple[Coordinate, Coordinate]] = Field(
        min_length=3,
        max_length=MAX_POINTS,
        description="[[x, y], ...] in `units`, not closed (the last point joins the first)",
    )
    inertia: int = Field(
        0,
        ge=0,
        le=MAX_INERTIA,
        strict=True,
        description="frames a tracked person still counts as inside after leaving (needs tracker:)",
    )

    @field_validator("polygon")
    @classmethod
    def _simple(cls, polygon: list[tuple[float, float]]) -> list[tuple[float, float]]:
        problem = polygon_problem(np.asarray(polygon, dtype=np.float64))
        if problem:
            raise PydanticCustomError("value_error", problem)
        return polygon


class FrameSize(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    width: int = Field(ge=1, le=MAX_SIDE, strict=True)
    height: int = Field(ge=1, le=MAX_SIDE, strict=True)


class PolygonsSettings(PluginSettings):
    zones: dict[ZoneName, PolygonZone] = Field(
        min_length=1, max_length=MAX_ZONES, description="{name: {level, polygon, inertia}}"
    )
    units: Units = Field(
        "relative",
        description="relative: fractions of W and H in [0, 1]; pixels: of the frame in `frame`",
    )
    frame: FrameSize | None = Field(
        None, description="{width, height} the pixel zones are drawn on (units: pixels only)"
    )
    anchor: Anchor = Field(
        "overlap",
        description="overlap: any part of the box (conservative); center: the box centre; "
        "bottom-center: the foot point (a floor zone)",
    )

    @model_validator(mode="after")
    def _in_frame(self) -> PolygonsSettings:
        """Every point inside the frame; errors carry their zone's path, not just `zoner`."""
        errors: list[tuple[tuple[str, ...], str]] = []
        frame = self.frame
        if self.units == "pixels" and frame is None:
            errors.append((("frame",), "required with units: pixels ({width, height})"))
        elif self.units == "relative" and frame is not None:
            errors.append((("frame",), "only with units: pixels (relative zones fit any frame)"))
        elif frame is not None:
            w, h, where = (
                float(frame.width),
                float(frame.height),
                f"the {frame.width}x{frame.height} frame",
            )
        else:
            w, h, where = 1.0, 1.0, "[0, 1] (relative: fractions of W and H)"
        total = sum(len(zone.polygon) for zone in self.zones.values())
        if total > MAX_TOTAL_POINTS:
            errors.append(
                (
                    ("zones",),
                    f"{total} points in all, at most {MAX_TOTAL_POINTS} (each costs time "
                    "on every frame)",
                )
            )
        for name, zone in self.zones.items() if not errors else ():
            out = [i for i, (x, y) in enumerate(zone.polygon) if not (0 <= x <= w and 0 <= y <= h)]
            if out:
                more = f" (and {len(out) - 1} more)" if len(out) > 1 else ""
                first = f"point {out[0]} {_pt(zone.polygon[out[0]])}{more}"
                errors.append((("zones", name, "polygon"), f"{first} is outside {where}"))
        if errors:
            raise ValidationError.from_exception_data(
                type(self).__name__,
                [
                    InitErrorDetails(
                        type=PydanticCustomError("value_error", m), loc=loc, input=None
                    )
                    for loc, m in errors
                ],
            )
        return self


def _pt(p: tuple[float, float] | np.ndarray) -> str:
    return f"[{float(p[0]):.6g}, {float(p[1]):.6g}]"


def polygon_problem(poly: np.ndarray) -> str | None:
    """Why `poly` (n x 2) is not a simple polygon with an area, or None.

    Every pair of edges is checked (n <= MAX_POINTS): non-adjacent edges must not meet at
    all, adjacent ones only at their shared point.
    """
    n = len(poly)
    big = float(np.max(np.abs(poly), initial=0.0))
    if big > 2.0**64:  # a power of two is exact: the tests below keep their answers
        poly = np.ldexp(poly, -math.frexp(big)[1])  # and no product overflows
    a, b = poly, np.roll(poly, -1, axis=0)
    for i in range(n):
        if np.array_equal(a[i], b[i]):
            which = "the last point repeats the first (leave it out: the polygon closes itself)"
            return which if i == n - 1 else f"point {i + 1} repeats point {i}"
    d = b - a
    # adjacent edges i and i+1 fold back on each other at point i+1 (a spike of zero width)
    nxt = np.roll(d, -1, axis=0)
    turn = d[:, 0] * nxt[:, 1] - d[:, 1] * nxt[:, 0]
    back = (turn == 0) & ((d * nxt).sum(axis=1) < 0)
    if back.any():
        i = int(np.flatnonzero(back)[0])
        return f"it folds back on itself at point {(i + 1) % n} {_pt(poly[(i + 1) % n])}"
    if n > 3:
        first, second = np.triu_indices(n, k=2)
        keep = ~((first == 0) & (second == n - 1))
        first, second = first[keep], second[keep]
        meet = _segments_meet(a[first], b[first], a[second], b[second])
        if meet.any():
            k = int(np.flatnonzero(meet)[0])
            p, q = int(first[k]), int(second[k])
            return (
                f"it crosses itself: the edge from point {p} to {(p + 1) % n} meets the edge "
                f"from point {q} to {(q + 1) % n}; a zone must be a simple polygon"
            )
    area = 0.5 * abs(float(np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1])))
    if not area > 0:
        return "it has zero area"
    return None


def _segments_meet(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Closed segments p1-p2 and q1-q2 share a point (touching counts), row by row."""

    def orient(o: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.sign(
            (s[:, 0] - o[:, 0]) * (t[:, 1] - o[:, 1]) - (s[:, 1] - o[:, 1]) * (t[:, 0] - o[:, 0])
        )

    def on(o: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """t within the bounding box of o-s (so on the segment, when collinear)."""
        lo, hi = np.minimum(o, s), np.maximum(o, s)
        return ((lo <= t) & (t <= hi)).all(axis=1)

    o1, o2 = orient(p1, p2, q1), orient(p1, p2, q2)
    o3, o4 = orient(q1, q2, p1), orient(q1, q2, p2)
    proper = (o1 * o2 < 0) & (o3 * o4 < 0)
    touch = (
        ((o1 == 0) & on(p1, p2, q1))
        | ((o2 == 0) & on(p1, p2, q2))
        | ((o3 == 0) & on(q1, q2, p1))
        | ((o4 == 0) & on(q1, q2, p2))
    )
    return np.asarray(proper | touch)


CHUNK = 1 << 18
"""People x edges per numpy pass: bounds the memory of a crowd in the largest config."""


@dataclass(frozen=True)
class Atlas:
    """Every zone's edges in pixels, end to end, so one numpy pass tests all zones at once.

    Edge e runs from (ax, ay) by (dx, dy) and belongs to the zone whose run of edges starts at
    `starts[k]`; `bounds` is each zone's (x_min, y_min, x_max, y_max).
    """

    polygons: list[np.ndarray]
    ax: np.ndarray
    ay: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    tol: np.ndarray  # TOUCH_PX times the edge's length: |cross| below it is "on the line"
    lo_x: np.ndarray
    hi_x: np.ndarray
    lo_y: np.ndarray
    hi_y: np.ndarray
    starts: np.ndarray
    bounds: np.ndarray

    @classmethod
    def of(cls, polygons: list[np.ndarray]) -> Atlas:
        a = np.concatenate(polygons)
        b = np.concatenate([np.roll(p, -1, axis=0) for p in polygons])
        d = b - a
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        starts = np.cumsum([0] + [len(p) for p in polygons[:-1]])
        bounds = np.array([[*p.min(axis=0), *p.max(axis=0)] for p in polygons])
        return cls(
            polygons, a[:, 0], a[:, 1], d[:, 0], d[:, 1], TOUCH_PX * np.hypot(d[:, 0], d[:, 1]),
            lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1], starts, bounds,
        )  # fmt: skip

    def _per_zone(self, edges: np.ndarray) -> np.ndarray:
        """(rows x edges) -> (rows x zones): does any edge of the zone say yes."""
        return np.logical_or.reduceat(edges, self.starts, axis=1)

    def contains(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """(points x zones): inside or on the boundary. Even-odd crossings of a ray to +x;
        a point on an edge (within TOUCH_PX) is inside whatever the crossings say."""
        x, y = px[:, None], py[:, None]
        cross = self.dx * (y - self.ay) - self.dy * (x - self.ax)
        t = TOUCH_PX
        near = (
            (self.lo_x - t <= x)
            & (x <= self.hi_x + t)
            & (self.lo_y - t <= y)
            & (y <= self.hi_y + t)
        )
        on_edge = self._per_zone((np.abs(cross) <= self.tol) & near)
        straddle = (self.ay > y) != (self.ay + self.dy > y)
        left = (cross > 0) == (self.dy > 0)  # the edge is right of the point
        crossings = np.add.reduceat(straddle & left & (cross != 0), self.starts, axis=1)
        return np.asarray(on_edge | (crossings % 2 == 1))

    def overlaps(self, boxes: np.ndarray) -> np.ndarray:
        """(boxes x zones): the closed box (maybe zero-area) shares a point with the polygon.

        True when an edge touches the box (separating axes: the box's two, the edge's
        normal) or, with no edge near it, when the box lies inside (one corner decides).
        """
        t = TOUCH_PX
        x1, y1, x2, y2 = (boxes[:, i : i + 1] for i in range(4))
        near = (
            (self.lo_x <= x2 + t)
            & (self.hi_x >= x1 - t)
            & (self.lo_y <= y2 + t)
            & (self.hi_y >= y1 - t)
        )
        above = np.ones(near.shape, dtype=bool)
        below = np.ones(near.shape, dtype=bool)
        for cx, cy in ((x1, y1), (x2, y1), (x2, y2), (x1, y2)):
            c = self.dx * (cy - self.ay) - self.dy * (cx - self.ax)
            above &= c > self.tol
            below &= c < -self.tol
        touch = self._per_zone(near & ~above & ~below)
        return np.asarray(touch | self.contains(boxes[:, 0], boxes[:, 1]))


class PolygonsZoner:
    """Named polygon zones (relative or pixels); inertia holds a tracked person in a zone."""

    def __init__(self, settings: PolygonsSettings):
        self.settings = settings
        zones = settings.zones
        self.names = list(zones)
        self.levels = [Mode[z.level.upper()] for z in zones.values()]
        self.inertia = [z.inertia for z in zones.values()]
        self.held = [k for k, n in enumerate(self.inertia) if n > 0]
        self.polygons = [np.asarray(z.polygon, dtype=np.float64) for z in zones.values()]
        self._atlases: dict[tuple[int, int], Atlas] = {}
        self.calls = 0  # zones() calls so far, one a frame: inertia counts them
        self.inside_at: dict[tuple[object, int], int] = {}  # (track, zone) -> last frame inside

    def atlas(self, width: int, height: int) -> Atlas:
        """The zones in pixels for this frame size; pixel zones are never rescaled."""
        atlas = self._atlases.get((width, height))
        if atlas is None:
            frame = self.settings.frame
            if self.settings.units == "pixels":
                assert frame is not None  # the settings model requires it
                if (width, height) != (frame.width, frame.height):
                    raise FencekitError(
                        f"the zones are in pixels of a {frame.width}x{frame.height} frame "
                        f"(zoner.frame) but this frame is {width}x{height}; pixel zones are "
                        "never rescaled: fix zoner.frame or use units: relative"
                    )
                scale = np.array([1.0, 1.0])
            else:
                scale = np.array([float(width), float(height)])
            atlas = Atlas.of([p * scale for p in self.polygons])
            if len(self._atlases) >= 8:  # layout() asks from a view thread: never re-read
                self._atlases.clear()
            self._atlases[width, height] = atlas
        return atlas

    def layout(self, width: int, height: int) -> dict[str, object]:
        atlas = self.atlas(width, height)
        return {
            name: {"level": str(level), "polygon": points.tolist()}
            for name, level, points in zip(self.names, self.levels, atlas.polygons, strict=True)
        }

    def inside(self, boxes: np.ndarray, width: int, height: int) -> np.ndarray:
        """(people x zones): who is in which zone this frame, by the anchor rule."""
        atlas = self.atlas(width, height)
        found = np.zeros((len(boxes), len(self.names)), dtype=bool)
        anchor = self.settings.anchor
        # what lies past the frame is pinned to its edge: a box wholly outside (a tracker's
        # prediction) or feet below the image still land in a zone along the border
        w, h = float(width), float(height)
        if anchor == "overlap":
            boxes = np.clip(boxes, 0.0, [w, h, w, h])
        else:
            px = np.clip((boxes[:, 0] + boxes[:, 2]) / 2, 0.0, w)
            bottom = boxes[:, 3] if anchor == "bottom-center" else (boxes[:, 1] + boxes[:, 3]) / 2
            boxes = np.stack([px, np.clip(bottom, 0.0, h)] * 2, axis=1)  # a point: x, y, x, y
        t = TOUCH_PX
        b = atlas.bounds
        near = (
            (boxes[:, 0:1] <= b[:, 2] + t)
            & (boxes[:, 2:3] >= b[:, 0] - t)
            & (boxes[:, 1:2] <= b[:, 3] + t)
            & (boxes[:, 3:4] >= b[:, 1] - t)
        )
        rows = np.flatnonzero(near.any(axis=1))  # people near no zone cost nothing more
        step = max(1, CHUNK // len(atlas.ax))
        for i in range(0, len(rows), step):
            r = rows[i : i + step]
            if anchor == "overlap":
                found[r] = atlas.overlaps(boxes[r])
            else:
                found[r] = atlas.contains(boxes[r, 0], boxes[r, 1])
        return found & near

    def zones(self, detections: list[Detection], width: int, height: int) -> list[ZoneHit]:
        self.calls += 1
        now = self.calls
        if self.inside_at:  # forget what inertia can no longer hold: state stays bounded
            self.inside_at = {
                key: at for key, at in self.inside_at.items() if now - at <= self.inertia[key[1]]
            }
        self.atlas(width, height)  # a frame of the wrong size is an error, nobody there or not
        if not detections:
            return []
        boxes = np.array([(d.x1, d.y1, d.x2, d.y2) for d in detections], dtype=np.float64)
        if not np.isfinite(boxes).all():
            raise FencekitError("a box has a coordinate that is not finite")
        found = self.inside(boxes, width, height)
        hits: list[ZoneHit] = []
        entered: list[tuple[object, int]] = []
        for i, det in enumerate(detections):
            row = found[i]
            track = det.track_id
            if track is not None:
                for k in self.held:
                    if row[k]:
                        entered.append((track, k))
                    elif (track, k) in self.inside_at:  # left less than `inertia` frames ago
                        row[k] = True
            hits.extend(ZoneHit(det, self.names[k], self.levels[k]) for k in np.flatnonzero(row))
        for key in entered:  # after every hit: this frame's state never changes this frame
            self.inside_at[key] = now
        return hits


@hookimpl
def register_zoners(register: Register[Zoner]) -> None:
    register("polygons", PolygonsZoner, PolygonsSettings)
