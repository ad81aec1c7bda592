"""A progress line for `fencekit run` on a file or a folder: frames, fps, mode, ETA.

Drawn by a thread of its own twice a second from counters the loop keeps anyway, so a
terminal that blocks (a paused ssh session, Ctrl-S) can only stop the progress line,
never the control loop. Off unless stdout and stderr are terminals.
"""

from __future__ import annotations

import shutil
import sys
import threading
import time
from collections.abc import Callable
from typing import IO, Any

BAR = 24
INTERVAL_S = 0.5
POLL_S = 0.02
"""How often the first frame is looked for: the length is asked while the source is open."""


def wanted(quiet: bool, source: Any) -> bool:
    """On a terminal, for a replay (a live source has no end to show), unless -q."""
    return not quiet and not source.live and sys.stdout.isatty() and sys.stderr.isatty()


class ProgressObserver:
    """The progress line as a frame observer: the loop's only cost is two assignments per
    frame; the line is drawn by `Progress`'s own thread from these counters. Off (it does
    nothing) unless `wanted` at the start of the run and the events do not go to stdout."""

    name = "progress"

    def __init__(self, quiet: bool, max_frames: int | None, out: IO[str] | None = None):
        self.quiet, self.max_frames, self.out = quiet, max_frames, out
        self.frames = 0
        self.mode: object = None
        self.line: Progress | None = None

    def start(self, run: Any) -> None:
        source = run.source
        if not wanted(self.quiet, source) or run.config.telemetry.events == "-":
            return

        def total() -> int | None:
            frames = source_length(source)
            limit = self.max_frames
            return min(frames, limit) if frames and limit else frames or limit

        self.line = Progress(lambda: (self.frames, self.mode), total, self.out)
        self.line.__enter__()

    def observe(self, result: Any) -> None:
        self.frames += 1
        self.mode = result.decision.mode

    def close(self) -> None:
        if self.line is not None:
            self.line.__exit__()
            self.line = None


def source_length(source: Any) -> int | None:
    """How many frames an open file or folder source holds, when it can tell."""
    if getattr(source, "loop", False):
        return None
    if isinstance(files := getattr(source, "files", None), list):
        return len(files)
    if (scenario := getattr(source, "scenario", None)) is not None:
        return int(scenario.n_frames)
    if (cap := getattr(source, "cap", None)) is not None:
        import cv2

        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        return count if count > 0 else None
    return None


class Progress:
    """`state()` gives (frames done, current mode or None); `total()` the frames to do."""

    def __init__(
        self,
        state: Callable[[], tuple[int, object]],
        total: Callable[[], int | None],
        out: IO[str] | None = None,
        interval_s: float = INTERVAL_S,
    ):
        self.state = state
        self.total = total
        self.out = out or sys.stderr
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fencekit-progress", daemon=True)
        self._start = 0.0
        self._known: int | None = None

    def __enter__(self) -> Progress:
        self._start = time.monotonic()
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join(2 * self.interval_s)
        self._draw(final=True)

    def _run(self) -> None:
        drawn = 0.0
        while not self._stop.wait(POLL_S):
            if self._known is None and self.state()[0] > 0:
                self._known = self.total()  # now, while the source is open
            if time.monotonic() - drawn >= self.interval_s:
                self._draw()
                drawn = time.monotonic()

    def _draw(self, final: bool = False) -> None:
        try:
            frames, mode = self.state()
            line = render_line(frames, self._known, time.monotonic() - self._start, mode)
            width = shutil.get_terminal_size((100, 20)).columns - 1
            self.out.write("\r\x1b[2K" + line[:width] + ("\n" if final else ""))
            self.out.flush()
        except (OSError, ValueError):  # a closed or broken terminal ends the progress line
            self._stop.set()


def render_line(frames: int, total: int | None, elapsed_s: float, mode: object) -> str:
    fps = frames / elapsed_s if elapsed_s > 0 else 0.0
    shown = str(mode).upper() if mode is not None else "-"
    if not total:
        return f"{frames} frames  {fps:.1f} fps  {shown}"
    done = min(frames / total, 1.0)
    filled = round(BAR * done)
    eta = (total - frames) / fps if fps > 0 else None
    eta_text = f"{int(eta // 60)}:{int(eta % 60):02d}" if eta is not None else "-:--"
    return (
        f"[{'#' * filled}{'.' * (BAR - filled)}] {frames}/{total} frames {done:4.0%}  "
        f"{fps:.1f} fps  {shown}  ETA {eta_text}"
    )
