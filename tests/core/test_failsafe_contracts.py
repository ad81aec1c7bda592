"""fencekit.contracts at its edges: what is just inside a contract passes, just outside fails."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from fencekit.contracts import (
    ContractViolation,
    check_decision,
    check_detections,
    check_robot_state,
    check_zone_hits,
    show,
)
from fencekit.errors import StageFault
from fencekit.types import Decision, Detection, Mode, RobotState, ZoneHit

W, H = 640, 360


def box(x1=10.0, y1=20.0, x2=60.0, y2=300.0, score=0.9, **kw) -> Detection:
    return Detection(x1, y1, x2, y2, score, **kw)


INSIDE = [
    box(score=0.0),
    box(score=1.0),
    box(x1=30.0, x2=30.0),  # zero width
    box(y1=40.0, y2=40.0),
    box(x1=-50.0, x2=0.0),  # touches the left edge
    box(x1=W, x2=W + 10.0),  # touches the right edge
    box(y1=-10.0, y2=0.0),
    box(y1=H, y2=H + 1.0),
    box(x1=np.float32(1.5), score=np.float64(0.5)),
    box(class_id=np.int64(3)),
]
OUTSIDE = [
    box(score=math.nextafter(1.0, 2.0)),
    box(score=math.nextafter(0.0, -1.0)),
    box(x1=30.0, x2=math.nextafter(30.0, 0.0)),
    box(y1=40.0, y2=math.nextafter(40.0, 0.0)),
    box(x1=-50.0, x2=math.nextafter(0.0, -1.0)),
    box(x1=math.nextafter(W, W + 1.0), x2=W + 10.0),
    box(y1=-10.0, y2=math.nextafter(0.0, -1.0)),
    box(y1=math.nextafter(H, H + 1.0), y2=H + 1.0),
    box(x1="12.5"),
    box(x1=None),
    box(x1=True),
    box(y2=10**400),
    box(score=float("nan")),
    box(class_id=1.0),
    box(class_id=False),
    box(label=None),
    box(label="x" * 10_000),
]


@pytest.mark.parametrize("detection", INSIDE, ids=range(len(INSIDE)))
def test_detections_just_inside_the_contract_pass(detection):
    assert check_detections([detection], W, H) == [detection]


@pytest.mark.parametrize("detection", OUTSIDE, ids=range(len(OUTSIDE)))
def test_detections_just_outside_the_contract_fail(detection):
    with pytest.raises(ContractViolation) as info:
        check_detections([detection], W, H)
    assert "\n" not in str(info.value) and len(str(info.value)) < 200


@pytest.mark.parametrize("value", [None, (), {}, "[]", np.zeros((0, 6)), [None]])
def test_only_a_list_of_detections_is_a_detector_answer(value):
    with pytest.raises(ContractViolation):
        check_detections(value, W, H)


def test_a_violation_is_a_stage_fault():
    assert issubclass(ContractViolation, StageFault)


def test_zone_hits_must_be_about_the_given_detections_with_a_mode_level():
    d = box()
    assert check_zone_hits([ZoneHit(d, "critical", Mode.STOP)], [d])
    for bad in (
        [ZoneHit(box(), "critical", Mode.STOP)],  # an equal box, not one it was given
        [ZoneHit(d, "critical", 2)],
        [ZoneHit(d, None, Mode.SLOW)],
        [d],
        None,
    ):
        with pytest.raises(ContractViolation):
            check_zone_hits(bad, [d])


def test_a_decision_has_a_mode_and_a_reason():
    assert check_decision(Decision(Mode.SLOW, "side")).mode == Mode.SLOW
    for bad in (None, Decision(1, "x"), Decision(Mode.STOP, None), "stop", Mode.STOP):
        with pytest.raises(ContractViolation):
            check_decision(bad)


def test_a_robot_state_has_sane_fields():
    good = RobotState(t=1.0, q=(0.1,) * 6, extra={"rtde_age_ms": 1.5, "phase": "moving"})
    assert check_robot_state(good) is good
    for bad in (
        None,
        {"t": 1.0},
        RobotState(t=float("nan")),
        RobotState(t=1.0, q=(float("inf"),)),
        RobotState(t=1.0, moving=1),
        RobotState(t=1.0, legs_completed=-1),
        RobotState(t=1.0, fault=3),
        RobotState(t=1.0, extra={"x": object()}),
    ):
        with pytest.raises(ContractViolation):
            check_robot_state(bad)


@given(st.one_of(st.integers(), st.text(), st.binary(), st.lists(st.integers()), st.floats()))
@example(10**100_000)
@example("x" * 1_000_000)
@example(list(range(1_000_000)))
@example(np.zeros((2000, 2000)))
def test_show_is_short_for_any_value(value):
    assert len(show(value)) <= 80
    assert len(show(value, 20)) <= 20
