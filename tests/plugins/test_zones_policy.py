"""Property tests for the zoner and the policy: the safety rules hold for any input."""

from __future__ import annotations

import math

import pytest
from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings
from fencekit_plugins.zoners.vertical_three import VerticalThreeSettings, VerticalThreeZoner
from fencekit_plugins.zoners.whole_frame import WholeFrameSettings, WholeFrameZoner
from hypothesis import given, settings
from hypothesis import strategies as st

from fencekit.types import Detection, Mode, ZoneHit

W, H = 1280, 720


@st.composite
def boxes(draw) -> Detection:
    x1 = draw(st.floats(0, W - 1))
    x2 = draw(st.floats(x1, W))
    y1 = draw(st.floats(0, H - 1))
    y2 = draw(st.floats(y1, H))
    return Detection(x1, y1, x2, y2, draw(st.floats(0.01, 1.0)))


def zones_of(zoner: VerticalThreeZoner, det: Detection) -> set[str]:
    return {h.zone for h in zoner.zones([det], W, H)}


@given(boxes(), st.sampled_from(["overlap", "center", "bottom-center"]))
def test_every_box_lands_in_exactly_the_zones_its_rule_says(det, rule):
    zoner = VerticalThreeZoner(VerticalThreeSettings(rule=rule))
    left, right = W / 4, 3 * W / 4
    if rule == "overlap":
        expected = {
            name
            for name, inside in (
                ("attention-left", det.x1 < left),
                ("critical", det.x2 >= left and det.x1 <= right),
                ("attention-right", det.x2 > right),
            )
            if inside
        }
    else:
        cx = (det.x1 + det.x2) / 2
        expected = {
            "attention-left" if cx < left else "attention-right" if cx > right else "critical"
        }
    assert zones_of(zoner, det) == expected
    assert expected, "every box is in at least one zone"


@given(boxes())
def test_overlap_is_at_least_as_strict_as_center(det):
    strict = VerticalThreeZoner(VerticalThreeSettings(rule="overlap"))
    paper = VerticalThreeZoner(VerticalThreeSettings(rule="center"))
    level = lambda z: max(h.level for h in z.zones([det], W, H))  # noqa: E731
    assert level(strict) >= level(paper)


def test_boundary_box_from_shared_footage_is_critical_under_overlap():
    """worker_f0040: box x 105-168 in a 480 px frame straddles W/4 = 120 (SOURCES.md)."""
    det = Detection(105, 50, 168, 250, 0.9)
    overlap = VerticalThreeZoner(VerticalThreeSettings())
    center = VerticalThreeZoner(VerticalThreeSettings(rule="center"))
    assert {h.zone for h in overlap.zones([det], 480, 270)} == {"attention-left", "critical"}
    assert {h.zone for h in center.zones([det], 480, 270)} == {"critical"}


QUARTER, THREE_QUARTERS = W / 4, 3 * W / 4  # 320.0 and 960.0: exact in binary
NUDGE = 1e-3


@pytest.mark.parametrize(
    ("rule", "x1", "x2", "expected"),
    [
        # overlap: a box touching a band edge is in the critical band (>= and <=, not > and <)
        ("overlap", 100.0, QUARTER, {"attention-left", "critical"}),
        ("overlap", 100.0, QUARTER - NUDGE, {"attention-left"}),
        ("overlap", THREE_QUARTERS, 1100.0, {"critical", "attention-right"}),
        ("overlap", THREE_QUARTERS + NUDGE, 1100.0, {"attention-right"}),
        # center: the same boxes are at the sides (their centres are); a centre exactly on
        # an edge is critical
        ("center", 200.0, QUARTER, {"attention-left"}),
        ("center", THREE_QUARTERS, 1100.0, {"attention-right"}),
        ("center", QUARTER - 20, QUARTER + 20, {"critical"}),
        ("center", QUARTER - 20 - NUDGE, QUARTER + 20 - NUDGE, {"attention-left"}),
        ("center", THREE_QUARTERS - 20, THREE_QUARTERS + 20, {"critical"}),
        ("center", THREE_QUARTERS - 20 + NUDGE, THREE_QUARTERS + 20 + NUDGE, {"attention-right"}),
    ],
)
def test_the_critical_band_includes_its_edges(
    rule: str, x1: float, x2: float, expected: set[str]
) -> None:
    """A box ending exactly at W/4 or starting exactly at 3W/4 (the centre, for the centre
    rule): the edges belong to the critical band, so a person at the edge stops the arm."""
    zoner = VerticalThreeZoner(VerticalThreeSettings(rule=rule))
    assert zones_of(zoner, Detection(x1, 100.0, x2, 500.0, 0.9)) == expected


@given(boxes())
def test_whole_frame_stops_for_anyone(det):
    hits = WholeFrameZoner(WholeFrameSettings()).zones([det], W, H)
    assert [h.level for h in hits] == [Mode.STOP]


# --- policy -----------------------------------------------------------------------------

DET = Detection(0, 0, 10, 10, 0.9)
LEVELS = st.sampled_from([None, Mode.NORMAL, Mode.SLOW, Mode.STOP])


def hits_for(level: Mode | None) -> list[ZoneHit]:
    return [] if level is None else [ZoneHit(DET, f"zone-{level}", level)]


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.tuples(st.floats(0.001, 0.5), LEVELS, st.booleans()), min_size=1, max_size=80),
    st.floats(0, 5),
    st.floats(0, 3),
)
def test_policy_safety_rules(steps, t_buffer, stop_release):
    policy = PaperPolicy(PaperPolicySettings(t_buffer_s=t_buffer, stop_release_s=stop_release))
    now = 0.0
    last_slow = last_stop = -math.inf
    for dt, level, fault in steps:
        now += dt
        decision = policy.decide(hits_for(level), now, "camera lost" if fault else None)
        demanded = Mode.STOP if fault else (level or Mode.NORMAL)
        if demanded >= Mode.SLOW:
            last_slow = now
        if demanded == Mode.STOP:
            last_stop = now
        # escalation is immediate: STOP in the same frame a person enters critical
        assert decision.mode >= demanded
        if fault:
            assert decision.mode == Mode.STOP and "camera lost" in decision.reason
        # STOP is not released within stop_release_s
        if now - last_stop < stop_release:
            assert decision.mode == Mode.STOP
        # never NORMAL within T_buffer after any detection
        if now - last_slow < t_buffer:
            assert decision.mode != Mode.NORMAL
        # and nothing is held longer than the rules say
        quiet = now - last_slow >= t_buffer and now - last_stop >= stop_release
        if demanded == Mode.NORMAL and quiet:
            assert decision.mode == Mode.NORMAL


def test_paper_timeline_with_reasons():
    policy = PaperPolicy(PaperPolicySettings(t_buffer_s=3.0, stop_release_s=1.0))
    assert policy.decide([], 0.0, None).mode == Mode.NORMAL
    assert policy.decide(hits_for(Mode.SLOW), 1.0, None).mode == Mode.SLOW
    stop = policy.decide(hits_for(Mode.STOP), 2.0, None)
    assert stop.mode == Mode.STOP and "zone-stop" in stop.reason
    held = policy.decide(hits_for(Mode.SLOW), 2.5, None)
    assert held.mode == Mode.STOP and held.reason.startswith("holding STOP")
    assert policy.decide(hits_for(Mode.SLOW), 3.0, None).mode == Mode.SLOW
    assert policy.decide([], 5.9, None).mode == Mode.SLOW
    assert policy.decide([], 6.0, None).mode == Mode.NORMAL


def test_stop_release_zero_reproduces_the_paper():
    policy = PaperPolicy(PaperPolicySettings(stop_release_s=0.0))
    policy.decide(hits_for(Mode.STOP), 1.0, None)
    assert policy.decide(hits_for(Mode.SLOW), 1.01, None).mode == Mode.SLOW
