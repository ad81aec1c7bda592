"""What watches a run without touching it: frame observers.

An observer (a recorder, a publisher, a dashboard feed) is told of each frame's result on
the control thread and must return at once. `QueuedObserver` does the hand-off once for all
of them: a bounded queue drained by a thread of the observer's own, which drops (and counts)
what a slow consumer cannot take; an observer that fails is logged once and switched off.
The run, and the robot, never notice either.

An observer may make the cell stricter, never release it: `RunContext.hold_stop` halts the
arm at once and refuses every move for the rest of the run (only a new run releases it).
"""

from __future__ import annotations

import functools
import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    from fencekit.config import Config
    from fencekit.results import FrameResult
    from fencekit.types import Source, Zoner

log = logging.getLogger("fencekit.observers")

CLOSE_WAIT_S = 2.0
"""How long closing an observer waits for its thread to finish what is queued."""


@dataclass(frozen=True)
class RunContext:
    """What an observer may know of the run it watches, and the one thing it may do to it."""

    config: Config
    source: Source
    """The first camera's source (its fps, whether it is live)."""
    zoner: Zoner
    """The first camera's zoner: `layout(width, height)` gives the zones to draw or publish."""
    hold_stop: Callable[[str], None]
    """Halt the arm now and refuse every move for the rest of the run; `reason` names who
    asked (e.g. `mqtt: stop command from plant/cell4/set`). Never blocks, never raises."""
    counts: Callable[[], tuple[int, int]] | None = None
    """The loop's running totals: (frames the live captures dropped, watchdog trips). Safe
    to call from any thread (it reads two integers), also while the loop is stalled."""
    cameras: tuple[tuple[str, Zoner], ...] = ()
    """Every camera's name and zoner, the first camera first."""
    camera_status: Callable[[], dict[str, dict[str, object]]] | None = None
    """Each camera's health by name (online, since, cause, losses, reopens, and the source's
    own `status()`); safe from any thread, also while the loop is reopening a camera."""


@runtime_checkable
class FrameObserver(Protocol):
    """Watches every frame's result.

    Contract:
    - `start(run)` is called once before the first frame, `close()` once after the last
      (also when the run fails); both on the control thread, `close` bounded in time.
    - `observe(result)` is called on the control thread after each frame, with the final
      decision and the command sent: it must return at once (hand the result to a thread of
      its own; `QueuedObserver` does) and must not change the result.
    - whatever it raises switches it off for the run, logged once; the run goes on.
    """

    name: str

    def start(self, run: RunContext) -> None: ...

    def observe(self, result: FrameResult) -> None: ...

    def close(self) -> None: ...


class QueuedObserver:
    """A FrameObserver whose work runs on its own thread, behind a bounded queue.

    Subclasses implement `handle(result)` (on that thread) and may override `begin(run)`
    (on the control thread, at start) and `finish()` (on that thread, after the last
    result). Results beyond `capacity` waiting are dropped and counted in `dropped`; a
    `handle` that raises switches the observer off, logged once (`failed` says why).
    """

    name = "observer"

    def __init__(self, capacity: int = 256):
        self.capacity = capacity
        self.dropped = 0
        self.handled = 0
        self.failed: str | None = None
        self.run: RunContext | None = None
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=capacity)
        self._thread: threading.Thread | None = None

    def begin(self, run: RunContext) -> None:
        """Open what the observer writes to (on the control thread, before the first frame)."""

    def handle(self, result: FrameResult) -> None:
        raise NotImplementedError

    def finish(self) -> None:
        """Flush and close (on the observer's thread, after the last result)."""

    def start(self, run: RunContext) -> None:
        self.run = run
        self.begin(run)
        self._thread = threading.Thread(target=self._serve, name=f"fencekit-{self.name}")
        self._thread.daemon = True
        self._thread.start()

    def observe(self, result: FrameResult) -> None:
        if self.failed is not None:
            return
        try:
            self._queue.put_nowait(result)
        except queue.Full:
            self.dropped += 1

    def close(self) -> None:
        thread = self._thread
        if thread is None:
            return
        self._thread = None
        try:
            self._queue.put(_END, timeout=CLOSE_WAIT_S)
        except queue.Full:
            log.warning("%s: queue still full at the end; giving up on what it holds", self.name)
        thread.join(CLOSE_WAIT_S)
        if thread.is_alive():
            log.warning("%s did not finish within %g s; left behind", self.name, CLOSE_WAIT_S)
        if self.dropped:
            log.warning("%s dropped %d results it could not keep up with", self.name, self.dropped)

    def _serve(self) -> None:
        while True:
            item = self._queue.get()
            if item is _END:
                break
            if self.failed is not None:
                continue
            try:
                self.handle(item)
                self.handled += 1
            except Exception as exc:
                self.failed = f"{type(exc).__name__}: {exc}"
                log.error("%s failed and is off for this run: %s", self.name, self.failed)
        try:
            self.finish()
        except Exception as exc:
            log.error("%s failed to finish: %s: %s", self.name, type(exc).__name__, exc)


_END = object()


class Observers:
    """The run's observers, each guarded: one that raises is switched off, logged once."""

    def __init__(self, observers: list[FrameObserver]):
        self.active = list(observers)
        self.off: dict[str, str] = {}
        """Observers switched off, with why."""

    def start(self, run: RunContext) -> None:
        for observer in list(self.active):
            self._guard(observer, "start", functools.partial(observer.start, run))

    def observe(self, result: FrameResult) -> None:
        for observer in tuple(self.active):
            try:
                observer.observe(result)
            except BaseException as exc:
                self._switch_off(observer, "observe", exc)

    def close(self) -> None:
        for observer in list(self.active):
            self._guard(observer, "close", observer.close)

    def _guard(self, observer: FrameObserver, call: str, fn: Callable[[], object]) -> None:
        try:
            fn()
        except BaseException as exc:
            self._switch_off(observer, call, exc)

    def _switch_off(self, observer: FrameObserver, call: str, exc: BaseException) -> None:
        name = str(getattr(observer, "name", type(observer).__name__))
        if observer in self.active:
            self.active.remove(observer)
        self.off[name] = f"{call} raised {type(exc).__name__}: {exc}"
        log.error("observer %s is off for this run: %s", name, self.off[name])
