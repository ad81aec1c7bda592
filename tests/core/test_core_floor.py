"""The core owns the floor: no command is below what this frame's zone hits demand.

A policy may hold a stricter mode for longer (T_buffer, stop_release); it may never answer
more leniently than the hits in front of it. A zoner may not leave out a person its own
layout puts in a zone, and a tracker may not drop a box the detector saw. Each of these is a
contract breach: a fault, STOP, and the audit names the plugin.
"""

from __future__ import annotations

import pytest
from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings
from fencekit_plugins.zoners.polygons import PolygonsSettings, PolygonsZoner
from fencekit_plugins.zoners.vertical_three import VerticalThreeSettings, VerticalThreeZoner
from fencekit_plugins.zoners.whole_frame import WholeFrameSettings, WholeFrameZoner
from hypothesis import example, given, settings
from hypothesis import strategies as st
from loop_doubles import Detector, H, Replay, W, pipeline, records

from fencekit.contracts import (
    ContractViolation,
    check_decision_floor,
    check_hits_cover_layout,
    check_layout,
)
from fencekit.types import Decision, Detection, Mode, ZoneHit

CRITICAL = Detection(300.0, 50.0, 340.0, 300.0, 0.9)
"""A person in the middle band of the vertical-three zoner (STOP)."""
ATTENTION = Detection(10.0, 50.0, 60.0, 300.0, 0.9)

MODES = st.sampled_from(list(Mode))
SPEEDS = st.floats(0.01, 1.0)
HITS = st.lists(
    st.builds(
        lambda level, speed: ZoneHit(CRITICAL, f"zone-{int(level)}", level, speed), MODES, SPEEDS
    ),
    max_size=4,
)


@given(hits=HITS, mode=MODES, speed=SPEEDS)
@example(hits=[ZoneHit(CRITICAL, "critical", Mode.STOP)], mode=Mode.SLOW, speed=1.0)
@example(hits=[ZoneHit(CRITICAL, "slow", Mode.SLOW, 0.5)], mode=Mode.SLOW, speed=0.5)
@example(hits=[ZoneHit(CRITICAL, "slow", Mode.SLOW, 0.5)], mode=Mode.SLOW, speed=0.5000001)
@example(hits=[ZoneHit(CRITICAL, "slow", Mode.SLOW, 0.5)], mode=Mode.STOP, speed=1.0)
def test_a_decision_passes_exactly_when_it_is_at_or_above_the_hits_floor(hits, mode, speed):
    decision = Decision(mode, "test", speed)
    demanded = max((h.level for h in hits), default=Mode.NORMAL)
    allowed = min((h.speed for h in hits), default=1.0)
    lenient = mode < demanded or (mode != Mode.STOP and speed > allowed + 1e-9)
    if lenient:
        with pytest.raises(ContractViolation, match="floor"):
            check_decision_floor(decision, hits)
    else:
        assert check_decision_floor(decision, hits) is decision


class LenientPolicy(PaperPolicy):
    """Well-formed but wrong: a person in the critical zone, and it answers `mode`."""

    def __init__(self, mode: Mode, speed: float = 1.0):
        super().__init__(PaperPolicySettings())
        self.mode, self.speed = mode, speed

    def decide(self, hits, now, fault):
        real = super().decide(hits, now, fault)
        return real if fault else Decision(self.mode, "I know better", self.speed)


@pytest.mark.parametrize("mode", [Mode.NORMAL, Mode.SLOW])
def test_a_policy_below_the_floor_never_moves_the_arm_and_the_audit_names_it(
    tmp_path, registry, mode
):
    """The reproduction: a policy answering NORMAL (or SLOW) with a person in `critical`
    had its move sent (the robot got NORMAL d=0.5 with a person in the zone)."""
    detector = Detector({i: [CRITICAL] for i in range(3, 8)})
    run, robot, results = pipeline(tmp_path, registry, detector, Replay(12))
    run.stages.policy = LenientPolicy(mode)
    run.run()
    for r in results[3:8]:
        assert r.decision.mode == Mode.STOP, r.decision
        assert any("policy 'paper' returned" in f and "floor" in f for f in r.faults), r.faults
    during = [c for _, c in robot.received if 3 <= c.frame_index < 8]
    assert during and all(c.mode == Mode.STOP for c in during), during
    faults = [r for r in records(tmp_path / "audit.jsonl") if r["kind"] == "fault"]
    assert any("policy 'paper'" in r["cause"] and "critical" in r["cause"] for r in faults)


def test_a_policy_faster_than_a_zone_allows_is_below_the_floor(tmp_path, registry):
    class FastZoner(VerticalThreeZoner):
        def zones(self, detections, width, height):
            return [ZoneHit(d, "limit", Mode.NORMAL, 0.4) for d in detections]

        def layout(self, width, height):
            frame = [[0, 0], [width, 0], [width, height], [0, height]]
            return {"limit": {"level": "normal", "polygon": frame}}

    run, _, results = pipeline(tmp_path, registry, Detector({2: [ATTENTION]}), Replay(4))
    run.stages.zoner = FastZoner(VerticalThreeSettings())
    run.lanes[0].camera.zoner = run.stages.zoner
    run.stages.policy = LenientPolicy(Mode.NORMAL, 1.0)
    run.run()
    assert results[2].decision.mode == Mode.STOP
    assert any("speed floor" in f for f in results[2].faults), results[2].faults


class ForgetfulZoner(VerticalThreeZoner):
    """Well-formed but wrong: says nobody is anywhere, while its layout has the bands."""

    def zones(self, detections, width, height):
        return []


def test_a_zoner_that_leaves_out_a_person_its_layout_places_is_a_fault(tmp_path, registry):
    run, robot, results = pipeline(tmp_path, registry, Detector({2: [CRITICAL]}), Replay(4))
    run.lanes[0].camera.zoner = ForgetfulZoner(VerticalThreeSettings())
    run.run()
    assert results[2].decision.mode == Mode.STOP
    assert any("zoner" in f and "own layout" in f for f in results[2].faults), results[2].faults
    assert [c.mode for _, c in robot.received if c.frame_index == 2] in ([], [Mode.STOP])
    assert results[1].faults == [] and results[3].faults == [], "nobody there: no fault"


BOXES = st.builds(
    lambda x, y, w, h: Detection(x, y, min(x + w, W), min(y + h, H), 0.9),
    st.floats(0, W - 2),
    st.floats(0, H - 2),
    st.floats(1, W),
    st.floats(1, H),
)


@pytest.mark.parametrize(
    "zoner",
    [
        VerticalThreeZoner(VerticalThreeSettings()),
        VerticalThreeZoner(VerticalThreeSettings(rule="center")),
        VerticalThreeZoner(VerticalThreeSettings(rule="bottom-center")),
        WholeFrameZoner(WholeFrameSettings()),
        PolygonsZoner(
            PolygonsSettings.model_validate(
                {
                    "anchor": "bottom-center",
                    "zones": {
                        "robot": {"level": "stop", "polygon": [[0.3, 0.2], [0.7, 0.2], [0.5, 0.9]]},
                        "near": {"level": "slow", "polygon": [[0, 0], [1, 0], [1, 1], [0, 1]]},
                    },
                }
            )
        ),
    ],
    ids=["overlap", "center", "bottom-center", "whole-frame", "polygons"],
)
@settings(max_examples=60, deadline=None)
@given(boxes=st.lists(BOXES, max_size=4))
@example(boxes=[Detection(W / 4 - 40, 50.0, W / 4, 300.0, 0.9)])  # ends on the band's edge
@example(boxes=[Detection(3 * W / 4, 50.0, 3 * W / 4 + 40, 300.0, 0.9)])
def test_the_built_in_zoners_always_agree_with_their_own_layout(zoner, boxes):
    hits = zoner.zones(boxes, W, H)
    check_hits_cover_layout(hits, boxes, check_layout(zoner.layout(W, H)), W, H)


def test_the_layout_check_catches_a_person_left_out_and_only_then():
    zones = check_layout(VerticalThreeZoner(VerticalThreeSettings()).layout(W, H))
    with pytest.raises(ContractViolation, match="critical"):
        check_hits_cover_layout([], [CRITICAL], zones, W, H)
    with pytest.raises(ContractViolation, match="attention-left"):
        check_hits_cover_layout([], [ATTENTION], zones, W, H)
    lower = [ZoneHit(CRITICAL, "critical", Mode.SLOW)]
    with pytest.raises(ContractViolation, match="demand slow"):
        check_hits_cover_layout(lower, [CRITICAL], zones, W, H)
    right = [ZoneHit(CRITICAL, "critical", Mode.STOP)]
    check_hits_cover_layout(right, [CRITICAL], zones, W, H)
    on_edge = Detection(W / 4 - 1.0, 50.0, W / 4 + 1.0, 300.0, 0.9)  # centre on the line
    check_hits_cover_layout([], [on_edge], zones, W, H)  # left to the zoner's own rule
