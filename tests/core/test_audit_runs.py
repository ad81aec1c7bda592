"""One audit log, one writer: a second run is refused with one line; every record names its run,
and `fencekit audit` summarises runs apart (old logs without run ids too); a full disk under
the log is a logged end, never a traceback.

Real processes holding the lock, a real full filesystem (a 64 KiB tmpfs, when this user may
mount one), no mocks.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from click.testing import CliRunner
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fencekit.audit import LEGACY_RUN, AuditLog, read_audit, summarise, summarise_run
from fencekit.cli import cli
from fencekit.errors import FencekitError

ROOT = Path(__file__).resolve().parents[2]
FENCEKIT = [sys.executable, "-m", "fencekit", "-q"]
SCENARIO = ROOT / "examples" / "scenarios" / "paper.yaml"
HOLD = """
import sys, time
from fencekit.audit import AuditLog
log = AuditLog(sys.argv[1])
log.write("start")
print("holding", flush=True)
time.sleep(120)
"""


def wait_until(condition: Any, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "never got that far"
        time.sleep(0.05)


@contextlib.contextmanager
def holder(path: Path) -> Iterator[subprocess.Popen[str]]:
    """Another process holding the audit log open."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline() == "holding\n"
        yield proc
    finally:
        proc.kill()
        proc.wait(timeout=30)


def test_a_second_writer_is_refused_naming_the_file_and_the_holder(tmp_path: Path) -> None:
    path = tmp_path / "audit.jsonl"
    with holder(path) as proc, pytest.raises(FencekitError) as refused:
        AuditLog(str(path))
    message = str(refused.value)
    assert "\n" not in message and str(path) in message and f"pid {proc.pid}" in message
    AuditLog(str(path)).close()  # the lock ended with its holder, even killed
    [record] = read_audit(path).records
    assert record["kind"] == "start", "the refused run wrote nothing"


def test_a_log_dropped_unclosed_lets_go_of_its_lock(tmp_path: Path) -> None:
    """A pipeline whose construction fails after opening its log does not keep the file
    locked for the rest of the process (a test session, a long-lived host)."""
    path = tmp_path / "audit.jsonl"

    def half_built() -> None:
        AuditLog(str(path)).write("start")
        raise RuntimeError("a later stage failed")

    with pytest.raises(RuntimeError):
        half_built()
    gc.collect()
    AuditLog(str(path)).close()


def config_file(tmp_path: Path, audit: Path, duration: float = 240) -> Path:
    tmp_path.mkdir(exist_ok=True)
    config = tmp_path / "config.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "source": {"plugin": "scenario", "path": str(SCENARIO), "duration": duration},
                "detector": "simulated",
                "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
                "telemetry": {"summary": False, "audit": str(audit)},
            }
        )
    )
    return config


def fencekit(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*FENCEKIT, *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_fencekit_run_refuses_a_log_another_run_writes(tmp_path: Path) -> None:
    audit = tmp_path / "audit.jsonl"
    first = subprocess.Popen(
        [*FENCEKIT, "run", str(config_file(tmp_path, audit)), "--realtime"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_until(lambda: audit.exists() and audit.read_text().count("\n") >= 2)
        second = fencekit("run", str(config_file(tmp_path / "second", audit)))
        assert second.returncode == 2
        [line] = second.stderr.splitlines()
        assert str(audit) in line and f"pid {first.pid}" in line and "in use" in line, line
    finally:
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=60)
    assert first.returncode == 0
    summary = summarise(read_audit(audit).records)
    assert summary["runs"] == 1 and summary["ended"] == "signal SIGTERM"


# ------------------------------------------------------------------------ run ids, per run


def one_run(tag: str, modes: list[str]) -> list[dict[str, Any]]:
    """A run's records, each mode 1 s on its own clock, ended."""
    records: list[dict[str, Any]] = [{"kind": "start", "run": tag, "config_sha256": tag * 8}]
    for t, mode in enumerate(modes):
        records.append({"kind": "mode", "run": tag, "mode": mode, "t": float(t)})
        records.append({"kind": "command", "run": tag, "command": {"mode": mode}})
    records.append({"kind": "end", "run": tag, "reason": f"{tag} ended", "t": float(len(modes))})
    return records


MODES = st.lists(st.sampled_from(["normal", "slow", "stop"]), max_size=6)


@settings(max_examples=80, deadline=None)
@given(a=MODES, b=MODES, order=st.lists(st.booleans(), max_size=40))
@example(a=["stop"], b=["normal"], order=[True, False] * 10)
def test_interleaved_runs_are_summarised_as_if_each_were_alone(
    a: list[str], b: list[str], order: list[bool]
) -> None:
    """However two runs' records interleave (two writers before the lock), each run's
    summary is its own, and the totals are their sums."""
    runs = {"aaaa": one_run("aaaa", a), "bbbb": one_run("bbbb", b)}
    queues = {tag: list(rs) for tag, rs in runs.items()}
    mixed: list[dict[str, Any]] = []
    for pick in order + [True] * 20 + [False] * 20:
        tag = "aaaa" if pick else "bbbb"
        if queues[tag]:
            mixed.append(queues[tag].pop(0))
    summary = summarise(mixed)
    per_run = {run["run"]: run for run in summary["per_run"]}
    assert per_run == {tag: summarise_run(tag, rs) for tag, rs in runs.items()}
    for tag, modes in (("aaaa", a), ("bbbb", b)):
        assert sum(per_run[tag]["time_per_mode_s"].values()) == len(modes)
        assert per_run[tag]["commands"] == len(modes) and per_run[tag]["ended"] == f"{tag} ended"
    assert summary["commands"] == len(a) + len(b)
    assert sum(summary["time_per_mode_s"].values()) == len(a) + len(b)


def test_every_record_names_its_run_and_the_cli_lists_each_run(tmp_path: Path) -> None:
    path = tmp_path / "audit.jsonl"
    ids = []
    for reason, mode in (("first done", "stop"), ("second done", "normal")):
        log = AuditLog(str(path))
        ids.append(log.run_id)
        log.write("start", config_sha256=mode[0] * 64)
        log.write("mode", mode=mode, t=0.0)
        log.write("end", reason=reason, t=1.5)
        log.close()
    records = read_audit(path).records
    assert len(set(ids)) == 2 and [r["run"] for r in records] == [ids[0]] * 3 + [ids[1]] * 3
    out = CliRunner().invoke(cli, ["audit", str(path)])
    assert out.exit_code == 0, out.output
    lines = out.output.splitlines()
    first, second = (next(i for i, ln in enumerate(lines) if f"run {r} " in ln) for r in ids)
    assert first < second
    assert "stop          1.50 s" in lines[first + 1] and "ended: first done" in out.output
    assert "normal        1.50 s" in lines[second + 1] and "ended: second done" in out.output
    summary = json.loads(CliRunner().invoke(cli, ["audit", str(path), "--json"]).output)
    assert [run["run"] for run in summary["per_run"]] == ids
    assert summary["time_per_mode_s"] == {"normal": 1.5, "stop": 1.5}


def test_a_log_without_run_ids_is_split_at_each_start(tmp_path: Path) -> None:
    """A log written before run ids: runs end at the next start (or the fence a next run
    wrote before its start)."""
    old = [
        {"kind": "start", "config_sha256": "a" * 64},
        {"kind": "mode", "mode": "stop", "t": 0.0},
        {"kind": "end", "reason": "one", "t": 2.0},
        {"kind": "start", "config_sha256": "b" * 64},
        {"kind": "mode", "mode": "slow", "t": 5.0},  # killed: its mode has no end
        {"kind": "torn_tail", "bytes": 3, "offset": 99},
        {"kind": "start", "config_sha256": "c" * 64},
        {"kind": "mode", "mode": "normal", "t": 0.0},
        {"kind": "end", "reason": "three", "t": 1.0},
    ]
    path = tmp_path / "old.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in old))
    summary = summarise(read_audit(path).records)
    assert [run["run"] for run in summary["per_run"]] == [f"{LEGACY_RUN} {n}" for n in (1, 2, 3)]
    assert [run["ended"] for run in summary["per_run"]][::2] == ["one", "three"]
    assert summary["per_run"][2]["torn_tails_fenced"] == 1
    assert summary["time_per_mode_s"] == {"normal": 1.0, "stop": 2.0}
    # a new run appends to the old log; its records carry its id
    log = AuditLog(str(path))
    log.write("start")
    log.close()
    assert summarise(read_audit(path).records)["per_run"][-1]["run"] == log.run_id


def test_an_audit_log_that_is_not_a_file_is_refused_in_one_line(tmp_path: Path) -> None:
    fifo = tmp_path / "audit.fifo"
    os.mkfifo(fifo)
    for path in (tmp_path, fifo):
        with pytest.raises(FencekitError, match="not a regular file"):
            AuditLog(str(path))
        out = CliRunner().invoke(cli, ["audit", str(path)])
        [line] = out.output.splitlines()
        assert out.exit_code == 2 and re.search("not a regular file|Is a directory", line), line


# ------------------------------------------------------------------------------- full disk


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 64 KiB filesystem (tmpfs), or skip saying why it cannot be mounted here."""
    if shutil.which("mount") is None:
        pytest.skip("needs mount(8) for a real full filesystem")
    disk = tmp_path / "disk"
    disk.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(disk)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a 64 KiB tmpfs here: {done.stderr.strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def fill(disk: Path, leave: int) -> None:
    """Fill `disk` to ENOSPC, then give back `leave` bytes (whole pages)."""
    filler = disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        with contextlib.suppress(OSError):
            while os.write(fd, b"\0" * 4096):
                pass
    finally:
        os.close(fd)
    os.truncate(filler, max(0, filler.stat().st_size - leave))


def test_a_full_disk_before_the_start_record_is_one_line(small_disk: Path, tmp_path: Path) -> None:
    audit = small_disk / "audit.jsonl"
    fill(small_disk, 0)
    done = fencekit("run", str(config_file(tmp_path, audit, duration=5)))
    assert done.returncode == 2, done.stderr
    [line] = done.stderr.splitlines()
    assert str(audit) in line and "No space left on device" in line, line


def test_a_disk_filling_mid_run_halts_and_ends_cleanly(small_disk: Path, tmp_path: Path) -> None:
    """The log fills after some records: the run halts the arm, ends with the cause logged,
    and exits without a traceback (closing the log included)."""
    audit = small_disk / "audit.jsonl"
    fill(small_disk, 4096)  # one page: the start and some records fit
    done = fencekit("run", str(config_file(tmp_path, audit)))
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    assert done.returncode == 0, done.stderr[-3000:]
    assert "audit log failed" in done.stderr and "No space left on device" in done.stderr
    robot = [json.loads(line) for line in (tmp_path / "robot.jsonl").read_text().splitlines()]
    assert any(r.get("halt", "").startswith("audit log failed") for r in robot)
    assert robot[-1]["command"]["mode"] == "stop"
    read = read_audit(audit)
    assert read.records[0]["kind"] == "start" and len(read.records) >= 3
    assert read.records[-1]["kind"] != "end", "the end record did not fit: that is logged"
    assert len(read.damage) <= 1, "at most the record the disk cut is torn"


def test_closing_a_log_on_a_full_disk_never_raises(small_disk: Path) -> None:
    fill(small_disk, 4096)
    log = AuditLog(str(small_disk / "audit.jsonl"))
    with pytest.raises(OSError, match="No space left on device"):
        for n in range(1000):
            log.write("mode", mode="stop", pad="x" * 200, n=n)
    with pytest.raises(OSError, match="No space left on device"):
        log.write("end", reason="after the halt")
    log.close()
    log.close()
    assert read_audit(small_disk / "audit.jsonl").records[-1]["kind"] == "mode"
