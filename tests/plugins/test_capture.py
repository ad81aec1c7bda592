"""The capture thread: replays lose nothing; live sources keep only the newest frame."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fencekit.capture import CaptureThread
from fencekit.types import Frame

PIXELS = np.zeros((4, 4, 3), np.uint8)


class Counting:
    """A source that makes a frame every `period` seconds, up to `count` frames."""

    def __init__(self, live: bool, count: int, period: float = 0.0, fail_at: int | None = None):
        self.live, self.fps, self.count, self.period, self.fail_at = (
            live,
            30.0,
            count,
            period,
            fail_at,
        )
        self.index = 0

    def open(self) -> None: ...
    def close(self) -> None: ...

    def read(self) -> Frame | None:
        if self.fail_at is not None and self.index == self.fail_at:
            raise ConnectionError("unplugged")
        if self.index >= self.count:
            return None
        time.sleep(self.period)
        frame = Frame(PIXELS, self.index, time.monotonic())
        self.index += 1
        return frame


def drain(capture: CaptureThread, work_s: float = 0.0) -> list[int]:
    seen = []
    while True:
        try:
            frame = capture.read(timeout=1.0)
        except TimeoutError:
            continue
        if frame is None:
            return seen
        seen.append(frame.index)
        time.sleep(work_s)


def test_replay_prefetch_keeps_every_frame_in_order():
    capture = CaptureThread(Counting(live=False, count=200), prefetch=4)
    capture.start()
    assert drain(capture, work_s=0.0005) == list(range(200))
    assert capture.dropped == 0
    assert capture.read() is None, "the end stays the end"
    capture.close()


def test_live_keeps_only_the_latest_frame_and_counts_drops():
    capture = CaptureThread(Counting(live=True, count=300, period=0.001))
    capture.start()
    seen = drain(capture, work_s=0.01)
    capture.close()
    assert seen == sorted(seen) and len(set(seen)) == len(seen)
    assert len(seen) < 150, "a slow loop skipped frames instead of queueing them"
    assert capture.dropped + len(seen) == 300


def test_source_errors_reach_the_loop():
    capture = CaptureThread(Counting(live=True, count=10, fail_at=3))
    capture.start()
    with pytest.raises(ConnectionError, match="unplugged"):
        for _ in range(10):
            capture.read(timeout=1.0)
    capture.close()


def test_read_times_out_while_the_source_stalls():
    capture = CaptureThread(Counting(live=True, count=2, period=0.5))
    capture.start()
    with pytest.raises(TimeoutError):
        capture.read(timeout=0.05)
    capture.close()


class FailsAfterFrames:
    """A live source that gives `n` frames at once, then fails (a camera lost while frames
    wait to be taken)."""

    live, fps = True, 30.0

    def __init__(self, n: int) -> None:
        self.n, self.reads = n, 0

    def open(self) -> None: ...
    def close(self) -> None: ...

    def read(self) -> Frame | None:
        self.reads += 1
        if self.reads <= self.n:
            return Frame(PIXELS, self.reads - 1, time.monotonic())
        raise ConnectionError("camera lost")


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 20))
@example(1)
def test_a_loss_drops_the_frames_still_waiting(n):
    """No frame read before a loss reaches a loop that had not taken it yet: the loss comes
    first, and every frame it replaced is counted as dropped."""
    capture = CaptureThread(FailsAfterFrames(n))
    capture.start()
    deadline = time.monotonic() + 5
    while capture._thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.001)
    with pytest.raises(ConnectionError, match="camera lost"):
        capture.read(timeout=1.0)
    assert capture.dropped == n
    capture.close()
