"""One camera's perception: its frames become person boxes and zone hits.

detect -> (track) -> zone run as one job on the camera's own worker thread: one thread
hand-off per frame instead of one per stage, and several cameras work side by side. With
one camera the job ends with the policy's decision too (`decide`): the policy then lives
on the camera's worker, and a frame costs one hand-off in all.
Each answer is checked against its contract (fencekit.contracts) inside the job; a
failure, or a job that does not answer by the frame's deadline, is a fault naming the
camera (when there are several), the stage and the plugin.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TypeVar

from fencekit.capture import CaptureThread
from fencekit.contracts import (
    ContractViolation,
    LayoutZone,
    check_detections,
    check_hits_cover_layout,
    check_layout,
    check_tracks,
    check_zone_hits,
    show,
    what,
)
from fencekit.errors import StageFault
from fencekit.frame_checks import CaptureOrder
from fencekit.types import Decision, Detection, Detector, Frame, Source, Tracker, ZoneHit, Zoner
from fencekit.worker import StageHung, StageWorker

T = TypeVar("T")
MAX_LAYOUTS = 8
"""Frame sizes whose zone layout a camera keeps (a folder of images may have many sizes)."""
TIMING_KEYS = {"detector": "detect", "tracker": "track", "zoner": "zone", "policy": "policy"}
"""Stage -> its key in a frame's `timings_ms` (prefixed `NAME.` for each of several cameras)."""


@dataclass
class Camera:
    """The plugins that watch the cell through one camera."""

    name: str
    source: Source
    detector: Detector
    zoner: Zoner
    tracker: Tracker | None = None


@dataclass
class Sighting:
    """What one camera's chain made of a frame; `fault` is set when any stage failed."""

    detections: list[Detection] = field(default_factory=list)
    hits: list[ZoneHit] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    fault: str | None = None
    decision: Decision | None = None
    """The policy's decision on these hits, when the job was asked for it and got one."""
    policy_fault: str | None = None
    """Why the policy gave no decision (it raised or broke its contract)."""


class CameraHealth:
    """Whether a camera is delivering, as the loop has seen it: offline from a failed read
    until its source is open again; `as_dict()` adds what the source itself says
    (`status()`, e.g. the rtsp camera's losses and sensor age). Read from other threads (the
    web view's /status) while the loop may be busy reopening the camera."""

    def __init__(self, source: Source, clock: Callable[[], float]):
        self.source = source
        self.clock = clock
        self.online = False
        """False until the source is open (and again from a failed read until reopened)."""
        self.since = clock()
        self.cause: str | None = "not opened yet"
        self.losses = 0
        self.reopens = 0

    def opened(self) -> None:
        if not self.online:
            self.online, self.cause, self.since = True, None, self.clock()

    def lost(self, cause: str) -> None:
        self.losses += 1
        self.online, self.cause, self.since = False, cause, self.clock()

    def reopened(self) -> None:
        self.reopens += 1
        self.opened()

    def as_dict(self) -> dict[str, object]:
        shown: dict[str, object] = {
            "online": self.online,
            "since": round(self.since, 6),
            "cause": self.cause,
            "losses": self.losses,
            "reopens": self.reopens,
        }
        status = getattr(self.source, "status", None)
        if callable(status):
            try:
                said = status()
                shown["source"] = said if isinstance(said, dict) else show(said)
            except Exception as exc:  # the view must not fail for a source's report
                shown["source"] = f"status() raised {what(exc)}"
        return shown


class CameraLane:
    """A camera in the loop: its worker, its capture thread, the last live capture time,
    whether it is delivering."""

    def __init__(
        self,
        camera: Camera,
        labels: dict[str, str],
        several: bool,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.camera = camera
        self.several = several
        """One of several cameras: faults, zones and timings then carry the camera's name."""
        self.labels = {stage: self.named(label) for stage, label in labels.items()}
        self.worker = StageWorker(f"camera-{camera.name}" if several else "perception", clock)
        self.stage = "detector"
        """The stage the chain is in (or was in, when it hung)."""
        self.capture: CaptureThread | None = None
        self.capture_order = CaptureOrder()
        """A live camera's capture times, which must only go forward."""
        self.health = CameraHealth(camera.source, clock)
        self.frames = 0
        self.faults = 0
        self.people = 0
        """Frames of this camera with at least one seen person."""
        self._layouts: dict[tuple[int, int], list[LayoutZone] | ContractViolation] = {}

    def named(self, text: str) -> str:
        return f"camera {self.camera.name}: {text}" if self.several else text

    def key(self, stage_key: str) -> str:
        return f"{self.camera.name}.{stage_key}" if self.several else stage_key

    def start(
        self,
        frame: Frame,
        latency_s: float,
        decide: Callable[[list[ZoneHit]], Decision] | None = None,
    ) -> int | Sighting:
        """Hand the frame to the worker; a ticket, or the fault if the worker is stuck.

        `decide` (the policy on the hits) runs at the end of the job when no stage failed,
        unless the loop has stopped waiting for the job: a late answer must not feed the
        policy.
        """
        try:
            return self.worker.start(lambda: self._chain(frame, latency_s, decide))
        except StageHung as exc:
            return Sighting(fault=f"{self.labels[self.stage]} {exc}")

    def finish(
        self, ticket: int | Sighting, deadline: float | None, keep_waiting: Callable[[], None]
    ) -> Sighting:
        """The chain's answer; a hang past `deadline` is a fault naming the stage it was in.

        What `keep_waiting` raises (a stop request) goes through.
        """
        if isinstance(ticket, Sighting):
            return self._count(ticket)
        t0 = time.perf_counter()
        try:
            seen = self.worker.wait(ticket, deadline, keep_waiting)
        except StageHung as exc:
            stage = self.stage
            waited = {self.key(TIMING_KEYS[stage]): (time.perf_counter() - t0) * 1e3}
            return self._count(Sighting(timings=waited, fault=f"{self.labels[stage]} {exc}"))
        except StageFault as exc:  # a BaseException the plugin raised, handed over
            return self._count(Sighting(fault=f"{self.labels[self.stage]} raised {what(exc)}"))
        assert isinstance(seen, Sighting)
        return self._count(seen)

    def policy_job(self, decide: Callable[[], Decision]) -> Callable[[], Decision]:
        """A policy call on this camera's worker outside a frame's job (on a fault), so that
        a hang in it is named as the policy's."""

        def job() -> Decision:
            self.stage = "policy"
            return decide()

        return job

    def _count(self, seen: Sighting) -> Sighting:
        self.frames += 1
        self.faults += seen.fault is not None
        self.people += any(d.origin == "seen" for d in seen.detections)
        return seen

    def _chain(
        self,
        frame: Frame,
        latency_s: float,
        decide: Callable[[list[ZoneHit]], Decision] | None,
    ) -> Sighting:
        """detect -> track -> zone (-> policy), on the worker; every answer checked, every
        stage timed."""
        cam, seen = self.camera, Sighting()
        w, h = frame.width, frame.height
        try:
            found = self._timed(
                "detector", seen, lambda: check_detections(_detect(cam.detector, frame), w, h)
            )
            seen.detections = found
            if (tracker := cam.tracker) is not None:
                given = found
                found = self._timed(
                    "tracker",
                    seen,
                    lambda: check_tracks(tracker.track(given, frame, latency_s), given),
                )
                seen.detections = found
            boxes = found
            hits = self._timed("zoner", seen, lambda: self._zone(boxes, w, h))
            seen.hits = (
                [replace(h, zone=self._named_zone(h.zone)) for h in hits] if self.several else hits
            )
        except ContractViolation as exc:
            seen.fault = f"{self.labels[self.stage]} returned {exc}"
        except Exception as exc:
            seen.fault = f"{self.labels[self.stage]} raised {what(exc)}"
        if decide is not None and seen.fault is None and self.worker.still_wanted():
            self._decide(decide, seen)
        return seen

    def _decide(self, decide: Callable[[list[ZoneHit]], Decision], seen: Sighting) -> None:
        """The policy's decision on the hits, or why there is none (never a perception
        fault: the camera saw the frame)."""
        try:
            seen.decision = self._timed("policy", seen, lambda: decide(seen.hits))
        except ContractViolation as exc:
            seen.policy_fault = f"{self.labels['policy']} returned {exc}"
        except Exception as exc:
            seen.policy_fault = f"{self.labels['policy']} raised {what(exc)}"

    def _zone(self, boxes: list[Detection], w: int, h: int) -> list[ZoneHit]:
        """The zoner's hits, checked against its contract and against its own layout (the
        core's floor: a person inside a zone is in that zone's hits)."""
        hits = check_zone_hits(self.camera.zoner.zones(boxes, w, h), boxes)
        check_hits_cover_layout(hits, boxes, self._layout(w, h), w, h)
        return hits

    def _layout(self, w: int, h: int) -> list[LayoutZone]:
        """The zoner's layout for this frame size, asked once per size (it is the same on
        every call); a zoner without one is not checked against it."""
        if (w, h) not in self._layouts:
            if len(self._layouts) >= MAX_LAYOUTS:
                self._layouts.clear()
            layout = getattr(self.camera.zoner, "layout", None)
            try:
                self._layouts[w, h] = check_layout(layout(w, h)) if callable(layout) else []
            except ContractViolation as exc:
                self._layouts[w, h] = ContractViolation(f"layout() {exc}")
            except Exception as exc:
                self._layouts[w, h] = ContractViolation(f"layout() raised {what(exc)}")
        known = self._layouts[w, h]
        if isinstance(known, ContractViolation):
            raise known
        return known

    def _named_zone(self, zone: str) -> str:
        return f"{self.camera.name}:{zone}"

    def _timed(self, stage: str, seen: Sighting, fn: Callable[[], T]) -> T:
        self.stage = stage
        t0 = time.perf_counter()
        try:
            return fn()
        finally:
            seen.timings[self.key(TIMING_KEYS[stage])] = (time.perf_counter() - t0) * 1e3


def _detect(detector: Detector, frame: Frame) -> list[Detection]:
    """The detector's answer; a failure of its prepare step is raised as its own."""
    if isinstance(frame.prepared, BaseException):
        raise frame.prepared
    return detector.detect(frame)
