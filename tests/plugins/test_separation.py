"""The separation zoner: ISO/TS 15066 speed and separation on a calibrated floor.

Geometry comes from a pinhole camera model (a camera at a known pose over the floor), so
every expected distance is known independently of the zoner's homography.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings
from fencekit_plugins.zoners.separation import (
    SeparationSettings,
    SeparationZoner,
    quad_problem,
    solve_homography,
)
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from fencekit.config import ConfigError, parse_config
from fencekit.testing import check_zoner, plugin_factory
from fencekit.types import Detection, Mode

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "separation.yaml"
W, H = 1280, 720
FLOOR = [[-1.5, -1.0], [1.5, -1.0], [1.5, 2.0], [-1.5, 2.0]]


class Camera:
    """A pinhole camera at `position` (metres), turned `yaw` from +y toward +x and pitched
    `pitch` degrees down; f and the principal point in pixels."""

    def __init__(
        self,
        position: tuple[float, float, float] = (0.0, -5.0, 3.0),
        yaw: float = 0.0,
        pitch: float = 30.0,
        f: float = 900.0,
        centre: tuple[float, float] = (640.0, 360.0),
    ):
        y, p = math.radians(yaw), math.radians(pitch)
        forward = np.array([math.sin(y) * math.cos(p), math.cos(y) * math.cos(p), -math.sin(p)])
        right = np.array([math.cos(y), -math.sin(y), 0.0])
        self.rotation = np.stack([right, np.cross(forward, right), forward])
        self.position = np.asarray(position, dtype=float)
        self.f, self.centre = f, np.asarray(centre)

    def depth(self, point: tuple[float, float]) -> float:
        return float((np.array([*point, 0.0]) - self.position) @ self.rotation[2])

    def pixel(self, point: tuple[float, float]) -> tuple[float, float]:
        c = self.rotation @ (np.array([*point, 0.0]) - self.position)
        u, v = c[:2] / c[2] * self.f + self.centre
        return float(u), float(v)

    def pixels(self, points: list[list[float]]) -> list[list[float]]:
        return [list(self.pixel((p[0], p[1]))) for p in points]


CAMERA = Camera()


def options(camera: Camera = CAMERA, **over: Any) -> dict[str, Any]:
    base: dict[str, Any] = {
        "calibration": {"pixels": camera.pixels(FLOOR), "floor_m": FLOOR},
        "robot": {"base_m": [0.0, 0.0], "reach_m": 0.9},
        "v_max_m_s": 1.0,
    }
    base.update(over)
    return base


def zoner(camera: Camera = CAMERA, **over: Any) -> SeparationZoner:
    return SeparationZoner(SeparationSettings.model_validate(options(camera, **over)))


def standing_at(point: tuple[float, float], camera: Camera = CAMERA) -> Detection:
    """A 60x160 box whose bottom centre is the pixel of floor `point`."""
    u, v = camera.pixel(point)
    return Detection(u - 30, v - 160, u + 30, v, 0.9)


def zoner_errors(registry, zoner_section: dict[str, Any]) -> list[str]:
    data = {"source": {"plugin": "scenario", "people": [], "duration": 1}}
    with pytest.raises(ConfigError) as err:
        parse_config({**data, "zoner": {"plugin": "separation", **zoner_section}}, registry)
    return err.value.errors


# --------------------------------------------------------------------------- the S_p model
def test_protective_distance_is_iso_ts_15066_term_by_term():
    z = zoner(reaction_time_s=0.2, stopping_time_s=0.3, v_max_m_s=1.0)
    terms = z.terms(1.0)
    assert terms == pytest.approx(
        {"S_h": 1.6 * 0.5, "S_r": 0.2, "S_s": 0.15, "C": 0.85, "Z_d": 0.1, "Z_r": 0.05}
    )
    assert z.full_m == pytest.approx(2.15)
    # 2.0 m: v_r = (2.0 - 1.8) / (T_r + T_s / 2) = 0.5714 m/s; rounded down to the 0.52 level
    assert z.speed_fraction(2.0) == pytest.approx(0.52)
    exact = zoner(reaction_time_s=0.2, stopping_time_s=0.3, speed_step=0)
    assert exact.speed_fraction(2.0) == pytest.approx(0.2 / 0.35)
    measured = zoner(stopping_distance_m=0.4)  # S_s from the arm's data, linear in v_r
    assert measured.terms(0.5)["S_s"] == pytest.approx(0.2)


durations = st.floats(0.0, 10.0, allow_nan=False)
speed_settings = st.fixed_dictionaries(
    {
        "reaction_time_s": st.floats(0.0, 1.0),
        "stopping_time_s": st.floats(0.0, 1.5),
        "v_max_m_s": st.floats(0.05, 3.0),
        "min_speed": st.floats(0.01, 1.0),
        "speed_step": st.sampled_from([0.0, 0.06, 0.1, 0.25]),
        "intrusion_m": st.floats(0.0, 1.0),
    }
)


@settings(max_examples=300, deadline=None)
@given(speed_settings, durations, durations)
@example({"speed_step": 0.06}, 0.0, 0.0)
@example({"speed_step": 0.0}, 0.0, 10.0)
@example({"speed_step": 0.0, "min_speed": 1.0}, 2.0, 2.9)
@example({"speed_step": 0.06, "min_speed": 0.95}, 2.0, 2.9)
@example({"reaction_time_s": 0.0, "stopping_time_s": 0.0, "speed_step": 0.0}, 1.0, 1.1)
def test_speed_fraction_is_monotone_in_distance_and_in_0_1(over, a, b):
    z = zoner(**over)
    near, far = sorted((a, b))
    f_near, f_far = z.speed_fraction(near), z.speed_fraction(far)
    assert 0.0 <= f_near <= f_far <= 1.0


@settings(max_examples=200, deadline=None)
@given(speed_settings)
@example({"speed_step": 0.06})
@example({"speed_step": 0.0})
@example({"speed_step": 0.0, "min_speed": 1.0})
def test_speed_is_1_exactly_at_s_p_of_v_max_and_less_just_below(over):
    z = zoner(**over)
    boundary = z.protective_distance(z.v_max)
    assert z.speed_fraction(boundary) == 1.0
    assert z.speed_fraction(math.nextafter(boundary, 0.0)) < 1.0
    assert z.speed_fraction(boundary + 1.0) == 1.0


@settings(max_examples=200, deadline=None)
@given(speed_settings, st.floats(0.0, 1.0))
@example({"speed_step": 0.06}, 0.0)
@example({"speed_step": 0.06}, 0.999999)
def test_below_the_stop_threshold_the_level_is_stop_and_above_it_a_speed(over, t):
    z = zoner(**over, foot_error_px=0.0)
    distance = t * z.full_m
    speed = z.speed_fraction(distance)
    if distance < z.stop_m:
        assert speed < z.lowest
    elif distance < z.full_m:
        assert z.lowest <= speed < 1.0
        assert distance >= z.protective_distance(speed * z.v_max) - 1e-12, "the level keeps S_p"
    levels = {round(1 - k * over["speed_step"], 9) for k in range(40)}
    if over["speed_step"] > 0 and 0 < speed < 1:
        assert speed in levels


def test_speeds_step_down_so_each_drop_reissues_the_move():
    from fencekit.controller import SPEED_STEP

    z = zoner()
    assert z.levels[:3] == [0.94, 0.88, 0.82] and z.lowest == 0.52
    assert all(a - b > SPEED_STEP for a, b in zip([1.0, *z.levels], z.levels, strict=False))


# ------------------------------------------------------------------------- zones() on a floor
@settings(max_examples=300, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-1.5, 6.0))
@example(0.0, 0.0)
@example(0.0, 0.9)
@example(0.0, 3.0)
def test_a_person_is_placed_where_the_camera_sees_them_and_gets_the_mode_of_the_distance(x, y):
    z = zoner(foot_error_px=0.0)
    det = standing_at((x, y))
    assume(det.y2 < H - 2 and CAMERA.depth((x, y)) > 0.5)
    where = z.place(det, W, H)
    assert where.fault is None and where.floor == pytest.approx((x, y), abs=1e-6)
    assert where.distance_m == pytest.approx(max(0.0, math.hypot(x, y) - 0.9), abs=1e-6)
    hits = z.zones([det], W, H)
    speed = z.speed_fraction(where.distance_m)
    if speed >= 1.0:
        assert hits == []
    else:
        (hit,) = hits
        assert hit.detection is det
        expected = Mode.STOP if where.distance_m < z.stop_m else Mode.NORMAL
        assert hit.level == expected
        assert hit.speed == (z.lowest if expected == Mode.STOP else speed)


@settings(max_examples=200, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(0.5, 6.0), st.floats(0.0, 1.0))
def test_walking_toward_the_base_in_the_image_never_raises_the_speed(x, y, t):
    """A homography maps the image segment toward the base's pixel onto the floor segment
    toward the base, so the separation only shrinks along it."""
    z = zoner()
    start = standing_at((x, y))
    assume(start.y2 < H - 2)
    bu, bv = CAMERA.pixel((0.0, 0.0))
    u, v = (start.x1 + start.x2) / 2, start.y2
    moved = Detection(u + t * (bu - u) - 30, 0, u + t * (bu - u) + 30, v + t * (bv - v), 0.9)

    def demand(det: Detection) -> tuple[Mode, float]:
        hits = z.zones([det], W, H)
        return max((h.level for h in hits), default=Mode.NORMAL), min(
            (h.speed for h in hits), default=1.0
        )

    (before_mode, before_speed), (after_mode, after_speed) = demand(start), demand(moved)
    assert after_mode >= before_mode
    assert after_mode == Mode.STOP or after_speed <= before_speed


def test_the_per_person_uncertainty_grows_with_distance_from_the_camera():
    z = zoner()
    near, far = z.place(standing_at((0.0, -1.0)), W, H), z.place(standing_at((0.0, 6.0)), W, H)
    assert 0 < near.uncertainty_m < far.uncertainty_m
    # 5 px at the foot: the floor distance one pixel spans, times five (central difference)
    x, y = 0.0, 6.0
    u, v = CAMERA.pixel((x, y))
    (x1, y1, _), (x2, y2, _) = z.map.to_floor(u, v + 0.5), z.map.to_floor(u, v - 0.5)
    assert far.uncertainty_m == pytest.approx(5 * math.hypot(x2 - x1, y2 - y1), rel=0.02)
    without = zoner(foot_error_px=0.0)
    d = standing_at((0.0, 3.5))  # 2.6 m from the reach: beyond S_p(v_max) = 2.57 m
    assert without.zones([d], W, H) == [] and zoner(foot_error_px=40).zones([d], W, H)


def test_a_foot_above_the_horizon_is_stop_never_ignored():
    level = Camera(pitch=10.0)  # the horizon at v = 360 - 900 tan(10 deg) = 201 px
    z = zoner(level)
    a, b, c = z.map.horizon()
    v_horizon = -(a * 640 + c) / b
    assert v_horizon == pytest.approx(360 - 900 * math.tan(math.radians(10)), abs=1e-3)
    sky = Detection(600, 20, 680, v_horizon - 5, 0.9)  # a person on a mezzanine, say
    (hit,) = z.zones([sky], W, H)
    assert (hit.level, hit.zone) == (Mode.STOP, "separation: foot above the horizon")
    assert hit.speed == z.lowest
    far = Detection(600, 20, 680, v_horizon + 0.5, 0.9)  # just below: hundreds of metres away
    (hit,) = z.zones([far], W, H)
    assert (hit.level, hit.zone) == (Mode.STOP, "separation: foot beyond 20 m")
    on_horizon = Detection(600, 20, 680, v_horizon, 0.9)
    assert [h.level for h in z.zones([on_horizon], W, H)] == [Mode.STOP]


def test_feet_cut_off_by_the_bottom_edge_are_stop_unless_told_otherwise():
    det = Detection(600, 400, 700, H, 0.9)
    (hit,) = zoner().zones([det], W, H)
    assert (hit.level, hit.zone) == (Mode.STOP, "separation: feet cut off by the frame")
    edge = zoner(feet_cut_off="bottom-edge").place(det, W, H)
    assert edge.fault is None and edge.floor is not None


def test_a_frame_of_another_size_is_rescaled_and_of_another_aspect_is_stop():
    calibration = {"pixels": CAMERA.pixels(FLOOR), "floor_m": FLOOR, "image_size": [W, H]}
    z = zoner(calibration=calibration)
    det = standing_at((0.5, 3.0))
    half = Detection(det.x1 / 2, det.y1 / 2, det.x2 / 2, det.y2 / 2, 0.9)
    assert z.place(half, W // 2, H // 2).floor == pytest.approx(z.place(det, W, H).floor)
    (hit,) = z.zones([det], 640, 480)
    assert hit.level == Mode.STOP and hit.zone == (
        "separation: a 640x480 frame is not the calibrated 1280x720 view"
    )
    assert hit.zone in z.layout(640, 480)


def test_every_person_is_judged_alone_and_the_policy_takes_the_slowest():
    z = zoner()
    close, middle, far = (standing_at((0.0, y)) for y in (1.0, 3.4, 5.0))
    hits = z.zones([far, middle, close], W, H)
    assert [h.detection for h in hits] == [middle, close]
    assert hits[0].level == Mode.NORMAL and hits[0].speed < 1 and hits[1].level == Mode.STOP
    policy = PaperPolicy(PaperPolicySettings(t_buffer_s=3.0, stop_release_s=0.0))
    decision = policy.decide(hits[:1], 100.0, None)
    assert decision.mode == Mode.NORMAL and decision.speed == hits[0].speed
    assert policy.decide(hits, 100.1, None).mode == Mode.STOP


# --------------------------------------------------------------------------------- layout
def test_layout_draws_the_stop_and_limit_circles_through_the_inverse_homography():
    z = zoner(foot_error_px=0.0)
    layout = z.layout(W, H)
    assert set(layout) == {
        "separation limit < 2.57 m",
        "separation stop < 2.35 m",
        "separation: foot above the horizon",
        "separation: foot beyond 20 m",
        "separation: feet cut off by the frame",
    }
    for name, radius in ((z.limit_zone, 0.9 + z.full_m), (z.stop_zone, 0.9 + z.stop_m)):
        entry = layout[name]
        assert isinstance(entry, dict)
        inside = [
            p for p in entry["polygon"] if -W < p[0] < 2 * W and -H < p[1] < 2 * H
        ]  # not on the clip box
        assert len(inside) > 20
        for u, v in inside:
            x, y, _ = z.map.to_floor(u, v)
            assert math.hypot(x, y) == pytest.approx(radius, abs=0.01)
    assert layout[z.stop_zone]["level"] == "stop"  # type: ignore[index]
    assert layout[z.limit_zone]["level"] == "normal"  # type: ignore[index]
    assert z.layout(W, H) == layout


def test_layout_clips_what_is_behind_the_camera_and_draws_the_horizon():
    level = Camera(position=(0.0, -1.0, 2.0), pitch=10.0)  # inside the STOP circle
    z = zoner(level)
    layout = z.layout(W, H)
    for entry in layout.values():
        points = np.asarray(entry["polygon"])  # type: ignore[index]
        assert points.shape[0] >= 3 and np.isfinite(points).all()
        assert np.abs(points).max() <= 2 * max(W, H) + 1
    sky = np.asarray(layout["separation: foot above the horizon"]["polygon"])  # type: ignore[index]
    a, b, c = z.map.horizon()
    assert all(a * u + b * v + c <= 1e-4 for u, v in sky) and sky[:, 1].min() < 0


# ----------------------------------------------------------------------- the homography
@st.composite
def quadrilaterals(draw) -> tuple[Camera, list[list[float]]]:
    """A floor quadrilateral (a jittered rotated rectangle) and a camera that sees it."""
    cx, cy = draw(st.floats(-5, 5)), draw(st.floats(-5, 5))
    w, h = draw(st.floats(0.5, 6)), draw(st.floats(0.5, 6))
    turn = draw(st.floats(0, 2 * math.pi))
    corners = []
    for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        jx, jy = draw(st.floats(-0.15, 0.15)), draw(st.floats(-0.15, 0.15))
        px, py = (sx + jx) * w / 2, (sy + jy) * h / 2
        corners.append(
            [
                cx + px * math.cos(turn) - py * math.sin(turn),
                cy + px * math.sin(turn) + py * math.cos(turn),
            ]
        )
    yaw, pitch = draw(st.floats(0, 360)), draw(st.floats(35, 89))
    height = draw(st.floats(2.0, 8.0))
    back = height / math.tan(math.radians(pitch))
    y = math.radians(yaw)
    camera = Camera((cx - back * math.sin(y), cy - back * math.cos(y), height), yaw, pitch)
    return camera, corners


@settings(max_examples=300, deadline=None)
@given(quadrilaterals())
def test_random_valid_quadrilaterals_validate_and_map_back_within_1e_6(case):
    camera, floor = case
    assume(all(camera.depth((p[0], p[1])) > 0.3 for p in floor))
    pixels = camera.pixels(floor)
    assert quad_problem(pixels) is None and quad_problem(floor) is None
    solved = solve_homography(pixels, floor)
    mapped = np.c_[pixels, np.ones(4)] @ solved.matrix.T
    assert np.all(mapped[:, 2] > 0)
    assert np.abs(mapped[:, :2] / mapped[:, 2:] - floor).max() <= 1e-6
    assert solved.reprojection_m <= 1e-6 and solved.condition < 1e3


def test_the_homography_is_the_one_opencv_gives():
    import cv2

    pixels = CAMERA.pixels(FLOOR)
    theirs = cv2.getPerspectiveTransform(np.float32(pixels), np.float32(FLOOR))
    mine = solve_homography(pixels, FLOOR).matrix
    assert mine / mine[2, 2] == pytest.approx(theirs / theirs[2, 2], rel=1e-4, abs=1e-6)


@settings(max_examples=150, deadline=None)
@given(quadrilaterals(), st.integers(0, 3), st.floats(-2.0, 3.0), st.booleans())
def test_collinear_points_are_refused_naming_the_yaml_path(registry, case, i, t, in_image):
    camera, floor = case
    assume(all(camera.depth((p[0], p[1])) > 0.3 for p in floor))
    pixels = camera.pixels(floor)
    points = pixels if in_image else floor
    a, b = points[(i + 1) % 4], points[(i + 2) % 4]
    points[i] = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
    errors = zoner_errors(registry, options(calibration={"pixels": pixels, "floor_m": floor}))
    key = "pixels" if in_image else "floor_m"
    (line,) = errors
    assert line.startswith(f"zoner.calibration.{key}: points ")
    assert "collinear" in line or "coincide" in line


@settings(max_examples=100, deadline=None)
@given(quadrilaterals())
def test_a_mirrored_mapping_is_refused(registry, case):
    camera, floor = case
    assume(all(camera.depth((p[0], p[1])) > 0.3 for p in floor))
    mirrored = [[-x, y] for x, y in floor]  # a left-handed floor frame
    errors = zoner_errors(
        registry, options(calibration={"pixels": camera.pixels(floor), "floor_m": mirrored})
    )
    (line,) = errors
    assert line.startswith("zoner.calibration: ") and "mirrored" in line


@pytest.mark.parametrize(
    ("pixels", "floor", "expected"),
    [
        (CAMERA.pixels(FLOOR)[:3], FLOOR[:3], "zoner.calibration.pixels: must be exactly 4"),
        (
            [[0, 0], [100, 0], [0, 100], [100, 100]],  # a bow tie: not in order around
            FLOOR,
            "zoner.calibration.pixels: points 1-4 do not form a convex quadrilateral",
        ),
        (
            CAMERA.pixels(FLOOR),
            [[-1.5, -1.0], [1.5, -1.0], [0.1, -0.2], [-1.5, 2.0]],  # a dart: concave
            "zoner.calibration.floor_m: points 1-4 do not form a convex",
        ),
        (
            CAMERA.pixels(FLOOR),
            [[-1.5, -1.0], [-1.5, -1.0], [1.5, 2.0], [-1.5, 2.0]],
            "zoner.calibration.floor_m: points 1 and 2 coincide",
        ),
        (
            [[368.0, 468.4], [912.0, 468.4], [818.5, math.inf], [461.5, 252.7]],
            FLOOR,
            "zoner.calibration.pixels.2.1: must be a finite number",
        ),
        (
            [[0.0, 0.0], [1000.0, 0.0], [1000.0, 1000.0], [0.0, 0.0005]],
            FLOOR,
            "zoner.calibration.pixels: points 1, 2, 4 are collinear",
        ),
    ],
    ids=["three-points", "bow-tie", "concave", "duplicate", "infinite", "nearly-collinear"],
)
def test_degenerate_calibrations_are_refused_naming_the_yaml_path(
    registry, pixels, floor, expected
):
    errors = zoner_errors(registry, options(calibration={"pixels": pixels, "floor_m": floor}))
    assert any(line.startswith(expected) for line in errors), errors


def test_an_ill_conditioned_calibration_is_refused(registry):
    # convex, no three points within 0.1 degrees of a line, yet a sliver of a mapping
    pixels = [[282.4, 638.7], [767.9, 267.8], [667.2, 941.3], [373.4, 712.7]]
    floor = [[-2.489, -1.942], [-1.965, -0.777], [-0.84, 1.2], [0.299, 1.572]]
    (line,) = zoner_errors(registry, options(calibration={"pixels": pixels, "floor_m": floor}))
    assert line.startswith("zoner.calibration: the homography is ill-conditioned")


def test_a_given_homography_must_match_the_points(registry):
    good = solve_homography(CAMERA.pixels(FLOOR), FLOOR).matrix
    z = zoner(homography=(-3 * good).tolist())  # any scale and sign of the same matrix
    assert z.full_m > 0
    stale = good.copy()
    stale[0, 2] += 0.05
    (line,) = zoner_errors(registry, options(homography=stale.tolist()))
    assert line.startswith("zoner.homography: does not match `calibration`")


def test_settings_that_would_not_reissue_or_are_out_of_range_are_refused(registry):
    (line,) = zoner_errors(registry, options(speed_step=0.03))
    assert line.startswith("zoner.speed_step: must be 0 or > 0.05")
    assert zoner_errors(registry, options(v_max_m_s=0))[0].startswith(
        "zoner.v_max_m_s: must be > 0"
    )
    lines = zoner_errors(registry, {"calibration": options()["calibration"]})
    assert {line.split(":")[0] for line in lines} == {"zoner.robot", "zoner.v_max_m_s"}


# ---------------------------------------------------------------------- the conformance kit
@pytest.mark.parametrize(
    "camera",
    [CAMERA, Camera(pitch=10.0), Camera(position=(0.0, -1.0, 2.0), pitch=60.0)],
    ids=["looking-down", "horizon-in-view", "over-the-robot"],
)
def test_separation_keeps_the_zoner_rules(camera):
    check_zoner(plugin_factory("zoner", "separation", options(camera)), covers_frame=False)


def test_separation_with_an_image_size_keeps_the_zoner_rules():
    calibration = {"pixels": CAMERA.pixels(FLOOR), "floor_m": FLOOR, "image_size": [W, H]}
    settings = options(calibration=calibration, speed_step=0.0, feet_cut_off="bottom-edge")
    check_zoner(plugin_factory("zoner", "separation", settings), covers_frame=False)


# ---------------------------------------------------------------------------- end to end
def test_the_arm_slows_step_by_step_as_a_person_approaches_and_stops_inside_s_p(registry, tmp_path):
    """examples/separation.yaml through the real pipeline: scenario, simulated detector,
    this zoner, the paper policy, the direct optimizer, the simulated arm."""
    from fencekit.pipeline import Pipeline

    data = yaml.safe_load(EXAMPLE.read_text())
    data["telemetry"] = {"summary": False}
    config = parse_config(data, registry)
    results: list[Any] = []
    Pipeline(config, on_frame=results.append).run()
    z = SeparationZoner(config.stages["zoner"].settings)  # type: ignore[arg-type]
    approach = [r for r in results if r.now <= 13.8]  # the visitor walks in until 13.8 s
    moves = [r.command for r in approach if r.command is not None]
    limited = [c for c in moves if c.mode == Mode.NORMAL and c.duration > 5.0]
    durations = [c.duration for c in limited]
    assert len(durations) == len(z.levels) >= 6, "one re-issued move per speed level"
    assert durations == sorted(durations) and len(set(durations)) == len(durations)
    assert durations == pytest.approx([5.0 / level for level in z.levels])
    first_stop = next(r for r in approach if r.decision.mode == Mode.STOP)
    assert first_stop.command is not None and first_stop.command.mode == Mode.STOP
    for r in approach:  # every frame: the mode its true distance demands
        (truth,) = r.frame.truth or (None,)
        if truth is None:
            continue
        where = z.place(truth, W, H)
        separation = where.distance_m - where.uncertainty_m
        if separation < z.stop_m:
            assert r.decision.mode == Mode.STOP, r.now
        elif separation < z.full_m and r.now < first_stop.now:
            assert r.decision.mode == Mode.NORMAL and r.decision.speed < 1, r.now
    standing = [r for r in results if 15.0 <= r.now <= 18.8]
    assert all(r.decision.mode == Mode.STOP and not r.robot.moving for r in standing)
    assert results[-1].decision.mode == Mode.NORMAL, "the visitor left T_buffer ago"
