"""The conformance kit itself: broken plugins fail it naming the rule; the example passes it.

Each broken plugin below breaks exactly one rule. They run in one pytest subprocess (pytester),
as a plugin author's tests would, and each failure must name the plugin and the rule.
"""

from __future__ import annotations

import functools
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import modules_loaded_by
from hypothesis import given, settings
from hypothesis import strategies as st

from fencekit.testing import DetectorRules, PolicyRules, RobotRules, ZonerRules, installed_registry

pytest_plugins = ["pytester"]

EXAMPLE_TESTS = (
    Path(__file__).resolve().parents[2] / "examples" / "fencekit-polygon-zoner" / "tests"
)

BROKEN = textwrap.dedent(
    '''
    import os
    import threading
    import time

    import fencekit.testing._checks
    from fencekit.testing import check_detector, check_policy, check_robot, check_zoner
    from fencekit.types import Decision, Mode, RobotState, ZoneHit


    # --- zoners ------------------------------------------------------------------------
    class EdgeDroppingZoner:
        def zones(self, detections, width, height):
            inside = [d for d in detections if 0 < d.x1 and d.x2 < width]
            return [ZoneHit(d, "cell", Mode.STOP) for d in inside]

        def layout(self, width, height):
            return {"cell": [0, width]}


    class IntLevelZoner(EdgeDroppingZoner):
        def zones(self, detections, width, height):
            return [ZoneHit(d, "cell", 2) for d in detections]


    class CrowdZoner(EdgeDroppingZoner):
        """A crowd lowers everyone to SLOW: one person hides another."""

        def zones(self, detections, width, height):
            level = Mode.STOP if len(detections) == 1 else Mode.SLOW
            return [ZoneHit(d, "cell", level) for d in detections]


    class NamelessLayoutZoner(EdgeDroppingZoner):
        def zones(self, detections, width, height):
            return [ZoneHit(d, "cell", Mode.STOP) for d in detections]

        def layout(self, width, height):
            return {"zones": 1}


    class InsideOutZoner(NamelessLayoutZoner):
        """SLOW in the middle, STOP at the sides, while declaring the middle strictest."""

        def zones(self, detections, width, height):
            middle = lambda d: abs((d.x1 + d.x2) / 2 - width / 2) < width / 4  # noqa: E731
            return [ZoneHit(d, "cell", Mode.SLOW if middle(d) else Mode.STOP) for d in detections]

        def layout(self, width, height):
            return {"cell": [0, width]}


    def test_zoner_dropping_edge_boxes():
        check_zoner(EdgeDroppingZoner())


    def test_zoner_with_int_levels():
        check_zoner(IntLevelZoner())


    def test_zoner_where_a_crowd_lowers_the_mode():
        check_zoner(CrowdZoner())


    def test_zoner_whose_layout_names_no_zone():
        check_zoner(NamelessLayoutZoner())


    def test_zoner_declared_monotone_but_inside_out():
        check_zoner(InsideOutZoner(), monotone_toward=(0.5, None))


    # --- policies ----------------------------------------------------------------------
    class Demanded:
        def decide(self, hits, now, fault):
            return Decision(max((h.level for h in hits), default=Mode.NORMAL), "demanded")


    class FaultBlindPolicy(Demanded):
        """Ignores faults: with nobody in view during a fault, it answers NORMAL."""


    class OneFrameLatePolicy(Demanded):
        """Never de-escalates, but a new demand shows only on the next call."""

        def __init__(self):
            self.previous = self.latched = Mode.NORMAL

        def decide(self, hits, now, fault):
            mode = Mode.STOP if fault else max(self.latched, self.previous)
            self.previous = super().decide(hits, now, None).mode
            self.latched = max(self.latched, mode)
            return Decision(mode, "one frame late")


    class ShortHoldPolicy(Demanded):
        """Keeps STOP 0.5 s after the last critical hit, declaring 1 s."""

        def __init__(self):
            self.last_stop = -1e18

        def decide(self, hits, now, fault):
            demanded = Mode.STOP if fault else super().decide(hits, now, None).mode
            if demanded == Mode.STOP:
                self.last_stop = now
            held = Mode.STOP if now - self.last_stop < 0.5 else Mode.NORMAL
            return Decision(max(demanded, held), "short hold")


    class ForgetfulPolicy(Demanded):
        """No hold at all: STOP, then NORMAL in the same instant."""

        def decide(self, hits, now, fault):
            return Decision(Mode.STOP if fault else super().decide(hits, now, None).mode, "x")


    def test_policy_de_escalating_during_a_fault():
        check_policy(FaultBlindPolicy)


    def test_policy_escalating_one_frame_late():
        check_policy(OneFrameLatePolicy)


    def test_policy_releasing_before_its_declared_hold():
        check_policy(ShortHoldPolicy, holds={Mode.STOP: 1.0})


    def test_policy_releasing_within_the_same_instant():
        check_policy(ForgetfulPolicy)


    # --- robots ------------------------------------------------------------------------
    class ToyArm:
        """A correct toy arm: moving from a move until a STOP or halt."""

        def __init__(self):
            self.moving = False
            self.closed = False

        def connect(self):
            pass

        def execute(self, command):
            if self.closed:
                raise RuntimeError("closed")
            self.moving = command.mode != Mode.STOP

        def halt(self, reason):
            self.moving = False

        def poll(self, now):
            return RobotState(t=now, moving=self.moving)

        def close(self):
            self.closed = True


    class SilentAfterClose(ToyArm):
        def execute(self, command):
            self.moving = command.mode != Mode.STOP and not self.closed


    class StopIgnoringArm(ToyArm):
        def execute(self, command):
            self.moving = self.moving or command.mode != Mode.STOP


    class BusyArm(ToyArm):
        """halt() refuses while poll() runs: not safe from another thread."""

        def __init__(self):
            super().__init__()
            self.lock = threading.Lock()

        def poll(self, now):
            with self.lock:
                time.sleep(0.0005)
                return super().poll(now)

        def halt(self, reason):
            if not self.lock.acquire(blocking=False):
                raise RuntimeError("busy")
            self.moving = False
            self.lock.release()


    def test_toy_arm_passes():
        check_robot(ToyArm)


    def test_robot_accepting_commands_after_close():
        check_robot(SilentAfterClose)


    def test_robot_ignoring_stop():
        check_robot(StopIgnoringArm, stop_within_s=0.2)


    def test_robot_whose_halt_is_not_thread_safe():
        check_robot(BusyArm)


    # --- detectors ---------------------------------------------------------------------
    class NoneDetector:
        def detect(self, frame):
            return None


    class OverconfidentDetector:
        def detect(self, frame):
            from fencekit.types import Detection

            return [Detection(0, 0, frame.width, frame.height, 1.5)]


    class TinyFrameCrash:
        def detect(self, frame):
            return [] if frame.width > 1 else 1 / 0


    class Scribbler:
        def detect(self, frame):
            frame.pixels[0, 0] = 255 - frame.pixels[0, 0]
            return []


    def test_detector_returning_none():
        check_detector(NoneDetector())


    def test_detector_with_scores_over_one():
        check_detector(OverconfidentDetector())


    def test_detector_crashing_on_a_1x1_frame():
        check_detector(TinyFrameCrash())


    def test_detector_drawing_on_the_frame():
        check_detector(Scribbler())


    # --- the pytest plugin -------------------------------------------------------------
    def test_kit_assertions_are_rewritten():
        loader = fencekit.testing._checks.__loader__
        assert type(loader).__name__ == "AssertionRewritingHook"


    def test_the_fixtures_build_plugins(fencekit_registry, fencekit_plugin):
        assert "vertical-three" in fencekit_registry.names("zoners")
        check_zoner(fencekit_plugin("zoner", "whole-frame"), max_examples=5)


    def test_the_budget_option_reaches_the_kit():
        assert os.environ["FENCEKIT_MAX_EXAMPLES"] == "15"
        assert fencekit.testing._checks._budget(None, "zoner") == 15
    '''
)

MUTATIONS = {
    "test_zoner_dropping_edge_boxes": ("EdgeDroppingZoner", ZonerRules.EVERY_BOX),
    "test_zoner_with_int_levels": ("IntLevelZoner", "level is not a Mode"),
    "test_zoner_where_a_crowd_lowers_the_mode": ("CrowdZoner", ZonerRules.ALONE),
    "test_zoner_whose_layout_names_no_zone": ("NamelessLayoutZoner", ZonerRules.LAYOUT),
    "test_zoner_declared_monotone_but_inside_out": ("InsideOutZoner", "monotone: moving a box"),
    "test_policy_de_escalating_during_a_fault": ("FaultBlindPolicy", PolicyRules.FAULT),
    "test_policy_escalating_one_frame_late": ("OneFrameLatePolicy", PolicyRules.ESCALATION),
    "test_policy_releasing_before_its_declared_hold": (
        "ShortHoldPolicy",
        "de-escalation only after the holds: stop is kept 1 s",
    ),
    "test_policy_releasing_within_the_same_instant": ("ForgetfulPolicy", PolicyRules.INSTANT),
    "test_robot_accepting_commands_after_close": ("SilentAfterClose", RobotRules.CLOSED),
    "test_robot_ignoring_stop": ("StopIgnoringArm", "STOP => not moving"),
    "test_robot_whose_halt_is_not_thread_safe": ("BusyArm", RobotRules.HALT_THREAD),
    "test_detector_returning_none": ("NoneDetector", DetectorRules.NONE),
    "test_detector_with_scores_over_one": ("OverconfidentDetector", "score outside [0, 1]"),
    "test_detector_crashing_on_a_1x1_frame": ("TinyFrameCrash", DetectorRules.EXTREME),
    "test_detector_drawing_on_the_frame": ("Scribbler", DetectorRules.PIXELS),
}
PASSING = ["test_toy_arm_passes", "test_kit_assertions_are_rewritten"]
PASSING += ["test_the_fixtures_build_plugins", "test_the_budget_option_reaches_the_kit"]

_runs: dict[str, pytest.RunResult] = {}


def run_broken(pytester: pytest.Pytester) -> pytest.RunResult:
    """One subprocess for every broken plugin, shared by the tests below."""
    if "broken" not in _runs:
        pytester.makepyfile(test_broken=BROKEN)
        _runs["broken"] = pytester.runpytest_subprocess(
            "-p", "no:cacheprovider", "--fencekit-max-examples", "15"
        )
    return _runs["broken"]


def failure_text(result: pytest.RunResult, test: str) -> str:
    """The failure section of one test in pytest's output."""
    out = result.stdout.str()
    start = out.find(f"_ {test} _")
    if start < 0:
        return ""
    end = out.find("\n____", start + 1)
    return out[start : end if end > 0 else len(out)]


@pytest.mark.parametrize("test", sorted(MUTATIONS))
def test_a_broken_plugin_fails_naming_the_plugin_and_the_rule(
    pytester: pytest.Pytester, test: str
) -> None:
    result = run_broken(pytester)
    plugin, rule = MUTATIONS[test]
    assert f"FAILED test_broken.py::{test}" in result.stdout.str(), result.stdout.str()[-3000:]
    text = failure_text(result, test)
    assert f"{plugin} (from test_broken) breaks the rule" in text, text[-3000:]
    assert rule in text, text[-3000:]
    assert "Falsifying example" in text or "input:" in text


def test_correct_plugins_pass_and_the_pytest_plugin_is_active(pytester: pytest.Pytester) -> None:
    out = run_broken(pytester).stdout.str()
    for test in PASSING:
        assert f"FAILED test_broken.py::{test}" not in out, failure_text(run_broken(pytester), test)
    assert f"{len(MUTATIONS)} failed, {len(PASSING)} passed" in out, out[-2000:]


def test_the_polygon_example_passes_its_own_conformance_test(pytester: pytest.Pytester) -> None:
    """As CI runs it: the installed (non-editable) package, its tests in their own pytest."""
    pytest.importorskip(
        "fencekit_polygon_zoner", reason="pip install ./examples/fencekit-polygon-zoner"
    )
    options = ["-p", "no:cacheprovider", "--fencekit-max-examples", "20"]
    result = pytester.runpytest_subprocess(str(EXAMPLE_TESTS), *options)
    result.assert_outcomes(passed=2)


def test_the_pytest_plugin_imports_nothing_heavy() -> None:
    heavy = {"hypothesis", "numpy", "pydantic", "fencekit.testing", "fencekit.registry"}
    assert not heavy & modules_loaded_by("import fencekit._pytest_plugin")


def test_the_pytest_plugin_can_be_turned_off(pytester: pytest.Pytester) -> None:
    pytester.makepyfile("def test_registry(fencekit_registry):\n    assert fencekit_registry\n")
    off = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-p", "no:fencekit")
    off.assert_outcomes(errors=1)
    assert "fixture 'fencekit_registry' not found" in off.stdout.str()


# --- built-ins declared wrongly: the checks discriminate on real code too -----------------
def test_a_zoner_declared_monotone_toward_the_wrong_point_fails() -> None:
    from fencekit.testing import check_zoner, plugin_factory

    zoner = plugin_factory("zoner", "vertical-three")
    with pytest.raises(AssertionError, match=r"vertical-three.*monotone: moving a box toward"):
        check_zoner(zoner, monotone_toward=(0.0, None), max_examples=20)


def test_a_policy_declared_with_longer_holds_than_it_keeps_fails() -> None:
    from fencekit.testing import check_policy, plugin_factory
    from fencekit.types import Mode

    paper = plugin_factory("policy", "paper", {"stop_release_s": 1.0, "t_buffer_s": 3.0})
    with pytest.raises(AssertionError, match=r"'paper'.*stop is kept 2 s after"):
        check_policy(paper, holds={Mode.STOP: 2.0, Mode.SLOW: 3.0})


def test_a_policy_without_holds_fails_the_same_instant_rule() -> None:
    from fencekit.testing import PolicyRules, check_policy, plugin_factory

    paper = plugin_factory("policy", "paper", {"stop_release_s": 0.0, "t_buffer_s": 0.0})
    with pytest.raises(AssertionError, match="never de-escalates within the same instant"):
        check_policy(paper)
    assert PolicyRules.INSTANT.startswith("never de-escalates")


# --- the strategies draw what the contracts accept ------------------------------------------
@settings(max_examples=30, deadline=None)
@given(st.data())
def test_the_strategies_draw_valid_inputs(data: st.DataObject) -> None:
    from fencekit.contracts import check_detections
    from fencekit.testing import detection_lists, frame_sizes, frames, timelines, zone_layouts

    frame = data.draw(frames(frame_sizes(max_side=64), truth=True))
    w, h = frame.width, frame.height
    assert frame.pixels.shape == (h, w, 3) and frame.pixels.dtype == np.uint8 and min(w, h) >= 1
    check_detections(list(frame.truth or ()), w, h)
    check_detections(data.draw(detection_lists(w, h)), w, h)
    nows = [step.now for step in data.draw(timelines())]
    assert nows == sorted(nows)
    polygon = polygon_settings()
    if polygon is not None:  # the layouts are what a polygon zoner takes
        polygon.model_validate({"zones": data.draw(zone_layouts())})


@functools.cache
def polygon_settings() -> Any:
    info = installed_registry().get("zoners", "polygon")
    return None if info is None else info.settings_model
