"""A watchdog independent of the frame loop: no completed frame in time => halt the robot.

It runs in its own thread on the wall clock, so a stage that hangs (a frozen
camera, a stuck detector) cannot keep the arm moving. It halts the robot itself,
then tells the loop, whose policy holds STOP until the fault clears.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger("fencekit.watchdog")


class Watchdog:
    def __init__(self, timeout_s: float, on_trip: Callable[[str], None]):
        self.timeout_s = timeout_s
        self.on_trip = on_trip
        self._last_beat: float | None = None
        self._tripped: str | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="fencekit-watchdog", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def beat(self) -> None:
        """A frame went through the whole pipeline."""
        with self._lock:
            self._last_beat = time.monotonic()

    def take_trip(self) -> str | None:
        """The cause of a trip since the last call, if any (the loop turns it into a fault)."""
        with self._lock:
            cause, self._tripped = self._tripped, None
            return cause

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)

    def _watch(self) -> None:
        period = min(self.timeout_s / 4, 0.02)
        armed = True
        while not self._stop.wait(period):
            with self._lock:
                last = self._last_beat
            if last is None:
                continue
            late = time.monotonic() - last
            if late > self.timeout_s and armed:
                cause = f"watchdog: no frame completed for {late:.3f} s (limit {self.timeout_s} s)"
                log.error("%s; halting the robot", cause)
                with self._lock:
                    self._tripped = cause
                self.on_trip(cause)
                armed = False
            elif late <= self.timeout_s:
                armed = True
