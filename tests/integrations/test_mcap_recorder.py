"""The MCAP recorder, read back by the independent reader: `fencekit run` writes the file with
foxglove-sdk; the `mcap` package (and mcap-protobuf-support, for Foxglove's protobuf schemas)
reads it, and every frame must be there with the Foxglove schema names, the frame's time and
the same event as the JSON-lines file. A recorder whose disk fails is switched off with one
line, and the run decides exactly as it does without it."""

from __future__ import annotations

import base64
import gc
import json
import logging
import os
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import hypothesis
import pytest
import yaml
from conftest import modules_loaded_by, shared_path, top_level
from hypothesis import example, given, settings
from hypothesis import strategies as st

pytest.importorskip("foxglove", reason="needs the foxglove extra: pip install 'fencekit[foxglove]'")
mcap_reader = pytest.importorskip("mcap.reader", reason="needs the mcap reader (foxglove extra)")
mcap_protobuf = pytest.importorskip("mcap_protobuf.decoder", reason="needs mcap-protobuf-support")

FRAMES = 45
WIDTH, HEIGHT, FPS = 320, 240, 30.0
JSON_SCHEMA_NAMES = {
    "/fencekit/events": "fencekit.FrameEvent",
    "/fencekit/d_star": "fencekit.MoveDuration",
    "/fencekit/commands": "fencekit.Command",
    "/fencekit/faults": "fencekit.Faults",
    "/fencekit/timings": "fencekit.StageTimings",
}


def schema_names(cameras: tuple[str, ...]) -> dict[str, str]:
    """Every topic a recording of these cameras has, with its schema's name."""
    images = {f"/fencekit/camera/{c}/image": "foxglove.CompressedImage" for c in cameras}
    notes = {f"/fencekit/camera/{c}/annotations": "foxglove.ImageAnnotations" for c in cameras}
    return images | notes | JSON_SCHEMA_NAMES


def scenario(tmp: Path, mcap: Any, frames: int = FRAMES, **telemetry: Any) -> Path:
    """A person walking across the three vertical zones, with a tracker (track ids)."""
    duration = frames / FPS
    walk = [[0.0, -40, 120], [duration / 2, 340, 120], [duration, -40, 120]]
    config = {
        "source": {
            "plugin": "scenario",
            "people": [{"size": [60, 150], "path": walk}],
            "width": WIDTH,
            "height": HEIGHT,
            "fps": FPS,
            "duration": duration,
        },
        "detector": {"plugin": "simulated"},
        "tracker": {"plugin": "kalman"},
        "zoner": {"plugin": "vertical-three"},
        "robot": {"plugin": "log", "output": str(tmp / "robot.jsonl")},
        "telemetry": {
            "events": str(tmp / "events.jsonl"),
            "summary": False,
            **({"mcap": mcap} if mcap is not None else {}),
            **telemetry,
        },
    }
    path = tmp / "run.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def fencekit(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fencekit", "-q", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "FENCEKIT_LOAD_PLUGINS": ""},
    )


def read_back(path: Path) -> dict[str, Any]:
    """Everything in the file, through the independent reader: per topic its schema name and
    its messages as (log time, decoded message)."""
    decoder = mcap_protobuf.DecoderFactory()
    topics: dict[str, dict[str, Any]] = {}
    with path.open("rb") as f:
        reader = mcap_reader.make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            topics[channel.topic] = {"schema": schema.name, "encoding": schema.encoding}
            topics[channel.topic]["messages"] = []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "json":
                assert schema is not None and schema.encoding == "jsonschema"
                decoded: Any = json.loads(message.data)
            else:
                assert channel.message_encoding == "protobuf"
                decode = decoder.decoder_for(channel.message_encoding, schema)
                assert decode is not None
                decoded = decode(message.data)
            topics[channel.topic]["messages"].append((message.log_time, decoded))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return {"topics": topics, "metadata": metadata}


def events(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def stamp_ns(message: Any) -> int:
    return int(message.timestamp.seconds) * 1_000_000_000 + int(message.timestamp.nanos)


def check_recording(
    recorded: dict[str, Any], jsonl: list[dict[str, Any]], cameras: tuple[str, ...] = ("main",)
) -> None:
    """Every channel, one image, annotation and event per frame, each at the frame's time,
    the events equal to the JSON-lines file's."""
    topics = recorded["topics"]
    names = schema_names(cameras)
    assert set(topics) == set(names)
    for topic, name in names.items():
        assert topics[topic]["schema"] == name
    offset = int(recorded["metadata"]["fencekit.time"]["offset_ns"])
    assert offset > 0, "a replay from 0 is placed at the wall time it was recorded"
    frames = [e["frame"] for e in jsonl]
    wanted = [round(e["t"] * 1e9) + offset for e in jsonl]
    for topic in [t for t in names if t != "/fencekit/commands"]:
        got = topics[topic]["messages"]
        assert len(got) == len(jsonl), f"{topic}: {len(got)} messages for {len(jsonl)} frames"
        # the events' t is rounded to the microsecond
        assert all(abs(t - w) <= 1000 for (t, _), w in zip(got, wanted, strict=True)), topic
    for name in cameras:
        image = topics[f"/fencekit/camera/{name}/image"]["messages"]
        annotated = topics[f"/fencekit/camera/{name}/annotations"]["messages"]
        for (t, picture), (t2, notes) in zip(image, annotated, strict=True):
            assert t == t2 == stamp_ns(picture) == stamp_ns(notes) > 0
            assert picture.format == "jpeg" and picture.data[:2] == b"\xff\xd8"
            assert picture.frame_id == name
            assert all(stamp_ns(p) == t for p in notes.points)
    recorded_events = [e for _, e in topics["/fencekit/events"]["messages"]]
    assert recorded_events == jsonl
    assert [e["frame"] for e in recorded_events] == frames
    commands = [e["command"] for e in jsonl if e["command"] is not None]
    assert [c for _, c in topics["/fencekit/commands"]["messages"]] == commands
    d_star = [m["d"] for _, m in topics["/fencekit/d_star"]["messages"]]
    assert commands and d_star[-1] in {c["d"] for c in commands}
    faults = [m["faults"] for _, m in topics["/fencekit/faults"]["messages"]]
    assert faults == [e["faults"] for e in jsonl]
    timings = [m["ms"] for _, m in topics["/fencekit/timings"]["messages"]]
    assert all(set(e["timings_ms"]) <= set(ms) for e, ms in zip(jsonl, timings, strict=True))
    recording = recorded["metadata"]["fencekit.recording"]
    assert recording == {"frames_written": str(len(jsonl)), "frames_dropped": "0"}


def test_a_recorded_scenario_has_every_channel_for_every_frame_as_the_reader_sees_it(tmp_path):
    config = scenario(tmp_path, {"path": "run.mcap", "queue": 2 * FRAMES})
    done = fencekit("run", str(config), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    recorded = read_back(tmp_path / "run.mcap")
    jsonl = events(tmp_path / "events.jsonl")
    assert len(jsonl) == FRAMES
    check_recording(recorded, jsonl)
    # what the annotations show: the zoner's three zones, every box with its track id, the banner
    annotated = [m for _, m in recorded["topics"]["/fencekit/camera/main/annotations"]["messages"]]
    for event, notes in zip(jsonl, annotated, strict=True):
        boxes = len(event["detections"])
        assert len(notes.points) == 3 + boxes, "three zone outlines, then one per box"
        assert all(len(p.points) >= 3 for p in notes.points[:3])
        texts = [t.text for t in notes.texts]
        assert texts[:3] == ["attention-left (slow)", "attention-right (slow)", "critical (stop)"]
        assert any(t.startswith(f"{event['mode'].upper()}  {event['reason']}") for t in texts)
        for d in event["detections"]:
            assert any(t.endswith(f"#{d['track']}") for t in texts if "track" in d), texts
    assert any(e["detections"] for e in jsonl) and any(e["mode"] == "stop" for e in jsonl)


def test_each_of_several_cameras_has_its_images_and_its_own_boxes(tmp_path):
    config = yaml.safe_load(
        scenario(tmp_path, {"path": "run.mcap", "queue": 2 * FRAMES}).read_text()
    )
    source = config.pop("source")
    late = {**source, "people": [{"size": [60, 150], "path": [[0.0, 160, 120], [1.5, 160, 120]]}]}
    config["cameras"] = {"door": {"source": source}, "bench": {"source": late}}
    path = tmp_path / "two.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    done = fencekit("run", str(path), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    recorded = read_back(tmp_path / "run.mcap")
    jsonl = events(tmp_path / "events.jsonl")
    check_recording(recorded, jsonl, cameras=("door", "bench"))
    for name in ("door", "bench"):
        notes = [
            m for _, m in recorded["topics"][f"/fencekit/camera/{name}/annotations"]["messages"]
        ]
        zones = 3 if name == "door" else 0  # an observer is told the first camera's zoner only
        for event, note in zip(jsonl, notes, strict=True):
            boxes = [d for d in event["detections"] if d["camera"] == name]
            assert len(note.points) == zones + len(boxes)
        images = recorded["topics"][f"/fencekit/camera/{name}/image"]["messages"]
        assert {m.frame_id for _, m in images} == {name}


def decisions(tmp: Path) -> list[tuple[Any, ...]]:
    """Each frame's decision and command (the times each stage took are not decisions)."""
    return [(e["frame"], e["t"], e["mode"], e["reason"], e["command"]) for e in events(tmp)]


def test_a_recorder_whose_disk_fails_is_off_with_one_line_and_the_decisions_do_not_change(
    tmp_path,
):
    plain, failing = tmp_path / "plain", tmp_path / "failing"
    plain.mkdir()
    failing.mkdir()
    (failing / "run.mcap").symlink_to("/dev/full")  # every write: ENOSPC, as on a full disk
    without = fencekit("run", str(scenario(plain, None)), cwd=plain)
    mcap = {"path": "run.mcap", "queue": 2 * FRAMES, "flush_s": 0.1}
    recording = fencekit("run", str(scenario(failing, mcap)), cwd=failing)
    assert without.returncode == recording.returncode == 0, recording.stderr
    lines = [line for line in recording.stderr.splitlines() if "mcap" in line]
    assert len(lines) == 1, recording.stderr
    assert "mcap failed and is off for this run" in lines[0] and "No space left" in lines[0]
    assert decisions(failing / "events.jsonl") == decisions(plain / "events.jsonl")
    robot = [json.loads(line) for line in (failing / "robot.jsonl").read_text().splitlines()]
    alone = [json.loads(line) for line in (plain / "robot.jsonl").read_text().splitlines()]
    assert robot == alone


@pytest.mark.shared
def test_the_shared_video_is_recorded_frame_for_frame_with_the_real_model(tmp_path):
    video = shared_path("video", "one-by-one-person-detection.mp4")
    model = shared_path("models", "yolov8n_int8.onnx")
    config = {
        "source": {"plugin": "video", "path": str(video)},
        "detector": {"plugin": "yolov8-onnx", "model": str(model)},
        "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
        "telemetry": {
            "events": str(tmp_path / "events.jsonl"),
            "summary": False,
            "mcap": {"path": "run.mcap", "queue": 64},
        },
    }
    path = tmp_path / "video.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    done = fencekit("run", str(path), "--max-frames", "20", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    jsonl = events(tmp_path / "events.jsonl")
    assert len(jsonl) == 20
    check_recording(read_back(tmp_path / "run.mcap"), jsonl)


@pytest.mark.parametrize(
    ("mcap", "line"),
    [
        ("run.txt", "telemetry.mcap.path: must end in .mcap, got 'run.txt'"),
        ({"path": "a.mcap", "jpeg_quality": 5}, "telemetry.mcap.jpeg_quality: "),
        ({"path": "a.mcap", "queue": 0}, "telemetry.mcap.queue: "),
        ({"path": "a.mcap", "jpg": 80}, "telemetry.mcap.jpg: unknown key"),
        ({"path": "a.mcap", "compression": "gzip"}, "telemetry.mcap.compression: "),
        ({}, "telemetry.mcap: set path (a file), live (the WebSocket server) or both"),
        ({"live": {"host": "0.0.0.0"}}, "telemetry.mcap.live.host: '0.0.0.0' is not a loopback"),
        ({"live": {"port": 70000}}, "telemetry.mcap.live.port: "),
    ],
)
def test_a_bad_recorder_setting_is_one_line_naming_its_yaml_path(tmp_path, mcap, line):
    from click.testing import CliRunner

    from fencekit.cli import cli

    done = CliRunner().invoke(cli, ["validate", str(scenario(tmp_path, mcap))])
    assert done.exit_code != 0
    errors = [x for x in done.output.splitlines() if x.strip()]
    assert len(errors) == 1 and line in errors[0], errors


def test_the_plain_path_form_records_and_the_core_never_imports_foxglove_for_it(tmp_path):
    loaded = modules_loaded_by(
        "from fencekit.config import TelemetryConfig\n"
        "assert TelemetryConfig(mcap='run.mcap').mcap.path == 'run.mcap'\n"
        "import fencekit.pipeline, fencekit.integrations"
    )
    assert "foxglove" not in top_level(loaded) and "mcap" not in top_level(loaded)


def listening_addresses(port: int) -> set[str]:
    """The local IPv4 addresses a TCP socket listens on at `port` (from /proc/net/tcp)."""
    found = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, hex_port = local.split(":")
        if state == "0A" and int(hex_port, 16) == port:  # LISTEN
            found.add(".".join(str(b) for b in reversed(bytes.fromhex(address))))
    return found


def test_the_live_server_serves_the_same_channels_on_loopback_to_an_independent_client(tmp_path):
    """foxglove-sdk's WebSocket server, read by the `websockets` package speaking the Foxglove
    WebSocket protocol itself: the advertised schemas, then each frame's messages as they
    happen, stamped as in the file."""
    from mcap.records import Schema
    from websockets.sync.client import connect

    from fencekit.cli import load
    from fencekit.integrations import observers_for
    from fencekit.pipeline import Pipeline

    # 5 s at the camera's pace: time enough to connect and subscribe on a loaded machine
    _, config = load(str(scenario(tmp_path, {"live": {"port": 0}}, frames=150)))
    observers = observers_for(config)
    (recorder,) = observers
    pipeline = Pipeline(config, realtime=True, observers=observers)
    run = threading.Thread(target=pipeline.run)
    run.start()
    try:
        end = time.monotonic() + 60
        while recorder.server is None and run.is_alive() and time.monotonic() < end:
            time.sleep(0.01)
        port = recorder.server.port
        assert listening_addresses(port) == {"127.0.0.1"}
        url = f"ws://127.0.0.1:{port}"
        received: dict[str, list[tuple[int, bytes]]] = {}
        with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=30) as ws:
            channels: dict[int, dict[str, Any]] = {}
            while len(channels) < len(schema_names(("main",))):
                message = ws.recv(timeout=30)
                if isinstance(message, str) and json.loads(message)["op"] == "advertise":
                    channels |= {c["id"]: c for c in json.loads(message)["channels"]}
            advertised = {c["topic"]: c["schemaName"] for c in channels.values()}
            assert advertised == schema_names(("main",))
            ws.send(
                json.dumps(
                    {
                        "op": "subscribe",
                        "subscriptions": [{"id": k, "channelId": k} for k in channels],
                    }
                )
            )
            while len(received.get("/fencekit/events", [])) < 10:
                message = ws.recv(timeout=30)
                if isinstance(message, bytes):
                    opcode, subscription, stamp = struct.unpack_from("<BIQ", message)
                    assert opcode == 1  # message data
                    topic = channels[subscription]["topic"]
                    received.setdefault(topic, []).append((stamp, message[13:]))
    finally:
        run.join(60)
    jsonl = {e["frame"]: e for e in events(tmp_path / "events.jsonl")}
    live_events = [(t, json.loads(data)) for t, data in received["/fencekit/events"]]
    offset = recorder.offset_ns
    for stamp, event in live_events:
        assert event == jsonl[event["frame"]]
        assert abs(stamp - (round(event["t"] * 1e9) + offset)) <= 1000
    image_channel = next(c for c in channels.values() if c["topic"].endswith("/image"))
    schema = Schema(
        id=1,
        name=image_channel["schemaName"],
        encoding=image_channel["schemaEncoding"],
        data=base64.b64decode(image_channel["schema"]),
    )
    decode = mcap_protobuf.DecoderFactory().decoder_for("protobuf", schema)
    assert decode is not None
    for stamp, data in received["/fencekit/camera/main/image"]:
        image = decode(data)
        assert image.format == "jpeg" and image.data[:2] == b"\xff\xd8"
        assert stamp_ns(image) == stamp > 0


def test_a_live_port_already_taken_is_one_line_and_leaves_no_file(tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        mcap = {"path": "run.mcap", "live": {"port": port}}
        done = fencekit("run", str(scenario(tmp_path, mcap)), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "observer mcap is off for this run" in lines[0], lines
    assert "Address already in use" in lines[0]
    assert not (tmp_path / "run.mcap").exists()
    assert len(events(tmp_path / "events.jsonl")) == FRAMES


@pytest.fixture(scope="module")
def small_disk(tmp_path_factory):
    """A real tmpfs of 256 KiB, mounted for these tests (skipped where mounting is not allowed)."""
    mount = tmp_path_factory.mktemp("tmpfs")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=True)


class Complaints(logging.Handler):
    """Every warning and error logged while installed (on the root logger)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(f"{record.name}: {record.getMessage()}")

    def __enter__(self) -> Complaints:
        logging.getLogger().addHandler(self)
        return self

    def __exit__(self, *exc: object) -> None:
        logging.getLogger().removeHandler(self)


def run_in_process(config_path: Path) -> Any:
    from fencekit.cli import load
    from fencekit.integrations import observers_for
    from fencekit.pipeline import Pipeline

    _, config = load(str(config_path))
    observers = observers_for(config)
    Pipeline(config, observers=observers).run()
    return observers


@settings(max_examples=10, deadline=None)
@given(room=st.integers(0, 48 * 1024))
@example(room=0)
@example(room=256 * 1024)
def test_whenever_the_disk_fills_the_recorder_is_off_with_one_line_and_decisions_do_not_change(
    tmp_path_factory, small_disk, room
):
    """The disk fills at any point of the run (`room` bytes were left on it): the recorder
    either finishes (a readable file with every frame) or is off with one line, and every
    decision and command is the one the run makes without it."""
    tmp = tmp_path_factory.mktemp("full")
    plain = tmp / "plain"
    plain.mkdir()
    run_in_process(scenario(plain, None))
    filler = small_disk / "filler"
    free = os.statvfs(small_disk).f_bavail * os.statvfs(small_disk).f_frsize
    filler.write_bytes(bytes(max(free - room, 0)))
    target = small_disk / "run.mcap"
    try:
        with Complaints() as logged:
            (recorder,) = run_in_process(scenario(tmp, {"path": str(target), "queue": 2 * FRAMES}))
            recorder._writer = None
            gc.collect()  # a writer the recorder left open would complain when collected
        complaints = logged.lines
        hypothesis.event("the disk filled" if complaints else "the recorder finished")
        if not complaints:
            assert recorder.failed is None
            check_recording(read_back(target), events(tmp / "events.jsonl"))
        else:  # while recording, or while finishing the file
            assert len(complaints) == 1, complaints
            assert "mcap failed" in complaints[0] and "No space left" in complaints[0]
    finally:
        filler.unlink()
        target.unlink(missing_ok=True)
    assert decisions(tmp / "events.jsonl") == decisions(plain / "events.jsonl")
    assert (tmp / "robot.jsonl").read_text() == (plain / "robot.jsonl").read_text()
