"""The event sink writes on a thread of its own: every event the loop hands over is written,
once, in order, whatever the disk does; a write that fails is raised at the loop, once.

Real files, a FIFO read slowly (a disk that lags) and /dev/full (a full disk), no mocks.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fencekit.telemetry import EVENT_BACKLOG, EventSink

DEV_FULL = Path("/dev/full")
SCENARIO = Path(__file__).parents[1] / "examples" / "scenarios" / "paper.yaml"


def lines(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@settings(max_examples=60, deadline=None)
@given(
    changes=st.lists(st.booleans(), max_size=3 * EVENT_BACKLOG),
    every=st.sampled_from(["frame", "change"]),
)
@example(changes=[], every="frame")
@example(changes=[True] * (EVENT_BACKLOG + 1), every="change")
def test_every_event_handed_over_is_written_once_in_order(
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
    assert [e["frame"] for e in lines(path)] == wanted
    assert built == wanted, "each event is built once, in order"


def test_a_lagging_disk_holds_the_loop_back_and_loses_nothing(tmp_path: Path) -> None:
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
    assert [e["frame"] for e in written] == list(range(count))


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


def test_a_hung_disk_holds_the_loop_until_a_stop_and_close_gives_up(tmp_path: Path) -> None:
    from fencekit import telemetry

    disk = StuckDisk(tmp_path)
    sink = EventSink(str(disk.path))
    stop = threading.Event()

    def keep_waiting() -> None:
        if stop.is_set():
            raise RuntimeError("stop requested")

    try:
        stop.set()  # keep_waiting is only called once the backlog is full
        with pytest.raises(RuntimeError, match="stop requested"):
            for frame in range(100_000):
                event = lambda frame=frame: {"frame": frame, "pad": "x" * 1000}  # noqa: E731
                sink.emit(event, False, frame, keep_waiting)
        assert sink._events.full() and frame < 1000, frame
        t0 = time.monotonic()
        with pytest.raises(OSError, match=r"event writer hung .* queued events not written"):
            sink.close()
        assert time.monotonic() - t0 < 2 * telemetry.CLOSE_WAIT_S + 5
    finally:
        disk.release()


def test_a_stop_during_a_hung_event_write_ends_the_run(tmp_path: Path) -> None:
    from fencekit.audit import read_audit
    from fencekit.config import parse_config
    from fencekit.pipeline import Pipeline
    from fencekit.registry import load_registry

    disk = StuckDisk(tmp_path)
    config = parse_config(
        {
            "source": {"plugin": "scenario", "path": str(SCENARIO), "duration": 3600},
            "detector": "simulated",
            "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
            "telemetry": {
                "events": str(disk.path),
                "summary": False,
                "audit": str(tmp_path / "audit.jsonl"),
            },
        },
        load_registry(),
    )
    pipeline = Pipeline(config)
    summaries: list[dict[str, Any]] = []
    run = threading.Thread(target=lambda: summaries.append(pipeline.run()), daemon=True)
    try:
        run.start()
        deadline = time.monotonic() + 60
        while not pipeline.events._events.full() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert pipeline.events._events.full(), "the loop never filled the backlog"
        frames = pipeline.stats.frames
        time.sleep(0.3)
        assert pipeline.stats.frames - frames <= 1, "the loop went on past a full backlog"
        pipeline.request_stop("operator")
        run.join(timeout=30)
        assert not run.is_alive(), "the run did not end"
    finally:
        disk.release()
    assert summaries and summaries[0]["end"] == "operator"
    robot = [json.loads(line) for line in (tmp_path / "robot.jsonl").read_text().splitlines()]
    assert robot[-1]["command"]["mode"] == "stop"
    records, _ = read_audit(tmp_path / "audit.jsonl")
    assert any("event writer hung" in str(r.get("cause", "")) for r in records)
