"""One camera's job ends with the policy's decision: what it may and may not do.

The decision is made only on a frame every stage answered, never by a job the loop has
stopped waiting for (a late answer must not feed the policy), and a policy failure is the
policy's, not the camera's.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest
from fencekit_plugins.zoners.vertical_three import VerticalThreeSettings, VerticalThreeZoner

from fencekit.perception import Camera, CameraLane
from fencekit.types import Decision, Detection, Frame, Mode, ZoneHit

PIXELS = np.zeros((360, 640, 3), np.uint8)
PERSON = [Detection(300.0, 50.0, 340.0, 300.0, 0.9)]
LABELS = {
    "source": "source 'test'",
    "detector": "detector 'test'",
    "tracker": "tracker 'test'",
    "zoner": "zoner 'vertical-three'",
    "policy": "policy 'test'",
}
FAR = 30.0


def never() -> None:
    return None


class Detector:
    def __init__(self, answer: Any = PERSON, gate: threading.Event | None = None):
        self.answer, self.gate = answer, gate
        self.started = threading.Event()

    def detect(self, frame: Frame) -> Any:
        self.started.set()
        if self.gate is not None:
            self.gate.wait(FAR)
        if isinstance(self.answer, Exception):
            raise self.answer
        return self.answer


class Policy:
    def __init__(self, answer: Any = None):
        self.answer = answer
        self.calls: list[list[ZoneHit]] = []

    def __call__(self, hits: list[ZoneHit]) -> Decision:
        self.calls.append(hits)
        if isinstance(self.answer, Exception):
            raise self.answer
        return self.answer or Decision(Mode.STOP, f"{len(hits)} hits")


def lane(detector: Detector) -> CameraLane:
    camera = Camera("main", None, detector, VerticalThreeZoner(VerticalThreeSettings()))  # type: ignore[arg-type]
    return CameraLane(camera, LABELS, several=False)


def run(one: CameraLane, decide: Policy, deadline: float = FAR) -> Any:
    ticket = one.start(Frame(PIXELS, 0, 0.0), 0.0, decide)
    return one.finish(ticket, time.monotonic() + deadline, never)


def test_a_healthy_frame_ends_with_the_decision_and_its_time() -> None:
    decide = Policy()
    seen = run(lane(Detector()), decide)
    assert seen.fault is None and seen.policy_fault is None
    assert seen.decision == Decision(Mode.STOP, "1 hits")
    assert decide.calls == [seen.hits] and seen.hits[0].zone == "critical"
    assert set(seen.timings) == {"detect", "zone", "policy"}


@pytest.mark.parametrize(
    "answer", [RuntimeError("broken"), [PERSON[0], "not a detection"], None, PERSON * 2 + [1]]
)
def test_no_decision_on_a_frame_a_stage_failed(answer: Any) -> None:
    decide = Policy()
    seen = run(lane(Detector(answer)), decide)
    assert seen.fault is not None and seen.fault.startswith("detector 'test'")
    assert seen.decision is None and decide.calls == []


@pytest.mark.parametrize(
    ("answer", "says"),
    [(ValueError("bad policy"), "raised ValueError: bad policy"), ("STOP", "returned")],
)
def test_a_policy_failure_is_the_policys_not_the_cameras(answer: Any, says: str) -> None:
    from fencekit.pipeline import checked_decision

    class Plugin:
        def decide(self, hits: list[ZoneHit], now: float, fault: str | None) -> Any:
            if isinstance(answer, Exception):
                raise answer
            return answer

    seen = run(lane(Detector()), lambda hits: checked_decision(Plugin(), hits, 0.0, None))  # type: ignore[arg-type]
    assert seen.fault is None and seen.decision is None
    assert seen.policy_fault is not None and seen.policy_fault.startswith(f"policy 'test' {says}")


def hung_job() -> tuple[CameraLane, Policy, threading.Event, int]:
    """A lane whose job is stuck in the detector until the gate opens, and its ticket."""
    gate = threading.Event()
    detector = Detector(gate=gate)
    one, decide = lane(detector), Policy()
    ticket = one.start(Frame(PIXELS, 0, 0.0), 0.0, decide)
    assert isinstance(ticket, int) and detector.started.wait(FAR)
    return one, decide, gate, ticket


def wait_idle(one: CameraLane) -> None:
    deadline = time.monotonic() + FAR
    while one.worker.busy and time.monotonic() < deadline:
        time.sleep(0.002)
    assert not one.worker.busy


def test_a_job_the_loop_stopped_waiting_for_never_asks_the_policy() -> None:
    one, decide, gate, ticket = hung_job()
    seen = one.finish(ticket, time.monotonic() + 0.05, never)
    assert seen.fault is not None and "gave no answer" in seen.fault
    assert seen.fault.startswith("detector 'test'")
    gate.set()
    wait_idle(one)
    assert decide.calls == [], "the late answer reached the policy"


def test_a_stop_request_while_waiting_also_keeps_the_late_answer_from_the_policy() -> None:
    one, decide, gate, ticket = hung_job()

    def stop() -> None:
        raise KeyboardInterrupt("stop requested")

    with pytest.raises(KeyboardInterrupt):
        one.finish(ticket, None, stop)
    gate.set()
    wait_idle(one)
    assert decide.calls == []
