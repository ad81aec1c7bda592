"""A live camera that is lost and comes back: the run says so while it is gone.

Invariants, over where the loss falls and how many reopen attempts fail:
- while the camera is gone (the loop busy reopening it), `Pipeline.camera_status()` and the
  web view's `/status` say it is offline, with the cause, and no move is sent;
- once it is back: online, one loss, one reopen; the event stream has one `camera` line
  going offline (with the cause) and one coming back, in that order, and no frame between;
- the first move after the loss waits for fresh frames and `stop_release_s`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights
from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings
from fencekit_plugins.zoners.vertical_three import VerticalThreeSettings, VerticalThreeZoner
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from loop_doubles import Detector, Robot
from scene_model import write_scene

from fencekit.config import parse_config
from fencekit.controller import MotionController
from fencekit.pipeline import FrameResult, Pipeline, Stages
from fencekit.types import Frame, Mode
from fencekit.views.hub import Views

PIXELS = np.zeros((360, 640, 3), np.uint8)
STOP_RELEASE_S = 0.2


class FlakyCamera:
    """A live camera whose read `lose_at` fails; then `failed_opens` opens fail before
    one works. `during_reopen` is called at every open after the loss."""

    live = True
    fps = 20.0

    def __init__(self, lose_at: int, failed_opens: int, during_reopen: Any):
        self.lose_at = lose_at
        self.failed_opens = failed_opens
        self.during_reopen = during_reopen
        self.reads = 0
        self.lost = False

    def open(self) -> None:
        if not self.lost:
            return
        self.during_reopen()
        if self.failed_opens > 0:
            self.failed_opens -= 1
            raise ConnectionError("camera still unreachable")

    def close(self) -> None: ...

    def read(self) -> Frame:
        self.reads += 1
        if self.reads == self.lose_at and not self.lost:
            self.lost = True
            raise ConnectionError("connection reset by the camera")
        time.sleep(1 / self.fps)
        return Frame(PIXELS, self.reads, time.monotonic())


def _run(tmp_path: Path, registry, lose_at: int, failed_opens: int, faults: Any = None):
    folder = tmp_path / "one-image"
    if not folder.exists():
        write_scene(folder, [False], size=(360, 640))
    events = tmp_path / "events.jsonl"
    config = parse_config(
        {
            "source": {"plugin": "images", "path": str(folder)},
            "detector": {"plugin": "yolov8-onnx", "model": __file__},
            "policy": {"plugin": "paper", "stop_release_s": STOP_RELEASE_S},
            "telemetry": {"audit": str(tmp_path / "audit.jsonl"), "events": str(events)},
            "safety": {"watchdog_s": 5.0},
            "faults": faults or {},
        },
        registry,
    )
    seen_while_gone: list[tuple[dict[str, Any], dict[str, Any], int]] = []
    robot = Robot(tmp_path / "audit.jsonl")

    def during_reopen() -> None:
        seen_while_gone.append((run.camera_status(), views.status(), len(robot.received)))

    camera = FlakyCamera(lose_at, failed_opens, during_reopen)
    stages = Stages(
        camera,
        Detector(),
        VerticalThreeZoner(VerticalThreeSettings()),
        PaperPolicy(PaperPolicySettings(stop_release_s=STOP_RELEASE_S)),
        MotionController(ClosedFormSolver(QPWeights()), config.motion),
        robot,
    )
    results: list[FrameResult] = []
    run = Pipeline(config, stages=stages, max_frames=lose_at + 12, on_frame=results.append)
    views = Views(config.telemetry, stages.zoner, camera, camera_status=run.camera_status)
    summary = run.run()
    lines = [json.loads(line) for line in events.read_text().splitlines()]
    return run, robot, results, seen_while_gone, lines, summary


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lose_at=st.integers(2, 6), failed_opens=st.integers(0, 2))
@example(lose_at=2, failed_opens=0)  # lost at once, back at the first attempt
@example(lose_at=6, failed_opens=2)
def test_a_lost_camera_is_offline_while_gone_and_online_once_back(
    tmp_path_factory, registry, lose_at, failed_opens
):
    tmp_path = tmp_path_factory.mktemp("flaky")
    run, robot, results, seen_while_gone, lines, summary = _run(
        tmp_path, registry, lose_at, failed_opens
    )
    assert summary["end"].startswith("max_frames"), summary

    # while gone: offline with the cause, in the pipeline's status and the web view's, and
    # nothing but the loss's STOP reached the robot during the reopen
    assert len(seen_while_gone) == failed_opens + 1
    sent_at_loss = seen_while_gone[0][2]
    for status, page, sent in seen_while_gone:
        assert status["main"]["online"] is False, status
        assert "connection reset by the camera" in status["main"]["cause"], status
        assert page["cameras"]["main"]["online"] is False, page
        assert sent == sent_at_loss  # no command while the camera is gone
    assert robot.received[sent_at_loss - 1][1].mode == Mode.STOP  # the arm was left stopped

    # back: online, one loss, one reopen
    after = run.camera_status()["main"]
    assert after["online"] is True and after["cause"] is None, after
    assert (after["losses"], after["reopens"]) == (1, 1), after

    # the events: one line offline (with the cause), one back, between the frames
    kinds = [(e.get("kind"), e.get("online")) for e in lines if e.get("kind") == "camera"]
    assert kinds == [("camera", False), ("camera", True)], kinds
    offline = next(e for e in lines if e.get("kind") == "camera")
    assert "connection reset by the camera" in offline["cause"]
    position = [i for i, e in enumerate(lines) if e.get("kind") == "camera"]
    assert all("frame" not in e for e in lines[position[0] + 1 : position[1]])  # none while gone
    assert any("frame" in e for e in lines[position[1] :])

    # the first move after the loss: on a fresh frame, after stop_release_s without faults
    moves_after = [c for _, c in robot.received[sent_at_loss:] if c.mode != Mode.STOP]
    if moves_after:
        back_at = next(r.now for r in results if r.frame.index > lose_at)
        first_move = next(r for r in results if r.command in moves_after)
        assert first_move.now - back_at >= STOP_RELEASE_S - 1e-9


def test_a_camera_lost_under_an_event_sink_drill_is_reported_like_any_other(tmp_path, registry):
    """With `faults:` planning a full disk for the event sink later in the run, the events
    go through the drill's wrapper: a camera's loss and return still reach the stream."""
    drill = {"inject": [{"stage": "events", "kind": "disk_full", "at_frame": 10_000}]}
    run, _, _, _, lines, summary = _run(tmp_path, registry, 3, 1, drill)
    assert summary["end"].startswith("max_frames"), summary
    kinds = [e["online"] for e in lines if e.get("kind") == "camera"]
    assert kinds == [False, True], kinds
    assert run.camera_status()["main"]["reopens"] == 1
