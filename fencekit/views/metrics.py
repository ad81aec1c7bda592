"""Prometheus metrics of one pipeline, in a registry of its own (never the global one).

Why a registry per pipeline: two pipelines in one process (tests, an experiment) must not
add up into one set of numbers, and nothing else in the process leaks into /metrics.
Why a `cell` label on every metric and a `camera` label on every per-camera one: a plant's
Prometheus scrapes dozens of cells, and its queries group by cell (`max by (cell)`) and by
camera without relabelling rules of their own.

One class serves both ways in: the web view feeds it the digest of every frame (on the
view thread) and the metrics port's observer feeds it every FrameResult (on its own
thread). Neither ever runs on the control thread.
"""

from __future__ import annotations

import re
import socket
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

from fencekit.types import Command, Mode

if TYPE_CHECKING:
    from fencekit.views.hub import Digest

LATENCY_BUCKETS_S = (
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25,
    0.5, 1.0, 2.5,
)  # fmt: skip
MAX_FAULT_LABELS = 16
"""Distinct fault `stage` labels kept; further ones count as `other` (bounded series)."""
MAX_CAMERAS = 32
"""Distinct `camera` labels kept; further ones count as `other` (bounded series)."""
ONLINE_WINDOW_S = 2.0
"""A camera is online while a good frame of it reached a decision within this long."""
SHARED = ""
"""The `camera` label of what belongs to no one camera (the policy, the robot, a frame set)."""
PER_CAMERA_STAGES = frozenset({"source", "detect", "track", "zone"})
"""Timing keys that are one camera's own when the pipeline has a single camera (with several,
each camera's are prefixed `NAME.` and `source` is the read of the whole frame set)."""
_CAMERA_FAULT = re.compile(r"camera (?P<camera>[^:\s]+): (?P<rest>.*)", re.DOTALL)
_CAMERA_FAULT_STAGES = frozenset({"source", "detector", "tracker", "zoner"})


def default_cell() -> str:
    """The cell's name when `telemetry.cell` is left out: this machine's host name (one cell
    per machine), so two machines are told apart without a line of config."""
    return socket.gethostname() or "cell"


@dataclass(frozen=True, slots=True)
class FrameFacts:
    """What the metrics take of one frame, already split by camera."""

    mode: Mode
    faults: Sequence[str]
    timings_ms: Mapping[str, float]
    command: Command | None
    people: Mapping[str, int]
    """People seen, by camera."""
    ages_s: Mapping[str, float]
    """How old each camera's frame was when the frame set was decided."""
    good: Sequence[str] = ()
    """Cameras whose frame arrived and passed the checks (for `fencekit_camera_online`)."""
    indices: Mapping[str, int] = field(default_factory=dict)
    """Each live camera's frame index: a gap is frames its capture dropped."""


class PipelineMetrics:
    """Every fencekit metric of one pipeline, labelled with its cell (and camera)."""

    def __init__(
        self,
        cell: str | None = None,
        cameras: Sequence[str] = ("main",),
        online_window_s: float = ONLINE_WINDOW_S,
    ) -> None:
        self.cell = cell or default_cell()
        self.cameras = tuple(cameras) or ("main",)
        r = self.registry = CollectorRegistry()
        c = self.cell
        self._frames = Counter(
            "fencekit_frames", "Frames through the pipeline.", ["cell"], registry=r
        )
        self.frames = self._frames.labels(c)
        self.stage_latency = Histogram(
            "fencekit_stage_latency_seconds",
            "Time each stage took per frame (source, detect, zone, policy, control, ...); "
            'camera "" for the stages the cameras share.',
            ["cell", "camera", "stage"],
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self._frame_latency = Histogram(
            "fencekit_frame_latency_seconds",
            "Time a frame took through the pipeline after its read (every stage but source).",
            ["cell"],
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.frame_latency = self._frame_latency.labels(c)
        self._mode = Gauge(
            "fencekit_mode",
            "Current mode: 0 normal, 1 slow, 2 stop (stop until the first frame is decided).",
            ["cell"],
            registry=r,
        )
        self.mode = self._mode.labels(c)
        self.mode.set(int(Mode.STOP))
        self.detections = Counter(
            "fencekit_detections", "People detected, by camera.", ["cell", "camera"], registry=r
        )
        self.people = Gauge(
            "fencekit_people_in_view",
            "People in the camera's newest frame.",
            ["cell", "camera"],
            registry=r,
        )
        self.faults = Counter(
            "fencekit_faults",
            'Fault causes by the stage they arose in; camera "" for shared stages.',
            ["cell", "camera", "stage"],
            registry=r,
        )
        self.commands = Counter(
            "fencekit_commands",
            "Commands sent to the robot by mode.",
            ["cell", "mode"],
            registry=r,
        )
        self.dropped = Counter(
            "fencekit_dropped_frames",
            "Frames dropped: by a camera's live capture (the loop was busy), by the web view "
            "(not drawn) or by the metrics port (it fell behind).",
            ["cell", "camera", "where"],
            registry=r,
        )
        self._trips = Counter("fencekit_watchdog_trips", "Watchdog trips.", ["cell"], registry=r)
        self.trips = self._trips.labels(c)
        self._duration = Gauge(
            "fencekit_move_duration_seconds",
            "d* of the last move (NaN after STOP).",
            ["cell"],
            registry=r,
        )
        self.duration = self._duration.labels(c)
        self.frame_age = Gauge(
            "fencekit_frame_age_seconds",
            "Age of the camera's newest frame when decided (a replay's: the time the "
            "pipeline took).",
            ["cell", "camera"],
            registry=r,
        )
        self._last_frame = Gauge(
            "fencekit_last_frame_timestamp_seconds",
            "Unix time the newest frame was decided: time() minus it shows a loop that stalled.",
            ["cell"],
            registry=r,
        )
        self.last_frame = self._last_frame.labels(c)
        self._clients = Gauge("fencekit_web_clients", "Open web streams.", ["cell"], registry=r)
        self.clients = self._clients.labels(c)
        self.online = CameraOnline(c, self.cameras, online_window_s)
        r.register(self.online)
        for camera in self.cameras:
            self.dropped.labels(c, camera, "capture")
            self.detections.labels(c, camera)
            self.people.labels(c, camera)
        self._fault_labels: set[str] = set()
        self._camera_labels: set[str] = set(self.cameras)
        self._seen: dict[tuple[str, str], int] = {}
        self._trips_seen = 0
        self._totals = threading.Lock()
        """Running totals may be turned into increments from two threads (a scrape's and
        the feeding one's): each increment is counted once."""
        self._indices: dict[str, int] = {}

    # --- ways in -----------------------------------------------------------------------
    def record(self, f: FrameFacts) -> None:
        """Account one frame (on the thread that feeds the metrics)."""
        c = self.cell
        self.frames.inc()
        work_ms = 0.0
        for key, ms in f.timings_ms.items():
            camera, stage = self._stage_of(key)
            self.stage_latency.labels(c, camera, stage).observe(ms / 1e3)
            if stage != "source":
                work_ms += ms
        self.frame_latency.observe(work_ms / 1e3)
        self.mode.set(int(f.mode))
        for camera, n in f.people.items():
            label = self._camera(camera)
            self.detections.labels(c, label).inc(n)
            self.people.labels(c, label).set(n)
        for cause in f.faults:
            camera, stage = self.fault_of(cause)
            self.faults.labels(c, camera, stage).inc()
        if f.command is not None:
            self.commands.labels(c, str(f.command.mode)).inc()
            duration = f.command.duration
            self.duration.set(float("nan") if duration is None else duration)
        for camera, age in f.ages_s.items():
            self.frame_age.labels(c, self._camera(camera)).set(age)
        for camera, index in f.indices.items():
            self._count_gap(camera, index)
        self.online.saw(f.good)
        self.last_frame.set(time.time())

    def observe(self, d: Digest) -> None:
        """The web view's digest of a frame (it does not split people or age by camera:
        with several cameras they go to camera "")."""
        one = self.cameras[0] if len(self.cameras) == 1 else SHARED
        problems = any(self.fault_of(cause)[1] == "source" for cause in d.faults)
        self.record(
            FrameFacts(
                d.mode,
                d.faults,
                d.timings_ms,
                d.command,
                {one: d.people},
                {one: d.age_s},
                () if problems else self.cameras,
            )
        )

    def count(self, capture_dropped: int, view_dropped: int, trips: int, clients: int = 0) -> None:
        """Totals kept elsewhere (the loop's, the view's), turned into counter increments.
        The loop's capture drops are the cameras' together: with several cameras, camera ""."""
        capture = self.cameras[0] if len(self.cameras) == 1 else SHARED
        self.count_dropped(capture, "capture", capture_dropped)
        self.count_dropped(SHARED, "view", view_dropped)
        self.count_trips(trips)
        self.clients.set(clients)

    def count_dropped(self, camera: str, where: str, total: int) -> None:
        """A running total of dropped frames, as the increments since the last call."""
        key = (camera, where)
        with self._totals:
            seen = self._seen.get(key, 0)
            if total > seen:
                self.dropped.labels(self.cell, camera, where).inc(total - seen)
                self._seen[key] = total

    def count_trips(self, total: int) -> None:
        """The watchdog's running total of trips, as the increments since the last call."""
        with self._totals:
            if total > self._trips_seen:
                self.trips.inc(total - self._trips_seen)
                self._trips_seen = total

    def text(self) -> bytes:
        return generate_latest(self.registry)

    # --- labels --------------------------------------------------------------------------
    def _count_gap(self, camera: str, index: int) -> None:
        """A live camera numbers every frame it reads; the ones the loop never saw were
        dropped by its capture (a reopened source starts again from 0: no gap)."""
        last = self._indices.get(camera)
        self._indices[camera] = index
        if last is not None and index > last + 1:
            self.dropped.labels(self.cell, self._camera(camera), "capture").inc(index - last - 1)

    def _stage_of(self, key: str) -> tuple[str, str]:
        camera, dot, stage = key.rpartition(".")
        if dot:
            return self._camera(camera), stage
        if stage in PER_CAMERA_STAGES and len(self.cameras) == 1:
            return self.cameras[0], stage
        return SHARED, stage

    def fault_of(self, cause: str) -> tuple[str, str]:
        """The (camera, stage) labels of a fault cause: `camera NAME: detector ...` is
        NAME's; a single camera's source, detector, tracker or zoner fault is its own."""
        camera = SHARED
        if (named := _CAMERA_FAULT.match(cause)) is not None:
            camera, cause = self._camera(named["camera"]), named["rest"]
        word = (cause.split(maxsplit=1) or ["other"])[0].strip(":'\"").lower() or "other"
        if word not in self._fault_labels and len(self._fault_labels) >= MAX_FAULT_LABELS:
            word = "other"
        self._fault_labels.add(word)
        if camera == SHARED and word in _CAMERA_FAULT_STAGES and len(self.cameras) == 1:
            camera = self.cameras[0]
        return camera, word

    def _camera(self, name: str) -> str:
        if name in self._camera_labels or name == SHARED:
            return name
        if len(self._camera_labels) >= MAX_CAMERAS:
            return "other"
        self._camera_labels.add(name)
        return name


class CameraOnline(Collector):
    """`fencekit_camera_online`, judged when scraped: 1 while a good frame of the camera
    reached a decision within the window. Judged at scrape time because a camera that
    went away (a loop busy reopening it, a loop that hung) sends no frame to say so."""

    def __init__(self, cell: str, cameras: Sequence[str], window_s: float):
        self.cell = cell
        self.cameras = tuple(cameras)
        self.window_s = window_s
        self._last_good: dict[str, float] = {}
        self._lock = threading.Lock()

    def saw(self, good: Sequence[str]) -> None:
        now = time.monotonic()
        with self._lock:
            for camera in good:
                self._last_good[camera] = now

    def collect(self) -> Iterator[GaugeMetricFamily]:
        family = GaugeMetricFamily(
            "fencekit_camera_online",
            "1 while a good frame of the camera reached a decision in the last "
            f"{self.window_s:g} s.",
            labels=["cell", "camera"],
        )
        now = time.monotonic()
        with self._lock:
            last = dict(self._last_good)
        for camera in self.cameras:
            fresh = now - last.get(camera, -float("inf")) <= self.window_s
            family.add_metric([self.cell, camera], 1.0 if fresh else 0.0)
        yield family
