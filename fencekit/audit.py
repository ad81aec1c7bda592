"""The write-ahead audit log: one JSON line per start, mode change, command, fault and stop.

A command's record is written and flushed (and, with `fsync`, forced to disk)
BEFORE the command is sent, so every command the robot received is in the log
even if the process is killed. Records are rare (not one per frame), so fsync on
every record costs little. A reader tolerates a torn last line.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import Counter
from pathlib import Path
from typing import IO, Any

from fencekit.types import FencekitError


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
            except OSError as exc:
                raise FencekitError(f"telemetry.audit: cannot open {path}: {exc}") from exc

    def write(self, kind: str, **fields: Any) -> None:
        """Append one record; raises OSError if it cannot be made durable."""
        if self._out is None:
            return
        record = {"kind": kind, "mono": time.monotonic(), "wall": time.time(), **fields}
        line = json.dumps(record, separators=(",", ":"), default=str) + "\n"
        with self._lock:
            self._out.write(line)
            self._out.flush()
            if self.fsync:
                os.fsync(self._out.fileno())

    def close(self) -> None:
        with self._lock:
            if self._out is not None:
                self._out.close()
                self._out = None


def read_audit(path: str | Path) -> tuple[list[dict[str, Any]], bool]:
    """Every complete record, and whether a torn (incomplete) last line was dropped."""
    try:
        lines = Path(path).read_text(encoding="utf-8", errors="replace").splitlines(keepends=True)
    except OSError as exc:
        raise FencekitError(f"cannot read audit log {path}: {exc}") from exc
    records: list[dict[str, Any]] = []
    torn = False
    for number, line in enumerate(lines, 1):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if number == len(lines) and not line.endswith("\n"):
                torn = True
                continue
            raise FencekitError(f"{path}:{number}: not a JSON record") from None
    return records, torn


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Time per mode, faults and stops, for an operator."""
    mode_time: Counter[str] = Counter()
    faults: Counter[str] = Counter()
    stops = commands = 0
    current: tuple[str, float] | None = None
    starts = [r for r in records if r["kind"] == "start"]
    for r in records:
        if r["kind"] == "mode":
            if current is not None:
                mode_time[current[0]] += r["t"] - current[1]
            current = (r["mode"], r["t"])
        elif r["kind"] == "command":
            commands += 1
            stops += r["command"]["mode"] == "stop"
        elif r["kind"] == "fault":
            faults[r["cause"].split(":")[0]] += 1
    end = next((r for r in reversed(records) if r["kind"] == "end"), None)
    if current is not None and end is not None and "t" in end:
        mode_time[current[0]] += max(0.0, end["t"] - current[1])
    return {
        "runs": len(starts),
        "config_sha256": starts[-1]["config_sha256"] if starts else None,
        "plugins": starts[-1].get("plugins") if starts else None,
        "commands": commands,
        "stops": stops,
        "time_per_mode_s": {k: round(v, 3) for k, v in sorted(mode_time.items())},
        "faults": dict(faults),
        "ended": end.get("reason") if end else "no end record (killed or still running)",
    }
