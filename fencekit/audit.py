"""The write-ahead audit log: one JSON line per start, mode change, command, fault and stop.

A command's record is written and flushed (and, with `fsync`, forced to disk)
BEFORE the command is sent, so every command the robot received is in the log
even if the process is killed. Records are rare (not one per frame), so fsync on
every record costs little.

A power cut or a full disk can leave a torn last line. Opening the log fences it
off (ends it with a newline and writes a `torn_tail` record saying how many bytes
it has) so the next run's records start on a line of their own, and the fragment
stays in the file as evidence. The reader reports every damaged line (torn, not
UTF-8, not JSON, not a record, too long) with its line and byte offset, and reads on.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import stat
import threading
import time
import uuid
import weakref
from collections import Counter, defaultdict
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any, NamedTuple

from fencekit.errors import os_reason, shown_path
from fencekit.types import FencekitError

log = logging.getLogger(__name__)

MAX_LINE_BYTES = 1 << 20
"""A longer line is reported as damage and not parsed: no record is near this size."""
_CHUNK = 1 << 16
TORN_LAST_LINE = "torn last line (no newline): its write did not finish"
LEGACY_RUN = "(no run id)"
"""The run id shown for records of logs written before every record carried one."""


class AuditWriteError(OSError, FencekitError):
    """A record could not be made durable: an OSError for the pipeline (which halts on it),
    and a user error naming the file wherever it is not caught (one line, exit 2)."""


class AuditLog:
    """The write-ahead log of one run, which holds the file's lock until it is closed.

    Why the lock: two runs given one log would interleave their records. A second writer is
    refused at open with one line naming the file and, when the kernel says, the pid holding
    it (flock, so it ends with the holder, even killed). Every record also carries the run's
    id (`run`), so a log written by versions without the lock, or copied together, still
    separates its runs.

    Each record is one os.write of the whole line, flushed to disk with fsync before `write`
    returns: nothing is buffered in the process, so a failed write cannot come back at close,
    and closing never raises (a failure there is logged: the run has ended, the robot is
    stopped). A write that failed part-way leaves a torn line; the next record starts on a
    line of its own.
    """

    def __init__(self, path: str | None, fsync: bool = True):
        self.path = path
        self.fsync = fsync
        self.run_id = uuid.uuid4().hex[:12]
        """Short, random: unique among the runs one log sees, and readable in a summary."""
        self._lock = threading.Lock()
        self._fd: int | None = None
        self._torn = False
        if path:
            self._open(path)

    def _open(self, path: str) -> None:
        shown = shown_path(path)
        try:
            with contextlib.suppress(FileNotFoundError):
                if not stat.S_ISREG(os.stat(path).st_mode):
                    raise FencekitError(
                        f"telemetry.audit: {shown} is not a regular file (a directory, FIFO, "
                        "socket or device); the audit log must be a file"
                    )
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(
                path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NONBLOCK | os.O_CLOEXEC, 0o666
            )
        except (OSError, ValueError) as exc:
            reason = os_reason(exc) if isinstance(exc, OSError) else str(exc)
            raise FencekitError(f"telemetry.audit: cannot open {shown}: {reason}") from None
        self._fd = fd
        self._finalizer = weakref.finalize(self, _close_quietly, fd)
        """A log dropped unclosed (a pipeline whose construction failed after it) lets go of
        its file and lock when it is collected, not at the process's exit."""
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise FencekitError(
                    f"telemetry.audit: {shown} is not a regular file (a FIFO, socket or device); "
                    "the audit log must be a file"
                )
            os.set_blocking(fd, True)
            self._take_lock(fd, shown)
            self._fence_torn_tail(path)
        except OSError as exc:
            self._release()
            raise FencekitError(f"telemetry.audit: cannot open {shown}: {os_reason(exc)}") from None
        except BaseException:
            self._release()
            raise

    @staticmethod
    def _take_lock(fd: int, shown: str) -> None:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _flock_holder(fd)
            by = f" (pid {holder})" if holder else ""
            raise FencekitError(
                f"telemetry.audit: {shown} is in use by another run{by}; "
                "give each run its own audit log"
            ) from None

    def _fence_torn_tail(self, path: str) -> None:
        """End a torn last line and say so, durably, before this run writes anything."""
        offset, size = _last_line_start(path)
        if size > offset:
            record = _line("torn_tail", self.run_id, {"bytes": size - offset, "offset": offset})
            self._append("\n" + record, fsync=True)

    def write(self, kind: str, **fields: Any) -> None:
        """Append one record; raises AuditWriteError (an OSError) if it cannot be made durable."""
        if self._fd is not None:
            self._append(_line(kind, self.run_id, fields), self.fsync)

    def _append(self, text: str, fsync: bool) -> None:
        with self._lock:
            if self._fd is None:  # closed by another thread meanwhile
                return
            data = memoryview((("\n" if self._torn else "") + text).encode("utf-8"))
            started = False
            try:
                while data:
                    written = os.write(self._fd, data)
                    if written == 0:
                        raise OSError(errno.EIO, "write wrote nothing")
                    started = True
                    data = data[written:]
                self._torn = False
                if fsync:
                    os.fsync(self._fd)
            except OSError as exc:
                self._torn = self._torn or started
                raise AuditWriteError(
                    exc.errno, f"cannot write {shown_path(self.path)}: {os_reason(exc)}"
                ) from exc

    def close(self) -> None:
        """Release the log; never raises (a failure is logged: the records are what they are)."""
        with self._lock:
            self._release()

    def _release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            self._finalizer.detach()
            try:
                os.close(fd)  # the lock goes with it
            except OSError as exc:
                log.critical(
                    "audit log %s: closing failed (%s); its last records may not be on disk",
                    shown_path(self.path),
                    os_reason(exc),
                )


def _close_quietly(fd: int) -> None:
    with contextlib.suppress(OSError):
        os.close(fd)


def _flock_holder(fd: int) -> int | None:
    """The pid holding an flock on `fd`'s file, from /proc/locks (Linux), or None."""
    info = os.fstat(fd)
    wanted = f"{os.major(info.st_dev):02x}:{os.minor(info.st_dev):02x}:{info.st_ino}"
    try:
        with open("/proc/locks", encoding="ascii", errors="replace") as f:
            for line in f:
                fields = line.split()
                if len(fields) >= 6 and fields[1] == "FLOCK" and fields[5] == wanted:
                    return int(fields[4]) if fields[4].isdigit() and fields[4] != "0" else None
    except OSError:
        return None
    return None


def _line(kind: str, run: str, fields: dict[str, Any]) -> str:
    record = {"kind": kind, "run": run, "mono": time.monotonic(), "wall": time.time(), **fields}
    return json.dumps(record, separators=(",", ":"), default=str) + "\n"


def _last_line_start(path: str) -> tuple[int, int]:
    """The byte offset where the file's last line starts, and the file's size."""
    with open(path, "rb") as f:
        size = pos = f.seek(0, os.SEEK_END)
        while pos > 0:
            step = min(_CHUNK, pos)
            f.seek(pos - step)
            newline = f.read(step).rfind(b"\n")
            if newline >= 0:
                return pos - step + newline + 1, size
            pos -= step
    return 0, size


@dataclass
class Damage:
    """A line that is not a record: where it is and what is wrong with it."""

    line: int
    offset: int
    bytes: int
    problem: str

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class AuditRead(NamedTuple):
    records: list[dict[str, Any]]
    damage: list[Damage]

    @property
    def torn_last_line(self) -> bool:
        """The last line lacks its newline and no run has fenced it off yet."""
        return bool(self.damage) and self.damage[-1].problem == TORN_LAST_LINE


class _Line(NamedTuple):
    head: bytes  # at most MAX_LINE_BYTES + 1 bytes, without the newline
    length: int  # bytes, without the newline
    newline: bool


def _lines(f: IO[bytes]) -> Iterator[_Line]:
    """Every line, in bounded memory however long a line is."""
    while head := f.readline(MAX_LINE_BYTES + 1):
        length, tail = len(head), head
        while not tail.endswith(b"\n") and (tail := f.readline(_CHUNK)):
            length += len(tail)
        newline = tail.endswith(b"\n")
        yield _Line(head.removesuffix(b"\n"), length - newline, newline)


def _parse(line: _Line) -> dict[str, Any] | str:
    """The record on a line, or what is wrong with it."""
    if line.length > MAX_LINE_BYTES:
        return f"line of {line.length} bytes, over the {MAX_LINE_BYTES}-byte limit"
    if not line.newline:
        return TORN_LAST_LINE
    try:
        value = json.loads(line.head.decode("utf-8"))
    except UnicodeDecodeError as exc:
        return f"not valid UTF-8 (byte {exc.start} of the line)"
    except (ValueError, RecursionError) as exc:
        return f"not JSON: {str(exc)[:80]}"
    if not isinstance(value, dict):
        return f"JSON {type(value).__name__}, not a record object"
    if not isinstance(value.get("kind"), str):
        return 'a JSON object without a string "kind"'
    return value


def read_audit(path: str | Path) -> AuditRead:
    """Every record, in order, and every damaged line; damage never stops the reading.

    A line that a `torn_tail` record right after it fenced is damage even if it
    parses (a record whose newline is missing was never complete: its command was
    not sent).
    """
    records: list[dict[str, Any]] = []
    damage: list[Damage] = []
    previous: tuple[int, bool] | None = None  # length of the last line, parsed as a record?
    shown = shown_path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)  # a FIFO must not hang
        with open(fd, "rb") as f:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise FencekitError(f"{shown}: not a regular file; an audit log is a file")
            offset = 0
            for number, line in enumerate(_lines(f), 1):
                parsed = _parse(line)
                if isinstance(parsed, str):
                    damage.append(Damage(number, offset, line.length, parsed))
                else:
                    if parsed["kind"] == "torn_tail" and previous is not None:
                        _fenced(records, damage, previous, parsed, number, offset)
                    records.append(parsed)
                previous = (line.length, not isinstance(parsed, str))
                offset += line.length + line.newline
    except OSError as exc:
        raise FencekitError(f"cannot read audit log {shown}: {os_reason(exc)}") from None
    except ValueError as exc:  # a NUL byte in the path
        raise FencekitError(f"cannot read audit log {shown}: {exc}") from None
    return AuditRead(records, damage)


def _fenced(
    records: list[dict[str, Any]],
    damage: list[Damage],
    previous: tuple[int, bool],
    fence: dict[str, Any],
    number: int,
    offset: int,
) -> None:
    """Mark the line a torn_tail record fenced off as torn."""
    length, was_record = previous
    if fence.get("bytes") != length:
        return
    problem = f"torn line, fenced off by the next run (torn_tail at line {number})"
    if was_record:
        records.pop()
        damage.append(Damage(number - 1, offset - length - 1, length, problem))
    elif damage and damage[-1].line == number - 1:
        damage[-1].problem = problem


def runs_of(records: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Each run's records, by run id, in the order the runs first appear.

    Records without a run id (logs written before every record had one) are split at each
    `start`, and at a `torn_tail` (which the next run writes at open, before its start); each
    such run is named `(no run id) N`."""
    runs: dict[str, list[dict[str, Any]]] = {}
    legacy, fenced = 0, False
    for r in records:
        run = r.get("run")
        if not isinstance(run, str):
            if r["kind"] == "torn_tail" or (r["kind"] == "start" and not fenced):
                legacy += 1
            fenced = r["kind"] == "torn_tail"
            run = f"{LEGACY_RUN} {legacy}"
        runs.setdefault(run, []).append(r)
    return runs


def summarise_run(run: str, records: list[dict[str, Any]]) -> dict[str, Any]:
    """One run's time per mode, commands, stops, faults and end.

    A mode's time ends at the next mode or at the run's end record; a killed run's last mode
    is not counted. Fields of the wrong type (a damaged or foreign record) are skipped."""
    mode_time: defaultdict[str, float] = defaultdict(float)
    faults: Counter[str] = Counter()
    stops = commands = 0
    current: tuple[str, float] | None = None
    for r in records:
        kind, t = r["kind"], _time(r)
        if kind in ("mode", "end") and current is not None and t is not None:
            mode_time[current[0]] += max(0.0, t - current[1])
        if kind in ("start", "end"):
            current = None
        elif kind == "mode" and t is not None:
            current = (str(r.get("mode")), t)
        elif kind == "command":
            commands += 1
            command = r.get("command")
            stops += int(isinstance(command, dict) and command.get("mode") == "stop")
        elif kind == "fault":
            faults[str(r.get("cause")).split(":")[0]] += 1
    start = next((r for r in records if r["kind"] == "start"), None)
    end = next((r for r in reversed(records) if r["kind"] == "end"), None)
    wall = records[0].get("wall")
    return {
        "run": run,
        "started_wall": wall if isinstance(wall, int | float) else None,
        "records": len(records),
        "config_sha256": start.get("config_sha256") if start else None,
        "plugins": start.get("plugins") if start else None,
        "commands": commands,
        "stops": stops,
        "time_per_mode_s": {k: round(v, 3) for k, v in sorted(mode_time.items())},
        "faults": dict(faults),
        "torn_tails_fenced": sum(r["kind"] == "torn_tail" for r in records),
        "ended": str(end.get("reason")) if end else "no end record (killed or still running)",
    }


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Each run's summary (`per_run`, in the order the runs started), and their totals.

    Each run's clock starts afresh, so times are summed per run, never across runs' records
    (two runs writing one log, in versions without the lock, interleave their records). The
    config, plugins and end at the top are the last run's."""
    per_run = [summarise_run(run, rs) for run, rs in runs_of(records).items()]
    mode_time: defaultdict[str, float] = defaultdict(float)
    faults: Counter[str] = Counter()
    for run in per_run:
        for mode, seconds in run["time_per_mode_s"].items():
            mode_time[mode] += seconds
        faults.update(run["faults"])
    last = per_run[-1] if per_run else None
    return {
        "runs": len(per_run),
        "config_sha256": last["config_sha256"] if last else None,
        "plugins": last["plugins"] if last else None,
        "commands": sum(run["commands"] for run in per_run),
        "stops": sum(run["stops"] for run in per_run),
        "time_per_mode_s": {k: round(v, 3) for k, v in sorted(mode_time.items())},
        "faults": dict(faults),
        "torn_tails_fenced": sum(run["torn_tails_fenced"] for run in per_run),
        "ended": last["ended"] if last else "no end record (killed or still running)",
        "per_run": per_run,
    }


def _time(record: dict[str, Any]) -> float | None:
    t = record.get("t")
    return float(t) if isinstance(t, int | float) and not isinstance(t, bool) else None
