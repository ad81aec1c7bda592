"""The overlay every output draws: zones, people, the mode banner and the numbers.

One renderer for the video file, the web stream and the screenshot, so they always agree.
Zones come from the zoner's own `layout()` (the format in `fencekit.types.Zoner`), so a
third-party zoner's zones are drawn without any change here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from fencekit.contracts import ContractViolation, check_layout
from fencekit.types import Mode

COLOURS: dict[Mode, tuple[int, int, int]] = {
    Mode.NORMAL: (80, 175, 76),  # BGR: green
    Mode.SLOW: (0, 165, 255),  # amber
    Mode.STOP: (54, 67, 244),  # red
}
ZONE_ALPHA = 0.28
BLANK_SIZE = (360, 640)
"""The canvas drawn when a frame has no usable pixels (the banner still says why)."""
FONT = cv2.FONT_HERSHEY_SIMPLEX
BANNER_PX = 48
"""Banner height on a 1280x720 frame; everything scales with the frame."""


@dataclass(frozen=True)
class Zone:
    name: str
    level: Mode
    polygon: np.ndarray
    """int32 points, shape (N, 1, 2), as cv2.fillPoly takes them."""


@dataclass(frozen=True)
class Person:
    box: tuple[float, float, float, float]
    score: float
    level: Mode
    """The most restrictive zone the box is in (NORMAL: in none)."""
    label: str = "person"


@dataclass(frozen=True)
class Scene:
    """Everything one annotated image shows."""

    pixels: np.ndarray
    zones: ZoneLayer | None
    people: list[Person]
    mode: Mode
    reason: str
    facts: list[str] = field(default_factory=list)
    """Short `name value` texts for the bottom line: d*, inference, fps, frame age."""
    faults: list[str] = field(default_factory=list)


def parse_layout(layout: object) -> list[Zone]:
    """The zones of a `layout()` answer, least severe first (so the strictest is on top).

    Raises ValueError naming the first entry that is not `{name: {level, polygon}}`.
    """
    try:
        zones = check_layout(layout)
    except ContractViolation as exc:
        raise ValueError(str(exc)) from None
    return sorted(
        (Zone(z.name, z.level, _contour(z.polygon)) for z in zones), key=lambda z: z.level
    )


def _contour(points: np.ndarray) -> np.ndarray:
    """A polygon as OpenCV draws it: int32 pixels, clipped far outside any frame."""
    return np.clip(np.round(points), -(2**20), 2**20).astype(np.int32).reshape(-1, 1, 2)


class ZoneLayer:
    """The zones drawn once for one frame size: a tint to blend, outlines and names to stamp.

    Why: zones do not move, so each frame costs three whole-image operations (a blend and
    two masked copies, all in OpenCV without the GIL) instead of filling and outlining
    every polygon again.
    """

    def __init__(self, zones: list[Zone], width: int, height: int):
        scale = _scale(width, height)
        self.size = (height, width)
        self.tint = np.zeros((height, width, 3), np.uint8)
        covered = np.zeros((height, width), np.uint8)
        for zone in zones:  # least severe first: the strictest ends on top
            colour = tuple(round(c * ZONE_ALPHA) for c in COLOURS[zone.level])
            cv2.fillPoly(self.tint, [zone.polygon], colour)
            cv2.fillPoly(covered, [zone.polygon], 255)
        self.outside = cv2.bitwise_not(covered) if covered.min() == 0 else None
        """Where no zone is: the frame shows through untouched."""
        self.ink = np.zeros_like(self.tint)
        for zone in zones:
            thick = max(1, round(2 * scale))
            cv2.polylines(self.ink, [zone.polygon], True, COLOURS[zone.level], thick, cv2.LINE_AA)
        for zone in zones:
            x, y = zone.polygon[:, 0, 0].min(), zone.polygon[:, 0, 1].min()
            x = int(min(max(x, 0), width - 1)) + round(6 * scale)
            y = int(min(max(y, BANNER_PX * scale), height - 1)) + round(30 * scale)
            name = f"{zone.name} ({zone.level})"
            _label(self.ink, name, (x, y), 0.6 * scale, COLOURS[zone.level])
        self.ink_mask = cv2.cvtColor(self.ink, cv2.COLOR_BGR2GRAY)
        self.ink_mask[self.ink_mask > 0] = 255

    def apply(self, frame: np.ndarray) -> np.ndarray:
        """A new image: the frame with the zones on it."""
        image = cv2.addWeighted(frame, 1 - ZONE_ALPHA, self.tint, 1.0, 0)
        if self.outside is not None:
            cv2.copyTo(frame, self.outside, image)
        cv2.copyTo(self.ink, self.ink_mask, image)
        return image


def render(scene: Scene) -> np.ndarray:
    """A new BGR image: the frame (never modified) with the overlay drawn on it."""
    px = scene.pixels
    usable = px.ndim == 3 and px.shape[0] > 0 and px.shape[1] > 0 and px.shape[2] == 3
    layer = scene.zones if usable and scene.zones is not None else None
    if layer is not None and layer.size == px.shape[:2]:
        image = layer.apply(px)
    else:
        image = px.copy() if usable else np.zeros((*BLANK_SIZE, 3), np.uint8)
    scale = _scale(image.shape[1], image.shape[0])
    for person in scene.people:
        _person(image, person, scale)
    _banner(image, scene.mode, scene.reason, scale)
    _footer(image, scene.facts, scene.faults, scale)
    return image


def _scale(width: int, height: int) -> float:
    """Text and line sizes relative to a 1280x720 frame."""
    return max(0.35, min(width, height * 16 / 9) / 1280)


def _person(image: np.ndarray, person: Person, scale: float) -> None:
    colour = COLOURS[person.level]
    x1, y1, x2, y2 = (round(v) for v in person.box)
    cv2.rectangle(image, (x1, y1), (x2, y2), colour, max(2, round(3 * scale)), cv2.LINE_AA)
    _label(image, f"{person.label} {person.score:.2f}", (x1, y1), 0.65 * scale, colour, fill=True)


def _banner(image: np.ndarray, mode: Mode, reason: str, scale: float) -> None:
    height = round(BANNER_PX * scale)
    cv2.rectangle(image, (0, 0), (image.shape[1], height), COLOURS[mode], -1)
    ink = (0, 0, 0) if mode == Mode.SLOW else (255, 255, 255)
    origin = (round(12 * scale), round(34 * scale))
    _text(image, f"{mode.name}  {_ascii(reason)}", origin, 0.9 * scale, ink)


def _footer(image: np.ndarray, facts: list[str], faults: list[str], scale: float) -> None:
    line = round(26 * scale)
    lines = [(f"FAULT {_ascii(f)}", (110, 110, 255)) for f in faults[:3]]
    lines.append(("   ".join(_ascii(f) for f in facts), (255, 255, 255)))
    top = image.shape[0] - line * len(lines) - round(8 * scale)
    cv2.rectangle(image, (0, top), (image.shape[1], image.shape[0]), (0, 0, 0), -1)
    for k, (text, colour) in enumerate(lines):
        _text(image, text, (round(12 * scale), top + line * (k + 1)), 0.6 * scale, colour)


def _label(
    image: np.ndarray,
    text: str,
    anchor: tuple[int, int],
    size: float,
    colour: tuple[int, int, int],
    fill: bool = False,
) -> None:
    """Text on a solid box whose bottom-left is `anchor` (kept inside the image)."""
    thick = max(1, round(2 * size))
    (tw, th), base = cv2.getTextSize(text, FONT, size, thick)
    x, y = anchor[0], max(anchor[1], th + base + 4)
    background = colour if fill else (20, 20, 20)  # not black: black is "no ink"
    cv2.rectangle(image, (x, y - th - base - 4), (x + tw + 6, y), background, -1)
    _text(image, text, (x + 3, y - base - 2), size, (255, 255, 255) if fill else colour)


def _text(
    image: np.ndarray, text: str, origin: tuple[int, int], size: float, colour: tuple[int, int, int]
) -> None:
    cv2.putText(image, text, origin, FONT, size, colour, max(1, round(2 * size)), cv2.LINE_AA)


def _ascii(text: str, limit: int = 160) -> str:
    """What cv2's Hershey fonts can draw: ASCII, one line, bounded."""
    flat = " ".join(text.split()).encode("ascii", "replace").decode()
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."
