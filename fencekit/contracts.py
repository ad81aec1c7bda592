"""What a plugin may hand back to the core, checked completely before anything uses it.

A detector, zoner, policy or robot backend is code fencekit did not write. Each
value it returns is checked here field by field (type, finiteness, range); any
violation raises ContractViolation, which the pipeline turns into a fault naming
the plugin. Values are shown with `show`, which never renders more than a few
dozen characters, whatever the plugin returned.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import reprlib
from collections.abc import Sequence

import numpy as np

from fencekit.errors import StageFault
from fencekit.types import ORIGINS, Decision, Detection, Mode, Policy, RobotState, ZoneHit

MAX_DETECTIONS = 10_000
MAX_TEXT = 4_096
"""Longest label, zone name, reason or robot fault accepted (they go into every log)."""


class ContractViolation(StageFault):
    """A plugin returned a value outside its contract; the pipeline treats it as a fault."""


class _Shower(reprlib.Repr):
    """reprlib that also bounds dataclasses, arrays and huge ints."""

    def repr1(self, x: object, level: int) -> str:
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            if level <= 0:
                return f"{type(x).__name__}(...)"
            fields = dataclasses.fields(x)
            parts = [
                f"{f.name}={self.repr1(getattr(x, f.name, None), level - 1)}"
                for f in fields[: self.maxlist + 4]
            ]
            return f"{type(x).__name__}({', '.join(parts)})"
        if isinstance(x, np.ndarray):
            return f"ndarray(shape={x.shape}, dtype={x.dtype})"
        return super().repr1(x, level)

    def repr_int(self, x: int, level: int) -> str:
        if x.bit_length() > 128:
            return f"<int of {x.bit_length()} bits>"
        return super().repr_int(x, level)


def show(value: object, limit: int = 80) -> str:
    """A repr of `value` of at most `limit` characters, safe for any value."""
    shower = _Shower()
    shower.maxlevel, shower.maxlist, shower.maxtuple, shower.maxdict = 3, 4, 4, 4
    shower.maxstring = shower.maxother = shower.maxlong = max(limit, 8)
    try:
        text = shower.repr(value)
    except Exception as exc:
        text = f"<{type(value).__name__}: repr raised {type(exc).__name__}>"
    return text if len(text) <= limit else text[: max(limit - 3, 0)] + "..."


def what(exc: BaseException) -> str:
    """`Type: message` of an exception, the message cut to a few hundred characters."""
    try:
        text = str(exc)
    except Exception:
        text = show(exc.args)
    return f"{type(exc).__name__}: {text if len(text) <= 200 else text[:197] + '...'}"


def _violation(what: str, value: object) -> ContractViolation:
    return ContractViolation(f"{what}: {show(value)}")


def _number(value: object, what: str) -> float:
    """`value` as a finite float; bools, strings and None are not numbers here."""
    if type(value) is float and math.isfinite(value):  # the common case, without the ABC check
        return value
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise _violation(f"{what} is not a number", value)
    try:
        number = float(value)
    except (OverflowError, ValueError, TypeError):
        raise _violation(f"{what} is not a finite number", value) from None
    if not math.isfinite(number):
        raise _violation(f"{what} is not finite", value)
    return number


def _integer(value: object, what: str) -> int:
    if type(value) is int and abs(value) <= 2**63:  # the common case, without the ABC check
        return value
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral):
        raise _violation(f"{what} is not an integer", value)
    if abs(int(value)) > 2**63:
        raise _violation(f"{what} is out of range", value)
    return int(value)


def _text(value: object, what: str) -> str:
    if not isinstance(value, str):
        raise _violation(f"{what} is not a str", value)
    if len(value) > MAX_TEXT:
        raise ContractViolation(f"{what} is {len(value)} characters long (at most {MAX_TEXT})")
    return value


def _list(value: object, what: str, limit: int = MAX_DETECTIONS) -> list[object]:
    if not isinstance(value, list):
        raise ContractViolation(f"{what} is {type(value).__name__}, not a list: {show(value)}")
    if len(value) > limit:
        raise ContractViolation(f"{what} has {len(value)} items (at most {limit})")
    return value


def check_detections(value: object, width: int, height: int) -> list[Detection]:
    """A detector's answer: a list of Detection with finite, ordered boxes in the frame."""
    items = _list(value, "detections")
    for i, item in enumerate(items):
        d = _check_box(item, f"detection {i}")
        if d.origin != "seen":
            raise _violation(f"detection {i} origin is not 'seen'", d)
        if not (d.x1 <= width and d.x2 >= 0 and d.y1 <= height and d.y2 >= 0):
            raise _violation(f"detection {i} box lies outside the {width}x{height} frame", d)
    return value  # type: ignore[return-value]


def _check_box(d: object, what: str) -> Detection:
    """Every field of one Detection."""
    if not isinstance(d, Detection):
        raise _violation(f"{what} is {type(d).__name__}, not a Detection", d)
    x1, y1, x2, y2 = (_number(getattr(d, k), f"{what} {k}") for k in _BOX)
    score = _number(d.score, f"{what} score")
    _integer(d.class_id, f"{what} class_id")
    _text(d.label, f"{what} label")
    if d.track_id is not None:
        _integer(d.track_id, f"{what} track_id")
    if not isinstance(d.origin, str) or d.origin not in ORIGINS:
        raise _violation(f"{what} origin is not one of {', '.join(ORIGINS)}", d.origin)
    if not 0.0 <= score <= 1.0:
        raise _violation(f"{what} score outside [0, 1]", d)
    if not (x1 <= x2 and y1 <= y2):
        raise _violation(f"{what} box has x1 > x2 or y1 > y2", d)
    return d


def check_tracks(value: object, detections: Sequence[Detection]) -> list[Detection]:
    """A tracker's answer: every given detection, unmoved, then held or predicted extras."""
    items = _list(value, "tracks", limit=MAX_DETECTIONS * 4)
    boxes = [_check_box(d, f"track box {i}") for i, d in enumerate(items)]
    seen = [d for d in boxes if d.origin == "seen"]
    if len(seen) != len(detections):
        raise ContractViolation(
            f"tracks hold {len(seen)} seen boxes for {len(detections)} detections "
            "(a tracker may add boxes, never drop one the detector saw)"
        )
    for i, (mine, given) in enumerate(zip(seen, detections, strict=True)):
        if _identity(mine) != _identity(given):
            raise _violation(f"seen box {i} differs from detection {i}", mine)
    return value  # type: ignore[return-value]


def _identity(d: Detection) -> tuple[object, ...]:
    return (d.x1, d.y1, d.x2, d.y2, d.score, d.class_id, d.label)


def _speed(value: object, what: str) -> float:
    speed = _number(value, what)
    if not 0.0 < speed <= 1.0:
        raise _violation(f"{what} outside (0, 1]", value)
    return speed


_BOX = ("x1", "y1", "x2", "y2")


def check_zone_hits(value: object, detections: Sequence[Detection]) -> list[ZoneHit]:
    """A zoner's answer: ZoneHits with a Mode level, each about one of `detections`."""
    given = {id(d) for d in detections}
    items = _list(value, "zone hits", limit=MAX_DETECTIONS * 16)
    for i, h in enumerate(items):
        if not isinstance(h, ZoneHit):
            raise _violation(f"zone hit {i} is {type(h).__name__}, not a ZoneHit", h)
        if not isinstance(h.level, Mode):
            raise _violation(f"zone hit {i} level is not a Mode", h.level)
        _text(h.zone, f"zone hit {i} zone")
        _speed(h.speed, f"zone hit {i} speed")
        if id(h.detection) not in given:
            raise _violation(f"zone hit {i} is about a detection it was not given", h.detection)
    return value  # type: ignore[return-value]


def check_decision(value: object) -> Decision:
    """A policy's answer: a Decision with a Mode and a str reason."""
    if not isinstance(value, Decision):
        raise _violation(f"{type(value).__name__}, not a Decision", value)
    if not isinstance(value.mode, Mode):
        raise _violation("a decision whose mode is not a Mode", value.mode)
    _text(value.reason, "decision reason")
    _speed(value.speed, "decision speed")
    return value


def check_robot_state(value: object) -> RobotState:
    """A robot backend's poll: a RobotState with finite numbers and plain extras."""
    if not isinstance(value, RobotState):
        raise _violation(f"{type(value).__name__}, not a RobotState", value)
    _number(value.t, "robot state t")
    for name in ("q", "qd"):
        joints = getattr(value, name)
        if not isinstance(joints, tuple | list) or len(joints) > 64:
            raise _violation(f"robot state {name} is not a short tuple", joints)
        for v in joints:
            _number(v, f"robot state {name}")
    for name in ("moving", "awaiting_move"):
        if not isinstance(getattr(value, name), bool):
            raise _violation(f"robot state {name} is not a bool", getattr(value, name))
    if _integer(value.legs_completed, "robot state legs_completed") < 0:
        raise _violation("robot state legs_completed is negative", value.legs_completed)
    _text(value.target, "robot state target")
    if value.fault is not None:
        _text(value.fault, "robot state fault")
    _check_extra(value.extra)
    return value


def _check_extra(extra: object) -> None:
    if not isinstance(extra, dict) or len(extra) > 64:
        raise _violation("robot state extra is not a small dict", extra)
    for key, v in extra.items():
        _text(key, "robot state extra key")
        if isinstance(v, str):
            _text(v, f"robot state extra {show(key, 40)}")
        elif v is not None and not isinstance(v, bool | numbers.Real):
            raise _violation(f"robot state extra {show(key, 40)} is not a plain scalar", v)


@dataclasses.dataclass(frozen=True, slots=True)
class LayoutZone:
    """One zone of a zoner's `layout()`: its name, the mode it demands, its polygon."""

    name: str
    level: Mode
    polygon: np.ndarray
    """(n, 2) float pixels, n >= 3, all finite."""


def check_layout(value: object) -> list[LayoutZone]:
    """A zoner's `layout()`: `{name: {"level": "normal" | "slow" | "stop", "polygon":
    [[x, y], ...]}}` with 3 or more finite points per zone (the format in `Zoner`)."""
    if not isinstance(value, dict):
        raise _violation(f"layout is a {type(value).__name__}, not a mapping of zones", value)
    zones = []
    for name, entry in value.items():
        if not isinstance(entry, dict):
            raise _violation(f"zone {show(name)}: expected {{level, polygon}}, got", entry)
        level = entry.get("level")
        if not isinstance(level, str) or level.upper() not in Mode.__members__:
            raise _violation(f"zone {show(name)}: level must be normal, slow or stop", level)
        try:
            points = np.asarray(entry.get("polygon"), dtype=float)
        except (TypeError, ValueError, OverflowError):
            points = np.zeros((0,))
        if points.ndim != 2 or points.shape[0] < 3 or points.shape[1] != 2:
            raise _violation(f"zone {show(name)}: polygon must be 3 or more [x, y] points", entry)
        if not np.isfinite(points).all():
            raise _violation(f"zone {show(name)}: polygon has a point that is not finite", entry)
        zones.append(LayoutZone(str(name), Mode[level.upper()], points))
    return zones


FLOOR_MARGIN_PX = 1.0
"""How far inside a zone's polygon a person's anchor points must lie for the core to demand
that zone's level (a point on an edge is left to the zoner's own rule)."""


def check_decision_floor(decision: Decision, hits: Sequence[ZoneHit]) -> Decision:
    """The core's floor under every policy: a decision is never below what this frame's zone
    hits demand: no lower mode than the strictest hit's level and, when it moves, no faster
    than the slowest hit's speed. A policy owns its holds (it may stay stricter for longer);
    it may never be more lenient than the hits in front of it."""
    if not hits:
        return decision
    strictest = max(hits, key=lambda h: h.level)
    if decision.mode < strictest.level:
        raise ContractViolation(
            f"{decision.mode} while {show(strictest.zone, 60)} demands {strictest.level} "
            "this frame (a decision below the zone hits' floor)"
        )
    if decision.mode != Mode.STOP:
        slowest = min(hits, key=lambda h: h.speed)
        if decision.speed > slowest.speed + 1e-9:
            raise ContractViolation(
                f"speed {decision.speed:.4g} while {show(slowest.zone, 60)} allows at most "
                f"{slowest.speed:.4g} this frame (a decision above the zone hits' speed floor)"
            )
    return decision


def check_hits_cover_layout(
    hits: Sequence[ZoneHit],
    detections: Sequence[Detection],
    zones: Sequence[LayoutZone],
    width: int,
    height: int,
) -> None:
    """A zoner's hits agree with its own layout: a person whose box centre and foot point
    both lie inside a zone (by FLOOR_MARGIN_PX, both inside the frame) has a hit there at that
    zone's level or stricter. Every anchor rule (overlap, centre, foot point) puts such a
    person in that zone, so a zoner that leaves one out would lower the floor."""
    if not detections or not zones:
        return
    levels: dict[int, Mode] = {}
    for h in hits:
        levels[id(h.detection)] = max(levels.get(id(h.detection), Mode.NORMAL), h.level)
    strict = [z for z in zones if z.level > Mode.NORMAL]
    m = FLOOR_MARGIN_PX
    for i, d in enumerate(detections):
        cx, cy = (d.x1 + d.x2) / 2, (d.y1 + d.y2) / 2
        if not (m <= cx <= width - m and m <= cy and d.y2 <= height - m):
            continue  # an anchor outside the frame: each rule pins it differently
        anchors = [(cx, cy), (cx, d.y2)]
        for zone in strict:
            if zone.level > levels.get(id(d), Mode.NORMAL) and _inside_by(anchors, zone.polygon, m):
                raise ContractViolation(
                    f"detection {i} lies inside zone {show(zone.name, 60)} ({zone.level}) "
                    f"but its hits demand {levels.get(id(d), Mode.NORMAL)} "
                    "(hits that disagree with the zoner's own layout)"
                )


def _inside_by(points: list[tuple[float, float]], polygon: np.ndarray, margin: float) -> bool:
    """Whether every point lies inside the polygon (even-odd rule), `margin` from its edges.
    Plain floats: a zone has a handful of corners, and this runs every frame."""
    corners = polygon.tolist()
    for x, y in points:
        inside = False
        nearest2 = math.inf
        x0, y0 = corners[-1]
        for x1, y1 in corners:
            if (y0 > y) != (y1 > y) and x < (x1 - x0) * (y - y0) / (y1 - y0) + x0:
                inside = not inside
            ex, ey = x1 - x0, y1 - y0
            length2 = ex * ex + ey * ey
            t = (
                0.0
                if length2 == 0
                else min(max(((x - x0) * ex + (y - y0) * ey) / length2, 0.0), 1.0)
            )
            dx, dy = x0 + t * ex - x, y0 + t * ey - y
            nearest2 = min(nearest2, dx * dx + dy * dy)
            x0, y0 = x1, y1
        if not inside or nearest2 < margin * margin:
            return False
    return True


def checked_decision(
    policy: Policy, hits: list[ZoneHit], now: float, cause: str | None
) -> Decision:
    """The policy's answer, checked: well-formed, not below the zone hits' floor, and STOP
    while a fault is the cause."""
    decision = check_decision_floor(check_decision(policy.decide(hits, now, cause)), hits)
    if cause is not None and decision.mode != Mode.STOP:
        raise ContractViolation(f"{decision.mode} during a fault")
    return decision
