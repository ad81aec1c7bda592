"""`telemetry.metrics`: Prometheus /metrics on a port of its own, without the web page.

A frame observer: the control thread only queues each FrameResult (QueuedObserver), and
the observer's thread turns it into PipelineMetrics (the web view's metrics, the same
names and labels), so a slow scrape or a stalled scraper cannot slow the loop. The server
is read-only (GET /metrics, nothing else) and follows the web view's rules: loopback by
default, with the Host header checked; another host only with `allow_remote` and a token.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING
from urllib.parse import urlsplit

from prometheus_client import CONTENT_TYPE_LATEST

from fencekit.config import MetricsConfig, WebConfig
from fencekit.errors import FencekitError
from fencekit.observers import QueuedObserver
from fencekit.types import Frame
from fencekit.views.hub import lower_priority
from fencekit.views.metrics import SHARED, FrameFacts, PipelineMetrics
from fencekit.views.web import BoundedServer, ReadOnlyHandler

if TYPE_CHECKING:
    from fencekit.config import Config
    from fencekit.observers import RunContext
    from fencekit.results import FrameResult

log = logging.getLogger("fencekit.metrics")

MAX_CONNECTIONS = 8
"""Scrapes served at once; more are closed unanswered (a scraper needs one)."""
REQUEST_TIMEOUT_S = 10.0


class MetricsObserver(QueuedObserver):
    """Feeds PipelineMetrics from every frame's result and serves them on `settings.port`."""

    name = "metrics"

    def __init__(self, config: Config, settings: MetricsConfig | None = None):
        super().__init__()
        self.settings = settings or config.telemetry.metrics or MetricsConfig()
        self.cameras = list(config.perception())
        self.metrics = PipelineMetrics(config.telemetry.cell, self.cameras)
        self.server: MetricsServer | None = None
        self.live = False
        self._watchdog_cause: str | None = None
        self._trips = 0
        self.loop_counts: Callable[[], tuple[int, int]] | None = None
        """The loop's own totals (frames dropped by the captures, watchdog trips), when the
        run context offers them: then trips are read, also at every scrape, not derived."""

    @property
    def url(self) -> str | None:
        return self.server.url if self.server is not None else None

    def begin(self, run: RunContext) -> None:
        self.live = bool(run.source.live)
        counts = getattr(run, "counts", None)
        self.loop_counts = counts if callable(counts) else None
        self.server = MetricsServer(self.settings, self.metrics, self.refresh)

    def handle(self, result: FrameResult) -> None:
        self.metrics.record(self.facts(result))
        self.refresh()

    def refresh(self) -> None:
        """The running totals into the counters: on the observer's thread after each frame,
        and on the server's before each scrape (so a trip shows while the loop is stalled)."""
        trips = self._trips if self.loop_counts is None else self.loop_counts()[1]
        self.metrics.count_trips(trips)
        self.metrics.count_dropped(SHARED, "metrics", self.dropped)

    def finish(self) -> None:
        if self.server is not None:
            self.server.close()

    def facts(self, result: FrameResult) -> FrameFacts:
        """The result split by camera. Unless the run context gives the loop's own totals,
        the watchdog's trips are counted from the frames that carry a new trip's cause (a
        trip latches STOP with its cause until a fresh frame clears it). A live camera's
        dropped frames are the gaps in its frame numbers (the loop's total is every
        camera's together)."""
        frames: dict[str, Frame] = result.cameras or {self.cameras[0]: result.frame}
        several = len(self.cameras) > 1
        if several:
            seen = Counter(result.camera_of)
            people = {camera: seen.get(camera, 0) for camera in frames}
        else:
            people = {self.cameras[0]: len(result.detections)}
        work_s = sum(ms for stage, ms in result.timings_ms.items() if stage != "source") / 1e3
        ages: dict[str, float] = {}
        indices: dict[str, int] = {}
        for camera, frame in frames.items():
            if frame.index < 0:
                continue  # no frame of this camera in the set
            if self.live:
                ages[camera] = max(result.now - frame.t_capture, 0.0) + work_s
                indices[camera] = frame.index
            else:
                ages[camera] = work_s
        troubled = {
            self.metrics.fault_of(cause)[0]
            for cause in result.faults
            if self.metrics.fault_of(cause)[1] == "source"
        }
        good = [c for c in frames if frames[c].index >= 0 and c not in troubled]
        watchdog = next((f for f in result.faults if f.startswith("watchdog:")), None)
        if watchdog is not None and watchdog != self._watchdog_cause:
            self._trips += 1
        self._watchdog_cause = watchdog
        return FrameFacts(
            result.decision.mode,
            result.faults,
            result.timings_ms,
            result.command,
            people,
            ages,
            good,
            indices,
        )


class MetricsServer:
    """GET /metrics from a ThreadingHTTPServer on a thread of its own (lower priority)."""

    def __init__(
        self,
        settings: MetricsConfig,
        metrics: PipelineMetrics,
        before_scrape: Callable[[], None] | None = None,
    ):
        self.settings = settings
        self.metrics = metrics
        self.before_scrape = before_scrape
        self.token = settings.token.get_secret_value().encode() if settings.token else None
        self.check_host = WebConfig.is_loopback(settings.host)
        try:
            self.httpd = _Server(settings.host, settings.port, self)
        except OSError as exc:
            raise FencekitError(
                f"telemetry.metrics: cannot listen on {settings.host}:{settings.port}: "
                f"{exc.strerror or exc}"
            ) from None
        self.port = int(self.httpd.server_address[1])
        self._thread = threading.Thread(target=self._serve, name="fencekit-metrics-http")
        self._thread.daemon = True
        self._thread.start()
        log.info("metrics on %smetrics", self.url)

    @property
    def url(self) -> str:
        host = self.settings.host
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}/"

    def _serve(self) -> None:
        lower_priority()  # and so every request thread started from here
        self.httpd.serve_forever(poll_interval=0.2)

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self._thread.join(2.0)


class _Server(BoundedServer):
    def __init__(self, host: str, port: int, owner: MetricsServer):
        self.owner = owner
        super().__init__(host, port, _Handler, MAX_CONNECTIONS)


class _Handler(ReadOnlyHandler):
    server: _Server
    timeout = REQUEST_TIMEOUT_S
    log_name = "metrics"

    def access(self) -> tuple[bytes | None, bool]:
        return self.server.owner.token, self.server.owner.check_host

    def do_GET(self) -> None:
        url = urlsplit(self.path)
        if not self._admitted(url.query):
            return
        if url.path == "/metrics":
            owner = self.server.owner
            if owner.before_scrape is not None:
                try:
                    owner.before_scrape()
                except Exception as exc:  # the scrape still gets what the counters hold
                    log.warning("metrics: the loop's totals unreadable: %s", exc)
            self._reply(200, owner.metrics.text(), CONTENT_TYPE_LATEST)
        elif url.path == "/":
            self._reply(200, b"fencekit: Prometheus metrics at /metrics\n", "text/plain")
        else:
            self._reply(404, b"not found\n", "text/plain")
