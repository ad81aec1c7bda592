"""The built-in `polygons` zoner: geometry against independent references, the boundary rule,
inertia, validation messages with their YAML paths, the conformance kit, and a real run.

References: OpenCV (cv2.pointPolygonTest in float32, cv2.fillPoly rasters), never the zoner's
own geometry. Comparisons skip ties (a box or point within a raster cell of the boundary),
where the zoner's answer is fixed by the boundary rule, tested on its own.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
from conftest import shared_path
from fencekit_plugins.zoners.polygons import (
    MAX_POINTS,
    MAX_TOTAL_POINTS,
    MAX_ZONES,
    PolygonsSettings,
    PolygonsZoner,
    polygon_problem,
)
from hypothesis import HealthCheck, assume, event, example, given, settings
from hypothesis import strategies as st
from shared_workdir import workdir_beside_shared

from fencekit.config import ConfigError, parse_config
from fencekit.errors import FencekitError
from fencekit.testing import check_zoner, plugin_factory
from fencekit.types import Detection, Mode
from fencekit.yamlfile import loads

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "polygon-zones.yaml"
W, H = 200, 160  # the frame of the property tests (relative zones, scaled to it)
SQUARE = [[0.25, 0.25], [0.75, 0.25], [0.75, 0.75], [0.25, 0.75]]
U_SHAPE = [[0.2, 0.3], [0.8, 0.3], [0.8, 0.9], [0.6, 0.9], [0.6, 0.5], [0.4, 0.5], [0.4, 0.9]]
U_SHAPE += [[0.2, 0.9]]
COMB = [[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.7, 0.9], [0.7, 0.3], [0.6, 0.3], [0.6, 0.9]]
COMB += [[0.4, 0.9], [0.4, 0.3], [0.3, 0.3], [0.3, 0.9], [0.1, 0.9]]
WHOLE = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def zoner(zones: dict[str, Any], **options: Any) -> PolygonsZoner:
    """Built from its settings model directly (the registry costs ~90 ms a build; the kit and
    the config tests below go through it)."""
    return PolygonsZoner(PolygonsSettings.model_validate({"zones": zones, **options}))


def test_the_registry_builds_it_as_a_config_does():
    built = plugin_factory(
        "zoner", "polygons", {"zones": {"z": {"level": "stop", "polygon": SQUARE}}}
    )()
    assert isinstance(built, PolygonsZoner)


def one_zone(polygon: list[list[float]], **options: Any) -> PolygonsZoner:
    return zoner({"z": {"level": "stop", "polygon": polygon}}, **options)


def box(x1: float, y1: float, x2: float, y2: float, track: int | None = None) -> Detection:
    return Detection(x1, y1, x2, y2, 0.9, track_id=track)


def in_zone(z: PolygonsZoner, det: Detection, w: int = W, h: int = H) -> bool:
    return bool(z.zones([det], w, h))


# ------------------------------------------------------------------------------ strategies
def _ring(draw: st.DrawFn, convex: bool) -> list[list[float]]:
    """Points around a centre at sorted distinct angles: convex on an ellipse, else a star
    (any radius per point: concave dents, spikes); on a 1/512 grid so rasters are exact."""
    n = draw(st.integers(3, 14))
    cx, cy = draw(st.floats(0.3, 0.7)), draw(st.floats(0.3, 0.7))
    reach = min(cx, cy, 1 - cx, 1 - cy)
    rx, ry = draw(st.floats(0.05, reach)), draw(st.floats(0.05, reach))
    angles = sorted(draw(st.lists(st.floats(0, 2 * math.pi), min_size=n, max_size=n)))
    radii = [1.0] * n if convex else draw(st.lists(st.floats(0.15, 1), min_size=n, max_size=n))
    points = [
        [
            round((cx + r * rx * math.cos(a)) * 512) / 512,
            round((cy + r * ry * math.sin(a)) * 512) / 512,
        ]
        for a, r in zip(angles, radii, strict=True)
    ]
    assume(polygon_problem(np.asarray(points)) is None)
    return points


@st.composite
def polygons(draw: st.DrawFn) -> list[list[float]]:
    """Simple polygons in relative units: convex, star-shaped (non-convex) and fixed shapes."""
    kind = draw(st.sampled_from(["convex", "star", "star", "fixed"]))
    if kind == "fixed":
        return draw(st.sampled_from([SQUARE, U_SHAPE, COMB, WHOLE]))
    return _ring(draw, convex=kind == "convex")


@st.composite
def boxes(draw: st.DrawFn) -> Detection:
    """Boxes in pixels of the W x H frame, some past its edges, some of zero width or height."""
    xs = sorted(draw(st.lists(st.floats(-20, W + 20), min_size=2, max_size=2)))
    ys = sorted(draw(st.lists(st.floats(-20, H + 20), min_size=2, max_size=2)))
    if draw(st.booleans()):
        xs = [xs[0], xs[0]] if draw(st.booleans()) else xs
        ys = [ys[0], ys[0]] if draw(st.booleans()) else ys
    return box(xs[0], ys[0], xs[1], ys[1])


# ------------------------------------------------------------------ references (OpenCV)
S = 4  # raster cells per pixel
MARGIN = 2  # cells: the raster's own blur at the boundary, and what counts as a tie


def raster(polygon: list[list[float]]) -> tuple[np.ndarray, np.ndarray]:
    """(surely inside, maybe inside) masks of the polygon, cell (r, c) ~ point (c / S, r / S).

    fillPoly (sub-pixel, shift=4) gives the area; polylines adds every boundary cell so a thin
    spike is never lost; erosion and dilation by MARGIN cells set the ties aside."""
    pts = np.round(np.asarray(polygon) * [W, H] * S * 16).astype(np.int32)
    mask = np.zeros((H * S + 1, W * S + 1), np.uint8)
    cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=4)
    outline = mask.copy()
    cv2.polylines(outline, [pts], True, 1, lineType=cv2.LINE_8, shift=4)
    kernel = np.ones((2 * MARGIN + 1, 2 * MARGIN + 1), np.uint8)
    return cv2.erode(mask, kernel).astype(bool), cv2.dilate(outline, kernel).astype(bool)


def reference_overlap(polygon: list[list[float]], det: Detection) -> bool | None:
    """True / False when the raster is sure, None for a tie. The box is pinned to the frame
    first, as the zoner documents (a box wholly past an edge lies on that edge)."""
    sure, maybe = raster(polygon)
    x1, x2 = min(max(det.x1, 0), W), min(max(det.x2, 0), W)
    y1, y2 = min(max(det.y1, 0), H), min(max(det.y2, 0), H)

    def cells(lo: float, hi: float, size: int, pad: int) -> slice:
        a, b = math.ceil(lo * S) - pad, math.floor(hi * S) + pad
        return slice(max(a, 0), max(min(b, size * S) + 1, 0))

    inner = sure[cells(y1, y2, H, 0), cells(x1, x2, W, 0)]
    if inner.any():
        return True
    outer = maybe[cells(y1, y2, H, MARGIN + 1), cells(x1, x2, W, MARGIN + 1)]
    return False if not outer.any() else None


def cv2_inside(polygon: list[list[float]], x: float, y: float) -> bool | None:
    """cv2.pointPolygonTest's verdict, or None within 1e-3 px of the boundary (a tie)."""
    contour = (np.asarray(polygon) * [W, H]).astype(np.float32).reshape(-1, 1, 2)
    distance = cv2.pointPolygonTest(contour, (float(x), float(y)), True)
    return None if abs(distance) < 1e-3 else distance > 0


# ------------------------------------------------------------------ geometry properties
@FAST
@given(polygons(), boxes())
@example(SQUARE, box(10, 10, 49, 39))  # beside the square (x 50-150, y 40-120), not touching
@example(SQUARE, box(60, 50, 140, 110))  # inside it
@example(U_SHAPE, box(90, 90, 110, 140))  # inside the U's notch: no overlap
@example(COMB, box(85, 60, 115, 150))  # across a tooth gap into two teeth
@example(U_SHAPE, box(100, 120, 100, 120))  # a zero-area box in the notch
def test_overlap_agrees_with_a_raster_away_from_ties(polygon, det):
    expected = reference_overlap(polygon, det)
    assume(expected is not None)
    event(f"overlap: {expected}")
    assert in_zone(one_zone(polygon), det) is expected


@FAST
@given(polygons(), boxes(), st.sampled_from(["bottom-center", "center"]))
@example(U_SHAPE, box(90, 60, 110, 120), "bottom-center")  # feet in the notch, body on the U
def test_anchor_points_agree_with_cv2_point_polygon_test(polygon, det, anchor):
    x = min(max((det.x1 + det.x2) / 2, 0), W)
    y = det.y2 if anchor == "bottom-center" else (det.y1 + det.y2) / 2
    expected = cv2_inside(polygon, x, min(max(y, 0), H))
    assume(expected is not None)
    assert in_zone(one_zone(polygon, anchor=anchor), det) is expected


@FAST
@given(polygons(), st.floats(0, 30), st.floats(0, 30), st.floats(0, 30), st.floats(0, 30))
@example(SQUARE, 0, 0, 0, 0)  # the box is exactly the polygon's bounding box
@example(COMB, 0, 0, 0, 0)
def test_a_box_that_contains_the_polygon_overlaps_it(polygon, left, top, right, bottom):
    p = np.asarray(polygon) * [W, H]
    (x0, y0), (x1, y1) = p.min(axis=0), p.max(axis=0)
    assert in_zone(one_zone(polygon), box(x0 - left, y0 - top, x1 + right, y1 + bottom))


# -------------------------------------------------------------------- the boundary rule
@FAST
@given(polygons(), st.data(), st.floats(0, 1))
@example(SQUARE, None, 0.0)  # a vertex
@example(SQUARE, None, 0.5)  # the middle of an edge
@example(WHOLE, None, 0.0)  # the frame's corner (0, 0): the zone touches the border
@example(WHOLE, None, 1.0)  # the border at 1
def test_a_point_on_the_boundary_is_inside_and_a_box_touching_it_overlaps(polygon, data, t):
    """Fail safe: the edge belongs to the zone, by every anchor, whatever side a box is on."""
    p = np.asarray(polygon, dtype=np.float64) * [W, H]
    i = data.draw(st.integers(0, len(p) - 1)) if data is not None else 0
    a, b = p[i], p[(i + 1) % len(p)]
    x, y = a + t * (b - a)
    point = box(x, y, x, y)  # zero-area: the anchor is the point itself
    for anchor in ("overlap", "center", "bottom-center"):
        assert in_zone(one_zone(polygon, anchor=anchor), point), anchor
    # boxes with a corner on the boundary point, on all four sides of it
    z = one_zone(polygon)
    for dx, dy in ((1, 1), (-1, 1), (1, -1), (-1, -1)):
        corner = box(min(x, x + 9 * dx), min(y, y + 9 * dy), max(x, x + 9 * dx), max(y, y + 9 * dy))
        assert in_zone(z, corner), (dx, dy)


@pytest.mark.parametrize(
    ("det", "inside"),
    [
        (box(10, 10, 50, 40), True),  # its corner (50, 40) is the square's corner
        (box(10, 50, 50, 60), True),  # its right edge lies on the square's left edge
        (box(10, 50, 49.999, 60), False),  # a thousandth of a pixel short
        (box(150, 120, 150, 120), True),  # a zero-area box on the square's corner (150, 120)
        (box(150.001, 120, 150.001, 120), False),
        (box(160, 40, 260, 50), False),  # right of the square, past the frame
    ],
)
def test_touching_the_square_from_outside(det, inside):
    assert in_zone(one_zone(SQUARE), det) is inside  # the square spans x 50-150, y 40-120


def test_a_diagonal_edge_holds_its_points():
    triangle = [[0, 0], [1, 0], [0, 1]]  # hypotenuse from (200, 0) to (0, 160)
    z = one_zone(triangle, anchor="bottom-center")
    assert in_zone(z, box(90, 0, 110, 80))  # (100, 80) is on the hypotenuse
    assert not in_zone(z, box(90, 0, 110, 80.001))


def test_a_zone_on_the_frame_border_holds_boxes_reaching_past_it():
    """A box past the frame (a tracker's prediction; feet below the image) still lands: the
    overlap rule sees the part inside, the anchor rules clamp their point to the frame."""
    for anchor in ("overlap", "center", "bottom-center"):
        z = one_zone([[0, 0.5], [1, 0.5], [1, 1], [0, 1]], anchor=anchor)
        assert in_zone(z, box(-30, 150, -10, 400)), anchor  # left of and below the frame
        assert in_zone(z, box(W, H, W + 50, H + 50)), anchor  # touching the corner (W, H)


# ------------------------------------------------------------------- levels and several zones
@FAST
@given(
    st.lists(
        st.tuples(polygons(), st.sampled_from(["normal", "slow", "stop"])), min_size=1, max_size=5
    ),
    st.lists(boxes(), max_size=6),
    st.sampled_from(["overlap", "center", "bottom-center"]),
)
def test_each_hit_has_its_zones_level_and_matches_the_zone_alone(zones, dets, anchor):
    config = {
        f"zone-{i}": {"level": level, "polygon": poly} for i, (poly, level) in enumerate(zones)
    }
    z = zoner(config, anchor=anchor)
    hits = z.zones(dets, W, H)
    for hit in hits:
        assert hit.level is Mode[config[hit.zone]["level"].upper()]
        assert any(hit.detection is d for d in dets) and hit.speed == 1.0
    for name, zone in config.items():  # several zones are independent: the same as each alone
        alone = one_zone(zone["polygon"], anchor=anchor)
        for det in dets:
            together = any(h.zone == name and h.detection is det for h in hits)
            assert together is in_zone(alone, det)


def test_layout_is_in_pixels_with_each_level():
    z = zoner(
        {"cell": {"level": "stop", "polygon": SQUARE}, "aisle": {"level": "slow", "polygon": WHOLE}}
    )
    assert z.layout(W, H) == {
        "cell": {
            "level": "stop",
            "polygon": [[50.0, 40.0], [150.0, 40.0], [150.0, 120.0], [50.0, 120.0]],
        },
        "aisle": {
            "level": "slow",
            "polygon": [[0.0, 0.0], [200.0, 0.0], [200.0, 160.0], [0.0, 160.0]],
        },
    }
    json.dumps(z.layout(1280, 720), allow_nan=False)


# ---------------------------------------------------------------------------- pixel units
def pixel_zoner(**options: Any) -> PolygonsZoner:
    polygon = [[320, 180], [960, 180], [960, 720], [320, 720]]
    return zoner({"cell": {"level": "stop", "polygon": polygon}}, units="pixels",
                 frame={"width": 1280, "height": 720}, **options)  # fmt: skip


def test_pixel_zones_are_used_as_they_are_and_match_relative_ones():
    pixels = pixel_zoner()
    relative = one_zone([[0.25, 0.25], [0.75, 0.25], [0.75, 1], [0.25, 1]])
    assert pixels.layout(1280, 720)["cell"]["polygon"][0] == [320.0, 180.0]
    rng = np.random.default_rng(7)
    for _ in range(300):
        x, y = np.sort(rng.uniform(-50, 1330, 2)), np.sort(rng.uniform(-50, 770, 2))
        det = box(x[0], y[0], x[1], y[1])
        assert in_zone(pixels, det, 1280, 720) is in_zone(relative, det, 1280, 720)


def test_a_frame_of_another_size_is_an_error_naming_both_never_a_rescale():
    z = pixel_zoner()
    with pytest.raises(FencekitError, match=r"1280x720 frame .* this frame is 640x360"):
        z.zones([box(0, 0, 10, 10)], 640, 360)
    with pytest.raises(FencekitError, match="never rescaled"):
        z.zones([], 1920, 1080)  # even with nobody there: the config is wrong for this camera
    with pytest.raises(FencekitError, match="640x360"):
        z.layout(640, 360)


# --------------------------------------------------------------------------------- inertia
@FAST
@given(
    st.integers(0, 6),
    st.lists(st.sampled_from(["in", "out", "gone"]), min_size=1, max_size=30),
)
@example(3, ["in", "out", "out", "out", "out", "in", "out"])
@example(0, ["in", "out", "in"])
@example(2, ["in", "gone", "out", "out"])
def test_inertia_holds_a_tracked_person_exactly_n_frames_after_leaving(n, path):
    """The model: in the zone at frame t iff inside now, or inside at one of the n frames
    before and seen now. So escalation is never delayed and no hold is longer than n."""
    z = zoner({"cell": {"level": "stop", "polygon": SQUARE, "inertia": n}})
    inside, outside = box(90, 70, 110, 90, track=7), box(0, 0, 10, 10, track=7)
    last_in = None
    for t, where in enumerate(path):
        dets = {"in": [inside], "out": [outside], "gone": []}[where]
        hits = z.zones(dets, W, H)
        if where == "in":
            last_in = t
        expected = where == "in" or (where == "out" and last_in is not None and t - last_in <= n)
        assert bool(hits) is expected, (t, where)
        assert all(h.detection is dets[0] and h.level is Mode.STOP for h in hits)
        assert len(z.inside_at) <= 1


CORNER = [[0, 0], [0.2, 0], [0.2, 0.2], [0, 0.2]]  # x 0-40, y 0-32 in W x H
PLACES = {"cell": box(90, 70, 110, 90), "corner": box(5, 5, 15, 15), "both": box(30, 20, 60, 50)}
PLACES["nowhere"] = box(170, 140, 190, 150)


@FAST
@given(
    st.integers(0, 4),
    st.integers(0, 4),
    st.lists(
        st.lists(st.sampled_from([*PLACES, "gone"]), min_size=3, max_size=3),
        min_size=1,
        max_size=25,
    ),
)
def test_inertia_for_several_people_and_zones_follows_the_model(n_cell, n_corner, frames):
    """Three tracks wander between two zones with their own inertia; every hit is what the
    model says for that track and zone, and nothing the model demands is missing."""
    z = zoner(
        {
            "cell": {"level": "stop", "polygon": SQUARE, "inertia": n_cell},
            "corner": {"level": "slow", "polygon": CORNER, "inertia": n_corner},
        }
    )
    inertia = {"cell": n_cell, "corner": n_corner}
    last_in: dict[tuple[int, str], int] = {}
    for t, places in enumerate(frames):
        dets = []
        for track, place in enumerate(places):
            if place != "gone":
                p = PLACES[place]
                dets.append(box(p.x1, p.y1, p.x2, p.y2, track=track))
        got = {(h.detection.track_id, h.zone) for h in z.zones(dets, W, H)}
        expected = set()
        for det in dets:
            for name in inertia:
                now_in = in_zone(one_zone(SQUARE if name == "cell" else CORNER), det)
                before = last_in.get((det.track_id, name))  # type: ignore[arg-type]
                if now_in or (before is not None and t - before <= inertia[name]):
                    expected.add((det.track_id, name))
        assert got == expected, t
        for track, name in got:
            det = next(d for d in dets if d.track_id == track)
            if in_zone(one_zone(SQUARE if name == "cell" else CORNER), det):
                last_in[track, name] = t  # type: ignore[index]


def test_inertia_needs_a_track_and_is_per_zone():
    z = zoner(
        {
            "cell": {"level": "stop", "polygon": SQUARE, "inertia": 5},
            "aisle": {"level": "slow", "polygon": [[0, 0], [0.2, 0], [0.2, 0.2], [0, 0.2]]},
        }
    )
    # untracked: no inertia, whatever the zone says
    assert z.zones([box(90, 70, 110, 90)], W, H)[0].zone == "cell"
    assert z.zones([box(190, 150, 195, 155)], W, H) == []
    # tracked: held in `cell` (inertia 5), never in `aisle` (inertia 0)
    z.zones([box(10, 10, 20, 20, track=1), box(90, 70, 110, 90, track=2)], W, H)
    moved = [box(190, 150, 195, 155, track=1), box(190, 150, 195, 155, track=2)]
    hits = z.zones(moved, W, H)
    assert [(h.zone, h.detection is moved[1]) for h in hits] == [("cell", True)]


def test_inertia_state_stays_bounded_under_a_flood_of_track_ids():
    n = 4
    z = zoner({"cell": {"level": "stop", "polygon": SQUARE, "inertia": n}})
    for frame in range(500):  # 20 new people inside every frame, never seen again
        z.zones([box(90, 70, 110, 90, track=frame * 20 + k) for k in range(20)], W, H)
        assert len(z.inside_at) <= 20 * (n + 1)
    for _ in range(n + 1):
        z.zones([], W, H)
    assert z.inside_at == {}


# -------------------------------------------------------------------- validation messages
WALK_IN = ROOT / "examples" / "scenarios" / "walk-in.yaml"  # 1280x720, 60 fps, one walker
SOURCE = {"plugin": "scenario", "path": str(WALK_IN)}


def errors(registry, zoner_section: dict[str, Any]) -> list[str]:
    with pytest.raises(ConfigError) as caught:
        parse_config({"source": SOURCE, "zoner": {"plugin": "polygons", **zoner_section}}, registry)
    return caught.value.errors


def critical(polygon: Any, **extra: Any) -> dict[str, Any]:
    return {"zones": {"critical": {"level": "stop", "polygon": polygon, **extra}}}


BOW_TIE = [[0, 0], [1, 1], [1, 0], [0, 1]]
CIRCLE_200 = [
    [0.5 + 0.4 * math.cos(a), 0.5 + 0.4 * math.sin(a)] for a in np.arange(200) * math.pi / 100
]
SIXTEEN_BY_NINE = {"units": "pixels", "frame": {"width": 1280, "height": 720}}
INVALID = {
    "crosses itself": (
        critical(BOW_TIE),
        "zoner.zones.critical.polygon: it crosses itself: the edge from point 0 to 1 meets "
        "the edge from point 2 to 3",
    ),
    "touches itself": (
        critical([[0, 0], [1, 0], [1, 1], [0.5, 0], [0, 1]]),
        "zoner.zones.critical.polygon: it crosses itself",
    ),
    "two points": (
        critical([[0, 0], [1, 1]]),
        "zoner.zones.critical.polygon: list should have at least 3 items",
    ),
    "a line": (
        critical([[0, 0], [0.5, 0.5], [1, 1]]),
        "zoner.zones.critical.polygon: it folds back on itself at point 2",
    ),
    "nan": (
        critical([[0, 0], [float("nan"), 1], [1, 1]]),
        "zoner.zones.critical.polygon.1.0: must be a finite number",
    ),
    "infinite": (
        critical([[0, 0], [1, 0], [1, float("inf")]]),
        "zoner.zones.critical.polygon.2.1: must be a finite number",
    ),
    "a bool": (
        critical([[0, 0], [True, 0], [1, 1]]),
        "zoner.zones.critical.polygon.1.0: input should be a valid number",
    ),
    "three numbers": (
        critical([[0, 0], [1, 0, 0], [1, 1]]),
        "zoner.zones.critical.polygon.1: tuple should have at most 2 items",
    ),
    "repeated point": (
        critical([[0, 0], [1, 0], [1, 0], [1, 1]]),
        "zoner.zones.critical.polygon: point 2 repeats point 1",
    ),
    "closed ring": (
        critical([[0, 0], [1, 0], [1, 1], [0, 0]]),
        "zoner.zones.critical.polygon: the last point repeats the first (leave it out",
    ),
    "past 1": (
        critical([[0, 0], [1.01, 0], [1, 1]]),
        "zoner.zones.critical.polygon: point 1 [1.01, 0] is outside [0, 1] (relative: fractions",
    ),
    "below 0": (
        critical([[-0.1, 0], [1, 0], [1, 2]]),
        "zoner.zones.critical.polygon: point 0 [-0.1, 0] (and 1 more) is outside [0, 1]",
    ),
    "pixels without a frame": (
        {**critical([[0, 0], [100, 0], [100, 100]]), "units": "pixels"},
        "zoner.frame: required with units: pixels",
    ),
    "pixels past the frame": (
        {**critical([[0, 0], [1280, 0], [1280, 721]]), **SIXTEEN_BY_NINE},
        "zoner.zones.critical.polygon: point 2 [1280, 721] is outside the 1280x720 frame",
    ),
    "a frame for relative zones": (
        {**critical(SQUARE), "frame": {"width": 1280, "height": 720}},
        "zoner.frame: only with units: pixels",
    ),
    "a zero frame": (
        {**critical(SQUARE), "units": "pixels", "frame": {"width": 0, "height": 720}},
        "zoner.frame.width: must be >= 1, got 0",
    ),
    "no zones": ({"zones": {}}, "zoner.zones: dictionary should have at least 1 item"),
    "zones missing": ({}, "zoner.zones: required"),
    "zones as a list": (
        {"zones": [{"level": "stop", "polygon": SQUARE}]},
        "zoner.zones: input should be a valid dictionary",
    ),
    "too many zones": (
        {"zones": {f"z{i}": {"level": "stop", "polygon": SQUARE} for i in range(MAX_ZONES + 1)}},
        f"zoner.zones: dictionary should have at most {MAX_ZONES} items",
    ),
    "too many points": (
        critical(
            [
                [0.5 + 0.4 * math.cos(a), 0.5 + 0.4 * math.sin(a)]
                for a in np.linspace(0, 6.2, MAX_POINTS + 1)
            ]
        ),
        f"zoner.zones.critical.polygon: list should have at most {MAX_POINTS} items",
    ),
    "too many points in all": (
        {"zones": {f"z{i}": {"level": "stop", "polygon": CIRCLE_200} for i in range(21)}},
        f"zoner.zones: 4200 points in all, at most {MAX_TOTAL_POINTS}",
    ),
    "a level that is not one": (
        {"zones": {"critical": {"level": "halt", "polygon": SQUARE}}},
        "zoner.zones.critical.level: input should be 'normal', 'slow' or 'stop'",
    ),
    "no level": (
        {"zones": {"critical": {"polygon": SQUARE}}},
        "zoner.zones.critical.level: required",
    ),
    "points, not polygon": (
        {"zones": {"critical": {"level": "stop", "points": SQUARE}}},
        "zoner.zones.critical.points: unknown key",
    ),
    "negative inertia": (
        critical(SQUARE, inertia=-1),
        "zoner.zones.critical.inertia: must be >= 0, got -1",
    ),
    "huge inertia": (
        critical(SQUARE, inertia=10_000),
        "zoner.zones.critical.inertia: must be <= 300, got 10000",
    ),
    "fractional inertia": (
        critical(SQUARE, inertia=1.5),
        "zoner.zones.critical.inertia: input should be a valid integer",
    ),
    "an empty name": ({"zones": {"": {"level": "stop", "polygon": SQUARE}}}, "zoner.zones"),
    "an anchor that is not one": (
        {**critical(SQUARE), "anchor": "feet"},
        "zoner.anchor: input should be 'overlap', 'center' or 'bottom-center'",
    ),
    "units that are not": (
        {**critical(SQUARE), "units": "cm"},
        "zoner.units: input should be 'relative' or 'pixels'",
    ),
}


@pytest.mark.parametrize(("section", "line"), INVALID.values(), ids=INVALID.keys())
def test_every_invalid_config_names_its_path(registry, section, line):
    found = errors(registry, section)
    assert any(e.startswith(line) for e in found), found


def test_every_broken_zone_is_reported_at_once(registry):
    found = errors(
        registry,
        {
            "zones": {
                "left": {"level": "slow", "polygon": BOW_TIE},
                "right": {"level": "stop", "polygon": [[0, 0], [1]]},
                "fine": {"level": "stop", "polygon": SQUARE},
            }
        },
    )
    assert [e.split(":")[0] for e in found] == [
        "zoner.zones.left.polygon",
        "zoner.zones.right.polygon.1.1",
    ]


def test_duplicate_zone_names_are_rejected_by_the_yaml_reader():
    text = (
        "zones:\n"
        "  cell: {level: stop, polygon: [[0, 0], [1, 0], [1, 1]]}\n"
        "  cell: {level: slow, polygon: [[0, 0], [1, 0], [0, 1]]}\n"
    )
    with pytest.raises(ConfigError, match="cell"):
        loads(text)


def zone(name: str, polygon: Any, **extra: Any) -> dict[str, Any]:
    return {"zones": {name: {"level": "stop", "polygon": polygon, **extra}}}


DOCUMENTED = [  # docs/ZONES.md, "What validation says", in its order
    zone("cell", [[0.3, 0.2], [0.7, 0.6], [0.7, 0.2], [0.3, 0.6]]),
    zone("door", [[0, 0], [0.1, 0]]),
    zone("gate", [[0, 0], [0.1, 0], [0.1, 0.1], [0, 0]]),
    zone("aisle", [[0, 0], [1.2, 0], [1, 1], [0, 1]]),
    zone("aisle", [[0, 0], [1, 0], [1, 1], [0, 1], [float("nan"), 3]]),
    {**zone("critical", [[0, 0], [1280, 0], [1280, 721]]), **SIXTEEN_BY_NINE},
    zone("b", [[0, 0], [1, 0], [2, 0]]),
    zone("cell", SQUARE, inertia=1000),
    {**zone("cell", [[0, 0], [100, 0], [100, 100]]), "units": "pixels"},
    {**zone("cell", SQUARE), "frame": {"width": 1280, "height": 720}},
    {"zones": {}},
]


def test_the_messages_in_the_docs_are_what_validation_says(registry):
    text = (ROOT / "docs" / "ZONES.md").read_text()
    block = text.split("## What validation says", 1)[1].split("```")[1]
    documented = [line.removeprefix("error: ") for line in block.splitlines() if line]
    assert len(documented) == len(DOCUMENTED)
    for line, section in zip(documented, DOCUMENTED, strict=True):
        assert line in errors(registry, section), line


def test_a_valid_config_gives_the_defaults():
    s = PolygonsSettings.model_validate(critical(SQUARE))
    assert (s.units, s.anchor, s.frame, s.zones["critical"].inertia) == (
        "relative",
        "overlap",
        None,
        0,
    )


# -------------------------------------------------------------------- the conformance kit
COVERING = {
    "u": {"level": "stop", "polygon": U_SHAPE, "inertia": 3},
    "all": {"level": "slow", "polygon": WHOLE},
}
NESTED = {
    "in": {"level": "stop", "polygon": [[0.4, 0.4], [0.6, 0.4], [0.6, 0.6], [0.4, 0.6]]},
    "mid": {"level": "slow", "polygon": [[0.2, 0.2], [0.8, 0.2], [0.8, 0.8], [0.2, 0.8]]},
}


@pytest.mark.parametrize("anchor", ["overlap", "center", "bottom-center"])
def test_the_conformance_kit(anchor):
    check_zoner(plugin_factory("zoner", "polygons", {"zones": COVERING, "anchor": anchor}))
    free = {"zones": {"comb": {"level": "stop", "polygon": COMB}}, "anchor": anchor}
    check_zoner(plugin_factory("zoner", "polygons", free), covers_frame=False)


@pytest.mark.parametrize("anchor", ["overlap", "center"])
def test_moving_toward_nested_zones_never_lowers_the_mode(anchor):
    """Rectangles centred on the frame's centre: approaching it can only escalate. (Not for
    bottom-center: the foot point can pass the centre's height while the box approaches.)"""
    check_zoner(
        plugin_factory("zoner", "polygons", {"zones": NESTED, "anchor": anchor}),
        covers_frame=False,
        monotone_toward=(0.5, 0.5),
    )


# ------------------------------------------------------------------------ a real run
def example_config() -> dict[str, Any]:
    return loads(EXAMPLE.read_text(), str(EXAMPLE))


def test_the_example_validates_without_the_shared_data(registry, tmp_path):
    config = example_config()
    config.update(source=SOURCE, detector="simulated")
    parsed = parse_config(config, registry)
    assert parsed.stages["zoner"].plugin.name == "polygons"
    assert parsed.stages["tracker"].plugin.name == "kalman"


def test_fencekit_validate_and_run_on_the_shared_frames(tmp_path):
    """`fencekit validate` on the example as shipped, then `fencekit run` with its zones on the
    shared office frames (768x432): empty room NORMAL, at the table STOP, walking out SLOW."""
    shared_path("video", "one-by-one-person-detection.mp4")
    model = shared_path("models", "yolov8n_int8.onnx")
    frames = [
        shared_path("images", f)
        for f in (
            "obo_f0000_empty-room_NOPERSON.png",
            "obo_f0300_mid.png",
            "obo_f1356_right-only.png",
        )
    ]
    cli = [sys.executable, "-m", "fencekit"]
    workdir = workdir_beside_shared(tmp_path)  # its ../shared is what shared_path checked
    done = subprocess.run(
        [*cli, "validate", str(EXAMPLE)], cwd=workdir, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr

    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(frames):
        (folder / f"{i}.png").write_bytes(f.read_bytes())
    config = example_config()
    config.update(
        source={"plugin": "images", "path": str(folder), "fps": 1},
        detector={**config["detector"], "model": str(model)},
    )
    config.pop("tracker", None)  # one frame per second: nothing to track across
    events = run(tmp_path, config)
    zones = [sorted({z["zone"] for z in e["zones"]}) for e in events]
    assert zones == [[], ["table"], ["approach"]], zones
    assert [e["mode"] for e in events[:2]] == ["normal", "stop"]


def run(tmp_path: Path, config: dict[str, Any], *args: str) -> list[dict[str, Any]]:
    """`fencekit run` in a subprocess, as a user runs it; the events it wrote."""
    config = {
        **config,
        "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
        "telemetry": {"events": str(tmp_path / "events.jsonl"), "summary": False},
    }
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(config))
    cli = [sys.executable, "-m", "fencekit", "run", str(path), *args]
    done = subprocess.run(cli, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]


DIAMOND = [[0.5, 0.3], [0.7, 0.6], [0.5, 0.95], [0.3, 0.6]]


def test_inertia_through_the_tracker_in_a_run(tmp_path):
    """The walk-in scenario (simulated detector, kalman tracker, 60 fps): the walker crosses a
    diamond; after the feet leave it the track stays in it for at most 6 frames, and every
    frame whose boxes are in it geometrically has the hit at once."""
    zone = {"level": "stop", "inertia": 6, "polygon": DIAMOND}
    events = run(
        tmp_path,
        {
            "source": SOURCE,
            "detector": "simulated",
            "tracker": "kalman",
            "zoner": {"plugin": "polygons", "anchor": "bottom-center", "zones": {"cell": zone}},
        },
        "--max-frames",
        "480",
    )
    geometric = one_zone(DIAMOND, anchor="bottom-center")
    last_inside: dict[int, int] = {}  # track -> last frame one of its boxes was in the diamond
    held: list[int] = []
    for e in events:
        t = e["frame"]
        boxes = [box(*d["box"], track=d.get("track")) for d in e["detections"]]
        reported = {h["det"] for h in e["zones"]}
        inside = {i for i, b in enumerate(boxes) if in_zone(geometric, b, 1280, 720)}
        assert inside <= reported, t  # escalation is never delayed
        assert e["mode"] == "stop" or not reported
        for i in reported - inside:  # held by inertia: its track was inside 1-6 frames ago
            track = boxes[i].track_id
            assert track is not None and 1 <= t - last_inside[track] <= 6, t
        if reported - inside and not inside:
            held.append(t)
        for i in inside:
            last_inside[boxes[i].track_id] = t  # type: ignore[index]
    leaving = [t for t in held if t > max(last_inside.values())]
    assert 1 <= len(leaving) <= 6, held  # the walker left the diamond within the run


def test_pixel_zones_on_frames_of_another_size_stop_the_arm(tmp_path):
    """The wrong frame size is a fault: STOP on every frame, the cause naming both sizes."""
    zones = {"cell": {"level": "stop", "polygon": [[0, 0], [100, 0], [100, 100]]}}
    frame = {"width": 640, "height": 480}
    zoner_section = {"plugin": "polygons", "units": "pixels", "frame": frame, "zones": zones}
    events = run(
        tmp_path,
        {"source": SOURCE, "detector": "simulated", "zoner": zoner_section},
        "--max-frames",
        "240",
    )
    assert len(events) == 240 and all(e["mode"] == "stop" for e in events)
    with_people = [e for e in events if e["detections"]]
    assert with_people, "the walker is in view within 4 s"
    assert all(
        "640x480" in str(e["faults"]) and "1280x720" in str(e["faults"]) for e in with_people
    )
