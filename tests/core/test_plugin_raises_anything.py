"""Whatever a plugin raises is a fault naming it: BaseException subclasses included.

`asyncio.CancelledError` out of `robot.poll` used to end the run with a traceback and "run
aborted". Every call into a plugin is now guarded the same way, whatever it raises. A
KeyboardInterrupt or SystemExit out of a plugin is its fault too; on the loop's own thread,
where a Ctrl-C lands when no signal handler is installed, it also ends the run (the STOP
and the end record are written, run() returns). On a stage's worker thread, where no signal
is ever delivered, it is the plugin's fault like any other.
"""

from __future__ import annotations

import asyncio

import pytest
from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights
from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings
from fencekit_plugins.zoners.vertical_three import VerticalThreeSettings, VerticalThreeZoner
from loop_doubles import Detector, Replay, Robot, pipeline, records

from fencekit.controller import MotionController
from fencekit.types import Mode


class PluginBaseException(BaseException):
    """Something a plugin might define: not an Exception."""


RAISED = [asyncio.CancelledError, GeneratorExit, PluginBaseException]
ENDS_THE_RUN = [KeyboardInterrupt, SystemExit]
AT = 2
"""The frame on which the plugin raises."""


def raising(exc_type: type[BaseException], frame: int | None = AT):
    def check(index: int) -> None:
        if frame is None or index == frame:
            raise exc_type("from the plugin")

    return check


class RaisingDetector(Detector):
    def __init__(self, exc_type):
        super().__init__()
        self.check = raising(exc_type)

    def detect(self, frame):
        self.check(frame.index)
        return super().detect(frame)


class RaisingTracker:
    def __init__(self, exc_type):
        self.check = raising(exc_type)

    def track(self, detections, frame, latency_s):
        self.check(frame.index)
        return detections


class RaisingZoner(VerticalThreeZoner):
    def __init__(self, exc_type, source):
        super().__init__(VerticalThreeSettings())
        self.check, self.source = raising(exc_type), source

    def zones(self, detections, width, height):
        self.check(self.source.i - 1)
        return super().zones(detections, width, height)


class RaisingPolicy(PaperPolicy):
    def __init__(self, exc_type, source):
        super().__init__(PaperPolicySettings())
        self.check, self.source = raising(exc_type), source

    def decide(self, hits, now, fault):
        self.check(self.source.i - 1)
        return super().decide(hits, now, fault)


class RaisingSolver(ClosedFormSolver):
    def __init__(self, exc_type, source):
        super().__init__(QPWeights())
        self.check, self.source = raising(exc_type), source

    def solve(self, problem):
        self.check(self.source.i - 1)
        return super().solve(problem)


class RaisingReplay(Replay):
    def __init__(self, exc_type):
        super().__init__(8)
        self.check = raising(exc_type)

    def read(self):
        self.check(self.i)
        return super().read()


class RaisingRobot(Robot):
    def __init__(self, audit, exc_type, where, source):
        super().__init__(audit)
        self.check, self.where, self.source = raising(exc_type), where, source
        self.awaiting = True

    def poll(self, now):
        if self.where == "poll":
            self.check(self.source.i - 1)
        return super().poll(now)

    def execute(self, command):
        super().execute(command)
        if self.where in ("execute", "halt") and command.frame_index == AT:
            if self.where == "halt":
                raise OSError("execute failed, so the pipeline halts")
            self.check(AT)

    def halt(self, reason):
        super().halt(reason)
        if self.where == "halt":
            self.check(None)

    def close(self):
        if self.where == "close":
            self.check(None)


ON_THE_LOOP_THREAD = {"source", "robot.poll", "robot.execute"}
STAGES = {
    "source": "source",
    "detector": "detector",
    "tracker": "tracker",
    "zoner": "zoner",
    "policy": "policy",
    "optimizer": "optimizer",
    "robot.poll": "robot 'log' poll raised",
    "robot.execute": "robot 'log' execute raised",
}


def build(tmp_path, registry, stage: str, exc_type):
    source = RaisingReplay(exc_type) if stage == "source" else Replay(8)
    detector = RaisingDetector(exc_type) if stage == "detector" else Detector()
    run, robot, results = pipeline(tmp_path, registry, detector, source)
    lane = run.lanes[0]
    if stage == "tracker":
        lane.camera.tracker = RaisingTracker(exc_type)
    elif stage == "zoner":
        lane.camera.zoner = RaisingZoner(exc_type, source)
    elif stage == "policy":
        run.stages.policy = RaisingPolicy(exc_type, source)
    elif stage == "optimizer":
        run.stages.controller = MotionController(RaisingSolver(exc_type, source), run.config.motion)
    if stage.startswith("robot."):
        robot = RaisingRobot(tmp_path / "audit.jsonl", exc_type, stage.split(".")[1], source)
        run.stages.robot = run.gate.robot = robot
    else:
        robot.awaiting = True  # a move is solved every frame: the optimizer is asked
    return run, robot, results


def assert_stopped_and_recorded(tmp_path, robot, summary):
    assert robot.received[-1][1].mode == Mode.STOP and robot.received[-1][1].frame_index == -1
    assert records(tmp_path / "audit.jsonl")[-1]["kind"] == "end"
    assert not robot.unlogged


@pytest.mark.parametrize("exc_type", [*RAISED, *ENDS_THE_RUN], ids=lambda e: e.__name__)
@pytest.mark.parametrize("stage", list(STAGES))
def test_a_base_exception_from_any_stage_is_a_fault_naming_it(tmp_path, registry, stage, exc_type):
    run, robot, results = build(tmp_path, registry, stage, exc_type)
    summary = run.run()  # never raises
    assert_stopped_and_recorded(tmp_path, robot, summary)
    if stage == "source":  # a replay's source failing ends it, with the cause
        assert summary["end"].startswith("source failed") and exc_type.__name__ in summary["end"]
        return
    if exc_type in ENDS_THE_RUN and stage in ON_THE_LOOP_THREAD:
        assert summary["end"].startswith(f"{exc_type.__name__} raised in {STAGES[stage][:9]}")
        assert len(results) <= AT + 1, "no frame after the one it came from"
        return
    faulty = results[AT]
    named = [f for f in faulty.faults if STAGES[stage] in f and exc_type.__name__ in f]
    assert named, faulty.faults
    assert faulty.decision.mode == Mode.STOP
    if stage != "robot.execute":  # there, the move was what raised: the halt follows it
        assert all(c.mode == Mode.STOP for _, c in robot.received if c.frame_index == AT)
    else:
        assert robot.halts, "a failed send is followed by a halt"
    assert summary["end"] != "run aborted" and len(results) == 8, "the run goes on"


@pytest.mark.parametrize("exc_type", [*RAISED, *ENDS_THE_RUN], ids=lambda e: e.__name__)
@pytest.mark.parametrize("where", ["halt", "close"])
def test_a_halt_or_close_that_raises_anything_still_ends_cleanly(
    tmp_path, registry, where, exc_type
):
    run, robot, _ = build(tmp_path, registry, f"robot.{where}", exc_type)
    summary = run.run()
    assert_stopped_and_recorded(tmp_path, robot, summary)
