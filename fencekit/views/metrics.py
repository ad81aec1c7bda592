"""Prometheus metrics of one pipeline, in a registry of its own (never the global one).

Why a registry per pipeline: two pipelines in one process (tests, an experiment) must not
add up into one set of numbers, and nothing else in the process leaks into /metrics.
Updated on the view thread from every frame's digest, never on the control thread.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

if TYPE_CHECKING:
    from fencekit.views.hub import Digest

LATENCY_BUCKETS_S = (
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25,
    0.5, 1.0, 2.5,
)  # fmt: skip
MAX_FAULT_LABELS = 16
"""Distinct fault `stage` labels kept; further ones count as `other` (bounded series)."""


class PipelineMetrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.frames = Counter("fencekit_frames", "Frames through the pipeline.", registry=r)
        self.stage_latency = Histogram(
            "fencekit_stage_latency_seconds",
            "Time each stage took per frame (source, detector, zoner, policy, control, ...).",
            ["stage"],
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.mode = Gauge("fencekit_mode", "Current mode: 0 normal, 1 slow, 2 stop.", registry=r)
        self.detections = Counter("fencekit_detections", "People detected.", registry=r)
        self.people = Gauge("fencekit_people_in_view", "People in the newest frame.", registry=r)
        self.faults = Counter(
            "fencekit_faults", "Fault causes by where they arose.", ["stage"], registry=r
        )
        self.commands = Counter(
            "fencekit_commands", "Commands sent to the robot by mode.", ["mode"], registry=r
        )
        self.dropped = Counter(
            "fencekit_dropped_frames",
            "Frames dropped: by the live capture (the loop was busy) or by the view (not drawn).",
            ["where"],
            registry=r,
        )
        self.trips = Counter("fencekit_watchdog_trips", "Watchdog trips.", registry=r)
        self.duration = Gauge(
            "fencekit_move_duration_seconds", "d* of the last move (NaN after STOP).", registry=r
        )
        self.frame_age = Gauge(
            "fencekit_frame_age_seconds", "Age of the newest frame when decided.", registry=r
        )
        self.clients = Gauge("fencekit_web_clients", "Open web streams.", registry=r)
        self._fault_labels: set[str] = set()
        self._seen = {"capture": 0, "view": 0, "trips": 0}

    def observe(self, d: Digest) -> None:
        self.frames.inc()
        for stage, ms in d.timings_ms.items():
            self.stage_latency.labels(stage).observe(ms / 1e3)
        self.mode.set(int(d.mode))
        self.detections.inc(d.people)
        self.people.set(d.people)
        for cause in d.faults:
            self.faults.labels(self._fault_label(cause)).inc()
        if d.command is not None:
            self.commands.labels(str(d.command.mode)).inc()
            duration = d.command.duration
            self.duration.set(float("nan") if duration is None else duration)
        self.frame_age.set(d.age_s)

    def count(self, capture_dropped: int, view_dropped: int, trips: int, clients: int) -> None:
        """Totals kept elsewhere, turned into counter increments."""
        for key, total, counter in (
            ("capture", capture_dropped, self.dropped.labels("capture")),
            ("view", view_dropped, self.dropped.labels("view")),
            ("trips", trips, self.trips),
        ):
            if total > self._seen[key]:
                counter.inc(total - self._seen[key])
                self._seen[key] = total
        self.clients.set(clients)

    def text(self) -> bytes:
        return generate_latest(self.registry)

    def _fault_label(self, cause: str) -> str:
        word = (cause.split(maxsplit=1) or ["other"])[0].strip(":'\"").lower() or "other"
        if word not in self._fault_labels and len(self._fault_labels) >= MAX_FAULT_LABELS:
            return "other"
        self._fault_labels.add(word)
        return word
