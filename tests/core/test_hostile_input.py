"""Hostile input: fuzzed configs, fuzzed frame sequences, broken files and devices."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import dataclass

import numpy as np
import pytest
import yaml
from conftest import shared_path
from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights
from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings
from fencekit_plugins.zoners.vertical_three import VerticalThreeSettings, VerticalThreeZoner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scene_model import build_scene_model, write_scene

from fencekit.config import SECTIONS, ConfigError, parse_config
from fencekit.controller import MotionController
from fencekit.pipeline import Pipeline, Stages
from fencekit.types import Detection, FencekitError, Frame, Mode, RobotState

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True),
    st.text(max_size=12),
    st.sampled_from(
        [
            "video",
            "yolov8-onnx",
            "paper",
            "log",
            "closed-form",
            "vertical-three",
            "frame",
            "per_frame",
            ".nan",
        ]
    ),
)
keys = st.one_of(
    st.sampled_from(
        [*SECTIONS, "plugin", "tau", "path", "alpha", "d_min", "rule", "inject", "stage", "kind"]
    ),
    st.text(max_size=8),
)
trees = st.recursive(
    scalars,
    lambda kids: st.one_of(st.lists(kids, max_size=4), st.dictionaries(keys, kids, max_size=5)),
    max_leaves=25,
)
configs = st.dictionaries(st.sampled_from(SECTIONS), trees, max_size=len(SECTIONS))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(trees, configs))
def test_fuzzed_config_is_valid_or_errors_naming_a_path(registry, data):
    try:
        parse_config(data, registry)
    except ConfigError as exc:
        assert exc.errors
        for line in exc.errors:
            path = line.split(":")[0]
            assert path == "(top level)" or path.split(".")[0] in SECTIONS or ":" in line, line
            assert "\n" not in line


def test_cli_prints_one_line_per_error_and_exits_2(tmp_path):
    bad = tmp_path / "fuzz.yaml"
    bad.write_text(
        "source: [1, 2]\ndetector: {plugin: 7}\nmotion: {d_min: .nan, extra: 1}\n"
        "faults: {inject: [{stage: detector, kind: melt}]}\n"
    )
    proc = subprocess.run(
        [sys.executable, "-m", "fencekit", "validate", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if not line.startswith("warning:")]
    assert all(line.startswith("error: ") for line in errors), errors
    paths = {line.removeprefix("error: ").split(":")[0] for line in errors}
    assert {
        "source.plugin",
        "detector.plugin",
        "motion.d_min",
        "motion.extra",
        "faults.inject.0",
    } <= paths, errors
    assert "Traceback" not in proc.stderr


# --- frame sequences through the real zoner, policy and optimizer ------------------------

W, H = 640, 360
PIXELS = np.zeros((H, W, 3), np.uint8)


@dataclass
class Script:
    """One frame of a fuzzed run: who is where, and whether a stage fails."""

    dt: float
    boxes: list[tuple[float, float]]
    detector_fails: bool
    robot_fault: bool
    leg_done: bool


class ScriptedDetector:
    def __init__(self) -> None:
        self.next: Script | None = None

    def detect(self, frame: Frame) -> list[Detection]:
        assert self.next is not None
        if self.next.detector_fails:
            raise RuntimeError("fuzzed detector failure")
        return [Detection(x, 50, x + w, 300, 0.9) for x, w in self.next.boxes]


class ScriptedRobot:
    def __init__(self, detector: ScriptedDetector) -> None:
        self.detector = detector
        self.commands: list = []

    def connect(self) -> None: ...
    def close(self) -> None: ...
    def halt(self, reason: str) -> None: ...

    def execute(self, command) -> None:
        self.commands.append(command)

    def poll(self, now: float) -> RobotState:
        s = self.detector.next
        assert s is not None
        return RobotState(
            t=now, awaiting_move=s.leg_done, fault="fuzzed disconnect" if s.robot_fault else None
        )


class NoSource:
    live = False
    fps = 30.0

    def open(self) -> None: ...
    def read(self) -> None: ...
    def close(self) -> None: ...


scripts = st.builds(
    Script,
    dt=st.floats(0.001, 0.6),
    boxes=st.lists(st.tuples(st.floats(0, W - 1), st.floats(1, 200)), max_size=3),
    detector_fails=st.booleans(),
    robot_fault=st.booleans(),
    leg_done=st.booleans(),
)


@pytest.fixture(scope="module")
def one_image(tmp_path_factory) -> str:
    """The config needs a real images folder; the stages below replace the source."""
    return str(write_scene(tmp_path_factory.mktemp("one"), [False], size=(H, W)))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(scripts, min_size=1, max_size=60),
    st.floats(0, 4),
    st.floats(0, 2),
    st.sampled_from(["per_move", "per_frame"]),
)
def test_fuzzed_frames_keep_every_safety_rule(
    registry, one_image, steps, t_buffer, stop_release, update
):
    config = parse_config(
        {
            "source": {"plugin": "images", "path": one_image},
            "detector": {"plugin": "yolov8-onnx", "model": __file__},
            "motion": {"d_prev_update": update},
        },
        registry,
    )
    detector = ScriptedDetector()
    robot = ScriptedRobot(detector)
    zoner = VerticalThreeZoner(VerticalThreeSettings())
    policy = PaperPolicy(PaperPolicySettings(t_buffer_s=t_buffer, stop_release_s=stop_release))
    controller = MotionController(ClosedFormSolver(QPWeights()), config.motion)
    pipeline = Pipeline(
        config, stages=Stages(NoSource(), detector, zoner, policy, controller, robot)
    )
    now, last_seen, last_stop = 0.0, -math.inf, -math.inf
    for index, s in enumerate(steps):
        now += s.dt
        detector.next = s
        before = len(robot.commands)
        result = pipeline.step(Frame(PIXELS, index, now))
        sent = robot.commands[before:]
        fault = s.detector_fails or s.robot_fault
        critical = not s.detector_fails and any(
            x + w >= W / 4 and x <= 3 * W / 4 for x, w in s.boxes
        )
        if (s.boxes and not s.detector_fails) or fault:
            last_seen = now
        if critical or fault:
            last_stop = now
        for command in sent:
            assert command.mode == Mode.STOP or (
                command.duration is not None
                and config.motion.d_min <= command.duration <= config.motion.d_max
            )
        if critical or fault:
            assert result.decision.mode == Mode.STOP, "STOP in the same frame"
            assert all(c.mode == Mode.STOP for c in sent), "never a move during a fault"
        if now - last_stop < stop_release:
            assert result.decision.mode == Mode.STOP
        if now - last_seen < t_buffer:
            assert result.decision.mode != Mode.NORMAL, "never NORMAL within T_buffer"
        mode_now = result.decision.mode
        last_sent = robot.commands[-1] if robot.commands else None
        assert last_sent is not None and last_sent.mode == mode_now, "the robot has the mode"


# --- broken files and devices, each a clear error before the robot moves ----------------


def open_error(tmp_path, registry, source: dict) -> str:
    """Validate, build and open the source alone, as `fencekit run` does before the robot.

    Where the config check already catches the problem the error is a ConfigError.
    """
    with pytest.raises(FencekitError) as info:
        config = parse_config(
            {"source": source, "detector": {"plugin": "yolov8-onnx", "model": __file__}}, registry
        )
        config.stages["source"].build().open()
    return str(info.value)


def test_truncated_video_is_a_clear_error(tmp_path, registry):
    video = shared_path("video", "one-by-one-person-detection.mp4")
    broken = tmp_path / "truncated.mp4"
    broken.write_bytes(video.read_bytes()[:2000])
    message = open_error(tmp_path, registry, {"plugin": "video", "path": str(broken)})
    assert message.startswith("source") and str(broken) in message, message


def test_not_a_video_is_a_clear_error(tmp_path, registry):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 100)
    message = open_error(tmp_path, registry, {"plugin": "video", "path": str(junk)})
    assert "video file" in message and str(junk) in message


def test_missing_video_is_a_config_error(tmp_path, registry):
    with pytest.raises(ConfigError) as info:
        parse_config(
            {
                "source": {"plugin": "video", "path": str(tmp_path / "none.mp4")},
                "detector": {"plugin": "yolov8-onnx", "model": __file__},
            },
            registry,
        )
    assert info.value.errors == [f"source.path: video file not found: {tmp_path / 'none.mp4'}"]


def test_camera_that_does_not_exist(tmp_path, registry):
    message = open_error(tmp_path, registry, {"plugin": "camera", "device": 57})
    assert message == "source: cannot open camera 57"


def test_empty_image_folder(tmp_path, registry):
    message = open_error(tmp_path, registry, {"plugin": "images", "path": str(tmp_path)})
    assert message.startswith("source") and f"no images match {str(tmp_path)!r}" in message


def test_cli_run_on_a_broken_video_exits_2_without_moving(tmp_path):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00" * 4096)
    model = build_scene_model(tmp_path / "scene.onnx")
    config = tmp_path / "c.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "source": {"plugin": "video", "path": str(junk)},
                "detector": {"plugin": "yolov8-onnx", "model": str(model)},
                "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
            }
        )
    )
    proc = subprocess.run(
        [sys.executable, "-m", "fencekit", "run", str(config)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "robot.jsonl").exists()
