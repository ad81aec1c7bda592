"""Speed and separation on the floor (ISO/TS 15066 clause 5.5.4), from one calibrated camera.

Each person's foot point (the bottom centre of the box) is mapped to the floor through a
homography from four marked floor points; its distance to the nearest point the arm can reach
is compared with the protective separation distance

    S_p(v_r) = S_h + S_r + S_s + C + Z_d + Z_r
             = v_h (T_r + T_s) + v_r T_r + S_s(v_r) + C + Z_d + Z_r

and the largest robot speed v_r <= v_max that keeps distance >= S_p(v_r) becomes the hit's
`speed` (v_r / v_max). Below `min_speed` the hit is STOP; a foot point fencekit cannot place
(above the horizon, beyond the trusted floor, cut off by the frame) is STOP too, never
ignored. NOT a rated speed and separation monitoring function: docs/SSM.md.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, ValidationInfo, field_validator, model_validator

from fencekit.controller import SPEED_STEP
from fencekit.plugin import Detection, Mode, PluginSettings, Register, ZoneHit, Zoner, hookimpl

Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]
"""A finite number; strict: `true` is not 1.0 (an int is fine, as is every YAML float)."""
Point = tuple[Finite, Finite]
Point3 = tuple[Finite, Finite, Finite]

COLLINEAR = 1e-3
"""Three points are collinear when their triangle's area is below this times its longest
side squared (an angle of about 0.1 degrees)."""
REPROJECTION_TOL = 1e-6
"""The homography must map each marked point back within this (metres on the floor, pixels
in the image), times the extent of the points when it is above 1."""
CONDITION_MAX = 1e3
"""Largest condition number of the homography between the two normalised point sets
(Hartley normalisation: centroid 0, mean distance sqrt 2); a good quadrilateral gives 1-100,
skinny ones that pass the collinearity test up to several thousand."""
AGREEMENT_TOL = 1e-6
"""A given `homography` must equal the one the points give within this, both scaled to unit
norm."""
ASPECT_TOL = 0.01
"""A frame whose aspect ratio differs from `calibration.image_size` by more than this is not
the calibrated view."""
CIRCLE_SAMPLES = 96
IN_FRONT = 1e-3
"""layout(): circle points are kept where the floor is at least this deep (1 = the depth of
the marked points), so no projected point is behind the camera or near infinity."""


# ------------------------------------------------------------------------------- geometry
def _cross(o: Sequence[float], a: Sequence[float], b: Sequence[float]) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def signed_area(points: Sequence[Sequence[float]]) -> float:
    """The shoelace area: positive counter-clockwise in (x right, y up) axes."""
    n = len(points)
    return 0.5 * sum(
        points[i][0] * points[(i + 1) % n][1] - points[(i + 1) % n][0] * points[i][1]
        for i in range(n)
    )


def quad_problem(points: Sequence[Sequence[float]]) -> str | None:
    """Why four points cannot be one side of a floor homography, or None.

    Exactly 4 finite points, none coinciding, no three collinear, and a convex
    quadrilateral in the order given (around its edge). Points are numbered from 1.
    """
    if len(points) != 4:
        return f"must be exactly 4 [x, y] points, got {len(points)}"
    pts = [(float(p[0]), float(p[1])) for p in points]
    if not all(math.isfinite(c) for p in pts for c in p):
        return "every coordinate must be a finite number"
    extent = max(max(abs(c) for p in pts for c in p), 1.0)
    # every test below is scale-free: on points scaled into [-1, 1] no square overflows
    pts = [(x / extent, y / extent) for x, y in pts]
    for (i, a), (j, b) in itertools.combinations(enumerate(pts), 2):
        if math.dist(a, b) <= 1e-9:
            return f"points {i + 1} and {j + 1} coincide"
    for i, j, k in itertools.combinations(range(4), 3):
        a, b, c = pts[i], pts[j], pts[k]
        longest = max(math.dist(a, b), math.dist(b, c), math.dist(a, c)) ** 2
        if abs(_cross(a, b, c)) / 2 <= COLLINEAR * longest:
            return f"points {i + 1}, {j + 1}, {k + 1} are collinear"
    turns = [_cross(pts[i], pts[(i + 1) % 4], pts[(i + 2) % 4]) for i in range(4)]
    if not (all(t > 0 for t in turns) or all(t < 0 for t in turns)):
        return (
            "points 1-4 do not form a convex quadrilateral in this order "
            "(list them around its edge, e.g. clockwise)"
        )
    return None


def _normaliser(points: np.ndarray) -> np.ndarray:
    """Hartley's similarity: the points' centroid to 0, their mean distance to sqrt 2
    (worked out on the points scaled into [-1, 1], so that coordinates near 1e308 cannot
    overflow a sum or a square)."""
    k = max(float(np.max(np.abs(points))), 1.0)
    q = points / k
    centre = q.mean(axis=0)
    d = q - centre
    spread = float(np.mean(np.hypot(d[:, 0], d[:, 1])))
    r = math.sqrt(2) / spread  # the scale for q; for the points it is r / k
    return np.array([[r / k, 0.0, -r * centre[0]], [0.0, r / k, -r * centre[1]], [0, 0, 1.0]])


def _apply(h: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points mapped through h: (mapped points, their homogeneous w)."""
    q = np.c_[points, np.ones(len(points))] @ h.T
    return q[:, :2] / q[:, 2:], q[:, 2]


def _perspective(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 3x3 homography taking four src points to four dst points (h33 = 1).

    The 8x8 linear system cv2.getPerspectiveTransform builds, solved in float64 (cv2's
    takes float32 points: 6e-8 m error on a 3 m quadrilateral); raises LinAlgError.
    """
    a = np.zeros((8, 8))
    b = np.zeros(8)
    for i, ((x, y), (u, v)) in enumerate(zip(src, dst, strict=True)):
        a[i] = (x, y, 1, 0, 0, 0, -x * u, -y * u)
        a[i + 4] = (0, 0, 0, x, y, 1, -x * v, -y * v)
        b[i], b[i + 4] = u, v
    return np.append(np.linalg.solve(a, b), 1.0).reshape(3, 3)


@dataclass(frozen=True)
class Homography:
    """Image pixels -> floor metres, scaled so that w (the homogeneous coordinate) is 1 on
    average at the marked points and positive on the whole visible floor."""

    matrix: np.ndarray
    reprojection_m: float
    """Largest distance between a marked floor point and its pixel mapped to the floor."""
    reprojection_px: float
    """The same in the image, through the inverse."""
    condition: float
    """Condition number between the normalised point sets (see CONDITION_MAX)."""


def solve_homography(
    pixels: Sequence[Sequence[float]], floor: Sequence[Sequence[float]]
) -> Homography:
    """The floor homography of four pixel/floor pairs, validated; ValueError says why not.

    Each set must already pass `quad_problem`. Checked here: a solution exists, the pixels
    are all on one side of the horizon, the mapping is not mirrored, it reproduces the
    points, and it is well conditioned.
    """
    px = np.asarray(pixels, dtype=float)
    fl = np.asarray(floor, dtype=float)
    t_px, t_fl = _normaliser(px), _normaliser(fl)
    try:
        normalised = _perspective(_apply(t_px, px)[0], _apply(t_fl, fl)[0])
    except np.linalg.LinAlgError:
        raise ValueError("the four pairs give no homography (a singular system)") from None
    with np.errstate(over="ignore", invalid="ignore"):
        h = np.linalg.inv(t_fl) @ normalised @ t_px
        _, w = _apply(h, px)
    if not (np.all(np.isfinite(h)) and np.all(np.isfinite(w))):
        raise ValueError(
            "the homography overflows: give pixels and metres as they are (not scaled by "
            "powers of ten)"
        )
    if not (np.all(w > 0) or np.all(w < 0)):
        raise ValueError(
            "the marked pixels straddle the horizon: every point must be on the floor in view"
        )
    h = h / float(np.mean(w))
    # the orientation of the normalised points (a positive similarity keeps it): no overflow
    if signed_area(_apply(t_px, px)[0].tolist()) * signed_area(_apply(t_fl, fl)[0].tolist()) > 0:
        raise ValueError(
            "the floor points run the same way round as the pixels, a mirrored mapping no "
            "camera gives (image y points down): floor_m must be in a right-handed frame with "
            "z up, like the robot's base frame; check the order of the pairs or swap x and y"
        )
    mapped, _ = _apply(h, px)
    back, _ = _apply(np.linalg.inv(h), fl)
    err_m = float(np.max(np.hypot(*(mapped - fl).T)))
    err_px = float(np.max(np.hypot(*(back - px).T)))
    tol_m = REPROJECTION_TOL * max(1.0, float(np.ptp(fl)))
    tol_px = REPROJECTION_TOL * max(1.0, float(np.ptp(px)))
    if not (err_m <= tol_m and err_px <= tol_px):
        raise ValueError(
            f"reprojection error {err_m:.2e} m / {err_px:.2e} px (at most {tol_m:.0e} m, "
            f"{tol_px:.0e} px): the points are nearly degenerate"
        )
    condition = float(np.linalg.cond(normalised))
    if not condition <= CONDITION_MAX:
        raise ValueError(
            f"the homography is ill-conditioned (condition number {condition:.3g} > "
            f"{CONDITION_MAX:g}): mark points farther apart, near the corners of the floor "
            "you watch"
        )
    return Homography(h, err_m, err_px, condition)


class FloorMap:
    """A validated floor homography, in plain floats for per-frame speed."""

    def __init__(self, matrix: np.ndarray):
        self.h = tuple(tuple(float(c) for c in row) for row in matrix)
        self.g = tuple(tuple(float(c) for c in row) for row in np.linalg.inv(matrix))

    def to_floor(self, u: float, v: float) -> tuple[float, float, float]:
        """(x, y, w): the floor point of pixel (u, v); w <= 0 is above the horizon."""
        (a1, a2, a3), (b1, b2, b3), (c1, c2, c3) = self.h
        w = c1 * u + c2 * v + c3
        if not w > 0:
            return math.nan, math.nan, w
        return (a1 * u + a2 * v + a3) / w, (b1 * u + b2 * v + b3) / w, w

    def metres_per_px(self, x: float, y: float, w: float) -> float:
        """How far the floor point moves, at most, when its pixel moves by one (the largest
        singular value of the map's Jacobian there)."""
        (a1, a2, _), (b1, b2, _), (c1, c2, _) = self.h
        j11, j12 = (a1 - x * c1) / w, (a2 - x * c2) / w
        j21, j22 = (b1 - y * c1) / w, (b2 - y * c2) / w
        s = j11 * j11 + j12 * j12 + j21 * j21 + j22 * j22
        det = j11 * j22 - j12 * j21
        return math.sqrt(max(0.0, (s + math.sqrt(max(0.0, s * s - 4 * det * det))) / 2))

    def depth(self, x: float, y: float) -> float:
        """1 / w of the floor point (x, y): positive in front of the camera, about 1 at the
        marked points, growing with distance from the camera."""
        g1, g2, g3 = self.g[2]
        return g1 * x + g2 * y + g3

    def to_image(self, x: float, y: float) -> tuple[float, float]:
        """The pixel of a floor point in front of the camera (depth > 0)."""
        (a1, a2, a3), (b1, b2, b3), (c1, c2, c3) = self.g
        q = c1 * x + c2 * y + c3
        return (a1 * x + a2 * y + a3) / q, (b1 * x + b2 * y + b3) / q

    def horizon(self) -> tuple[float, float, float]:
        """(a, b, c): w = a u + b v + c, the horizon is w = 0, the floor w > 0."""
        a, b, c = self.h[2]
        return a, b, c


Polygon = list[tuple[float, float]]


def clip(polygon: Polygon, a: float, b: float, c: float) -> Polygon:
    """The part of a convex polygon where a x + b y + c >= 0 (Sutherland-Hodgman)."""
    out: Polygon = []
    n = len(polygon)
    for i in range(n):
        p, q = polygon[i], polygon[(i + 1) % n]
        fp, fq = a * p[0] + b * p[1] + c, a * q[0] + b * q[1] + c
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            t = fp / (fp - fq)
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def clip_box(polygon: Polygon, x0: float, y0: float, x1: float, y1: float) -> Polygon:
    for a, b, c in ((1, 0, -x0), (-1, 0, x1), (0, 1, -y0), (0, -1, y1)):
        if polygon:
            polygon = clip(polygon, a, b, c)
    return polygon


# ------------------------------------------------------------------------------- settings
class Calibration(PluginSettings):
    """Four floor points marked in the image and measured on the floor, in the same order."""

    pixels: list[Point] = Field(
        description="four [u, v] pixels of marked floor points, around their quadrilateral"
    )
    floor_m: list[Point] = Field(
        description="the same four points on the floor, [x, y] metres in a right-handed frame "
        "with z up (e.g. the robot's base frame)"
    )
    image_size: (
        tuple[Annotated[int, Field(strict=True)], Annotated[int, Field(strict=True)]] | None
    ) = Field(
        None,
        description="[width, height] of the image the pixels were marked in; frames of "
        "another size with the same aspect are rescaled, of another aspect are STOP. "
        "null: pixels are those of every frame as it comes",
    )

    @field_validator("pixels", "floor_m")
    @classmethod
    def _quadrilateral(cls, points: list[Point]) -> list[Point]:
        problem = quad_problem(points)
        if problem:
            raise ValueError(problem)
        return points

    @field_validator("image_size")
    @classmethod
    def _positive(cls, size: tuple[int, int] | None) -> tuple[int, int] | None:
        if size is not None and not (0 < size[0] <= 65536 and 0 < size[1] <= 65536):
            raise ValueError(f"width and height must be in 1..65536, got {list(size)}")
        return size

    @model_validator(mode="after")
    def _homography(self) -> Calibration:
        self.homography()
        return self

    def homography(self) -> Homography:
        return solve_homography(self.pixels, self.floor_m)


class RobotGeometry(PluginSettings):
    base_m: Point = Field(description="[x, y] of the robot's base on the floor, metres")
    reach_m: float = Field(
        ge=0,
        le=100,
        allow_inf_nan=False,
        strict=True,
        description="the arm's reach around the base, metres",
    )


class SeparationSettings(PluginSettings):
    calibration: Calibration = Field(description="the floor homography's four point pairs")
    homography: tuple[Point3, Point3, Point3] | None = Field(
        None,
        description="the 3x3 image->floor matrix `fencekit calibrate` prints; checked against "
        "`calibration` (a stale copy is an error)",
    )
    robot: RobotGeometry
    v_max_m_s: float = Field(
        gt=0,
        le=10,
        allow_inf_nan=False,
        strict=True,
        description="v_max: the TCP's peak speed in a NORMAL move (motion.d_normal), m/s; the "
        "speed fraction scales it",
    )
    v_human_m_s: float = Field(
        1.6,
        gt=0,
        le=10,
        allow_inf_nan=False,
        strict=True,
        description="v_h: a person's speed (ISO 13855)",
    )
    reaction_time_s: float = Field(
        0.2,
        ge=0,
        le=10,
        allow_inf_nan=False,
        strict=True,
        description="T_r: from a person's step to the arm's reaction: a frame period, "
        "detection, pipeline and the controller's response",
    )
    stopping_time_s: float = Field(
        0.5,
        ge=0,
        le=10,
        allow_inf_nan=False,
        strict=True,
        description="T_s: the arm's stopping time from v_max (its manual's stop data)",
    )
    stopping_distance_m: float | None = Field(
        None,
        ge=0,
        le=10,
        allow_inf_nan=False,
        strict=True,
        description="S_s at v_max, metres, scaled linearly with speed; null: v_r T_s / 2 "
        "(constant deceleration)",
    )
    intrusion_m: float = Field(
        0.85,
        ge=0,
        le=10,
        allow_inf_nan=False,
        strict=True,
        description="C: how far a person reaches past the detected body (ISO 13855: 0.85 m "
        "when only the body is seen, not a hand)",
    )
    position_uncertainty_m: float = Field(
        0.1,
        ge=0,
        le=10,
        allow_inf_nan=False,
        strict=True,
        description="Z_d, fixed part: the foot point's error on the floor (box fit, calibration)",
    )
    foot_error_px: float = Field(
        5.0,
        ge=0,
        le=1000,
        allow_inf_nan=False,
        strict=True,
        description="Z_d, per person: this many pixels of box error, in metres at the foot "
        "point (grows with distance from the camera)",
    )
    robot_uncertainty_m: float = Field(
        0.05,
        ge=0,
        le=10,
        allow_inf_nan=False,
        strict=True,
        description="Z_r: the arm's position error",
    )
    min_speed: float = Field(
        0.5,
        gt=0,
        le=1,
        allow_inf_nan=False,
        strict=True,
        description="below this fraction of v_max the hit is STOP; keep it >= d_normal / d_max "
        "(5 / 11 by default), the slowest move the duration bound allows",
    )
    speed_step: float = Field(
        0.06,
        ge=0,
        le=0.5,
        allow_inf_nan=False,
        strict=True,
        description="speeds are rounded down to 1 - k * step, so each drop re-issues the move "
        f"(the controller re-issues on a drop > {SPEED_STEP}); 0: unrounded",
    )
    max_range_m: float = Field(
        20.0,
        gt=0,
        le=1000,
        allow_inf_nan=False,
        strict=True,
        description="a foot point farther than this from the base is off the trusted floor: STOP",
    )
    feet_cut_off: Literal["stop", "bottom-edge"] = Field(
        "stop",
        description="a box touching the frame's bottom edge hides the feet: stop, or "
        "bottom-edge (take the edge as the foot; not fail-safe)",
    )
    edge_margin_px: float = Field(
        1.0,
        ge=0,
        le=100,
        allow_inf_nan=False,
        strict=True,
        description="how near the bottom edge 'touching' is",
    )

    @field_validator("speed_step")
    @classmethod
    def _re_issues(cls, step: float) -> float:
        if 0 < step <= SPEED_STEP:
            raise ValueError(
                f"must be 0 or > {SPEED_STEP} (the controller re-issues a running move only on a "
                f"larger drop), got {step:g}"
            )
        return step

    @field_validator("homography")
    @classmethod
    def _agrees(
        cls, given: tuple[Point3, Point3, Point3] | None, info: ValidationInfo
    ) -> tuple[Point3, Point3, Point3] | None:
        calibration = info.data.get("calibration")
        if given is None or calibration is None:
            return given
        mine = calibration.homography().matrix
        theirs = np.asarray(given, dtype=float)
        if not np.any(theirs):
            raise ValueError("is all zeros")
        theirs = theirs / np.max(np.abs(theirs))  # entries near 1e308: no norm overflows
        norm = float(np.linalg.norm(theirs))
        a, b = mine / np.linalg.norm(mine), theirs / norm
        off = float(np.max(np.abs(a - b * math.copysign(1.0, float(np.sum(a * b))))))
        if not off <= AGREEMENT_TOL:
            raise ValueError(
                f"does not match `calibration` (differs by {off:.2g} at unit norm): rerun "
                "fencekit calibrate with the pairs, or remove it"
            )
        return given


# ---------------------------------------------------------------------------------- zoner
@dataclass(frozen=True)
class Placement:
    """Where one person stands, as far as the zoner can tell."""

    fault: str | None
    """The fail-safe zone's name when the foot point cannot be placed (then STOP)."""
    floor: tuple[float, float] | None = None
    distance_m: float = 0.0
    """From the foot point to the arm's reach circle, floored at 0."""
    uncertainty_m: float = 0.0
    """The per-person part of Z_d (foot_error_px at this point)."""


class SeparationZoner:
    """Each person's floor distance to the arm's reach against ISO/TS 15066's S_p: a speed
    limit (NORMAL with `speed` < 1) inside S_p(v_max), STOP below `min_speed`."""

    def __init__(self, settings: SeparationSettings):
        self.settings = s = settings
        self.calibration = settings.calibration.homography()
        self.map = FloorMap(self.calibration.matrix)
        self.v_max = s.v_max_m_s
        self.full_m = self.protective_distance(self.v_max)
        """S_p(v_max): from here on nothing is limited."""
        if s.speed_step > 0:
            count = math.floor((1 - s.min_speed) / s.speed_step + 1e-9)
            levels = (round(1 - k * s.speed_step, 9) for k in range(1, count + 1))
            self.levels = [v for v in levels if v > 0]  # 1 - 2 x 0.5 is no speed: STOP
        else:
            self.levels = [] if s.min_speed >= 1 else [s.min_speed]
        self.lowest = self.levels[-1] if self.levels else 1.0
        """The slowest speed the arm may move at; a STOP hit carries it for after the STOP."""
        self._thresholds = [(self.protective_distance(v * self.v_max), v) for v in self.levels]
        self.stop_m = self._thresholds[-1][0] if self.levels else self.full_m
        """Below this separation: STOP."""
        self.limit_zone = f"separation limit < {self.full_m:.2f} m" if self.levels else None
        self.stop_zone = f"separation stop < {self.stop_m:.2f} m"
        self.horizon_zone = "separation: foot above the horizon"
        self.range_zone = f"separation: foot beyond {s.max_range_m:g} m"
        self.cut_zone = "separation: feet cut off by the frame"
        self._layouts: dict[tuple[int, int], dict[str, object]] = {}

    # ---- ISO/TS 15066
    def terms(self, v_r: float) -> dict[str, float]:
        """Each term of S_p(v_r) in metres (the fixed part of Z_d)."""
        s = self.settings
        t_r, t_s = s.reaction_time_s, s.stopping_time_s
        if s.stopping_distance_m is None:
            s_s = v_r * t_s / 2
        else:
            s_s = s.stopping_distance_m * v_r / self.v_max
        return {
            "S_h": s.v_human_m_s * (t_r + t_s),
            "S_r": v_r * t_r,
            "S_s": s_s,
            "C": s.intrusion_m,
            "Z_d": s.position_uncertainty_m,
            "Z_r": s.robot_uncertainty_m,
        }

    def protective_distance(self, v_r: float) -> float:
        """S_p(v_r) = S_h + S_r + S_s + C + Z_d + Z_r, metres."""
        return sum(self.terms(v_r).values())

    def speed_fraction(self, distance_m: float) -> float:
        """v_r / v_max for the largest allowed v_r at this separation: 1 from S_p(v_max) on,
        rounded down to a level, below `min_speed` less than it (0 for rounded levels)."""
        if not distance_m >= 0:
            distance_m = 0.0
        if distance_m >= self.full_m:
            return 1.0
        if self.settings.speed_step > 0:
            for threshold, level in self._thresholds:
                if distance_m >= threshold:
                    return level
            return 0.0
        fixed = self.protective_distance(0.0)
        per_speed = self.protective_distance(1.0) - fixed
        if not per_speed > 0:  # T_r = T_s = 0: S_p is one distance, nothing in between
            return 0.0
        exact = (distance_m - fixed) / (per_speed * self.v_max)
        if distance_m >= self.stop_m:
            return min(max(exact, self.lowest), math.nextafter(1.0, 0.0))
        return min(max(exact, 0.0), math.nextafter(self.lowest, 0.0))

    # ---- placing people
    def _scale(self, width: int, height: int) -> tuple[float, float] | None:
        """Frame pixels -> calibration pixels, or None when the frame is another view."""
        size = self.settings.calibration.image_size
        if size is None:
            return 1.0, 1.0
        iw, ih = size
        if abs(width * ih - height * iw) > ASPECT_TOL * width * ih:
            return None
        return iw / width, ih / height

    def _mismatch_zone(self, width: int, height: int) -> str:
        iw, ih = self.settings.calibration.image_size or (0, 0)
        return f"separation: a {width}x{height} frame is not the calibrated {iw}x{ih} view"

    def place(self, det: Detection, width: int, height: int) -> Placement:
        """Where the person of `det` stands on the floor, or the fail-safe reason why not."""
        s = self.settings
        scale = self._scale(width, height)
        if scale is None:
            return Placement(self._mismatch_zone(width, height))
        if s.feet_cut_off == "stop" and det.y2 >= height - s.edge_margin_px:
            return Placement(self.cut_zone)
        sx, sy = scale
        x, y, w = self.map.to_floor((det.x1 + det.x2) / 2 * sx, det.y2 * sy)
        if not w > 0:
            return Placement(self.horizon_zone)
        bx, by = s.robot.base_m
        from_base = math.hypot(x - bx, y - by)
        if not from_base <= s.max_range_m:  # also NaN and inf (w near 0)
            return Placement(self.range_zone)
        uncertainty = s.foot_error_px * max(sx, sy) * self.map.metres_per_px(x, y, w)
        distance = max(0.0, from_base - s.robot.reach_m)
        return Placement(None, (x, y), distance, uncertainty)

    def zones(self, detections: list[Detection], width: int, height: int) -> list[ZoneHit]:
        hits: list[ZoneHit] = []
        for det in detections:
            where = self.place(det, width, height)
            if where.fault is not None:
                hits.append(ZoneHit(det, where.fault, Mode.STOP, self.lowest))
                continue
            speed = self.speed_fraction(where.distance_m - where.uncertainty_m)
            if speed >= 1.0:
                continue
            if speed < self.lowest or self.limit_zone is None:
                hits.append(ZoneHit(det, self.stop_zone, Mode.STOP, self.lowest))
            else:
                hits.append(ZoneHit(det, self.limit_zone, Mode.NORMAL, speed))
        return hits

    # ---- drawing
    def layout(self, width: int, height: int) -> dict[str, object]:
        key = (width, height)
        if key not in self._layouts:
            if len(self._layouts) >= 16:
                self._layouts.clear()
            self._layouts[key] = self._layout(width, height)
        return self._layouts[key]

    def _layout(self, width: int, height: int) -> dict[str, object]:
        w, h = float(width), float(height)
        scale = self._scale(width, height)
        if scale is None:
            frame = [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]
            return {self._mismatch_zone(width, height): {"level": "stop", "polygon": frame}}
        sx, sy = scale
        box = (-w * sx, -h * sy, 2 * w * sx, 2 * h * sy)
        """The frame and one frame's size around it, in calibration pixels."""

        def frame_px(polygon: Polygon) -> list[list[float]]:
            if len(polygon) < 3:  # nothing of it near the frame: a point off to the side
                return [[-w, -h]] * 3
            return [[round(u / sx, 2), round(v / sy, 2)] for u, v in polygon]

        s = self.settings
        out: dict[str, object] = {}
        if self.limit_zone is not None:
            disc = self._disc(s.robot.reach_m + self.full_m, box)
            out[self.limit_zone] = {"level": "normal", "polygon": frame_px(disc)}
        disc = self._disc(s.robot.reach_m + self.stop_m, box)
        out[self.stop_zone] = {"level": "stop", "polygon": frame_px(disc)}
        a, b, c = self.map.horizon()
        rect = [(box[0], box[1]), (box[2], box[1]), (box[2], box[3]), (box[0], box[3])]
        out[self.horizon_zone] = {"level": "stop", "polygon": frame_px(clip(rect, -a, -b, -c))}
        out[self.range_zone] = {"level": "stop", "polygon": frame_px(self._beyond(rect))}
        if s.feet_cut_off == "stop":
            top = h - s.edge_margin_px
            strip = [[0.0, top], [w, top], [w, h], [0.0, h]]
            out[self.cut_zone] = {"level": "stop", "polygon": strip}
        return out

    def _disc(self, radius: float, box: tuple[float, float, float, float]) -> Polygon:
        """The pixels within `radius` (+ the per-person Z_d there) of the base: the circle
        sampled on the floor, cut where the floor is behind or far from the camera, projected
        and clipped to `box`."""
        s = self.settings
        bx, by = s.robot.base_m
        floor: Polygon = []
        for i in range(CIRCLE_SAMPLES):
            angle = 2 * math.pi * i / CIRCLE_SAMPLES
            dx, dy = math.cos(angle), math.sin(angle)
            r = radius
            depth = self.map.depth(bx + r * dx, by + r * dy)
            if depth > IN_FRONT and s.foot_error_px > 0:  # one step toward where D - u = S
                x, y = bx + r * dx, by + r * dy
                r += s.foot_error_px * self.map.metres_per_px(x, y, 1 / depth)
                r = min(r, s.max_range_m)
            floor.append((bx + r * dx, by + r * dy))
        g1, g2, g3 = self.map.g[2]
        front = clip(floor, g1, g2, g3 - IN_FRONT)
        image = [self.map.to_image(x, y) for x, y in front]
        return clip_box(image, *box) if len(image) >= 3 else []

    def _beyond(self, rect: Polygon) -> Polygon:
        """Pixels surely beyond max_range: deeper than the deepest point of that circle."""
        s = self.settings
        bx, by = s.robot.base_m
        deepest = max(
            self.map.depth(
                bx + s.max_range_m * math.cos(2 * math.pi * i / CIRCLE_SAMPLES),
                by + s.max_range_m * math.sin(2 * math.pi * i / CIRCLE_SAMPLES),
            )
            for i in range(CIRCLE_SAMPLES)
        )
        if not deepest > 0:  # the whole circle behind the camera: everything in view is beyond
            return rect
        a, b, c = self.map.horizon()  # w = 1 / depth < 1 / deepest
        return clip(rect, -a, -b, 1 / deepest - c)


@hookimpl
def register_zoners(register: Register[Zoner]) -> None:
    register("separation", SeparationZoner, SeparationSettings)
