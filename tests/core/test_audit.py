"""The write-ahead audit log, proven with a real process killed mid-run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule
from scene_model import build_scene_model, write_scene

from fencekit.audit import MAX_LINE_BYTES, TORN_LAST_LINE, AuditLog, read_audit, summarise
from fencekit.cli import cli
from fencekit.config import parse_config
from fencekit.pipeline import Pipeline
from fencekit.registry import load_registry


@pytest.fixture
def busy_run(tmp_path) -> tuple[Path, Path, Path]:
    """A realtime replay whose mode flips every other frame: a command on most frames."""
    model = build_scene_model(tmp_path / "scene.onnx")
    scene = write_scene(tmp_path / "scene", [(i // 2) % 2 == 1 for i in range(400)])
    config = tmp_path / "config.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "source": {"plugin": "images", "path": str(scene), "fps": 20},
                "detector": {"plugin": "yolov8-onnx", "model": str(model)},
                "optimizer": "closed-form",
                "policy": {"plugin": "paper", "t_buffer_s": 0, "stop_release_s": 0},
                "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
                "telemetry": {"audit": str(tmp_path / "audit.jsonl")},
            }
        )
    )
    return config, tmp_path / "robot.jsonl", tmp_path / "audit.jsonl"


def start(config: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "fencekit", "-q", "run", str(config), "--realtime"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_until(condition, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "the run never got that far"
        time.sleep(0.05)


def wait_for_lines(path: Path, count: int) -> None:
    wait_until(lambda: path.exists() and len(path.read_text().splitlines()) >= count)


def received(robot_log: Path) -> list[dict]:
    lines = robot_log.read_text().splitlines()
    complete = [json.loads(line) for line in lines if line.endswith("}")]
    return [r["command"] for r in complete if "command" in r]


def test_sigkill_every_received_command_is_in_the_log(busy_run):
    config, robot_log, audit_log = busy_run
    proc = start(config)
    try:
        wait_until(lambda: robot_log.exists() and len(received(robot_log)) >= 12)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    records, _torn = read_audit(audit_log)
    logged = {r["command"]["seq"] for r in records if r["kind"] == "command"}
    got = received(robot_log)
    assert len(got) >= 12
    assert {c["seq"] for c in got} <= logged, "a command reached the robot without a record"
    assert records[0]["kind"] == "start" and len(records[0]["config_sha256"]) == 64
    assert not any(r["kind"] == "end" for r in records), "killed: no end record"
    assert summarise(records)["ended"].startswith("no end record")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_the_robot_flushes_and_exits_0(busy_run, sig):
    config, robot_log, audit_log = busy_run
    proc = start(config)
    wait_for_lines(robot_log, 6)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr
    last = received(robot_log)[-1]
    assert last["mode"] == "stop" and last["reason"] == f"run ended: signal {sig.name}"
    records, torn = read_audit(audit_log)
    assert not torn and records[-1]["kind"] == "end"
    assert records[-1]["reason"] == f"signal {sig.name}"


def test_every_kind_of_damage_is_reported_and_reading_goes_on(tmp_path):
    log = tmp_path / "audit.jsonl"
    huge = b'{"kind":"mode","pad":"' + b"x" * MAX_LINE_BYTES + b'"}'
    lines = [
        b'{"kind":"start","config_sha256":"x"}',
        b"not json",
        b'{"kind":"mode","note":"caf\xe9"}',  # Latin-1, not UTF-8
        b"[1, 2]",
        b'{"mode":"stop"}',
        b'{"kind":7}',
        b"",
        b"[" * 100_000,
        huge,
        b'{"kind":"end","reason":"source ended"}',
    ]
    log.write_bytes(b"\n".join(lines) + b'\n{"kind":"mo')
    records, damage = read_audit(log)
    assert [r["kind"] for r in records] == ["start", "end"]
    starts = [0]
    for line in lines:
        starts.append(starts[-1] + len(line) + 1)
    problems = {d.line: (d.offset, d.bytes, d.problem) for d in damage}
    assert sorted(problems) == [2, 3, 4, 5, 6, 7, 8, 9, 11]
    for number, (offset, size, _) in problems.items():
        assert offset == starts[number - 1]
        assert size == (len(lines[number - 1]) if number <= len(lines) else len(b'{"kind":"mo'))
    assert problems[2][2].startswith("not JSON")
    assert problems[3][2] == "not valid UTF-8 (byte 26 of the line)"
    assert problems[4][2] == "JSON list, not a record object"
    assert problems[5][2] == problems[6][2] == 'a JSON object without a string "kind"'
    assert problems[8][2].startswith("not JSON")  # nested too deeply for the parser
    assert problems[9][2] == f"line of {len(huge)} bytes, over the {MAX_LINE_BYTES}-byte limit"
    assert problems[11][2] == TORN_LAST_LINE and read_audit(log).torn_last_line


def test_opening_a_torn_log_fences_the_fragment_and_keeps_it(tmp_path):
    log = tmp_path / "audit.jsonl"
    fragment = b'{"kind":"command","command":{"seq":3,"mo'
    log.write_bytes(b'{"kind":"start"}\n' + fragment)
    audit = AuditLog(str(log))
    audit.write("start", config_sha256="y")
    audit.close()
    assert fragment + b"\n" in log.read_bytes(), "the evidence is kept"
    read = read_audit(log)
    assert [r["kind"] for r in read.records] == ["start", "torn_tail", "start"]
    fence = read.records[1]
    assert fence["bytes"] == len(fragment) and fence["offset"] == len(b'{"kind":"start"}\n')
    [damage] = read.damage
    assert (damage.line, damage.offset, damage.bytes) == (2, fence["offset"], len(fragment))
    assert damage.problem == "torn line, fenced off by the next run (torn_tail at line 3)"
    assert not read.torn_last_line


def test_a_record_torn_only_of_its_newline_is_not_a_record(tmp_path):
    """Its write never returned, so its command was never sent."""
    log = tmp_path / "audit.jsonl"
    log.write_bytes(b'{"kind":"start"}\n{"kind":"command","command":{"seq":1}}')
    assert [r["kind"] for r in read_audit(log).records] == ["start"]
    AuditLog(str(log)).close()
    read = read_audit(log)
    assert [r["kind"] for r in read.records] == ["start", "torn_tail"]
    assert [d.line for d in read.damage] == [2]


def test_an_intact_log_is_opened_without_a_fence(tmp_path):
    log = tmp_path / "audit.jsonl"
    for _ in range(2):
        audit = AuditLog(str(log), fsync=False)
        audit.write("start")
        audit.close()
    read = read_audit(log)
    assert [r["kind"] for r in read.records] == ["start", "start"] and not read.damage


class FsyncedSizes:
    """os.fsync, recording how many bytes of each file were on disk when it returned."""

    def __init__(self) -> None:
        self.sizes: list[int] = []
        self._fsync = os.fsync

    def __call__(self, fd: int) -> None:
        self._fsync(fd)
        self.sizes.append(os.fstat(fd).st_size)


@pytest.mark.parametrize("kind", ["command", "mode", "fault", "halt", "end"])
def test_every_record_is_fsynced_before_write_returns(tmp_path, monkeypatch, kind):
    fsynced = FsyncedSizes()
    monkeypatch.setattr(os, "fsync", fsynced)
    log = tmp_path / "audit.jsonl"
    audit = AuditLog(str(log))
    for seq in range(5):
        audit.write(kind, command={"seq": seq, "mode": "slow"})
        assert fsynced.sizes[-1:] == [log.stat().st_size], "write() returned before fsync"
    audit.close()


def test_the_fence_is_fsynced_before_the_run_writes_anything(tmp_path, monkeypatch):
    """Even with audit_fsync off: the next records must not land on the fragment."""
    log = tmp_path / "audit.jsonl"
    log.write_bytes(b'{"kind":"start"}\n{"kind":"mo')
    fsynced = FsyncedSizes()
    monkeypatch.setattr(os, "fsync", fsynced)
    audit = AuditLog(str(log), fsync=False)
    assert fsynced.sizes == [log.stat().st_size] and log.read_bytes().endswith(b"}\n")
    audit.close()


def test_every_command_the_robot_receives_was_fsynced_first(tmp_path, monkeypatch):
    """Write-ahead through the real pipeline: the robot sees a command only once its record is on
    disk."""
    fsynced = FsyncedSizes()
    monkeypatch.setattr(os, "fsync", fsynced)
    log = tmp_path / "audit.jsonl"
    config = parse_config(
        {
            "source": {
                "plugin": "scenario",
                "fps": 10,
                "people": [{"size": [200, 400], "path": [[0, -200, 400], [8, 1480, 400]]}],
            },
            "detector": "simulated",
            "optimizer": "closed-form",
            "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
            "telemetry": {"audit": str(log), "summary": False},
        },
        load_registry(),
    )
    pipeline = Pipeline(config)
    execute = pipeline.stages.robot.execute
    sent: list[int] = []

    def checked_execute(command):
        durable = log.read_bytes()[: fsynced.sizes[-1]].splitlines()
        logged = [json.loads(line) for line in durable]
        assert any(r.get("command", {}).get("seq") == command.seq for r in logged)
        sent.append(command.seq)
        return execute(command)

    pipeline.stages.robot.execute = checked_execute
    pipeline.run()
    assert len(sent) >= 4, "normal, slow, stop and back: several commands were sent"


def test_cli_audit_summary(busy_run):
    config, robot_log, audit_log = busy_run
    proc = start(config)
    wait_for_lines(robot_log, 8)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=30)
    out = subprocess.run(
        [sys.executable, "-m", "fencekit", "audit", str(audit_log), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["runs"] == 1 and summary["ended"] == "signal SIGTERM"
    assert summary["stops"] >= 2 and summary["commands"] == len(received(robot_log))
    assert set(summary["time_per_mode_s"]) == {"normal", "stop"}
    text = subprocess.run(
        [sys.executable, "-m", "fencekit", "audit", str(audit_log)],
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout
    assert "ended: signal SIGTERM" in text and "faults: none" in text


def test_cli_audit_reports_damage_and_summarises_the_runs_after_it(tmp_path):
    log = tmp_path / "audit.jsonl"
    first = AuditLog(str(log))
    first.write("start", config_sha256="a" * 64)
    first.write("mode", mode="stop", t=0.0)
    first.close()
    with log.open("ab") as f:
        f.write(b'{"kind":"command","comm')  # the power went
    second = AuditLog(str(log))
    second.write("start", config_sha256="b" * 64)
    second.write("mode", mode="normal", t=0.0)
    second.write("command", command={"seq": 0, "mode": "normal"})
    second.write("end", reason="source ended", t=2.5)
    second.close()
    out = CliRunner().invoke(cli, ["audit", str(log), "--json"])
    assert out.exit_code == 0, out.output
    summary = json.loads(out.output)
    assert summary["runs"] == 2 and summary["config_sha256"] == "b" * 64
    assert summary["ended"] == "source ended" and summary["time_per_mode_s"] == {"normal": 2.5}
    assert summary["torn_tails_fenced"] == 1 and not summary["torn_last_line"]
    [damage] = summary["damage"]
    assert damage["line"] == 3 and damage["bytes"] == len(b'{"kind":"command","comm')
    text = CliRunner().invoke(cli, ["audit", str(log)]).output
    assert "damage: 1 line(s)" in text
    assert f"line 3 (byte {damage['offset']}, 23 bytes): torn line, fenced off" in text


class TornTailMachine(RuleBasedStateMachine):
    """Runs write records, crashes cut the file at any byte of the run, runs reopen it.

    The model is the list of lines the file should hold: a record (kind, seq or fence
    size) or a torn fragment (its size), each with the byte offset where it ends.
    """

    def __init__(self) -> None:
        super().__init__()
        self.dir = tempfile.TemporaryDirectory()
        self.path = Path(self.dir.name) / "audit.jsonl"
        self.log: AuditLog | None = None
        self.lines: list[tuple[str, str, int]] = []  # ("record", kind, id) or ("torn", "", bytes)
        self.ends: list[int] = []
        self.run_floor = 0  # a crash cuts only what this run wrote
        self.seq = 0

    def _size(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0

    @precondition(lambda self: self.log is None)
    @rule(fsync=st.booleans())
    def open_run(self, fsync: bool) -> None:
        self.log = AuditLog(str(self.path), fsync)
        if self.lines and self.lines[-1][0] == "torn":
            self.ends[-1] += 1  # the fence's newline ends the fragment
            self.lines.append(("record", "torn_tail", self.lines[-1][2]))
            self.ends.append(self._size())
        self.run_floor = self._size()
        self.write("start", "")

    @precondition(lambda self: self.log is not None)
    @rule(kind=st.sampled_from(["mode", "command", "fault", "halt"]), note=st.text(max_size=30))
    def write(self, kind: str, note: str) -> None:
        assert self.log is not None
        self.seq += 1
        self.log.write(kind, seq=self.seq, note=note)
        self.lines.append(("record", kind, self.seq))
        self.ends.append(self._size())

    @precondition(lambda self: self.log is not None)
    @rule()
    def end_run(self) -> None:
        self.write("end", "")
        self.close()

    @precondition(lambda self: self.log is not None)
    @rule(data=st.data())
    def crash(self, data: st.DataObject) -> None:
        self.close()
        size = self._size()
        bounds = [self.run_floor, *(e for e in self.ends if e > self.run_floor)]
        # Drawn independently of the sizes (timestamps make them vary from run to run).
        where = data.draw(st.sampled_from(["anywhere", "boundary", "after", "newline lost"]))
        n = data.draw(st.integers(0, 2**20))
        edge = bounds[n % len(bounds)]
        cut = {
            "anywhere": self.run_floor + n % (size - self.run_floor + 1),
            "boundary": edge,
            "after": min(edge + 1, size),  # one byte after a boundary
            "newline lost": max(edge - 1, self.run_floor),
        }[where]
        os.truncate(self.path, cut)
        kept = sum(end <= cut for end in self.ends)
        start = self.ends[kept - 1] if kept else 0
        del self.lines[kept:], self.ends[kept:]
        if cut > start:
            self.lines.append(("torn", "", cut - start))
            self.ends.append(cut)

    def close(self) -> None:
        if self.log is not None:
            self.log.close()
            self.log = None

    @invariant()
    def reads_back_every_complete_record_and_the_damage_exactly(self) -> None:
        if not self.path.exists():
            return
        read = read_audit(self.path)  # never raises: the log stays readable
        got = [(r["kind"], r.get("seq", r.get("bytes"))) for r in read.records]
        assert got == [(kind, ident) for what, kind, ident in self.lines if what == "record"]
        starts = [0, *self.ends]
        torn = [
            (number, starts[number - 1], size)
            for number, (what, _, size) in enumerate(self.lines, 1)
            if what == "torn"
        ]
        assert [(d.line, d.offset, d.bytes) for d in read.damage] == torn
        for d in read.damage:
            fenced = d.line < len(self.lines)
            assert (
                d.problem.startswith("torn line, fenced") if fenced else d.problem == TORN_LAST_LINE
            )

    def teardown(self) -> None:
        self.close()
        self.dir.cleanup()


TornTailMachine.TestCase.settings = settings(
    max_examples=int(os.environ.get("FENCEKIT_STATEFUL_EXAMPLES", "60")),
    stateful_step_count=25,
    deadline=None,
)
test_torn_tails_never_lose_a_complete_record = TornTailMachine.TestCase
