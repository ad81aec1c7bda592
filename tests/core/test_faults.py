"""Fault injection: every fault ends in STOP, with a record naming its cause.

The scene is real: PNG frames on disk read by the images source, the onnxruntime
detector on a small model whose person appears on white frames (tests/scene_model.py).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest
from fencekit_plugins.sources.images import ImagesSource
from scene_model import build_scene_model, write_scene

from fencekit.audit import read_audit
from fencekit.config import parse_config
from fencekit.pipeline import FrameResult, Pipeline
from fencekit.types import Mode, StageFault

FPS = 10.0
FAULT_AT = 5


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    return build_scene_model(tmp_path_factory.mktemp("model") / "scene.onnx")


@pytest.fixture(scope="module")
def empty_scene(tmp_path_factory) -> Path:
    return write_scene(tmp_path_factory.mktemp("empty"), [False] * 60)


def make_config(tmp: Path, model: Path, scene: Path, registry, **sections: Any):
    data: dict[str, Any] = {
        "source": {"plugin": "images", "path": str(scene), "fps": FPS},
        "detector": {"plugin": "yolov8-onnx", "model": str(model)},
        "optimizer": "closed-form",
        "robot": {"plugin": "log", "output": str(tmp / "robot.jsonl")},
        "telemetry": {"events": str(tmp / "events.jsonl"), "audit": str(tmp / "audit.jsonl")},
    }
    data.update(sections)
    return parse_config(data, registry)


def run(config, **kwargs) -> tuple[list[FrameResult], dict[str, Any]]:
    results: list[FrameResult] = []
    pipeline = Pipeline(config, on_frame=results.append, **kwargs)
    summary = pipeline.run()
    return results, summary


def robot_log(tmp: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (tmp / "robot.jsonl").read_text().splitlines()]


def audit_causes(tmp: Path) -> list[str]:
    records, _ = read_audit(tmp / "audit.jsonl")
    return [r["cause"] for r in records if r["kind"] == "fault"]


def test_scene_model_drives_the_real_detector(tmp_path, model, registry):
    scene = write_scene(tmp_path / "scene", [False] * 5 + [True] * 5 + [False] * 40)
    results, _ = run(make_config(tmp_path, model, scene, registry))
    modes = [r.decision.mode for r in results]
    assert modes[:5] == [Mode.NORMAL] * 5
    assert modes[5:10] == [Mode.STOP] * 5, "STOP in the same frame the person appears"
    assert modes[10:20] == [Mode.STOP] * 10, "held for stop_release_s = 1 s"
    assert Mode.NORMAL not in modes[10:39], "never NORMAL within T_buffer = 3 s"
    assert modes[39:] == [Mode.NORMAL] * 11


FRAME_FAULTS = [
    ("source", "bad_shape", "source: bad frame"),
    ("source", "bad_dtype", "source: bad frame"),
    ("source", "empty", "source: empty frame"),
    ("detector", "raise", "detector 'yolov8-onnx' raised RuntimeError: injected"),
    ("detector", "nan", "detector 'yolov8-onnx' returned detection 0 x1 is not finite: nan"),
    ("detector", "inf", "detector 'yolov8-onnx' returned detection 0 x1 is not finite: inf"),
    ("detector", "wrong_type", "detector 'yolov8-onnx' returned detections is ndarray, not a list"),
    ("optimizer", "raise", "optimizer raised ArithmeticError: injected"),
    ("optimizer", "nan", "optimizer status 'optimal'"),
    ("optimizer", "status", "optimizer status 'max_iter_reached (injected)'"),
    ("robot", "disconnect", "robot: injected: connection lost"),
    ("robot", "raise", "robot 'log' execute raised ConnectionResetError"),
]


@pytest.mark.parametrize(("stage", "kind", "cause"), FRAME_FAULTS)
def test_frame_fault_stops_in_the_same_frame(
    tmp_path, model, empty_scene, registry, stage, kind, cause
):
    at = FAULT_AT
    if stage in ("optimizer", "robot"):
        # the optimizer runs when a move is issued: fault the frame where leg 1 ends (t = 5 s)
        at = 50
    faults = {"inject": [{"stage": stage, "kind": kind, "at_frame": at, "frames": 2}]}
    config = make_config(
        tmp_path, model, empty_scene, registry, faults=faults, motion={"d_normal": 5.0}
    )
    if stage == "robot" and kind == "raise":
        config = make_config(
            tmp_path,
            model,
            empty_scene,
            registry,
            faults={"inject": [{"stage": "robot", "kind": "raise", "at_frame": 0, "frames": 1}]},
        )
        at = 0
    results, summary = run(config)
    hit = results[at]
    assert hit.decision.mode == Mode.STOP, (hit.faults, hit.decision)
    assert any(cause in f for f in hit.faults), hit.faults
    assert cause in hit.decision.reason or hit.command is None or hit.command.mode == Mode.STOP
    assert any(cause in c for c in audit_causes(tmp_path))
    sent = [r for r in robot_log(tmp_path) if "command" in r]
    moves_during_fault = [
        r for r in sent if r["command"]["frame"] in (at, at + 1) and r["command"]["mode"] != "stop"
    ]
    assert not moves_during_fault, "never a move while a fault is active"
    if stage == "robot" and kind == "raise":
        assert any("halt" in r for r in robot_log(tmp_path))
    else:
        assert any(r["command"]["mode"] == "stop" and r["command"]["frame"] == at for r in sent)
    assert summary["end"] == "source ended", "the process keeps running to the end"
    assert results[-1].frame.index == 59


def test_source_eof_stops_and_ends(tmp_path, model, empty_scene, registry):
    faults = {"inject": [{"stage": "source", "kind": "eof", "at_frame": 7}]}
    results, summary = run(make_config(tmp_path, model, empty_scene, registry, faults=faults))
    assert summary["end"] == "source ended" and len(results) == 7
    last = robot_log(tmp_path)[-1]["command"]
    assert last["mode"] == "stop" and last["reason"] == "run ended: source ended"


def test_replay_source_failure_stops_and_ends(tmp_path, model, empty_scene, registry):
    faults = {"inject": [{"stage": "source", "kind": "disconnect", "at_frame": 3}]}
    _, summary = run(make_config(tmp_path, model, empty_scene, registry, faults=faults))
    assert summary["end"].startswith("source failed: ConnectionError: injected")
    assert robot_log(tmp_path)[-1]["command"]["mode"] == "stop"


def test_stale_frame_is_a_fault(tmp_path, model, empty_scene, registry):
    faults = {"inject": [{"stage": "source", "kind": "stale", "at_frame": 4}]}
    results, _ = run(
        make_config(
            tmp_path, model, empty_scene, registry, faults=faults, safety={"max_frame_age_s": 0.5}
        )
    )
    assert results[4].decision.mode == Mode.STOP
    assert results[4].faults[0].startswith("source: stale frame 4: 9.900 s old")


def test_events_disk_full_halts_and_exits_cleanly(tmp_path, model, empty_scene, registry):
    faults = {"inject": [{"stage": "events", "kind": "disk_full", "at_frame": 6}]}
    _, summary = run(make_config(tmp_path, model, empty_scene, registry, faults=faults))
    assert summary["end"].startswith("event sink failed: [Errno 28]")
    log = robot_log(tmp_path)
    assert any(r.get("halt", "").startswith("event sink failed") for r in log)
    assert log[-1]["command"]["mode"] == "stop"
    assert any(c.startswith("event sink failed") for c in audit_causes(tmp_path))


@pytest.mark.parametrize("every", ["frame", "change"])
def test_events_disk_full_drill_fires_without_an_events_file(
    tmp_path, model, empty_scene, registry, every
):
    """The loop builds a frame's event only when the sink keeps it, but a drill always runs."""
    faults = {"inject": [{"stage": "events", "kind": "disk_full", "at_frame": 6}]}
    telemetry = {"events": None, "events_every": every, "audit": str(tmp_path / "audit.jsonl")}
    config = make_config(tmp_path, model, empty_scene, registry, faults=faults, telemetry=telemetry)
    _, summary = run(config)
    assert summary["end"].startswith("event sink failed: [Errno 28]")
    assert robot_log(tmp_path)[-1]["command"]["mode"] == "stop"


def test_event_sink_wants_only_what_it_writes(tmp_path):
    from fencekit.telemetry import EventSink

    assert not EventSink(None).wants(True)
    every_frame = EventSink(str(tmp_path / "a.jsonl"))
    assert every_frame.wants(False) and every_frame.wants(True)
    changes = EventSink(str(tmp_path / "b.jsonl"), "change")
    assert changes.wants(True) and not changes.wants(False)


class LiveImages(ImagesSource):
    """The images source, timestamped as a live camera would be."""

    live = True

    def read(self):
        frame = super().read()
        if frame is None:
            raise StageFault("camera unplugged")
        time.sleep(1 / self.fps)
        from dataclasses import replace

        return replace(frame, t_capture=time.monotonic())


def live_pipeline(tmp_path, model, scene, registry, results, **sections):
    config = make_config(tmp_path, model, scene, registry, **sections)
    from fencekit.pipeline import build_stages

    stages = build_stages(config)
    inner = stages.source
    live = LiveImages(config.stages["source"].settings)
    stages.source = (
        type(inner)(live, inner._specs, inner._counter) if hasattr(inner, "_specs") else live
    )
    return Pipeline(config, stages=stages, on_frame=results.append, max_frames=40)


@pytest.mark.parametrize(
    ("stage", "kind"), [("source", "stall"), ("detector", "slow"), ("robot", "timeout")]
)
def test_a_stalled_loop_is_halted_within_the_bound(
    tmp_path, model, empty_scene, registry, stage, kind
):
    """A stall past the watchdog: the watchdog halts the arm, or the loop abandons the stage."""
    results: list[FrameResult] = []
    at = 50 if stage == "robot" else 5
    faults = {"inject": [{"stage": stage, "kind": kind, "at_frame": at, "seconds": 0.6}]}
    config = make_config(
        tmp_path, model, empty_scene, registry, faults=faults, safety={"watchdog_s": 0.25}
    )
    pipeline = Pipeline(config, on_frame=results.append)
    pipeline.run()
    causes = audit_causes(tmp_path)
    assert any(c.startswith("watchdog:") or "gave no answer within" in c for c in causes), causes
    assert Mode.STOP in (results[at].decision.mode, results[at + 1].decision.mode)
    sent = [r["command"] for r in robot_log(tmp_path) if "command" in r]
    after = (at + 1,) if stage == "robot" else (at, at + 1)  # the hung move itself left before
    assert not [c for c in sent if c["frame"] in after and c["mode"] != "stop"]
    if stage != "detector":  # the loop itself was stuck: only the watchdog could halt
        halts = [r for r in robot_log(tmp_path) if "halt" in r]
        assert halts and halts[0]["halt"].startswith("watchdog: no frame completed for")
        assert pipeline.watchdog_trips >= 1


def test_live_source_disconnect_and_reconnect(tmp_path, model, empty_scene, registry):
    results: list[FrameResult] = []
    faults = {"inject": [{"stage": "source", "kind": "disconnect", "at_frame": 5, "frames": 3}]}
    # a loaded machine must not add stale-frame faults (each restarts the holds): the bound
    # is wide here, the subject is the reconnect
    safety = {"watchdog_s": 2.0}
    pipeline = live_pipeline(
        tmp_path, model, empty_scene, registry, results, faults=faults, safety=safety
    )
    summary = pipeline.run()
    assert summary["end"] == "max_frames 40 reached", "it kept running after reconnecting"
    log = robot_log(tmp_path)
    stop = next(r for r in log if r["command"]["mode"] == "stop")
    assert "source failed: ConnectionError: injected" in stop["command"]["reason"]
    records, _ = read_audit(tmp_path / "audit.jsonl")
    ends = [r for r in records if r["kind"] == "fault_end" and "source failed" in r["cause"]]
    assert sum("source failed" in c for c in audit_causes(tmp_path)) == 1, "one record, not 3"
    assert len(ends) == 1 and ends[0]["count"] >= 3, "... with the count of failed reads"
    assert results[5].decision.mode == Mode.STOP, "the STOP is held after the source comes back"
    assert results[-1].decision.mode == Mode.NORMAL, "and released once the holds elapse"


EXPLODING_ZONER = '''
from fencekit import hookimpl
from fencekit.registry import PluginSettings


class ExplodingZoner:
    """A third-party zoner that fails on the fourth frame."""

    def __init__(self, settings):
        self.calls = 0

    def layout(self, width, height):
        return {}

    def zones(self, detections, width, height):
        self.calls += 1
        if self.calls == 4:
            raise KeyError("third-party bug")
        return []


@hookimpl
def register_zoners(register):
    register("exploding", ExplodingZoner, PluginSettings)
'''


def test_exception_in_a_third_party_plugin_stops(tmp_path, model, empty_scene, monkeypatch):
    import importlib

    from fencekit.registry import load_registry

    (tmp_path / "fk_exploding.py").write_text(EXPLODING_ZONER)
    monkeypatch.syspath_prepend(str(tmp_path))
    registry = load_registry(extra_modules=[importlib.import_module("fk_exploding")])
    results, summary = run(make_config(tmp_path, model, empty_scene, registry, zoner="exploding"))
    assert results[3].decision.mode == Mode.STOP
    assert results[3].faults == ["zoner 'exploding' raised KeyError: 'third-party bug'"]
    assert results[2].decision.mode == Mode.NORMAL and summary["end"] == "source ended"
