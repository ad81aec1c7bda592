"""Hypothesis strategies for what crosses fencekit's stage boundaries.

Sizes are (width, height), as `Zoner.zones` takes them; pixels are HxWx3 uint8 BGR, as a
`Source` delivers them. The extremes (1x1, one pixel high, 4K) are drawn often on purpose:
they are where plugins break.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from hypothesis import strategies as st

from fencekit.types import Command, Detection, Frame, Mode, ZoneHit

EXTREME_SIZES: tuple[tuple[int, int], ...] = (
    (1, 1),
    (2, 1),
    (1, 2),
    (3840, 1),
    (1, 2160),
    (3840, 2160),
)
"""(width, height) every check tries: a pixel, a line, a column, 4K UHD."""

COMMON_SIZES: tuple[tuple[int, int], ...] = ((640, 480), (1280, 720), (1920, 1080), (480, 270))

BOX_KINDS = ("inside", "edge", "crossing", "degenerate")
"""inside the frame; touching or lying on its border; partly outside it; zero width or height."""

PATTERNS = ("black", "white", "gray", "noise", "gradient", "blobs")

ODD_TEXT = "az AZ09-_.:é\u00a0\n\t\x00\u202e\U0001f6a8"
"""Letters, spaces, a NUL, a right-to-left override, an emoji: what odd names are made of
(an explicit alphabet also spares hypothesis building its Unicode tables, seconds per run)."""


def frame_sizes(max_side: int = 3840) -> st.SearchStrategy[tuple[int, int]]:
    """(width, height): the extremes, common camera sizes, and anything up to `max_side`."""
    fixed = [s for s in (*EXTREME_SIZES, *COMMON_SIZES) if max(s) <= max_side]
    side = st.integers(1, max_side)
    return st.one_of(st.sampled_from(fixed), st.tuples(side, side))


def pattern_pixels(width: int, height: int, pattern: str, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shape = (height, width, 3)
    if pattern == "black":
        return np.zeros(shape, np.uint8)
    if pattern == "white":
        return np.full(shape, 255, np.uint8)
    if pattern == "gray":
        return np.full(shape, int(rng.integers(0, 256)), np.uint8)
    if pattern == "noise":
        return rng.integers(0, 256, shape, dtype=np.uint8)
    if pattern == "gradient":
        row = np.linspace(0, 255, width, dtype=np.float32)
        return np.broadcast_to(row[None, :, None], shape).astype(np.uint8)
    pixels = np.full(shape, 114, np.uint8)  # blobs: a few person-sized dark rectangles
    for _ in range(int(rng.integers(1, 4))):
        x1, x2 = sorted(rng.integers(0, width + 1, 2))
        y1, y2 = sorted(rng.integers(0, height + 1, 2))
        pixels[y1:y2, x1:x2] = rng.integers(0, 80, 3, dtype=np.uint8)
    return pixels


@st.composite
def frames(
    draw: st.DrawFn,
    sizes: st.SearchStrategy[tuple[int, int]] | None = None,
    truth: bool = False,
) -> Frame:
    """A Frame of any size and content; with `truth`, ground-truth people inside it.

    Content is built from a drawn pattern and seed (blank, noise, gradient, dark blobs),
    so a 4K frame costs milliseconds, not megabytes of drawn bytes.
    """
    width, height = draw(sizes if sizes is not None else frame_sizes())
    pattern = draw(st.sampled_from(PATTERNS))
    pixels = pattern_pixels(width, height, pattern, draw(st.integers(0, 2**32 - 1)))
    people = None
    if truth:
        people = tuple(draw(st.lists(detections(width, height, kinds=("inside",)), max_size=4)))
    index = draw(st.integers(0, 10**6))
    t_capture = draw(st.floats(0, 1e6, allow_nan=False))
    return Frame(pixels, index, t_capture, people)


def _coordinate(draw: st.DrawFn, limit: int) -> float:
    return draw(st.one_of(st.just(0.0), st.just(float(limit)), st.floats(0, limit)))


@st.composite
def detections(
    draw: st.DrawFn,
    width: int,
    height: int,
    kinds: Sequence[str] = BOX_KINDS,
    scores: st.SearchStrategy[float] | None = None,
) -> Detection:
    """A box for a `width` x `height` frame, of one of `kinds` (see BOX_KINDS).

    Every box intersects the frame (the detector contract), finite and ordered.
    """
    kind = draw(st.sampled_from(list(kinds)))
    w, h = float(width), float(height)
    if kind == "crossing":  # one or more sides beyond the frame, still overlapping it
        x1 = draw(st.floats(-w, w))
        x2 = draw(st.floats(max(x1, 0.0), 2 * w))
        y1 = draw(st.floats(-h, h))
        y2 = draw(st.floats(max(y1, 0.0), 2 * h))
    else:
        x1, x2 = sorted((_coordinate(draw, width), _coordinate(draw, width)))
        y1, y2 = sorted((_coordinate(draw, height), _coordinate(draw, height)))
        if kind == "edge":  # pin one side (or the whole box) to the border
            side = draw(st.sampled_from(["left", "right", "top", "bottom", "all"]))
            if side in ("left", "all"):
                x1 = 0.0
            if side in ("right", "all"):
                x2 = w
            if side in ("top", "all"):
                y1 = 0.0
            if side in ("bottom", "all"):
                y2 = h
        elif kind == "degenerate":  # a line or a point
            if draw(st.booleans()):
                x2 = x1
            if draw(st.booleans()):
                y2 = y1
    score = draw(scores if scores is not None else st.sampled_from([0.0, 1.0]) | st.floats(0, 1))
    class_id = draw(st.sampled_from([0, 0, 0, 1, 79]))
    return Detection(x1, y1, x2, y2, score, class_id, "person" if class_id == 0 else "other")


def detection_lists(
    width: int, height: int, max_size: int = 6, kinds: Sequence[str] = BOX_KINDS
) -> st.SearchStrategy[list[Detection]]:
    """Several boxes for one frame, each a distinct object (hits refer to them by identity)."""
    return st.lists(detections(width, height, kinds), max_size=max_size)


def modes() -> st.SearchStrategy[Mode]:
    return st.sampled_from(list(Mode))


def zone_names() -> st.SearchStrategy[str]:
    """Usual names, and now and then any text (empty included)."""
    usual = st.sampled_from(["critical", "attention-left", "attention-right", "aisle", ""])
    return st.one_of(usual, usual, usual, st.text(ODD_TEXT, max_size=12))


PEOPLE = (
    Detection(0.0, 0.0, 0.0, 0.0, 0.0),
    Detection(100.0, 50.0, 260.0, 700.0, 0.91),
    Detection(600.0, 0.0, 1280.0, 720.0, 1.0),
    Detection(315.5, 200.0, 330.25, 460.0, 0.66, 1, "other"),
)
"""A few boxes in a 1280x720 frame: policies see boxes only through their hits."""


@st.composite
def zone_hits(
    draw: st.DrawFn,
    levels: st.SearchStrategy[Mode] | None = None,
    people: st.SearchStrategy[Detection] | None = None,
) -> ZoneHit:
    """A hit of some person in some zone, demanding some mode."""
    det = draw(people if people is not None else st.sampled_from(PEOPLE))
    return ZoneHit(det, draw(zone_names()), draw(levels if levels is not None else modes()))


@st.composite
def zone_layouts(draw: st.DrawFn, max_zones: int = 4) -> list[dict[str, object]]:
    """Named polygon zones in normalised image coordinates, each demanding a level.

    `[{"name": "cell", "level": "stop", "points": [[x, y], ...]}, ...]`: the shape polygon
    zoners take. Rectangles, triangles and arbitrary (possibly self-crossing) outlines.
    """
    count = draw(st.integers(1, max_zones))
    names = draw(st.lists(st.sampled_from("abcdefgh"), min_size=count, max_size=count, unique=True))
    unit = st.floats(0, 1)
    zones: list[dict[str, object]] = []
    for name in names:
        shape = draw(st.sampled_from(["rectangle", "triangle", "outline"]))
        if shape == "rectangle":
            x1, x2 = sorted((draw(unit), draw(unit)))
            y1, y2 = sorted((draw(unit), draw(unit)))
            points = [[x1, y1], [x2, y1], [x2, y2], [x1, y2]]
        else:
            n = 3 if shape == "triangle" else draw(st.integers(4, 8))
            points = [[draw(unit), draw(unit)] for _ in range(n)]
        level = draw(st.sampled_from(["normal", "slow", "stop"]))
        zones.append({"name": f"zone-{name}", "level": level, "points": points})
    return zones


def mode_sequences(max_size: int = 40) -> st.SearchStrategy[list[tuple[float, Mode]]]:
    """(now, demanded mode) pairs with `now` never going backwards (repeats allowed)."""
    return timelines(max_size=max_size, faults=False).map(
        lambda steps: [(s.now, s.demanded) for s in steps]
    )


@dataclass(frozen=True)
class Instant:
    """One call of `Policy.decide`: the hits at `now` and the fault, if any."""

    now: float
    hits: list[ZoneHit]
    fault: str | None

    @property
    def demanded(self) -> Mode:
        """What the rules demand at once: the most restrictive hit, STOP on a fault."""
        if self.fault is not None:
            return Mode.STOP
        return max((h.level for h in self.hits), default=Mode.NORMAL)


FAULTS = ("camera lost", "detector raised StageFault: boom", "watchdog: no frame for 0.2 s")


def timelines(
    max_size: int = 30,
    faults: bool = True,
    gaps: Sequence[float] = (),
    start: float | None = None,
) -> st.SearchStrategy[list[Instant]]:
    """Zone-hit sequences over time: what a policy sees frame after frame.

    Time never goes backwards; gaps of 0 (the same instant twice), tiny, frame-sized and long
    gaps are drawn, plus each of `gaps` exactly (a check passes its holds here to hit their
    edges). `start` defaults to 0, a typical monotonic clock, or a large one.
    """
    gap = st.one_of(
        st.just(0.0),
        st.floats(0, 1e-3),
        st.floats(0, 0.5),
        st.floats(0, 5.0),
        st.sampled_from([*gaps, 1 / 30]),
    )
    fault = (
        st.one_of(
            st.none(),
            st.none(),
            st.sampled_from(FAULTS),
            st.text(ODD_TEXT, min_size=1, max_size=30),
        )
        if faults
        else st.none()
    )
    step = st.tuples(gap, st.lists(zone_hits(), max_size=3), fault)
    origin = st.just(start) if start is not None else st.sampled_from([0.0, 12345.678, 1e9])

    def build(drawn: tuple[float, list[tuple[float, list[ZoneHit], str | None]]]) -> list[Instant]:
        now, steps = drawn
        out = []
        for dt, hits, cause in steps:
            now += dt
            out.append(Instant(now, hits, cause))
        return out

    return st.tuples(origin, st.lists(step, min_size=1, max_size=max_size)).map(build)


@dataclass(frozen=True)
class RobotStep:
    """One command for a robot backend, then `gap` seconds of polling."""

    mode: Mode
    duration: float | None
    gap: float

    def command(self, seq: int, now: float) -> Command:
        return Command(self.mode, self.duration, "conformance check", seq, now, seq)


def command_scripts(
    durations: tuple[float, float] = (4.0, 11.0),
    max_size: int = 6,
    max_gap: float = 1.0,
) -> st.SearchStrategy[list[RobotStep]]:
    """Move (NORMAL/SLOW with d in `durations`) and STOP commands with gaps between them."""
    lo, hi = durations
    d = st.sampled_from([lo, hi]) | st.floats(lo, hi)
    gap = st.sampled_from([0.0, max_gap]) | st.floats(0, max_gap)
    move = st.builds(RobotStep, st.sampled_from([Mode.NORMAL, Mode.SLOW]), d, gap)
    stop = st.builds(RobotStep, st.just(Mode.STOP), st.none(), gap)
    return st.lists(move | stop, min_size=1, max_size=max_size)


def finite_or_not() -> st.SearchStrategy[float]:
    """The odd `now` values a defensive policy must survive."""
    return st.sampled_from([math.nan, math.inf, -math.inf])


@dataclass(frozen=True)
class TrackStep:
    """One call of `Tracker.track`: `dt` seconds after the previous frame, these boxes."""

    dt: float
    detections: tuple[Detection, ...]
    latency_s: float
    what: str
    """how the boxes came about: "first", "moved", "missed" (some dropped), "new", "none"."""


@st.composite
def track_scripts(
    draw: st.DrawFn,
    width: int,
    height: int,
    gaps: Sequence[float] = (),
    max_size: int = 25,
    max_people: int = 4,
) -> list[TrackStep]:
    """Frame after frame of boxes, as a tracker sees them: people moving a little (any speed
    up to a jump), people missed for a frame or more, new people, nobody, time steps of 0,
    a frame, long ones and each of `gaps` exactly (a check passes a max age here). Every box
    keeps the detector contract (finite, ordered, intersecting the frame)."""
    w, h = float(width), float(height)
    gap = st.one_of(
        st.just(0.0),
        st.just(1 / 30),
        st.floats(0, 0.2),
        st.floats(0, 3.0),
        st.sampled_from([*gaps, 1 / 30]),
    )
    latency = st.sampled_from([0.0, 0.03, 0.25]) | st.floats(0, 1.0)
    people = list(draw(detection_lists(width, height, max_size=max_people)))
    steps = [TrackStep(0.0, tuple(people), draw(latency), "first")]
    for _ in range(draw(st.integers(0, max_size - 1))):
        what = draw(st.sampled_from(["moved", "moved", "moved", "missed", "new", "none"]))
        if what == "new":
            people = list(draw(detection_lists(width, height, max_size=max_people)))
            shown = people
        elif what == "none":
            shown = []
        else:
            step_px = draw(st.sampled_from([0.0, 1.0, 20.0]) | st.floats(-0.5, 0.5))
            people = [
                _moved(d, step_px * w, draw(st.floats(-1, 1)) * step_px * h, w, h) for d in people
            ]
            shown = people
            if what == "missed" and people:
                keep = draw(st.lists(st.booleans(), min_size=len(people), max_size=len(people)))
                shown = [d for d, k in zip(people, keep, strict=True) if k]
        steps.append(TrackStep(draw(gap), tuple(shown), draw(latency), what))
    return steps


def _moved(d: Detection, dx: float, dy: float, w: float, h: float) -> Detection:
    """`d` shifted by (dx, dy), then pulled back so it still intersects the w x h frame."""
    dx = min(max(dx, -d.x2), w - d.x1)
    dy = min(max(dy, -d.y2), h - d.y1)
    return Detection(d.x1 + dx, d.y1 + dy, d.x2 + dx, d.y2 + dy, d.score, d.class_id, d.label)
