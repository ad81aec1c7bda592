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

import json
import os
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any, NamedTuple

from fencekit.types import FencekitError

MAX_LINE_BYTES = 1 << 20
"""A longer line is reported as damage and not parsed: no record is near this size."""
_CHUNK = 1 << 16
TORN_LAST_LINE = "torn last line (no newline): its write did not finish"


class AuditLog:
    def __init__(self, path: str | None, fsync: bool = True):
        self.path = path
        self.fsync = fsync
        self._lock = threading.Lock()
        self._out: IO[str] | None = None
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            try:
                self._out = open(path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()
                self._fence_torn_tail(path)
            except OSError as exc:
                self.close()
                raise FencekitError(f"telemetry.audit: cannot open {path}: {exc}") from exc

    def _fence_torn_tail(self, path: str) -> None:
        """End a torn last line and say so, durably, before this run writes anything."""
        offset, size = _last_line_start(path)
        if size > offset:
            record = _line("torn_tail", {"bytes": size - offset, "offset": offset})
            self._append("\n" + record, fsync=True)

    def write(self, kind: str, **fields: Any) -> None:
        """Append one record; raises OSError if it cannot be made durable."""
        if self._out is not None:
            self._append(_line(kind, fields), self.fsync)

    def _append(self, text: str, fsync: bool) -> None:
        with self._lock:
            if self._out is None:  # closed by another thread meanwhile
                return
            self._out.write(text)
            self._out.flush()
            if fsync:
                os.fsync(self._out.fileno())

    def close(self) -> None:
        with self._lock:
            if self._out is not None:
                self._out.close()
                self._out = None


def _line(kind: str, fields: dict[str, Any]) -> str:
    record = {"kind": kind, "mono": time.monotonic(), "wall": time.time(), **fields}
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
    try:
        with open(path, "rb") as f:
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
        raise FencekitError(f"cannot read audit log {path}: {exc}") from exc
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


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Time per mode, faults and stops, for an operator.

    Each run's clock starts afresh, so a mode's time ends at the next mode or at its
    run's end record; a killed run's last mode is not counted. Fields of the wrong
    type (a damaged or foreign record) are skipped, never fatal.
    """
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
    starts = [r for r in records if r["kind"] == "start"]
    end = records[-1] if records and records[-1]["kind"] == "end" else None
    return {
        "runs": len(starts),
        "config_sha256": starts[-1].get("config_sha256") if starts else None,
        "plugins": starts[-1].get("plugins") if starts else None,
        "commands": commands,
        "stops": stops,
        "time_per_mode_s": {k: round(v, 3) for k, v in sorted(mode_time.items())},
        "faults": dict(faults),
        "torn_tails_fenced": sum(r["kind"] == "torn_tail" for r in records),
        "ended": end.get("reason") if end else "no end record (killed or still running)",
    }


def _time(record: dict[str, Any]) -> float | None:
    t = record.get("t")
    return float(t) if isinstance(t, int | float) and not isinstance(t, bool) else None
