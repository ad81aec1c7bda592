"""Several cameras: the fused mode is the most restrictive camera's, and a fault on any
camera is a fault.

The invariants are tested over generated scripts of what each camera sees and where it
fails; the real run replays the shared footage twice, offset in time.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import shared_path
from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights
from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings
from fencekit_plugins.zoners.vertical_three import VerticalThreeSettings, VerticalThreeZoner
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fencekit.config import ConfigError, parse_config
from fencekit.controller import MotionController
from fencekit.perception import Camera
from fencekit.pipeline import FrameResult, Pipeline, Stages
from fencekit.types import Command, Detection, FencekitError, Frame, Mode, RobotState

W, H = 640, 360
PIXELS = np.zeros((H, W, 3), np.uint8)
VIDEO = "video", "one-by-one-person-detection.mp4"
BOXES = {
    "nobody": None,
    "attention": Detection(10.0, 50.0, 60.0, 300.0, 0.9),
    "critical": Detection(300.0, 50.0, 340.0, 300.0, 0.9),
}
"""What a camera sees in one frame, in the vertical-three zones of a 640-wide frame."""


class Script:
    """A camera whose frames and detections follow a script; 'raise' and 'none' are faults,
    'stall' blocks the read (a live camera that stops delivering, then comes back)."""

    fps = 10.0

    def __init__(self, steps: list[str], live: bool = False, stall_s: float = 0.6):
        self.steps = steps
        self.live = live
        self.stall_s = stall_s
        self.i = 0

    def open(self) -> None: ...
    def close(self) -> None: ...

    def read(self) -> Frame | None:
        if self.i >= len(self.steps):
            return None
        if self.live:
            time.sleep(1 / self.fps)  # a camera delivers at its frame rate
        if self.steps[self.i] == "stall":
            time.sleep(self.stall_s)
        self.i += 1
        t = time.monotonic() if self.live else (self.i - 1) / self.fps
        return Frame(PIXELS, self.i - 1, t)

    def detect(self, frame: Frame) -> Any:
        step = self.steps[frame.index]
        if step == "raise":
            raise RuntimeError("scripted detector failure")
        if step == "none":
            return None
        box = BOXES.get(step)
        return [box] if box is not None else []


class Robot:
    def __init__(self) -> None:
        self.commands: list[Command] = []
        self.halts: list[str] = []

    def connect(self) -> None: ...
    def close(self) -> None: ...

    def halt(self, reason: str) -> None:
        self.halts.append(reason)

    def execute(self, command: Command) -> None:
        self.commands.append(command)

    def poll(self, now: float) -> RobotState:
        return RobotState(t=now, awaiting_move=True)


def cell(registry, scripts: dict[str, Script], tmp_path: Path, **safety: Any):
    config = parse_config(
        {
            "cameras": {
                name: {"source": {"plugin": "images", "path": str(tmp_path)}} for name in scripts
            },
            "safety": safety,
        },
        registry,
    )
    cameras = [
        Camera(name, s, s, VerticalThreeZoner(VerticalThreeSettings()))
        for name, s in scripts.items()
    ]
    first = cameras.pop(0)
    robot = Robot()
    stages = Stages(
        first.source,
        first.detector,
        first.zoner,
        PaperPolicy(PaperPolicySettings(t_buffer_s=0.0, stop_release_s=0.0)),
        MotionController(ClosedFormSolver(QPWeights()), config.motion),
        robot,
        camera_name=first.name,
        more_cameras=cameras,
    )
    results: list[FrameResult] = []
    return Pipeline(config, stages=stages, on_frame=results.append), robot, results


@pytest.fixture
def image_dir(tmp_path: Path) -> Path:
    """The config needs an images folder per camera; the scripted stages replace them."""
    import cv2

    cv2.imwrite(str(tmp_path / "frame.png"), PIXELS)
    return tmp_path


STEP = st.sampled_from(["nobody", "attention", "critical", "raise", "none"])


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.lists(st.tuples(STEP, STEP), min_size=1, max_size=12))
@example([("nobody", "critical")])
@example([("critical", "nobody")])
@example([("attention", "raise")])
@example([("nobody", "none"), ("nobody", "nobody")])
def test_the_most_restrictive_camera_wins_and_any_fault_stops(registry, image_dir, script):
    """Every frame: the mode is at least what either camera alone demands; a fault on
    either camera means STOP and no move leaves; zones and faults name the camera."""
    a, b = Script([s for s, _ in script]), Script([s for _, s in script])
    pipeline, robot, results = cell(registry, {"left": a, "right": b}, image_dir)
    summary = pipeline.run()
    assert len(results) == len(script)
    moves = {c.frame_index for c in robot.commands if c.mode != Mode.STOP}
    for r, steps in zip(results, script, strict=True):
        demanded = Mode.NORMAL
        for name, step in zip(("left", "right"), steps, strict=True):
            if step in ("raise", "none"):
                demanded = Mode.STOP
                assert any(f.startswith(f"camera {name}: detector") for f in r.faults), r.faults
            elif step == "critical":
                demanded = Mode.STOP
                assert f"{name}:critical" in {h.zone for h in r.hits}
            elif step == "attention":
                demanded = max(demanded, Mode.SLOW)
        assert r.decision.mode >= demanded, (steps, r.decision)
        if r.faults:
            assert r.decision.mode == Mode.STOP and r.frame.index not in moves
    assert summary["cameras"]["left"]["frames"] == len(script)
    assert summary["cameras"]["right"]["faults"] == sum(s in ("raise", "none") for _, s in script)


def test_a_camera_that_stalls_stops_the_arm_until_it_is_back(registry, image_dir):
    """A live camera that stops delivering for 1.5 s (watchdog 0.5 s) while the other is
    fine: the arm is halted during the stall, no move is sent on the stalled frame set, and
    moves resume after the camera is back. Windows are wide: this passes on a loaded machine."""
    steps = ["nobody"] * 80  # outlives the other: the run ends when the stalled one does
    stalled = ["nobody"] * 5 + ["stall"] + ["nobody"] * 20
    a, b = Script(steps, live=True), Script(stalled, live=True, stall_s=1.5)
    pipeline, robot, results = cell(registry, {"left": a, "right": b}, image_dir, watchdog_s=0.5)
    done = threading.Event()
    threading.Thread(target=lambda: (pipeline.run(), done.set()), daemon=True).start()
    assert done.wait(60)
    assert robot.halts, "the watchdog did not halt the arm during the stall"
    right = [r.cameras["right"].index for r in results]
    during = results[right.index(5)]
    assert during.decision.mode == Mode.STOP
    assert any("watchdog" in f or "stale" in f for f in during.faults), during.faults
    moves = [c for c in robot.commands if c.mode != Mode.STOP]
    assert during.frame.index not in {c.frame_index for c in moves}
    later = {r.frame.index for r in results[right.index(5) + 1 :]}
    assert any(c.frame_index in later for c in moves), "no move after the camera came back"
    assert pipeline.stats.frames == len(stalled)


def test_cameras_config_errors_name_their_path(registry, image_dir):
    video = {"plugin": "images", "path": str(image_dir)}
    cases = {
        "cameras: give `source` (one camera) or `cameras` (several), not both": {
            "source": video,
            "cameras": {"a": {"source": video}},
        },
        "cameras.a.source: required": {"cameras": {"a": {"detector": "simulated"}}},
        "cameras.a.zone: unknown key": {"cameras": {"a": {"source": video, "zone": {}}}},
        "cameras.a b: a camera name is": {"cameras": {"a b": {"source": video}}},
        "cameras: a mapping": {"cameras": {}},
        "cameras: 9 cameras (at most 8)": {
            "cameras": {f"c{i}": {"source": video} for i in range(9)}
        },
        "cameras.a.detector.tau: must be <= 1": {
            "cameras": {
                "a": {
                    "source": video,
                    "detector": {"plugin": "yolov8-onnx", "model": __file__, "tau": 2},
                }
            }
        },
        "faults.inject.0.camera: unknown camera 'c'": {
            "cameras": {"a": {"source": video}},
            "faults": {"inject": [{"stage": "detector", "kind": "raise", "camera": "c"}]},
        },
    }
    for expected, data in cases.items():
        with pytest.raises(ConfigError) as err:
            parse_config(data, registry)
        assert any(line.startswith(expected) for line in err.value.errors), (expected, err.value)


def test_cameras_fall_back_to_the_top_level_sections(registry, image_dir):
    video = {"plugin": "images", "path": str(image_dir)}
    config = parse_config(
        {
            "cameras": {"a": {"source": video}, "b": {"source": video, "zoner": "whole-frame"}},
            "detector": {"plugin": "yolov8-onnx", "model": __file__, "tau": 0.5},
            "tracker": "kalman",
        },
        registry,
    )
    assert set(config.stages) == {"policy", "optimizer", "robot"}
    assert config.cameras["a"]["detector"].settings.tau == 0.5
    assert config.cameras["a"]["zoner"].plugin.name == "vertical-three"
    assert config.cameras["b"]["zoner"].plugin.name == "whole-frame"
    assert config.cameras["b"]["tracker"].plugin.name == "kalman"
    assert "cameras.b.zoner" in config.plugin_versions()


def test_a_fault_injected_on_one_camera_names_it(registry, tmp_path, image_dir):
    """faults.inject with `camera:` wraps that camera's detector only."""
    scene = {"plugin": "images", "path": str(image_dir)}
    config = parse_config(
        {
            "cameras": {"a": {"source": scene}, "b": {"source": scene}},
            "detector": {"plugin": "yolov8-onnx", "model": __file__},
            "faults": {"inject": [{"stage": "detector", "kind": "raise", "camera": "b"}]},
        },
        registry,
    )
    assert [s.camera for s in config.faults.inject] == ["b"]


@pytest.mark.shared
def test_two_replays_of_the_shared_footage_offset_in_time(tmp_path):
    """Camera a replays the recording from its start (an empty room), camera b the same
    file 30 s later (a person in the middle): the fused mode is b's STOP, the events say
    which camera saw whom, and the summary counts each camera."""
    import subprocess
    import sys

    import yaml

    video = str(shared_path(*VIDEO))
    model = str(shared_path("models", "yolov8n_f32.onnx"))
    config = {
        "cameras": {
            "a": {"source": {"plugin": "video", "path": video}},
            "b": {"source": {"plugin": "video", "path": video, "start_s": 30}},
        },
        "detector": {
            "plugin": "yolov8-onnx",
            "model": model,
            "intra_op_threads": 1,
        },
        "robot": {"plugin": "sim"},
        "telemetry": {"events": str(tmp_path / "events.jsonl")},
    }
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(config))
    run = subprocess.run(
        [sys.executable, "-m", "fencekit", "run", str(path), "--max-frames", "4"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert len(events) == 4
    for event in events:
        assert event["mode"] == "stop"
        assert {d["camera"] for d in event["detections"]} == {"b"}
        assert "b:critical" in {z["zone"] for z in event["zones"]}
        assert set(event["cameras"]) == {"a", "b"}
    summary = json.loads(run.stdout[run.stdout.index("{") :])
    cameras = summary["summary"]["cameras"] if "summary" in summary else summary["cameras"]
    assert cameras["a"]["frames_with_people"] == 0
    assert cameras["b"]["frames_with_people"] == 4


def test_replays_at_different_frame_rates_are_refused_not_misaligned(registry, image_dir):
    """Replays are paired frame by frame: a 10 fps and a 30 fps file would drift apart
    silently, so the run refuses to start, naming both rates."""
    a, b = Script(["nobody"] * 3), Script(["nobody"] * 3)
    b.fps = 30.0
    pipeline, robot, results = cell(registry, {"left": a, "right": b}, image_dir)
    with pytest.raises(FencekitError, match="left 10 fps, right 30 fps"):
        pipeline.run()
    assert not results and not robot.commands


def test_a_stop_request_during_one_cameras_stall_halts_and_ends_the_run(registry, image_dir):
    """A signal (request_stop) while a live camera is stalled for 20 s: the arm is halted at
    once and the run ends without waiting for the camera; the last command is the final STOP."""
    a = Script(["nobody"] * 400, live=True)
    b = Script(["nobody"] * 3 + ["stall"] + ["nobody"] * 3, live=True, stall_s=20.0)
    pipeline, robot, results = cell(registry, {"left": a, "right": b}, image_dir, watchdog_s=0.5)
    done = threading.Event()
    threading.Thread(target=lambda: (pipeline.run(), done.set()), daemon=True).start()
    deadline = time.monotonic() + 30
    while not (results and results[-1].cameras["right"].index >= 2):
        assert time.monotonic() < deadline, "the cell never ran"
        time.sleep(0.01)
    time.sleep(0.5)  # camera b is now stalled
    asked = time.monotonic()
    pipeline.request_stop("signal SIGTERM")
    assert done.wait(10), "the run waited for the stalled camera"
    assert time.monotonic() - asked < 5
    assert any("signal SIGTERM" in h or "watchdog" in h for h in robot.halts)
    assert robot.commands[-1].mode == Mode.STOP and robot.commands[-1].frame_index == -1
