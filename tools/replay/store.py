"""Result files: one JSON-lines file per cell, written whole or not at all.

A file is written to a temporary name beside its place, fsynced, renamed over the place
and the folder fsynced, so a kill at any moment leaves the old file, the new one, or a
stray temporary (ignored, and removed by the next run) - never half a result under the
result's name. A file is taken as a cell's result only if it is complete: its first line
names the cell and the two digests it was run for, its last line counts the lines before
it and carries their sha256. Anything else (torn, edited, another format, other digests)
is run again.

Lines, in order: `cell` (ids, digests, frame cap, format), `segment` lines (runs of one
mode, speed and set of occupied zones), `faults` lines (runs of the same fault causes),
`summary` (status, frames, time per mode, faults, frames per zone), `timings` (wall time,
stage timings, where it ran: the only line that differs between two runs of a cell) and
`end`. `decisions_sha256` in `end` covers every line but `timings`: equal digests mean
equal decisions.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import fencekit

from .cell import RESULT_FORMAT
from .manifest import Cell

TMP_MARK = ".tmp-"
LOCK_NAME = ".replay.lock"
MAX_RESULT_BYTES = 1 << 30
"""A result file larger than this is not read (it cannot be one of ours)."""


@dataclass(frozen=True)
class CellResult:
    lines: list[dict[str, Any]]

    @property
    def header(self) -> dict[str, Any]:
        return self.lines[0]

    def of(self, kind: str) -> list[dict[str, Any]]:
        return [line for line in self.lines if line.get("kind") == kind]

    @property
    def summary(self) -> dict[str, Any]:
        return self.of("summary")[0]

    @property
    def timings(self) -> dict[str, Any]:
        found = self.of("timings")
        return found[0] if found else {}

    @property
    def decisions_sha256(self) -> str:
        return str(self.lines[-1]["decisions_sha256"])


def result_path(out: Path, cell: Cell) -> Path:
    return out / "cells" / cell.recording.id / f"{cell.config.id}.jsonl"


def header(cell: Cell) -> dict[str, Any]:
    return {
        "kind": "cell",
        "format": RESULT_FORMAT,
        "recording": cell.recording.id,
        "config": cell.config.id,
        "recording_sha256": cell.recording.sha256,
        "config_sha256": cell.config.sha256,
        "max_frames": cell.recording.max_frames,
        "fencekit": fencekit.__version__,
    }


def encode(cell: Cell, ran: dict[str, Any]) -> str:
    """The result file's text for what a worker returned."""
    body = [header(cell), *ran["segments"], *ran["faults"], ran["summary"]]
    decisions = hashlib.sha256()
    for line in body:
        decisions.update(_dumps(line).encode() + b"\n")
    body.append(ran["timings"])
    text = "".join(_dumps(line) + "\n" for line in body)
    end = {
        "kind": "end",
        "lines": len(body),
        "sha256": hashlib.sha256(text.encode()).hexdigest(),
        "decisions_sha256": decisions.hexdigest(),
    }
    return text + _dumps(end) + "\n"


def _dumps(line: dict[str, Any]) -> str:
    return json.dumps(line, sort_keys=True, separators=(",", ":"), allow_nan=False)


def write_atomic(path: Path, text: str) -> None:
    """`text` at `path`, whole or not at all (temporary file, fsync, rename, fsync folder)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}{TMP_MARK}{os.getpid()}")
    try:
        with tmp.open("w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def read_result(path: Path) -> CellResult | None:
    """The complete result at `path`, or None (missing, torn, damaged, not ours)."""
    try:
        if path.stat().st_size > MAX_RESULT_BYTES:
            return None
        raw = path.read_bytes()
    except OSError:
        return None
    if not raw.endswith(b"\n"):
        return None
    try:
        text = raw.decode("utf-8")
        rows = text.splitlines(keepends=True)
        lines = [json.loads(row) for row in rows]
    except (UnicodeDecodeError, ValueError):
        return None
    if len(lines) < 3 or not all(isinstance(line, dict) for line in lines):
        return None
    end, first = lines[-1], lines[0]
    body = "".join(rows[:-1])
    if (
        end.get("kind") != "end"
        or first.get("kind") != "cell"
        or first.get("format") != RESULT_FORMAT
        or end.get("lines") != len(lines) - 1
        or end.get("sha256") != hashlib.sha256(body.encode()).hexdigest()
        or not isinstance(end.get("decisions_sha256"), str)
        or sum(line.get("kind") == "summary" for line in lines) != 1
    ):
        return None
    return CellResult(lines)


def finished(path: Path, cell: Cell) -> CellResult | None:
    """The cell's result if one is complete at `path` for the same recording and config."""
    result = read_result(path)
    if result is None:
        return None
    want = header(cell)
    same = all(
        result.header.get(k) == want[k]
        for k in ("recording", "config", "recording_sha256", "config_sha256", "max_frames")
    )
    return result if same else None


def remove_strays(out: Path) -> int:
    """Temporary files a killed run left behind; they are never results."""
    removed = 0
    cells = out / "cells"
    if not cells.is_dir():
        return 0
    for stray in cells.glob(f"*/.*{TMP_MARK}*"):
        with contextlib.suppress(OSError):
            stray.unlink()
            removed += 1
    return removed


@contextlib.contextmanager
def locked(out: Path) -> Iterator[None]:
    """One replay per result folder at a time (the lock goes with the process, even killed)."""
    from fencekit.errors import shown_path
    from fencekit.types import FencekitError

    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FencekitError(
                f"{shown_path(out)}: another fencekit replay is writing results here; wait for "
                "it or give --out another folder"
            ) from None
        yield
    finally:
        os.close(fd)
