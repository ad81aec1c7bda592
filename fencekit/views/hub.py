"""The view thread: takes the newest FrameResult, draws it once, hands it to every output.

The control thread only calls `Views.publish`, which stores the newest result, appends a
digest without pixels to a bounded backlog and sets an Event: no lock shared with a view,
no I/O, nothing that can block or raise. Everything else runs here, on the view thread:
metrics and events from every digest, the overlay from the newest frame only (at most at
the source's or the browser's rate), the video file and the web server. A view that fails
is logged and switched off; the run, and the robot, never notice.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from fencekit.types import Command, Mode
from fencekit.views import overlay
from fencekit.views.overlay import Person, Scene

if TYPE_CHECKING:
    from fencekit.config import TelemetryConfig
    from fencekit.observers import RunContext
    from fencekit.results import FrameResult
    from fencekit.types import Source, Zoner
    from fencekit.views.metrics import PipelineMetrics
    from fencekit.views.video import VideoRecorder
    from fencekit.views.web import WebServer

log = logging.getLogger("fencekit.views")

BACKLOG = 4096
"""Digests waiting for the view thread; beyond this the oldest are lost (and counted)."""
HISTORY = 50
"""Recent change events a new browser is sent first."""
FPS_WINDOW_S = 2.0
MAX_LAYOUTS = 8
"""Frame sizes whose zone layers are kept (a folder of images may have many sizes)."""
CLOSE_WAIT_S = 5.0
VIEW_NICE = 10
"""How much lower the view threads' CPU priority is than the control loop's (Linux nice)."""


@dataclass(frozen=True, slots=True)
class Digest:
    """What the views keep of every frame: no pixels, so a backlog holds no images."""

    index: int
    item: str | None
    t: float
    t_capture: float
    mode: Mode
    reason: str
    people: int
    command: Command | None
    faults: list[str]
    timings_ms: dict[str, float]
    published: float
    """time.monotonic() when the control thread published it."""
    age_s: float = 0.0


class Views:
    """The overlay and its outputs (video file, web server, metrics) for one pipeline."""

    def __init__(
        self,
        telemetry: TelemetryConfig,
        zoner: Zoner,
        source: Source,
        counts: Callable[[], tuple[int, int]] | None = None,
        cameras: Sequence[str] = ("main",),
        camera_status: Callable[[], dict[str, dict[str, object]]] | None = None,
    ):
        """`counts()` gives (frames dropped by the live capture, watchdog trips); `cameras`
        the cameras' names (the metrics' `camera` label); `camera_status()` each camera's
        health, asked on every /status (it is current while the loop reopens a camera)."""
        self.camera_status = camera_status
        self.zoner = zoner
        self.source = source
        self.counts = counts
        self.published = 0
        self.lost = 0
        self.rendered = 0
        self.disabled: dict[str, str] = {}
        """Outputs switched off after a failure, with the failure."""
        self._backlog: deque[Digest] = deque(maxlen=BACKLOG)
        self._latest: FrameResult | None = None
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._dead = False
        self._layouts: dict[tuple[int, int], overlay.ZoneLayer | None] = {}
        self._stamps: deque[float] = deque(maxlen=256)
        self._history: tuple[dict[str, Any], ...] = ()
        """Replaced, never changed, so request threads read it without a lock."""
        self._last: Digest | None = None
        self._d: float | None = None
        self._status: dict[str, Any] = {"running": True, "frame": None}
        self.metrics: PipelineMetrics | None = None
        self.web: WebServer | None = None
        self.video: VideoRecorder | None = None
        if telemetry.video:
            from fencekit.views.video import VideoRecorder

            self.video = VideoRecorder(telemetry.video)
        if telemetry.web is not None:
            from fencekit.views.metrics import PipelineMetrics
            from fencekit.views.web import WebServer

            self.metrics = PipelineMetrics(telemetry.cell, cameras)
            self.web = WebServer(telemetry.web, self)
        web_fps = telemetry.web.fps if telemetry.web is not None else math.inf
        self._max_fps = math.inf if self.video is not None else web_fps
        self._thread = threading.Thread(target=self._run, name="fencekit-view", daemon=True)
        self._thread.start()

    # --- the control thread: a FrameObserver (fencekit.observers) ---------------------
    name = "views"

    def start(self, run: RunContext) -> None:
        """Built and serving already (the live view's address is printed before the run)."""

    def observe(self, result: FrameResult) -> None:
        self.publish(result)

    def publish(self, result: FrameResult) -> None:
        """Hand over one frame's result: stores it, never blocks, never raises."""
        if self._dead:
            return
        try:
            frame = result.frame
            backlog = self._backlog
            if len(backlog) == BACKLOG:
                self.lost += 1
            backlog.append(
                Digest(
                    frame.index,
                    getattr(frame, "item", None),
                    result.now,
                    frame.t_capture,
                    result.decision.mode,
                    result.decision.reason,
                    len(result.detections),
                    result.command,
                    result.faults,
                    result.timings_ms,
                    time.monotonic(),
                )
            )
            self._latest = result
            self.published += 1
            if not self._wake.is_set():
                self._wake.set()
        except Exception:
            self._dead = True
            log.exception("the views failed to take a frame; they are off for this run")

    # --- anyone ----------------------------------------------------------------------
    @property
    def url(self) -> str | None:
        return self.web.url if self.web is not None else None

    def status(self) -> dict[str, Any]:
        """The newest frame's mode, reason, d*, timings and the views' own counts, and
        every camera's health as it is now."""
        if self.camera_status is None:
            return self._status
        try:
            return {**self._status, "cameras": self.camera_status()}
        except Exception as exc:  # the page must not fail for it
            return {**self._status, "cameras": f"unavailable: {type(exc).__name__}"}

    def history(self) -> tuple[dict[str, Any], ...]:
        return self._history

    def close(self) -> None:
        """Draw the last frame, finish the video file, stop the web server (once)."""
        if self._closing.is_set():
            return
        self._closing.set()
        self._wake.set()
        self._thread.join(CLOSE_WAIT_S)
        if self._thread.is_alive():
            log.warning("the view thread did not finish within %g s", CLOSE_WAIT_S)
        if self.web is not None:
            _close("web", self.web.close)

    # --- the view thread -------------------------------------------------------------
    def _run(self) -> None:
        lower_priority()
        try:
            self._serve()
        except Exception as exc:
            self._dead = True
            self.disabled["views"] = f"{type(exc).__name__}: {exc}"
            log.exception("the view thread failed; the views are off for this run")
        finally:
            self._status = {**self._status, "running": False}
            if self.video is not None:
                _close("video", self.video.close)

    def _serve(self) -> None:
        drawn: FrameResult | None = None
        next_draw = 0.0
        while True:
            self._wake.wait(timeout=0.5)
            self._wake.clear()
            closing = self._closing.is_set()
            self._drain()
            delay = next_draw - time.monotonic()
            if delay > 0 and not closing:
                self._closing.wait(delay)  # meanwhile newer frames replace this one
                self._drain()
            result = self._latest
            if result is not None and result is not drawn:
                self._draw(result)
                drawn = result
                next_draw = time.monotonic() + 1.0 / self._rate()
            if closing:
                return

    def _rate(self) -> float:
        fps = self.source.fps if self.source.fps and self.source.fps > 0 else 30.0
        return min(fps, self._max_fps)

    def _drain(self) -> None:
        """Account every digest published since the last call (metrics, events, fps)."""
        backlog = self._backlog
        drained = bool(backlog)
        while backlog:
            d = backlog.popleft()
            d = dataclasses.replace(d, age_s=self._age(d))
            self._stamps.append(d.published)
            if d.command is not None:
                self._d = d.command.duration
            if self.metrics is not None:
                self._guard("metrics", self.metrics.observe, d)
            previous, self._last = self._last, d
            if previous is None or _changed(previous, d):
                event = _change_event(d)
                self._history = (*self._history[1 - HISTORY :], event)
                if self.web is not None:
                    self._guard("web", self.web.send_event, "change", event)
        if self._last is None:
            return  # no frame yet: the pipeline may still be being built
        if drained:  # the same status object while nothing new came (readers compare it)
            self._status = self._make_status(self._last)
        if self.metrics is not None:
            dropped, trips = self.counts() if self.counts is not None else (0, 0)
            clients = self.web.clients() if self.web is not None else 0
            skipped = max(0, self.published - self.rendered)
            self._guard("metrics", self.metrics.count, dropped, skipped, trips, clients)

    def _age(self, d: Digest) -> float:
        """How old the frame was when decided; a replay's, the time the pipeline took."""
        return d.published - d.t_capture if self.source.live else _work_ms(d.timings_ms) / 1e3

    def _draw(self, result: FrameResult) -> None:
        status = self._status
        if self.web is not None:  # the page's numbers go on even if drawing has failed
            self._guard("web", self.web.send_event, "status", status)
        image = self._guard("render", lambda: overlay.render(self._scene(result, status)))
        if image is None:
            return
        self.rendered += 1
        if self.video is not None:
            fps = float(self.source.fps or 0.0)
            self._guard("video", self.video.write, image, result.frame.index, fps)
        if self.web is not None:
            self._guard("web", self.web.send_frame, image)

    def _scene(self, result: FrameResult, status: dict[str, Any]) -> Scene:
        px = result.frame.pixels
        levels: dict[int, Mode] = {}
        for hit in result.hits:
            key = id(hit.detection)
            levels[key] = max(levels.get(key, Mode.NORMAL), hit.level)
        people = [
            Person((d.x1, d.y1, d.x2, d.y2), d.score, levels.get(id(d), Mode.NORMAL), d.label)
            for d in result.detections
        ]
        return Scene(
            px,
            self._zones(px),
            people,
            result.decision.mode,
            result.decision.reason,
            _facts(status),
            list(result.faults),
        )

    def _zones(self, pixels: np.ndarray) -> overlay.ZoneLayer | None:
        """The zoner's layout for this frame size (asked once per size, on this thread)."""
        if pixels.ndim != 3 or pixels.shape[0] == 0 or pixels.shape[1] == 0:
            return None
        h, w = pixels.shape[:2]
        if (w, h) not in self._layouts:
            if len(self._layouts) >= MAX_LAYOUTS:
                self._layouts.clear()
            try:
                zones = overlay.parse_layout(self.zoner.layout(w, h))
                self._layouts[w, h] = overlay.ZoneLayer(zones, w, h)
            except Exception as exc:
                log.warning("zones not drawn for %dx%d: the zoner's layout(): %s", w, h, exc)
                self._layouts[w, h] = None
        return self._layouts[w, h]

    def _make_status(self, d: Digest) -> dict[str, Any]:
        return {
            "running": not self._closing.is_set(),
            "frame": d.index,
            "item": d.item,
            "t": round(d.t, 6),
            "mode": str(d.mode),
            "reason": d.reason,
            "d": self._d,
            "inference_ms": _round(d.timings_ms.get("detect")),
            "loop_ms": _round(_work_ms(d.timings_ms)),
            "fps": _round(self._fps(), 2),
            "frame_age_s": _round(d.age_s, 4),
            "people": d.people,
            "faults": d.faults,
            "published": self.published,
            "rendered": self.rendered,
            "lost": self.lost,
            "clients": self.web.clients() if self.web is not None else 0,
            "stream_dropped": self.web.dropped() if self.web is not None else 0,
            "disabled": dict(self.disabled),
        }

    def _fps(self) -> float | None:
        stamps = self._stamps
        if len(stamps) < 2:
            return None
        newest = stamps[-1]
        recent = [t for t in stamps if newest - t <= FPS_WINDOW_S]
        span = newest - recent[0]
        return (len(recent) - 1) / span if span > 0 else None

    def _guard(self, name: str, fn: Callable[..., Any], *args: Any) -> Any:
        """fn(*args); a failure switches that output off for the rest of the run."""
        if name in self.disabled:
            return None
        try:
            return fn(*args)
        except Exception as exc:
            self.disabled[name] = f"{type(exc).__name__}: {exc}"
            log.error("view output %r failed and is off for this run: %s", name, exc)
            return None


def _close(name: str, close: Callable[[], None]) -> None:
    """Close an output, also one switched off after a failure; never raises."""
    try:
        close()
    except Exception as exc:
        log.error("view output %r did not close cleanly: %s", name, exc)


def lower_priority() -> None:
    """Make the calling thread yield the CPU to the control loop and the detector.

    On Linux a thread's nice value is its own (and inherited by the threads it starts, so
    the web server's request threads follow). Elsewhere this is a no-op.
    """
    with contextlib.suppress(AttributeError, OSError):
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + VIEW_NICE)


def _work_ms(timings_ms: dict[str, float]) -> float:
    """The frame's time in the pipeline, without waiting for the source (or pacing)."""
    return sum(ms for stage, ms in timings_ms.items() if stage != "source")


def _changed(before: Digest, now: Digest) -> bool:
    return now.mode != before.mode or now.command is not None or now.faults != before.faults


def _change_event(d: Digest) -> dict[str, Any]:
    return {
        "frame": d.index,
        "item": d.item,
        "t": round(d.t, 6),
        "mode": str(d.mode),
        "reason": d.reason,
        "command": d.command.as_dict() if d.command is not None else None,
        "faults": d.faults,
    }


def _facts(status: dict[str, Any]) -> list[str]:
    d = status.get("d")
    facts = [
        f"d* {d:.2f} s" if d is not None else "d* -",
        _fact("inference", status.get("inference_ms"), "{:.1f} ms"),
        _fact("loop", status.get("loop_ms"), "{:.1f} ms"),
        _fact("", status.get("fps"), "{:.1f} fps"),
        _fact("age", status.get("frame_age_s"), "{:.0f} ms", 1e3),
        f"frame {status.get('frame')}",
        _fact("t", status.get("t"), "{:.2f} s"),
    ]
    if status.get("item"):
        facts.append(str(status["item"]))
    return facts


def _fact(name: str, value: float | None, fmt: str, factor: float = 1.0) -> str:
    shown = fmt.format(value * factor) if value is not None else "-"
    return f"{name} {shown}".strip()


def _round(value: float | None, digits: int = 3) -> float | None:
    return None if value is None else round(value, digits)
