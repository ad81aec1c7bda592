"""The polygons zoner under hostile zones and people (ZONES.md).

A hostile config (polygons that are no polygon, collinear, duplicated, folded, crossed or over
the caps; names, levels, inertia, units, anchor or frame of the wrong kind) is error lines
naming their YAML paths under `zoner`, never a traceback, or it builds a zoner that runs. A
relative zone's answers change neither with a point added in the middle of an edge nor with
the frame size. Inertia only delays leaving a zone and forgets a track N frames after it left.
The largest config (64 zones of 64 points) gives each of 10,000 people the hits they get when
judged alone.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, ClassVar

import numpy as np
import pytest
from fencekit_plugins.zoners.polygons import PolygonsSettings, PolygonsZoner
from hostile_values import HOSTILE_NUMBERS, SOURCE, SQUARE, H, W, config_lines, polygons
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, rule

from fencekit.contracts import check_zone_hits
from fencekit.types import Detection

HOSTILE_ZONES = st.one_of(
    st.sampled_from(HOSTILE_NUMBERS).map(lambda v: {"a": {"level": "stop", "polygon": v}}),
    st.sampled_from(HOSTILE_NUMBERS).map(
        lambda v: {"a": {"level": "stop", "polygon": [[v, 0.5], *SQUARE[1:]]}}
    ),
    st.sampled_from(HOSTILE_NUMBERS).map(
        lambda v: {"a": {"level": "stop", "polygon": SQUARE, "inertia": v}}
    ),
    st.sampled_from([*HOSTILE_NUMBERS, "STOP", "halt", "critical"]).map(
        lambda v: {"a": {"level": v, "polygon": SQUARE}}
    ),
    st.sampled_from(
        [1, None, True, 1.5, "", "x" * 10_000, "a\nb", "\x00", " ", "ü" * 65, ("a",)]
    ).map(lambda name: {name: {"level": "stop", "polygon": SQUARE}}),
    st.sampled_from(
        [
            [[0.1, 0.1], [0.2, 0.2], [0.3, 0.3]],  # collinear only: zero area
            [[0.1, 0.1], [0.5, 0.1], [0.5, 0.1], [0.5, 0.5]],  # a duplicate point
            [[0.1, 0.1], [0.5, 0.1], [0.3, 0.1], [0.3, 0.5]],  # folds back along an edge
            [[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]],  # a bow tie
            [[0.5, 0.5]] * 3,
            [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.0, 0.0]],  # closed by hand
            [[i / 300, 0.5 + 0.4 * (i % 2)] for i in range(257)],  # 257 points
        ]
    ).map(lambda poly: {"a": {"level": "stop", "polygon": poly}}),
    st.just({f"z{i}": {"level": "slow", "polygon": SQUARE} for i in range(65)}),
    st.just(  # 17 zones x 250 points: 4250 > 4096 in all
        {
            f"z{i}": {
                "level": "slow",
                "polygon": [
                    [0.5 + 0.4 * math.cos(k / 40), 0.5 + 0.4 * math.sin(k / 40)]
                    for k in range(250)
                ],
            }
            for i in range(17)
        }
    ),
)  # fmt: skip


@pytest.mark.filterwarnings("error::RuntimeWarning")  # an overflow is a bug here too
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    HOSTILE_ZONES,
    st.fixed_dictionaries(
        {},
        optional={
            "units": st.sampled_from(["relative", "pixels", "metres", None, True]),
            "anchor": st.sampled_from(["overlap", "feet", None, 1]),
            "frame": st.sampled_from(
                [None, {"width": 1280, "height": 720}, {"width": True, "height": 1},
                 {"width": 10**400, "height": 1}, {"width": 0, "height": 1}, [1280, 720]]
            ),
        },
    ),
)  # fmt: skip
def test_a_hostile_polygons_config_is_lines_naming_paths_never_a_traceback(
    zones: Any, over: dict[str, Any]
) -> None:
    """Every error names its YAML path (ZONES.md): whatever the zones, names, levels,
    inertia, units, anchor or frame, parse_config gives error lines under `zoner.`, each one
    line of bounded length, or accepts a config whose zoner then builds and runs."""
    lines = config_lines({"source": SOURCE, "zoner": polygons(zones, **over)})
    if lines is None:
        options = {k: v for k, v in polygons(zones, **over).items() if k != "plugin"}
        z = PolygonsZoner(PolygonsSettings.model_validate(options))
        frame = z.settings.frame
        w, h = (frame.width, frame.height) if frame else (W, H)
        z.zones([Detection(0.0, 0.0, float(w), float(h), 0.9)], w, h)
        return
    assert lines and all(line.startswith("zoner") for line in lines), lines
    assert all("\n" not in line and len(line) <= 400 for line in lines), lines


GRID = 64
"""Zone points and boxes on a 1/64 grid: every product in the geometry is exact, so an
answer can only change if the rule does."""


@st.composite
def grid_polygon(draw: Any) -> list[tuple[float, float]]:
    """A star-shaped polygon (so simple) on the grid: angles sorted around a centre."""
    n = draw(st.integers(3, 9))
    cx, cy = draw(st.integers(20, 44)), draw(st.integers(20, 44))
    angles = sorted(draw(st.lists(st.integers(0, 359), min_size=n, max_size=n, unique=True)))
    radii = draw(st.lists(st.integers(4, 19), min_size=n, max_size=n))
    points = []
    for a, r in zip(angles, radii, strict=True):
        x = cx + round(r * math.cos(math.radians(a)))
        y = cy + round(r * math.sin(math.radians(a)))
        points.append((x / GRID, y / GRID))
    from fencekit_plugins.zoners.polygons import polygon_problem

    assume(polygon_problem(np.asarray(points)) is None)
    return points


def grid_box(draw: Any) -> tuple[float, float, float, float]:
    c = st.integers(-8, GRID + 8)
    x1, x2 = sorted((draw(c), draw(c)))
    y1, y2 = sorted((draw(c), draw(c)))
    return x1 / GRID, y1 / GRID, x2 / GRID, y2 / GRID


def zoner_of(polys: list[list[tuple[float, float]]], anchor: str, **zone: Any) -> PolygonsZoner:
    zones = {f"z{i}": {"level": "stop", "polygon": p, **zone} for i, p in enumerate(polys)}
    return PolygonsZoner(PolygonsSettings.model_validate({"zones": zones, "anchor": anchor}))


def hit_set(z: PolygonsZoner, people: list[Detection], w: int, h: int) -> set[tuple[int, str]]:
    hits = check_zone_hits(z.zones(people, w, h), people)
    index = {id(d): i for i, d in enumerate(people)}
    return {(index[id(hit.detection)], hit.zone) for hit in hits}


ANCHORS = st.sampled_from(["overlap", "center", "bottom-center"])


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(grid_polygon(), min_size=1, max_size=3), ANCHORS, st.data())
def test_collinear_points_on_an_edge_and_the_frame_size_change_no_answer(
    polys: list[list[tuple[float, float]]], anchor: str, data: Any
) -> None:
    """Two metamorphic laws of a relative zone: a point added in the middle of an edge (a
    collinear run) changes no answer, and neither does the frame (1x1, 1280x720, 4K, a
    16384-wide strip), boxes scaled with it; people at vertices, on edges and on the frame's
    border included."""
    boxes_rel = [grid_box(data.draw) for _ in range(data.draw(st.integers(1, 8)))]
    corners = [p for poly in polys for p in poly][:4]  # a point exactly on a vertex
    boxes_rel += [(x, y, x, y) for x, y in corners]
    runs = [
        [q for i, p in enumerate(poly) for q in (p, _mid(p, poly[(i + 1) % len(poly)]))]
        for poly in polys
    ]
    plain, dense = zoner_of(polys, anchor), zoner_of(runs, anchor)
    answers = set()
    for w, h in [(1, 1), (1280, 720), (3840, 2160), (16384, 1)]:
        people = [Detection(x1 * w, y1 * h, x2 * w, y2 * h, 0.9) for x1, y1, x2, y2 in boxes_rel]
        a, b = hit_set(plain, people, w, h), hit_set(dense, people, w, h)
        assert a == b, (w, h, a ^ b)
        answers.add(frozenset(a))
    assert len(answers) == 1, answers


def _mid(p: tuple[float, float], q: tuple[float, float]) -> tuple[float, float]:
    return (p[0] + q[0]) / 2, (p[1] + q[1]) / 2


class InertiaMachine(RuleBasedStateMachine):
    """Tracked people walk in and out of two zones with inertia N (and an untracked one
    wanders), frames come with people missing; after every frame the inertia zoner's hits
    are a model's: geometrically in (the same zoner with inertia 0: entering is never
    delayed), or the track was in that zone, by any of its boxes, at most N frames ago
    (ZONES.md: held until outside for N consecutive frames, then released). Its state stays
    within the tracks inside in the last N + 1 frames."""

    ZONES: ClassVar[list[list[tuple[float, float]]]] = [
        [(0.25, 0.25), (0.5, 0.25), (0.5, 0.75), (0.25, 0.75)],
        [(0.5, 0.25), (0.75, 0.25), (0.75, 0.75), (0.5, 0.75)],
    ]

    @initialize(n=st.sampled_from([1, 2, 5, 300]), anchor=ANCHORS)
    def start(self, n: int, anchor: str) -> None:
        self.n = n
        self.held = zoner_of(self.ZONES, anchor, inertia=n)
        self.plain = zoner_of(self.ZONES, anchor)
        self.people: dict[int | None, Detection] = {}
        self.calls = 0
        self.last_in: dict[tuple[int, str], int] = {}

    @rule(track=st.sampled_from([1, 2, 3, None]), x=st.integers(0, 64), w=st.integers(0, 8))
    def moves(self, track: int | None, x: int, w: int) -> None:
        self.people[track] = Detection(
            x / GRID * W, 0.4 * H, (x + w) / GRID * W, 0.6 * H, 0.9, track_id=track
        )

    @rule(track=st.sampled_from([1, 2, 3, None]))
    def leaves(self, track: int | None) -> None:
        self.people.pop(track, None)

    @rule(predicted=st.booleans(), miss=st.sets(st.sampled_from([1, 2, 3])))
    def frame(self, predicted: bool, miss: set[int]) -> None:
        people = [d for t, d in self.people.items() if t not in miss]
        if predicted:  # a tracker's second box for the same track, further right
            people += [replace(d, x2=d.x2 + 40, origin="predicted") for d in people if d.track_id]
        self.calls += 1
        got = hit_set(self.held, people, W, H)
        geometric = hit_set(self.plain, people, W, H)
        assert geometric <= got, "inertia delayed entering a zone"
        expected = set(geometric)
        for i, d in enumerate(people):
            for zone in ("z0", "z1"):
                at = self.last_in.get((d.track_id, zone)) if d.track_id is not None else None
                if at is not None and self.calls - at <= self.n:
                    expected.add((i, zone))
        assert got == expected, (got ^ expected, self.calls)
        for i, zone in geometric:
            track = people[i].track_id
            if track is not None:
                self.last_in[(track, zone)] = self.calls
        assert len(self.held.inside_at) <= 2 * 3  # (track, zone) pairs: 3 tracks, 2 zones
        assert all(self.calls - at <= self.n for at in self.held.inside_at.values())


InertiaMachine.TestCase.settings = settings(
    max_examples=40, stateful_step_count=30, deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)  # fmt: skip
test_inertia_only_delays_leaving_and_forgets_after_n_frames = InertiaMachine.TestCase


def test_ten_thousand_people_in_the_largest_config_get_the_answers_each_gets_alone() -> None:
    """64 zones x 64 points (the caps), 10,000 people (the detector contract's cap): the
    chunked pass gives every person the hits they get when judged alone."""
    rng = np.random.default_rng(13)
    zones = {}
    for i in range(64):
        cx, cy = (i % 8 + 0.5) / 8, (i // 8 + 0.5) / 8
        angle = np.sort(rng.uniform(0, 2 * np.pi, 64))
        radius = rng.uniform(0.02, 0.06, 64)
        poly = np.c_[cx + radius * np.cos(angle), cy + radius * np.sin(angle)].clip(0, 1)
        zones[f"z{i}"] = {"level": "slow" if i % 2 else "stop", "polygon": poly.tolist()}
    for anchor in ("overlap", "bottom-center"):
        z = PolygonsZoner(PolygonsSettings.model_validate({"zones": zones, "anchor": anchor}))
        x = rng.uniform(-50, W + 50, 10_000)
        y = rng.uniform(-50, H + 50, 10_000)
        people = [
            Detection(float(a), float(b), float(a) + 30, float(b) + 60, 0.9)
            for a, b in zip(x, y, strict=True)
        ]
        everyone = hit_set(z, people, W, H)
        for i in range(0, 10_000, 97):
            alone = {(i, zone) for _, zone in hit_set(z, [people[i]], W, H)}
            assert {hz for hz in everyone if hz[0] == i} == alone, i
