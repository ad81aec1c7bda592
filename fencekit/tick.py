"""One frame's record through the loop, and the one guard around a plugin call.

pytest's runner keeps one result object per phase (`CallInfo.from_call`) instead of passing
lists around; fencekit does the same with a `Tick`: each phase of `Pipeline.step` (begin,
poll, perceive, decide, control, send, finish) reads what the phases before it put there and
adds its own. A fault is a line in `tick.faults`; a stage's time is an entry in
`tick.timings_ms`. `guarded` is how a call into a plugin becomes a fault instead of an
exception, whatever it raises.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, TypeVar

from fencekit.contracts import ContractViolation

if TYPE_CHECKING:
    from fencekit.perception import Sighting
    from fencekit.types import Command, Decision, Frame, RobotState, ZoneHit

T = TypeVar("T")


@dataclass
class Tick:
    """What the loop knows of one frame so far."""

    frames: list[Frame]
    """One per camera (a placeholder with index -1 where a camera gave none usable)."""
    now: float
    """The pipeline's clock for this frame (monotonic live; the file's timeline in a replay)."""
    captured: float | None
    """When the oldest picture used was taken (what the frame-age bound counts from)."""
    bound: float | None
    """How old the decision may be when its command is sent (None: no bound)."""
    started: float
    """time.perf_counter() when the frame's read began."""
    faults: list[str] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    frame_problems: list[str] = field(default_factory=list)
    """Why a frame cannot be used (checked at begin, counted as faults from perceive on)."""
    tripped: str | None = None
    """The gate's standing trip when the frame began (a clean frame clears exactly it)."""
    trips: int = 0
    seen: list[Sighting] = field(default_factory=list)
    state: RobotState | None = None
    decision: Decision | None = None
    command: Command | None = None

    @property
    def index(self) -> int:
        return self.frames[0].index

    @property
    def deadline(self) -> float | None:
        """When the perception of this frame is too late to be decided on."""
        if self.bound is None or self.captured is None:
            return None
        return self.captured + self.bound

    @property
    def hits(self) -> list[ZoneHit]:
        return [h for one in self.seen for h in one.hits]

    def fault(self, cause: str) -> None:
        self.faults.append(cause)

    def only_the_trip(self) -> bool:
        """No fault but the standing trip (which a clean frame is there to clear)."""
        return self.faults == ([self.tripped] if self.tripped else [])

    @contextmanager
    def timed(self, key: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings_ms[key] = (time.perf_counter() - t0) * 1e3


def guarded(
    tick: Tick, label: str, call: Callable[[], T], raised: Callable[[BaseException, str], str]
) -> T | None:
    """call(), or None with the failure as a fault of the frame naming `label`: a contract
    breach (`returned ...`) or anything raised, BaseException included (`raised ...`;
    `raised` renders it, and ends the run for a KeyboardInterrupt or SystemExit)."""
    try:
        return call()
    except ContractViolation as exc:
        tick.fault(f"{label} returned {exc}")
    except BaseException as exc:
        tick.fault(f"{label} raised {raised(exc, label)}")
    return None
