"""A Kalman tracker: stable IDs, held boxes for people the detector lost, swept predictions.

Why: the zoner judges one frame at a time, so a person the detector misses for a frame is
"nobody", and a fast person is judged where they were ~latency ago, not where they will be
when the arm has stopped. This tracker gives the zoner two kinds of extra boxes: the last
seen box of a lost person (for `max_age_s`), and the box swept from where a person is to
where their velocity takes them within the horizon (latency + the arm's stopping time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import Field, field_validator

from fencekit.contracts import show
from fencekit.plugin import Detection, Frame, PluginSettings, Register, Tracker, hookimpl

if TYPE_CHECKING:
    from filterpy.kalman import KalmanFilter

MIN_SIDE_PX = 1.0
"""Boxes thinner than this are widened to it (about their centre) for IoU only, so a line
or a point still overlaps its own track."""
CHUNK = 1 << 18
"""Track x detection pairs whose IoU one numpy pass works out (bounds a crowd's memory)."""
MAX_SWEEP_PX = 1e9
"""A prediction moves an edge at most this far (any frame is far smaller): the swept box
stays finite, and reaches past every zone, however long the horizon or the time unseen."""
MAX_STD = 1e100
"""Standard deviations (prior velocity, process noise) are capped here, so that squaring
a huge setting cannot overflow; beyond it every value means 'unknown'."""


class KalmanSettings(PluginSettings):
    iou_min: float = Field(
        0.1,
        strict=True,
        gt=0,
        le=1,
        description="a detection continues a track only if its IoU with the track's "
        "predicted box is at least this",
    )
    max_age_s: float = Field(
        1.0,
        strict=True,
        gt=0,
        allow_inf_nan=False,
        description="a lost track's last box is held (origin held) this long after it was "
        "last seen, then the track is deleted",
    )
    predict: bool = Field(
        True,
        strict=True,
        description="add the swept predicted box of each track (false: IDs and holds only)",
    )
    horizon_s: float | Literal["auto"] = Field(
        "auto",
        description="how far ahead to predict, s; auto = the pipeline's measured "
        "capture-to-command latency (a replay's: its processing time) + stopping_time_s",
    )
    stopping_time_s: float = Field(
        0.3,
        strict=True,
        ge=0,
        allow_inf_nan=False,
        description="the arm's stopping time, s (added to the latency when horizon_s is auto)",
    )
    max_speed_px_s: float = Field(
        5000.0,
        strict=True,
        gt=0,
        allow_inf_nan=False,
        description="a prediction never moves a box faster than this, px/s (a glitch cannot "
        "throw a box to infinity)",
    )
    min_observations: int = Field(
        2, strict=True, ge=2, le=1000, description="detections a track needs before it is predicted"
    )
    max_tracks: int = Field(
        256,
        strict=True,
        ge=1,
        le=100_000,
        description="tracks kept at most; past it the oldest held track is dropped first",
    )
    accel_noise_px_s2: float = Field(
        1000.0,
        strict=True,
        gt=0,
        allow_inf_nan=False,
        description="process noise: how much a centre's velocity may change in one second, "
        "px/s per s (std)",
    )
    size_noise_px_s2: float = Field(
        500.0,
        strict=True,
        gt=0,
        allow_inf_nan=False,
        description="process noise: how much the growth rate of a box's width or height may "
        "change in one second, px/s per s (std)",
    )
    measurement_noise_px: float = Field(
        5.0,
        strict=True,
        gt=0,
        allow_inf_nan=False,
        description="measurement noise: std of a detected box's centre, width and height, px",
    )

    @field_validator("horizon_s", mode="before")
    @classmethod
    def _horizon(cls, value: object) -> object:
        """One clear error, not one per member of the union."""
        if value == "auto":
            return value
        if isinstance(value, int | float) and not isinstance(value, bool):
            try:
                seconds = float(value)
            except OverflowError:  # a 400-digit YAML integer
                seconds = math.inf
            if math.isfinite(seconds) and seconds >= 0:
                return seconds
        raise ValueError(
            f"must be 'auto' or a finite number of seconds >= 0, got {show(value, 40)}"
        )

    def horizon(self, latency_s: float) -> float:
        """The prediction horizon, s, for the pipeline's measured latency."""
        if self.horizon_s == "auto":
            return latency_s + self.stopping_time_s
        return float(self.horizon_s)


@dataclass
class _Track:
    """One person: the filter (state cx, cy, w, h and their rates) and the last box seen."""

    track_id: int
    kf: KalmanFilter
    last: Detection
    last_seen: float
    t_filter: float
    observations: int = 1


class KalmanTracker:
    """IoU association (Hungarian) and a constant-velocity Kalman filter per person.

    Every detection comes back once, in order, unchanged but for its `track_id`; then a
    held box (the last seen box, unmoved) for each track missed this frame and last seen at
    most `max_age_s` ago; then, with `predict`, for each track with `min_observations`, the
    hull of its box now and that box moved by its edges' velocities over the horizon (for a
    held track, over its time unseen plus the horizon), each capped at `max_speed_px_s`.
    Time is `frame.t_capture`; a non-finite or backwards time raises (the pipeline STOPs).
    Memory is bounded: at most `max_tracks` tracks; a new person past that evicts the
    oldest held track; if every track was seen this frame the extra detections pass through
    untracked (track_id None, no hold, no prediction) rather than raising.
    """

    def __init__(self, settings: KalmanSettings):
        from filterpy.kalman import KalmanFilter  # ~0.8 s of scipy: not at fencekit start-up
        from scipy.optimize import linear_sum_assignment

        self.settings = settings
        self._filter_class = KalmanFilter
        self._assign = linear_sum_assignment
        self.tracks: dict[int, _Track] = {}
        self._next_id = 1
        self._t: float | None = None
        self._motion_cache: tuple[float, np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------------- the stage
    def track(self, detections: list[Detection], frame: Frame, latency_s: float) -> list[Detection]:
        s = self.settings
        now = float(frame.t_capture)
        if not math.isfinite(now):
            raise ValueError(f"kalman tracker: frame {frame.index} time is {now!r}, not finite")
        if self._t is not None and now < self._t:
            raise ValueError(
                f"kalman tracker: time went backwards, frame {frame.index} at {now!r} s "
                f"after {self._t!r} s"
            )
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise ValueError(f"kalman tracker: latency_s must be finite and >= 0, got {latency_s}")
        horizon = s.horizon(latency_s)
        self._t = now
        self._expire(now)
        for tr in self.tracks.values():
            self._predict_to(tr, now)
        matches = self._associate(detections)
        ids: list[int | None] = [None] * len(detections)
        seen_now: set[int] = set()
        for det_index, track_id in matches.items():
            tr = self.tracks[track_id]
            self._update(tr, detections[det_index], now)
            ids[det_index] = track_id
            seen_now.add(track_id)
        for i, det in enumerate(detections):
            if ids[i] is None and (new := self._start(det, now, seen_now)) is not None:
                ids[i] = new.track_id
                seen_now.add(new.track_id)
        out = [
            d if t is None else replace(d, track_id=t) for d, t in zip(detections, ids, strict=True)
        ]
        held = [tr for tid, tr in sorted(self.tracks.items()) if tid not in seen_now]
        out.extend(replace(tr.last, track_id=tr.track_id, origin="held") for tr in held)
        if s.predict:
            for _, tr in sorted(self.tracks.items()):
                box = self._swept(tr, now, horizon)
                if box is not None:
                    out.append(box)
        return out

    # -------------------------------------------------------------------------- the parts
    def _expire(self, now: float) -> None:
        """Delete tracks last seen more than max_age_s ago (held up to and at the limit)."""
        limit = self.settings.max_age_s
        for tid in [tid for tid, tr in self.tracks.items() if now - tr.last_seen > limit]:
            del self.tracks[tid]

    def _associate(self, detections: list[Detection]) -> dict[int, int]:
        """{detection index: track id}: the assignment maximising total IoU, gated by iou_min.

        Up to CHUNK pairs: one dense problem. A crowd beyond that keeps only overlapping
        pairs (IoU worked out CHUNK pairs at a time) and solves each group of tracks and
        detections linked by overlaps on its own: the same optimum, in memory that grows
        with the overlaps, not with max_tracks x the crowd (256 x 10,000 took 145 MB).
        """
        if not detections or not self.tracks:
            return {}
        ids = list(self.tracks)
        predicted = np.array([_box_of(self.tracks[t].kf.x) for t in ids])
        measured = np.array([(d.x1, d.y1, d.x2, d.y2) for d in detections])
        codes: dict[int, int] = {}  # class ids as small ints (a class_id may be 2**63)
        track_class = np.array(
            [codes.setdefault(self.tracks[t].last.class_id, len(codes)) for t in ids]
        )
        det_class = np.array([codes.setdefault(d.class_id, len(codes)) for d in detections])
        gate = self.settings.iou_min
        if len(ids) * len(measured) <= CHUNK:  # the usual scene: one dense problem
            iou = _iou(predicted, measured)
            same = track_class[:, None] == det_class[None, :]
            iou = np.where(same & np.isfinite(iou), iou, 0.0)
            a, b = self._assign(-iou)
            return {int(j): ids[i] for i, j in zip(a, b, strict=True) if iou[i, j] >= gate}
        rows, cols, values = [], [], []
        step = max(1, CHUNK // len(measured))
        for i in range(0, len(ids), step):
            iou = _iou(predicted[i : i + step], measured)
            same = track_class[i : i + step, None] == det_class[None, :]
            r, c = np.nonzero(same & (iou > 0))  # NaN compares False: no pair
            rows.append(r + i)
            cols.append(c)
            values.append(iou[r, c])
        r, c, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(values)
        matches: dict[int, int] = {}
        for tr, dt, iou in self._groups(r, c, v, len(ids), len(measured)):
            if len(tr) == 1 and len(dt) == 1:  # one track, one detection: nothing to solve
                if iou[0, 0] >= gate:
                    matches[int(dt[0])] = ids[int(tr[0])]
                continue
            a, b = self._assign(-iou)
            matches.update(
                (int(dt[j]), ids[int(tr[i])])
                for i, j in zip(a, b, strict=True)
                if iou[i, j] >= gate
            )
        return matches

    @staticmethod
    def _groups(
        r: np.ndarray, c: np.ndarray, v: np.ndarray, n: int, m: int
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The overlapping pairs (track r, detection c, IoU v) split into the connected
        groups of the track-detection overlap graph: (tracks, detections, dense IoU)."""
        if not len(r):
            return []
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        graph = coo_matrix((np.ones(len(r)), (r, c + n)), shape=(n + m, n + m))
        _, label = connected_components(graph, directed=False)
        group = label[r]
        order = np.argsort(group, kind="stable")
        cuts = np.flatnonzero(np.diff(group[order])) + 1
        out = []
        for edges in np.split(order, cuts):
            tracks, ti = np.unique(r[edges], return_inverse=True)
            dets, di = np.unique(c[edges], return_inverse=True)
            dense = np.zeros((len(tracks), len(dets)))
            dense[ti, di] = v[edges]
            out.append((tracks, dets, dense))
        return out

    def _start(self, det: Detection, now: float, seen_now: set[int]) -> _Track | None:
        """A new track for an unmatched detection, evicting the oldest held track if full."""
        if len(self.tracks) >= self.settings.max_tracks:
            held = [tr for tid, tr in self.tracks.items() if tid not in seen_now]
            if not held:
                return None
            oldest = min(held, key=lambda tr: (tr.last_seen, tr.track_id))
            del self.tracks[oldest.track_id]
        tr = _Track(self._next_id, self._new_filter(det), det, now, now)
        self._next_id += 1
        self.tracks[tr.track_id] = tr
        return tr

    def _new_filter(self, det: Detection) -> KalmanFilter:
        s = self.settings
        kf = self._filter_class(dim_x=8, dim_z=4)
        kf.x = np.concatenate([_measured(det), np.zeros(4)]).reshape(8, 1)
        kf.H = np.hstack([np.eye(4), np.zeros((4, 4))])
        kf.R = np.eye(4) * s.measurement_noise_px**2
        r2, v2 = s.measurement_noise_px**2, min(s.max_speed_px_s / 2, MAX_STD) ** 2
        kf.P = np.diag([r2] * 4 + [v2] * 4)  # the rates are unknown until the second box
        return kf

    def _predict_to(self, tr: _Track, now: float) -> None:
        """Advance the filter to `now` (continuous white-noise acceleration: two short
        steps give the same as one long one, so missed frames cost no accuracy)."""
        dt = now - tr.t_filter
        if dt <= 0:
            return
        kf = tr.kf
        kf.F, kf.Q = self._motion(dt)
        with np.errstate(over="ignore", invalid="ignore"):  # a huge step: reset below
            kf.predict()
        tr.t_filter = now
        if not np.all(np.isfinite(kf.x)) or not np.all(np.isfinite(kf.P)):
            tr.kf = self._new_filter(tr.last)  # never carry a broken state forward

    def _motion(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """F and Q for a step of dt (shared, read-only: every track usually steps the same)."""
        if self._motion_cache is not None and self._motion_cache[0] == dt:
            return self._motion_cache[1], self._motion_cache[2]
        s = self.settings
        f = np.eye(8)
        f[:4, 4:] = np.eye(4) * dt
        std = np.minimum([s.accel_noise_px_s2] * 2 + [s.size_noise_px_s2] * 2, MAX_STD)
        q, step = std**2, np.float64(dt)  # numpy: a step of years is inf, not OverflowError
        k = np.arange(4)
        noise = np.zeros((8, 8))
        with np.errstate(over="ignore"):  # inf: _predict_to starts the filter afresh
            noise[k, k] = q * step**3 / 3
            noise[k, k + 4] = noise[k + 4, k] = q * step**2 / 2
            noise[k + 4, k + 4] = q * step
        f.flags.writeable = noise.flags.writeable = False
        self._motion_cache = (dt, f, noise)
        return f, noise

    def _update(self, tr: _Track, det: Detection, now: float) -> None:
        with np.errstate(over="ignore", invalid="ignore"):  # a huge box: reset below
            tr.kf.update(_measured(det).reshape(4, 1))
        if not np.all(np.isfinite(tr.kf.x)) or not np.all(np.isfinite(tr.kf.P)):
            tr.kf = self._new_filter(det)
            tr.observations = 0
        tr.last, tr.last_seen = det, now
        tr.observations += 1

    def _swept(self, tr: _Track, now: float, horizon: float) -> Detection | None:
        """The hull of the last seen box and that box moved by its edges' velocities over the
        unseen time plus the horizon, each edge's speed capped at max_speed_px_s."""
        if tr.observations < self.settings.min_observations:
            return None
        ahead = min((now - tr.last_seen) + horizon, 1e300)  # finite: inf x 0 would be nan
        vx, vy, vw, vh = (float(v) for v in np.asarray(tr.kf.x, dtype=float).ravel()[4:8])
        edges = np.array([vx - vw / 2, vy - vh / 2, vx + vw / 2, vy + vh / 2])
        if not np.all(np.isfinite(edges)):
            edges = np.zeros(4)  # no velocity to trust: the box itself, never no box
        cap = self.settings.max_speed_px_s
        with np.errstate(over="ignore"):
            move = np.clip(np.clip(edges, -cap, cap) * ahead, -MAX_SWEEP_PX, MAX_SWEEP_PX)
        b = tr.last
        fx1, fy1, fx2, fy2 = (
            c + float(m) for c, m in zip((b.x1, b.y1, b.x2, b.y2), move, strict=True)
        )
        if fx1 > fx2:  # the box would shrink past nothing: a point at its centre
            fx1 = fx2 = (fx1 + fx2) / 2
        if fy1 > fy2:
            fy1 = fy2 = (fy1 + fy2) / 2
        x1, y1 = min(b.x1, fx1), min(b.y1, fy1)
        x2, y2 = max(b.x2, fx2), max(b.y2, fy2)
        if not all(math.isfinite(c) for c in (x1, y1, x2, y2)):  # a box near 1e308 moved out
            x1, y1, x2, y2 = b.x1, b.y1, b.x2, b.y2
        return replace(b, x1=x1, y1=y1, x2=x2, y2=y2, track_id=tr.track_id, origin="predicted")


def _measured(det: Detection) -> np.ndarray:
    """[cx, cy, w, h] of a box."""
    w, h = det.x2 - det.x1, det.y2 - det.y1
    return np.array([det.x1 + w / 2, det.y1 + h / 2, w, h], dtype=float)


def _box_of(x: np.ndarray) -> tuple[float, float, float, float]:
    """(x1, y1, x2, y2) of a filter state; a negative size counts as none."""
    cx, cy, w, h = (float(v) for v in np.asarray(x, dtype=float).ravel()[:4])
    w, h = max(w, 0.0), max(h, 0.0)
    return cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box in `a` (n, 4) with every box in `b` (m, 4), sides at least
    MIN_SIDE_PX so that degenerate boxes still overlap."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        a, b = _widened(a), _widened(b)
        # IoU does not change with scale: boxes near 1e308 are scaled down so that no width
        # or area overflows (a person standing still keeps their track whatever the box)
        every = np.concatenate([a.ravel(), b.ravel()])
        big = float(np.max(np.abs(every[np.isfinite(every)]), initial=1.0))
        if big > 1e100:
            a, b = a / big, b / big
        x1 = np.maximum(a[:, None, 0], b[None, :, 0])
        y1 = np.maximum(a[:, None, 1], b[None, :, 1])
        x2 = np.minimum(a[:, None, 2], b[None, :, 2])
        y2 = np.minimum(a[:, None, 3], b[None, :, 3])
        inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
        area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
        area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        return inter / (area_a[:, None] + area_b[None, :] - inter)


def _widened(boxes: np.ndarray) -> np.ndarray:
    out = boxes.astype(float).copy()
    for lo, hi in ((0, 2), (1, 3)):
        short = out[:, hi] - out[:, lo] < MIN_SIDE_PX
        mid = out[short, lo] / 2 + out[short, hi] / 2
        # far from 0 half a pixel is lost in rounding: at least one step of the float there
        half = np.maximum(MIN_SIDE_PX / 2, np.abs(np.spacing(mid)))
        out[short, lo], out[short, hi] = mid - half, mid + half
    return out


@hookimpl
def register_trackers(register: Register[Tracker]) -> None:
    register("kalman", KalmanTracker, KalmanSettings)
