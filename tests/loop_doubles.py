"""Small stand-ins around the real pipeline, zoner, policy and controller: a replay
source, a scripted detector and a robot that checks the write-ahead rule. Shared by the
tests of the loop's fail-safe behaviour."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights
from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings
from fencekit_plugins.zoners.vertical_three import VerticalThreeSettings, VerticalThreeZoner
from scene_model import write_scene

from fencekit.audit import read_audit
from fencekit.config import parse_config
from fencekit.controller import MotionController
from fencekit.pipeline import FrameResult, Pipeline, Stages
from fencekit.types import Command, Detection, Frame, RobotState

W, H = 640, 360
PIXELS = np.zeros((H, W, 3), np.uint8)
ATTENTION = Detection(10.0, 50.0, 60.0, 300.0, 0.9)
"""A person at the left edge: the attention zone of the vertical-three zoner (SLOW)."""


class Replay:
    """A replay of `n` frames at 10 fps on the file's timeline; notes when each was read."""

    live = False
    fps = 10.0

    def __init__(self, n: int = 30):
        self.n = n
        self.i = 0
        self.read_at: dict[int, float] = {}

    def open(self) -> None: ...
    def close(self) -> None: ...

    def read(self) -> Frame | None:
        if self.i >= self.n:
            return None
        self.read_at[self.i] = time.monotonic()
        self.i += 1
        return Frame(PIXELS, self.i - 1, (self.i - 1) / self.fps)


class Detector:
    """Scripted answers by frame index; a stall sleeps, then answers."""

    def __init__(
        self, answers: dict[int, Any] | None = None, stall: dict[int, float] | None = None
    ):
        self.answers = answers or {}
        self.stall = stall or {}

    def detect(self, frame: Frame) -> Any:
        if frame.index in self.stall:
            time.sleep(self.stall[frame.index])
        return self.answers.get(frame.index, [])


class Robot:
    """Records every command with the time it arrived, and checks the write-ahead rule."""

    def __init__(self, audit: Path):
        self.audit = audit
        self.received: list[tuple[float, Command]] = []
        self.halts: list[tuple[float, str]] = []
        self.unlogged: list[int] = []

    def connect(self) -> None: ...
    def close(self) -> None: ...

    def halt(self, reason: str) -> None:
        self.halts.append((time.monotonic(), reason))

    def execute(self, command: Command) -> None:
        logged = {r["command"]["seq"] for r in records(self.audit) if r["kind"] == "command"}
        if command.seq not in logged:
            self.unlogged.append(command.seq)
        self.received.append((time.monotonic(), command))

    awaiting = False
    """True: the arm always waits for its next leg, so a move is solved every frame."""

    def poll(self, now: float) -> RobotState:
        return RobotState(t=now, awaiting_move=self.awaiting)


def records(audit: Path) -> list[dict[str, Any]]:
    return read_audit(audit)[0] if audit.exists() else []


def pipeline(tmp_path: Path, registry, detector: Any, source: Any, **safety: Any):
    """The real pipeline, zoner, policy and controller around `detector` and `source`; the
    config's images folder (one black image) is only there to validate."""
    folder = tmp_path / "one-image"
    if not folder.exists():
        write_scene(folder, [False], size=(H, W))
    config = parse_config(
        {
            "source": {"plugin": "images", "path": str(folder)},
            "detector": {"plugin": "yolov8-onnx", "model": __file__},
            "telemetry": {"audit": str(tmp_path / "audit.jsonl")},
            "safety": safety,
        },
        registry,
    )
    robot = Robot(tmp_path / "audit.jsonl")
    stages = Stages(
        source,
        detector,
        VerticalThreeZoner(VerticalThreeSettings()),
        PaperPolicy(PaperPolicySettings()),
        MotionController(ClosedFormSolver(QPWeights()), config.motion),
        robot,
    )
    results: list[FrameResult] = []
    return Pipeline(config, stages=stages, on_frame=results.append), robot, results
