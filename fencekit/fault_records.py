"""Fault records for the audit log: one when a cause starts, one when it ends, with a count.

A sustained fault (a camera unplugged for an hour) would otherwise write an
fsynced record every frame. A cause is identified by its text with the numbers
taken out ("stale frame 20: 9.900 s old" and "stale frame 21: 9.950 s old" are one
cause), so a cause that changes is one that ends and another that starts.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger("fencekit")
_NUMBER = re.compile(r"\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def cause_key(cause: str) -> str:
    """The cause with its numbers taken out: what stays the same while the fault lasts."""
    return _NUMBER.sub("#", cause)


@dataclass
class _Episode:
    cause: str
    since: float
    frame: int
    count: int = 1


class FaultRecords:
    """Turns each frame's fault list into `fault` (start) and `fault_end` audit records."""

    def __init__(self, write: Callable[..., None]):
        self._write = write
        self._active: dict[str, _Episode] = {}
        self._this_frame: set[str] = set()

    @property
    def active(self) -> list[str]:
        return [e.cause for e in self._active.values()]

    def note(self, causes: Iterable[str], t: float, frame: int) -> None:
        """These causes are active in the current frame (a cause new to the run is recorded)."""
        for cause in causes:
            key = cause_key(cause)
            if key in self._this_frame:
                continue
            self._this_frame.add(key)
            if key in self._active:
                self._active[key].count += 1
                continue
            self._active[key] = _Episode(cause, t, frame)
            log.warning("frame %d: fault -> STOP: %s", frame, cause)
            self._write("fault", cause=cause, t=t, frame=frame)

    def end_frame(self, t: float, frame: int) -> None:
        """Close the frame (or failed read): every cause not noted in it has cleared.

        `count` in the end record is the number of frames and failed reads it lasted.
        """
        for key in [k for k in self._active if k not in self._this_frame]:
            self._end(key, t, frame, "cleared")
        self._this_frame.clear()

    def end_run(self, t: float, frame: int) -> None:
        for key in list(self._active):
            self._end(key, t, frame, "run ended")

    def _end(self, key: str, t: float, frame: int, why: str) -> None:
        episode = self._active.pop(key)
        fields: dict[str, Any] = {"cause": episode.cause, "count": episode.count}
        log.info("fault %s after %d frame(s): %s", why, episode.count, episode.cause)
        self._write("fault_end", **fields, since=episode.since, t=t, frame=frame, why=why)
