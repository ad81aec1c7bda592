"""The separation zoner under hostile settings, calibrations and boxes.

A setting that is not a number is one line naming it. A calibration that cannot be trusted
(huge, tiny, bool, nearly collinear, duplicated, crossed, mirrored at any scale, too few points)
is one line per problem under `zoner.calibration`, never a traceback; one it accepts is well
conditioned and maps every pixel back to its floor point. Every person gets a fail-safe answer
whatever the box or the frame: one hit or none, STOP or a speed in [lowest, 1), no hit only at
S_p(v_max) and its uncertainty from the reach; a foot on or just below the horizon, beyond
max_range, at the cut-off line or in a frame of another aspect is STOP. layout() draws only
finite polygons.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import pytest
from fencekit_plugins.zoners.separation import SeparationSettings, SeparationZoner
from hostile_values import (
    FAST,
    FLOOR,
    HOSTILE_NUMBERS,
    PIXELS_OF_FLOOR,
    SOURCE,
    H,
    W,
    assert_one_clear_line,
    config_lines,
    scaled,
    separation,
)
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from fencekit.contracts import check_zone_hits
from fencekit.types import Detection, Mode

SEPARATION_NUMBERS = [
    "v_max_m_s",
    "v_human_m_s",
    "reaction_time_s",
    "stopping_time_s",
    "stopping_distance_m",
    "intrusion_m",
    "position_uncertainty_m",
    "foot_error_px",
    "robot_uncertainty_m",
    "min_speed",
    "speed_step",
    "max_range_m",
    "edge_margin_px",
]


@FAST
@given(st.sampled_from(SEPARATION_NUMBERS), st.sampled_from(HOSTILE_NUMBERS))
@example("v_max_m_s", True)  # broke: accepted as 1.0 m/s
@example("min_speed", True)  # broke: accepted as 1.0
def test_a_separation_number_that_is_not_a_number_is_one_line_naming_it(
    key: str, value: Any
) -> None:
    """bool, null, strings, lists, mappings, 400-digit and non-finite numbers: one error line
    naming zoner.KEY (a number in range is the S_p tests' business)."""
    plain = isinstance(value, int | float) and not isinstance(value, bool)
    assume(not (plain and abs(value) <= 1.7e308))
    lines = config_lines({"source": SOURCE, "zoner": separation(**{key: value})})
    if key == "stopping_distance_m" and value is None:
        assert lines is None  # null: v_r T_s / 2
        return
    assert_one_clear_line(lines, f"zoner.{key}")


POINT_SETS = st.one_of(
    st.sampled_from([1e-300, 1e-9, 1e150, 1e200, 1e300, 1.7e308]).map(
        lambda k: ("pixels", scaled(PIXELS_OF_FLOOR, k))
    ),
    st.sampled_from([1e-300, 1e200, 1e300]).map(lambda k: ("floor_m", scaled(FLOOR, k))),
    st.lists(
        st.lists(st.sampled_from([0.0, 1.0, -1.0, 1e-12, 1e308, -1e308, 10**400, True]),
                 min_size=2, max_size=2),
        min_size=0, max_size=6,
    ).map(lambda pts: ("pixels", pts)),
    st.tuples(st.sampled_from(["pixels", "floor_m"]), st.sampled_from([
        [[0, 0], [1, 0], [2, 0.0000001], [0, 1]],  # three nearly collinear
        [[0, 0], [1, 0], [1, 0], [0, 1]],  # a duplicate point
        [[0, 0], [1, 1], [1, 0], [0, 1]],  # a bow tie
        [[0, 0], [1, 0], [1, 1]],  # three points
        [[0, 0], [1e-300, 0], [1e-300, 1e-300], [0, 1e-300]],  # a square too small to see
        [[1e308, 1e308], [-1e308, 1e308], [-1e308, -1e308], [1e308, -1e308]],
        [[True, False], [1, 0], [1, 1], [0, 1]],
        None, "0,0", [], [[0, 0, 0]] * 4,
    ])),
)  # fmt: skip


@pytest.mark.filterwarnings("error::RuntimeWarning")  # an overflow is a bug here too
def pulled_in(points: list[list[float]], eps: float) -> list[list[float]]:
    """Point 3 moved toward the line through points 2 and 4, leaving a fraction eps of its
    distance: eps 0 puts three points on a line, small eps nearly so."""
    (x2, y2), (x3, y3), (x4, y4) = points[1], points[2], points[3]
    dx, dy = x4 - x2, y4 - y2
    t = ((x3 - x2) * dx + (y3 - y2) * dy) / (dx * dx + dy * dy)
    fx, fy = x2 + t * dx, y2 + t * dy
    return [points[0], points[1], [fx + eps * (x3 - fx), fy + eps * (y3 - fy)], points[3]]


NEARLY_COLLINEAR = st.tuples(
    st.sampled_from(["pixels", "floor_m"]),
    st.one_of(st.sampled_from([0.0, 1e-12, 1e-6, 1e-3, 2e-3, 5e-3]), st.floats(0, 0.1)),
).map(lambda c: (c[0], pulled_in(PIXELS_OF_FLOOR if c[0] == "pixels" else FLOOR, c[1])))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(POINT_SETS | NEARLY_COLLINEAR)
@example(("pixels", scaled(PIXELS_OF_FLOOR, 1e200)))  # broke: OverflowError, a traceback
@example(("floor_m", scaled(FLOOR, 1e300)))
def test_a_calibration_that_cannot_be_trusted_is_one_line_or_a_sound_homography(
    case: tuple[str, Any],
) -> None:
    """Hostile calibration points (huge, tiny, bool, nearly collinear, duplicated, crossed,
    too few): `fencekit validate` gives one line per problem naming the YAML path, never a
    traceback; a set it accepts is well conditioned and maps every pixel back to its floor
    point."""
    key, points = case
    calibration = {"pixels": PIXELS_OF_FLOOR, "floor_m": FLOOR, key: points}
    lines = config_lines({"source": SOURCE, "zoner": separation(calibration=calibration)})
    if lines is None:
        z = SeparationZoner(_separation_settings(calibration))
        assert z.calibration.condition <= 1e3
        for (u, v), (x, y) in zip(calibration["pixels"], calibration["floor_m"], strict=True):
            fx, fy, w = z.map.to_floor(u, v)
            assert w > 0 and math.hypot(fx - x, fy - y) <= 1e-6 * max(1.0, abs(x), abs(y))
        return
    assert lines and all(line.startswith("zoner.calibration") for line in lines), lines
    assert all("\n" not in line and len(line) <= 400 for line in lines), lines


def _separation_settings(calibration: dict[str, Any], **over: Any) -> SeparationSettings:
    options = separation(calibration=calibration, **over)
    del options["plugin"]
    return SeparationSettings.model_validate(options)


@pytest.mark.filterwarnings("error::RuntimeWarning")  # an overflow is a bug here too
@FAST
@given(st.sampled_from([1e-6, 1e-3, 1.0, 1e3, 1e100, 1e200, 1e300]), st.booleans())
@example(1e200, True)  # broke: OverflowError before the mirror test (and its area was nan)
def test_a_mirrored_calibration_is_refused_at_every_scale(k: float, pixels: bool) -> None:
    mirrored = [PIXELS_OF_FLOOR[i] for i in (1, 0, 3, 2)]
    calibration = {"pixels": mirrored, "floor_m": FLOOR}
    calibration["pixels" if pixels else "floor_m"] = scaled(mirrored if pixels else FLOOR, k)
    lines = config_lines({"source": SOURCE, "zoner": separation(calibration=calibration)})
    assert lines is not None and len(lines) == 1, lines
    assert lines[0].startswith("zoner.calibration"), lines


SEPARATION_OPTIONS = st.fixed_dictionaries(
    {},
    optional={
        "speed_step": st.sampled_from([0.0, 0.06, 0.5]),
        "min_speed": st.sampled_from([5e-324, 0.5, 1.0]),
        "reaction_time_s": st.sampled_from([0.0, 0.2, 10.0]),
        "stopping_time_s": st.sampled_from([0.0, 0.5]),
        "feet_cut_off": st.sampled_from(["stop", "bottom-edge"]),
        "foot_error_px": st.sampled_from([0.0, 5.0, 1000.0]),
        "max_range_m": st.sampled_from([1e-9, 20.0, 1000.0]),
        "edge_margin_px": st.sampled_from([0.0, 1.0, 100.0]),
    },
)
FRAME_SIZES = st.sampled_from([(1280, 720), (1, 1), (3840, 2160), (640, 360), (720, 1280)])
WIDE = st.one_of(
    st.floats(-3000, 5000, allow_nan=False),
    st.sampled_from([-1e308, 1e308, 0.0, 252.7, 468.4, 1e9]),
)


@st.composite
def any_boxes(draw: Any) -> Detection:
    x1, x2 = sorted((draw(WIDE), draw(WIDE)))
    y1, y2 = sorted((draw(WIDE), draw(WIDE)))
    origin = draw(st.sampled_from(["seen", "held", "predicted"]))
    return Detection(x1, y1, x2, y2, 0.9, track_id=1 if origin != "seen" else None, origin=origin)


@pytest.mark.filterwarnings("error::RuntimeWarning")  # an overflow is a bug here too
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    SEPARATION_OPTIONS,
    st.sampled_from([None, (1280, 720), (640, 360), (1, 1)]),
    FRAME_SIZES,
    st.lists(any_boxes(), max_size=6),
)
@example(  # broke: levels 0.5 and 0.0, a hit at speed 0 (a contract violation every frame)
    {"speed_step": 0.5, "min_speed": 5e-324}, None, (1280, 720), [Detection(0, 0, 0, 0, 0.9)]
)
@example({}, (1280, 720), (1280, 720), [Detection(600.0, 0.0, 700.0, 10.0, 0.9)])  # horizon
@example({}, (1280, 720), (1280, 721), [Detection(0.0, 0.0, 1.0, 1.0, 0.9)])  # aspect off
@example({"feet_cut_off": "bottom-edge"}, None, (1, 1), [Detection(-1e308, 0, 1e308, 1e308, 1)])
def test_every_person_gets_a_fail_safe_answer_whatever_the_box_or_the_frame(
    options: dict[str, Any],
    image_size: tuple[int, int] | None,
    size: tuple[int, int],
    people: list[Detection],
) -> None:
    """The separation zoner never raises for a box the contracts let through (and a tracker's
    held or predicted box far outside the frame): each person gets exactly one hit or none;
    a hit is STOP, or NORMAL with a speed in [lowest, 1); no hit only for a foot placed on
    the floor at least S_p(v_max) (+ its uncertainty) from the reach; a foot above the
    horizon, beyond max_range, cut off or in a frame of another aspect is STOP. layout()
    never raises and draws only finite polygons."""
    calibration: dict[str, Any] = {"pixels": PIXELS_OF_FLOOR, "floor_m": FLOOR}
    if image_size is not None:
        calibration["image_size"] = list(image_size)
    z = SeparationZoner(_separation_settings(calibration, **options))
    w, h = size
    hits = check_zone_hits(z.zones(people, w, h), people)
    by_person: dict[int, list[Any]] = {}
    for hit in hits:
        by_person.setdefault(id(hit.detection), []).append(hit)
    for person in people:
        mine = by_person.get(id(person), [])
        assert len(mine) <= 1
        where = z.place(person, w, h)
        if where.fault is not None:
            assert [(x.level, x.zone) for x in mine] == [(Mode.STOP, where.fault)]
            continue
        assert where.floor is not None and all(map(math.isfinite, where.floor))
        if not mine:
            assert where.distance_m - where.uncertainty_m >= z.full_m
        elif mine[0].level == Mode.NORMAL:
            assert z.lowest <= mine[0].speed < 1.0
        else:
            assert mine[0].level == Mode.STOP
    for name, zone in z.layout(w, h).items():
        polygon = zone["polygon"]  # type: ignore[index]
        assert len(polygon) >= 3 and all(math.isfinite(c) for p in polygon for c in p), name


def test_a_foot_exactly_on_the_horizon_and_just_below_it_is_stop() -> None:
    """w = 0 exactly (the horizon line through the calibration) and the pixel just below it
    (w tiny: the floor point near infinity) are both STOP, never a speed."""
    z = SeparationZoner(_separation_settings({"pixels": PIXELS_OF_FLOOR, "floor_m": FLOOR}))
    a, b, c = z.map.horizon()
    u = 640.0
    v = -(a * u + c) / b  # w(u, v) = 0
    for foot in (v, math.nextafter(v, math.inf), math.nextafter(v, -math.inf), v + 1e-9):
        person = Detection(u - 1, foot - 10, u + 1, foot, 0.9)
        hits = z.zones([person], W, H)
        assert [hit.level for hit in hits] == [Mode.STOP], (foot, hits)


@pytest.mark.parametrize("margin", [0.0, 1.0, 2.5])
def test_feet_exactly_at_the_cut_off_line_are_stop_and_just_above_it_are_placed(
    margin: float,
) -> None:
    """`feet_cut_off: stop`: a box whose bottom is at height - edge_margin_px exactly (or
    below) hides the feet: STOP; one float above it is placed on the floor like anyone
    (guards `det.y2 >= height - edge_margin_px`; mutated to `>`, the first assert fails)."""
    z = SeparationZoner(
        _separation_settings({"pixels": PIXELS_OF_FLOOR, "floor_m": FLOOR}, edge_margin_px=margin)
    )
    line = H - margin
    at = Detection(600.0, line - 100, 680.0, line, 0.9)
    assert z.place(at, W, H).fault == z.cut_zone
    above = replace(at, y2=math.nextafter(line, 0.0))
    assert z.place(above, W, H).fault is None
