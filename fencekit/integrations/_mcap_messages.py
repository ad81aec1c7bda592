"""What a run's MCAP recording puts on its channels, apart from the images themselves.

The JSON channels' schemas (titled, so a file names its channels' types), and the
ImageAnnotations drawn over each camera's image: the zones, the boxes in the colour of the
strictest zone each is in, and the mode banner, in the live view's colours. foxglove-sdk is
imported inside each builder, so importing this module needs no extra.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fencekit.results import FrameResult

PREFIX = "/fencekit"
ZONE_ALPHA = 0.28
"""How opaque a zone's fill is (the live view's tint)."""

# JSON schemas of the JSON channels: titled, so the file names them (fencekit.FrameEvent ...).
SCHEMAS: dict[str, dict[str, Any]] = {
    "events": {
        "title": "fencekit.FrameEvent",
        "type": "object",
        "description": "the frame's event, as fencekit's JSON-lines events file has it",
    },
    "d_star": {
        "title": "fencekit.MoveDuration",
        "type": "object",
        "properties": {
            "frame": {"type": "integer"},
            "t": {"type": "number"},
            "mode": {"type": "string"},
            "d": {
                "type": ["number", "null"],
                "description": "d* of the last move; null after STOP",
            },
        },
    },
    "commands": {
        "title": "fencekit.Command",
        "type": "object",
        "description": "a command sent to the robot (on the frames that sent one)",
    },
    "faults": {
        "title": "fencekit.Faults",
        "type": "object",
        "properties": {
            "frame": {"type": "integer"},
            "t": {"type": "number"},
            "faults": {"type": "array", "items": {"type": "string"}},
        },
    },
    "timings": {
        "title": "fencekit.StageTimings",
        "type": "object",
        "properties": {
            "frame": {"type": "integer"},
            "t": {"type": "number"},
            "ms": {"type": "object", "additionalProperties": {"type": "number"}},
        },
    },
}


def _rgba(mode: Any, alpha: float = 1.0) -> Any:
    from foxglove.messages import Color

    from fencekit.views.overlay import COLOURS

    b, g, r = COLOURS[mode]
    return Color(r=r / 255, g=g / 255, b=b / 255, a=alpha)


def _zone(zone: Any, stamp: Any) -> tuple[Any, Any]:
    from foxglove.messages import Point2, PointsAnnotation, PointsAnnotationType, TextAnnotation

    points = [Point2(x=float(x), y=float(y)) for x, y in zone.polygon]
    outline = PointsAnnotation(
        timestamp=stamp,
        type=PointsAnnotationType.LineLoop,
        points=points,
        outline_color=_rgba(zone.level),
        fill_color=_rgba(zone.level, ZONE_ALPHA),
        thickness=2.0,
    )
    x = float(min(p[0] for p in zone.polygon)) + 6
    y = float(min(p[1] for p in zone.polygon)) + 20
    name = TextAnnotation(
        timestamp=stamp,
        position=Point2(x=x, y=y),
        text=f"{zone.name} ({zone.level})",
        font_size=14.0,
        text_color=_rgba(zone.level),
        background_color=_rgba(zone.level, 0.0),
    )
    return outline, name


def _people(result: FrameResult, camera: str, stamp: Any) -> tuple[list[Any], list[Any]]:
    """Each of the camera's boxes in the colour of the strictest zone it is in, labelled with
    its class, score and track id."""
    from foxglove.messages import Point2, PointsAnnotation, PointsAnnotationType, TextAnnotation

    from fencekit.types import Mode

    levels: dict[int, Mode] = {}
    for hit in result.hits:
        key = id(hit.detection)
        levels[key] = max(levels.get(key, Mode.NORMAL), hit.level)
    boxes, labels = [], []
    for k, d in enumerate(result.detections):
        if result.camera_of and k < len(result.camera_of) and result.camera_of[k] != camera:
            continue
        level = levels.get(id(d), Mode.NORMAL)
        corners = [(d.x1, d.y1), (d.x2, d.y1), (d.x2, d.y2), (d.x1, d.y2)]
        boxes.append(
            PointsAnnotation(
                timestamp=stamp,
                type=PointsAnnotationType.LineLoop,
                points=[Point2(x=float(x), y=float(y)) for x, y in corners],
                outline_color=_rgba(level),
                thickness=3.0,
            )
        )
        text = f"{d.label} {d.score:.2f}"
        if d.track_id is not None:
            text += f" #{d.track_id}"
        if d.origin != "seen":
            text += f" ({d.origin})"
        labels.append(
            TextAnnotation(
                timestamp=stamp,
                position=Point2(x=float(d.x1), y=max(float(d.y1) - 4, 14.0)),
                text=text,
                font_size=14.0,
                text_color=_white(),
                background_color=_rgba(level),
            )
        )
    return boxes, labels


def _banner(result: FrameResult, d: float | None, stamp: Any, pixels: Any) -> list[Any]:
    """The mode banner and its reason, and a line with d* and the first faults."""
    from foxglove.messages import Color, Point2, TextAnnotation

    from fencekit.types import Mode

    mode = result.decision.mode
    height = int(pixels.shape[0]) if getattr(pixels, "ndim", 0) == 3 else 720
    size = max(12.0, height / 24)
    ink = Color(r=0, g=0, b=0, a=1) if mode == Mode.SLOW else _white()
    facts = f"d* {d:.2f} s" if d is not None else "d* -"
    facts += f"   frame {result.frame.index}   t {result.now:.2f} s"
    lines = [
        TextAnnotation(
            timestamp=stamp,
            position=Point2(x=8.0, y=8.0 + size),
            text=f"{mode.name}  {result.decision.reason}",
            font_size=size,
            text_color=ink,
            background_color=_rgba(mode),
        ),
        TextAnnotation(
            timestamp=stamp,
            position=Point2(x=8.0, y=16.0 + 2 * size),
            text=facts + "".join(f"\nFAULT {f}" for f in result.faults[:3]),
            font_size=size * 0.6,
            text_color=_white(),
            background_color=Color(r=0, g=0, b=0, a=0.6),
        ),
    ]
    return lines


def _white() -> Any:
    from foxglove.messages import Color

    return Color(r=1, g=1, b=1, a=1)
