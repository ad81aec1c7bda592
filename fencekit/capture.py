"""Capture and decode in their own thread, so inference never waits for the camera.

Live sources use the latest-frame policy: only the newest frame is kept and the
ones the loop had no time for are dropped (and counted), never queued, so the
latency is inference + overhead. A read that fails (a camera lost) drops the frame
still waiting, so the loop hears of the loss first and never decides on a frame from
before it. Replays prefetch a few frames ahead without
dropping any, so a replay stays deterministic. Each frame can be prepared here
(`prepare`, e.g. the detector's letterboxing) while the loop is busy with the last.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable

from fencekit.types import Frame, Source

_END = object()
JOIN_S = 0.3
"""How long closing waits for a read in flight: a hung camera must not delay a stop."""


class CaptureThread:
    def __init__(
        self, source: Source, prefetch: int = 4, prepare: Callable[[Frame], Frame] | None = None
    ):
        self.source = source
        self.prepare = prepare
        """Applied to every frame before it is queued; must not raise."""
        self.latest_only = bool(source.live)
        self.capacity = 1 if self.latest_only else max(1, prefetch)
        self.dropped = 0
        self._items: deque[object] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="fencekit-capture", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def read(self, timeout: float = 0.1) -> Frame | None:
        """The next frame (None at the end); raises what the source raised.

        Waits at most `timeout`; raises TimeoutError when no frame came, so the
        loop stays responsive to stop requests while the camera is stalled.
        """
        with self._cond:
            if not self._items and not self._cond.wait_for(lambda: bool(self._items), timeout):
                raise TimeoutError("no frame yet")
            item = self._items.popleft()
            self._cond.notify_all()
        if item is _END:
            with self._cond:
                self._items.appendleft(_END)
            return None
        if isinstance(item, BaseException):
            raise item
        assert isinstance(item, Frame)
        return item

    def close(self) -> None:
        """Stop the thread; one stuck in a read is left behind (a daemon) after JOIN_S."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=JOIN_S)

    def _run(self) -> None:
        while True:
            try:
                item: object = self.source.read()
            except BaseException as exc:  # handed to the loop, which decides
                item = exc
            if item is None:
                item = _END
            elif self.prepare is not None and isinstance(item, Frame):
                item = self.prepare(item)
            with self._cond:
                if not self.latest_only:
                    self._cond.wait_for(lambda: len(self._items) < self.capacity or self._closed)
                elif self._items and isinstance(item, Frame | BaseException):
                    # the newest frame replaces the one waiting; a failure replaces it too:
                    # a frame from before a loss is not decided after the loss is known
                    self.dropped += sum(isinstance(i, Frame) for i in self._items)
                    self._items.clear()
                if self._closed:
                    return
                self._items.append(item)
                self._cond.notify_all()
            if item is _END or isinstance(item, BaseException):
                return
