"""The event sink writes on a thread of its own and never holds up the loop: the events it
keeps are written once, in order; beyond its backlog it drops and counts; a write that fails is
raised at the loop, once; closing ends within its bound and says what was lost.

Real files, FIFOs read slowly or not at all (by a thread or another process) and /dev/full (a
full disk), no mocks.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fencekit.telemetry import EVENT_BACKLOG, EventSink

DEV_FULL = Path("/dev/full")
SCENARIO = Path(__file__).parents[2] / "examples" / "scenarios" / "paper.yaml"


def lines(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@settings(max_examples=60, deadline=None)
@given(
    changes=st.lists(st.booleans(), max_size=3 * EVENT_BACKLOG),
    every=st.sampled_from(["frame", "change"]),
)
@example(changes=[], every="frame")
@example(changes=[True] * (EVENT_BACKLOG + 1), every="change")
def test_every_event_kept_is_written_once_in_order_and_the_rest_are_counted(
    tmp_path_factory: pytest.TempPathFactory, changes: list[bool], every: str
) -> None:
    path = tmp_path_factory.mktemp("events") / "events.jsonl"
    sink = EventSink(str(path), every)
    built: list[int] = []
    for frame, changed in enumerate(changes):
        if sink.wants(changed):
            sink.emit(lambda frame=frame: built.append(frame) or {"frame": frame}, changed, frame)
    sink.close()
    wanted = [f for f, changed in enumerate(changes) if every == "frame" or changed]
    written = lines(path)
    end = written.pop() if written and written[-1].get("kind") == "events_dropped" else None
    frames = [e["frame"] for e in written]
    assert frames == sorted(set(frames)) and set(frames) <= set(wanted), "in order, once"
    assert built == frames, "a dropped event is never built"
    assert len(frames) + sink.dropped == len(wanted) and sink.written == len(frames)
    assert (end is None) == (sink.dropped == 0)
    assert end is None or end == {
        "kind": "events_dropped",
        "dropped": sink.dropped,
        "written": len(frames),
    }


def test_a_lagging_reader_never_holds_the_loop_and_what_it_gets_is_in_order(
    tmp_path: Path,
) -> None:
    fifo = tmp_path / "events.fifo"
    os.mkfifo(fifo)
    received: list[bytes] = []

    def slow_reader() -> None:
        with open(fifo, "rb") as f:
            while chunk := f.read(64):
                received.append(chunk)
                time.sleep(0.002)

    reader = threading.Thread(target=slow_reader)
    reader.start()
    sink = EventSink(str(fifo))
    count = 10 * EVENT_BACKLOG
    for frame in range(count):
        sink.emit(lambda frame=frame: {"frame": frame, "pad": "x" * 200}, False, frame)
        assert sink._events.qsize() <= EVENT_BACKLOG
    sink.close()
    reader.join(timeout=60)
    written = [json.loads(line) for line in b"".join(received).decode().splitlines()]
    if sink.dropped:
        assert written.pop() == {
            "kind": "events_dropped",
            "dropped": sink.dropped,
            "written": sink.written,
        }
    frames = [e["frame"] for e in written]
    assert frames == sorted(set(frames)) and len(frames) + sink.dropped == count


@pytest.mark.skipif(not DEV_FULL.exists(), reason="needs /dev/full (Linux)")
def test_a_full_disk_is_raised_at_the_loop_once() -> None:
    sink = EventSink(str(DEV_FULL))
    raised: list[OSError] = []
    for frame in range(2000):
        try:
            sink.emit(lambda frame=frame: {"frame": frame, "pad": "x" * 100}, False, frame)
        except OSError as exc:
            raised.append(exc)
        if raised:
            break
        time.sleep(0.0005)
    deadline = time.monotonic() + 30
    while not raised and time.monotonic() < deadline:
        try:
            sink.emit(lambda: {"frame": -1}, False, -1)
        except OSError as exc:
            raised.append(exc)
        time.sleep(0.01)
    assert raised and raised[0].errno == 28, raised
    sink.close()  # already raised: the end of the run does not raise it again


def test_a_failure_after_the_last_emit_is_raised_by_close(tmp_path: Path) -> None:
    sink = EventSink(str(tmp_path / "events.jsonl"))

    def broken() -> dict[str, Any]:
        raise ValueError("a bug in the event")

    sink.emit(broken, False, 0)
    with pytest.raises(OSError, match="event writer failed: ValueError: a bug in the event"):
        sink.close()


def test_a_failed_writer_writes_nothing_more(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    sink = EventSink(str(path))
    sink.emit(lambda: {"frame": 0}, False, 0)

    def broken() -> dict[str, Any]:
        raise ValueError("broken")

    sink.emit(broken, False, 1)
    deadline = time.monotonic() + 30
    with pytest.raises(OSError, match="event writer failed"):
        while time.monotonic() < deadline:
            sink.emit(lambda: {"frame": 2}, False, 2)
            time.sleep(0.005)
    sink.close()
    assert [e["frame"] for e in lines(path)] == [0]


def test_a_pipeline_writing_to_a_full_disk_halts_and_ends(tmp_path: Path) -> None:
    if not DEV_FULL.exists():
        pytest.skip("needs /dev/full (Linux)")
    from fencekit.config import parse_config
    from fencekit.pipeline import Pipeline
    from fencekit.registry import load_registry

    config = parse_config(
        {
            "source": {"plugin": "scenario", "path": str(SCENARIO), "duration": 600},
            "detector": "simulated",
            "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
            "telemetry": {"events": str(DEV_FULL), "summary": False},
        },
        load_registry(),
    )
    summary = Pipeline(config).run()
    assert summary["end"].startswith("event sink failed: [Errno 28]"), summary["end"]
    robot = [json.loads(line) for line in (tmp_path / "robot.jsonl").read_text().splitlines()]
    assert any(r.get("halt", "").startswith("event sink failed") for r in robot)
    assert robot[-1]["command"]["mode"] == "stop"


class StuckDisk:
    """A FIFO whose reader opens it and never reads: once the pipe's buffer is full, every
    write blocks, as on a hung network disk. `release` drains it so the writer can end."""

    def __init__(self, tmp_path: Path):
        self.path = tmp_path / "stuck.fifo"
        os.mkfifo(self.path)
        self.opened = threading.Event()
        self.go = threading.Event()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        with open(self.path, "rb") as f:
            self.opened.set()
            self.go.wait(120)
            while f.read(65536):
                pass

    def release(self) -> None:
        self.go.set()
        self.reader.join(timeout=1)  # it reads on until the writer ends (a daemon)


def test_a_hung_disk_never_holds_the_loop_and_close_gives_up_within_its_bound(
    tmp_path: Path,
) -> None:
    from fencekit import telemetry

    disk = StuckDisk(tmp_path)
    sink = EventSink(str(disk.path))
    try:
        for frame in range(100_000):
            event = lambda frame=frame: {"frame": frame, "pad": "x" * 1000}  # noqa: E731
            sink.emit(event, False, frame)
        assert sink._events.full() and sink.dropped > 90_000, sink.dropped
        with pytest.raises(OSError, match=r"could not finish .* queued events not written") as e:
            sink.close()
        assert f"{sink.dropped} dropped" in str(e.value)
        assert not any(t.name == "fencekit-events" for t in threading.enumerate()), (
            "the writer ended: nothing is left waiting on the reader"
        )
        assert telemetry.CLOSE_WAIT_S <= 2.0, "the documented bound"
    finally:
        disk.release()


def scenario_with_a_person_in_the_critical_zone(tmp_path: Path) -> Path:
    path = tmp_path / "critical.yaml"
    person = {"name": "worker", "size": [160, 440], "path": [[0, 640, 420], [3600, 640, 420]]}
    path.write_text(
        json.dumps({"width": 1280, "height": 720, "fps": 30, "duration": 3600, "people": [person]})
    )
    return path


SLOW_READER = """
import sys, time
fifo, count = sys.argv[1], sys.argv[2]
with open(fifo, "rb", buffering=0) as f:  # unbuffered: the pipe drains a line at a time
    n = 0
    while f.readline():
        n += 1
        with open(count, "w") as out:
            out.write(str(n))
        time.sleep(1.0)
"""


def test_a_fifo_read_a_line_a_second_never_stalls_the_fence(tmp_path: Path) -> None:
    """Another process reads the events a line a second while a person stands in the critical
    zone: every frame is decided (STOP) at the loop's own pace, the events it could not take
    are dropped and counted, and the run ends with the arm stopped, within the close bound."""
    from fencekit import telemetry
    from fencekit.audit import read_audit
    from fencekit.config import parse_config
    from fencekit.pipeline import FrameResult, Pipeline
    from fencekit.registry import load_registry

    fifo, count = tmp_path / "events.fifo", tmp_path / "read.txt"
    os.mkfifo(fifo)
    reader = subprocess.Popen([sys.executable, "-c", SLOW_READER, str(fifo), str(count)])
    try:
        config = parse_config(
            {
                "source": {
                    "plugin": "scenario",
                    "path": str(scenario_with_a_person_in_the_critical_zone(tmp_path)),
                },
                "detector": "simulated",
                "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
                "telemetry": {
                    "events": str(fifo),
                    "summary": False,
                    "audit": str(tmp_path / "audit.jsonl"),
                },
            },
            load_registry(),
        )
        frames = 600
        seen: list[tuple[str, float, int]] = []  # mode, ms in the event sink, lines read

        def on_frame(r: FrameResult) -> None:
            read = int(count.read_text() or 0) if count.exists() else 0
            seen.append((str(r.decision.mode), r.timings_ms["events"], read))

        pipeline = Pipeline(config, max_frames=frames, on_frame=on_frame)
        summary = pipeline.run()
    finally:
        reader.kill()
        reader.wait(timeout=30)
    assert summary["frames"] == frames and summary["end"] == f"max_frames {frames} reached"
    assert all(mode == "stop" for mode, _, _ in seen[1:]), "the person is seen on every frame"
    assert seen[-1][2] < frames, "the loop went on while the reader had read fewer lines"
    assert pipeline.events.dropped > 0 and summary["events_dropped"] == pipeline.events.dropped
    assert max(ms for _, ms, _ in seen) < telemetry.CLOSE_WAIT_S * 1e3, "emit never waits"
    robot = [json.loads(line) for line in (tmp_path / "robot.jsonl").read_text().splitlines()]
    assert robot[-1]["command"]["mode"] == "stop"
    records, _ = read_audit(tmp_path / "audit.jsonl")
    assert records[-1]["kind"] == "end" and records[-1]["events_dropped"] > 0
    assert any("queued events not written" in str(r.get("cause", "")) for r in records)
