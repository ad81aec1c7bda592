"""A watchdog independent of the frame loop: no completed frame in time => halt the robot.

It runs in its own thread, so a stage that hangs (a frozen camera, a stuck
detector, a robot call that never returns) cannot keep the arm moving. On a trip
it calls `on_trip`, which halts the robot and latches STOP in the loop until a
fresh frame has passed the whole pipeline.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger("fencekit.watchdog")


class Watchdog:
    def __init__(
        self,
        timeout_s: float,
        on_trip: Callable[[str], None],
        clock: Callable[[], float] = time.monotonic,
    ):
        self.timeout_s = timeout_s
        self.on_trip = on_trip
        self.clock = clock
        self._last_beat: float | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="fencekit-watchdog", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def beat(self) -> None:
        """A frame went through the whole pipeline (the watchdog arms at the first one)."""
        with self._lock:
            self._last_beat = self.clock()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)

    def _watch(self) -> None:
        """Trip once per stall: a stall is identified by the beat it follows."""
        period = min(self.timeout_s / 4, 0.02)
        tripped_after: float | None = None
        while not self._stop.wait(period):
            with self._lock:
                last = self._last_beat
            if last is None or last == tripped_after:
                continue
            late = self.clock() - last
            if late > self.timeout_s:
                cause = f"watchdog: no frame completed for {late:.3f} s (limit {self.timeout_s} s)"
                log.error("%s; halting the robot", cause)
                self.on_trip(cause)
                tripped_after = last
