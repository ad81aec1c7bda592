"""The experiment's metrics, each defined in docs/METRICS.md.

Inputs are what a run leaves behind: one record per frame (from the pipeline's
`on_frame` callback), the arm's 500 Hz trace, and, for a scenario, the ground truth
at any time (to place zone entries and exits between frames).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fencekit.types import ArmTrace, Command, Detection, Mode, Zoner

TruthAt = Callable[[float], Sequence[Detection]]
AFTER_COMMAND = frozenset({"events"})
"""Stage timings measured after the command was sent: not part of the latency."""


@dataclass(frozen=True, slots=True)
class CommandRecord:
    row: int
    frame: int
    seq: int
    mode: Mode
    duration: float | None
    t: float
    compute_ms: float
    timings_ms: dict[str, float]

    def as_dict(self) -> dict[str, Any]:
        return {
            "frame": self.frame,
            "seq": self.seq,
            "mode": str(self.mode),
            "d": None if self.duration is None else round(self.duration, 6),
            "t": round(self.t, 4),
        }


class FrameLog:
    """Per-frame columns collected from `Pipeline(on_frame=...)`.

    Truth and detections are both placed by the same truth zoner (the physical
    zones), whatever zoner the method under test uses. The true level is where people
    are at the step's time (`truth_at(now)` when the source can say): a delayed frame
    (the scenario's `latency_s`) shows, in `frame.truth`, where they were when it was
    captured, and judging CAR by that would give the arm the delay for free.
    """

    def __init__(self, truth_zoner: Zoner, truth_at: TruthAt | None = None):
        self.zoner = truth_zoner
        self.truth_at = truth_at
        self.t: list[float] = []
        self.mode: list[int] = []
        self.truth_level: list[int] = []
        self.det_level: list[int] = []
        self.compute_ms: list[float] = []
        self.commands: list[CommandRecord] = []
        self.has_truth = True
        self.size = (0, 0)

    def __call__(self, result: Any) -> None:
        frame = result.frame
        self.size = (frame.width, frame.height)
        self.t.append(result.now)
        self.mode.append(int(result.decision.mode))
        if frame.truth is None:
            self.has_truth = False
        truth = frame.truth or ()
        if frame.truth is not None and self.truth_at is not None:
            truth = self.truth_at(result.now)
        self.truth_level.append(self.level(truth))
        self.det_level.append(self.level(result.detections))
        compute = float(sum(v for k, v in result.timings_ms.items() if k not in AFTER_COMMAND))
        self.compute_ms.append(compute)
        cmd: Command | None = result.command
        if cmd is not None:
            self.commands.append(
                CommandRecord(
                    len(self.t) - 1,
                    frame.index,
                    cmd.seq,
                    cmd.mode,
                    cmd.duration,
                    cmd.t_decided,
                    compute,
                    dict(result.timings_ms),
                )
            )

    def level(self, boxes: Sequence[Detection]) -> int:
        if not boxes:
            return int(Mode.NORMAL)
        hits = self.zoner.zones(list(boxes), self.size[0], self.size[1])
        return int(max((h.level for h in hits), default=Mode.NORMAL))


@dataclass(frozen=True)
class Interval:
    start: float
    end: float
    level: Mode


def _refine(lo: float, hi: float, pred: Callable[[float], bool], steps: int = 14) -> float:
    """The earliest time in (lo, hi] where pred holds, given pred(lo) false and pred(hi) true."""
    for _ in range(steps):
        mid = (lo + hi) / 2
        if pred(mid):
            hi = mid
        else:
            lo = mid
    return hi


def truth_intervals(log: FrameLog, truth_at: TruthAt | None, level: Mode) -> list[Interval]:
    """Maximal intervals with the true level >= `level`, ends refined between frames."""
    if not log.has_truth or not log.t:
        return []

    def at_level(t: float) -> bool:
        return truth_at is not None and log.level(truth_at(t)) >= level

    above = np.asarray(log.truth_level) >= int(level)
    out = []
    i, n = 0, len(above)
    while i < n:
        if not above[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and above[j + 1]:
            j += 1
        start = (
            log.t[i] if i == 0 or truth_at is None else _refine(log.t[i - 1], log.t[i], at_level)
        )
        if j + 1 < n and truth_at is not None:
            end = _refine(log.t[j], log.t[j + 1], lambda t: not at_level(t))
        else:
            end = log.t[j + 1] if j + 1 < n else log.t[j]
        out.append(Interval(start, end, level))
        i = j + 1
    return out


def operational_efficiency(
    trace: ArmTrace | None, legs_target: int, d_normal: float, t_end: float
) -> dict[str, Any]:
    """Ideal time (legs x d_normal) / time the arm took to complete them; n/a if it did not."""
    ideal = legs_target * d_normal
    legs = len(trace.legs) if trace is not None else 0
    out: dict[str, Any] = {
        "oe": None,
        "ideal_s": ideal,
        "completed": False,
        "t_complete": None,
        "legs": legs,
        "legs_target": legs_target,
        "t_end": t_end,
    }
    if trace is not None and legs >= legs_target:
        t_done = trace.legs[legs_target - 1]
        out.update(oe=ideal / t_done, completed=True, t_complete=t_done)
    return out


def collision_avoidance(
    encounters: list[Interval], trace: ArmTrace | None, budget_s: float, standstill: float
) -> dict[str, Any]:
    """An encounter is avoided when the arm stands still from start + budget to its end."""
    if trace is None or not trace.t.size:
        return {"car": None, "encounters": len(encounters), "avoided": None, "detail": []}
    detail = [_encounter(enc, trace, budget_s, standstill) for enc in encounters]
    avoided = sum(bool(d["avoided"]) for d in detail)
    return {
        "car": avoided / len(detail) if detail else None,
        "encounters": len(detail),
        "avoided": avoided,
        "restarts": sum(int(d["restarts"]) for d in detail),
        "detail": detail,
    }


def _encounter(
    enc: Interval, trace: ArmTrace, budget_s: float, standstill: float
) -> dict[str, Any]:
    speed = trace.speed
    k0 = int(np.searchsorted(trace.t, enc.start))
    lo = int(np.searchsorted(trace.t, enc.start + budget_s - 1e-9))
    hi = int(np.searchsorted(trace.t, enc.end, side="right"))
    window = speed[lo:hi]
    moving = np.nonzero(speed[k0:hi] >= standstill)[0]
    still_after = (
        None if not moving.size else float(trace.t[k0 + moving[-1]]) + 1 / trace.rate_hz - enc.start
    )
    restarts = sum(
        1
        for e in trace.effects
        if e.mode not in ("stop", "halt") and enc.start + budget_s <= e.t_effect <= enc.end
    )
    return {
        "start": round(enc.start, 4),
        "end": round(enc.end, 4),
        "avoided": bool(window.size == 0 or window.max() < standstill),
        "standstill_after_s": None if still_after is None else round(still_after, 4),
        "max_speed_in_window": round(float(window.max()), 5) if window.size else 0.0,
        "restarts": restarts,
    }


def latency(
    log: FrameLog, trace: ArmTrace | None, entries: list[tuple[float, int, Mode]]
) -> dict[str, Any]:
    """Entry into a zone -> the command that answers it -> the arm reacting.

    `entries` are (true entry time, first frame index in the log, demanded level).
    Entries the arm was already safe for (mode >= level) are pre-empted, not timed.
    """
    effect_at = {e.seq: e.t_effect for e in trace.effects} if trace else {}
    by_row = {c.row: c for c in log.commands}
    events: list[dict[str, Any]] = []
    preempted = missed = 0
    for t_entry, i, level in entries:
        if (log.mode[i - 1] if i > 0 else int(Mode.NORMAL)) >= level:
            preempted += 1
            continue
        cmd = _answer(log, by_row, i, level)
        if cmd is None:
            missed += 1
            continue
        j = cmd.row
        k = next((f for f in range(i, len(log.t)) if log.det_level[f] >= level), None)
        arm_ms = (effect_at[cmd.seq] - cmd.t) * 1e3 if cmd.seq in effect_at else None
        sampling = (log.t[i] - t_entry) * 1e3
        waiting = (cmd.t - log.t[i]) * 1e3
        total = sampling + waiting + cmd.compute_ms + (arm_ms or 0.0)
        events.append(
            {
                "t_entry": round(t_entry, 4),
                "level": str(level),
                "command_seq": cmd.seq,
                "sampling_ms": round(sampling, 3),
                "detection_frames": None if k is None else k - i,
                "decision_frames": j - i,
                "wait_ms": round(waiting, 3),
                "compute_ms": round(cmd.compute_ms, 3),
                "stages_ms": {s: round(v, 4) for s, v in cmd.timings_ms.items()},
                "arm_ms": None if arm_ms is None else round(arm_ms, 3),
                "sl_ms": round(total, 3),
            }
        )
    return {
        "events": events,
        "preempted": preempted,
        "missed": missed,
        "sl_ms": _mean([e["sl_ms"] for e in events]),
        "components_ms": {
            key: _mean([e[key] for e in events if e[key] is not None])
            for key in ("sampling_ms", "wait_ms", "compute_ms", "arm_ms")
        },
        "detection_frames": _mean(
            [e["detection_frames"] for e in events if e["detection_frames"] is not None]
        ),
    }


def _answer(
    log: FrameLog, by_row: dict[int, CommandRecord], i: int, level: Mode
) -> CommandRecord | None:
    """The command of the first frame from i on whose mode meets `level`, while it is needed."""
    for f in range(i, len(log.t)):
        if log.truth_level[f] < level:
            return None
        if log.mode[f] >= level:
            return by_row.get(f)
    return None


def _at_least(log: FrameLog, truth_at: TruthAt, level: Mode) -> Callable[[float], bool]:
    return lambda t: log.level(truth_at(t)) >= level


def entries(log: FrameLog, truth_at: TruthAt | None) -> list[tuple[float, int, Mode]]:
    """Each frame where the true level rises, with the refined entry time."""
    out = []
    prev = int(Mode.NORMAL)
    for i, level in enumerate(log.truth_level):
        if level > prev:
            mode = Mode(level)
            t = log.t[i]
            if i > 0 and truth_at is not None:
                t = _refine(log.t[i - 1], t, _at_least(log, truth_at, mode))
            out.append((t, i, mode))
        prev = level
    return out


def phases(log: FrameLog, mode: Mode) -> dict[str, Any]:
    """Runs of frames decided as `mode`: how many and how long in total."""
    if not log.t:
        return {"count": 0, "total_s": 0.0}
    t = np.asarray(log.t)
    period = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    dt = np.append(np.diff(t), period)
    on = np.asarray(log.mode) == int(mode)
    starts = int(np.count_nonzero(on[1:] & ~on[:-1]) + int(on[0]))
    return {"count": starts, "total_s": round(float(dt[on].sum()), 3)}


def smoothness(trace: ArmTrace | None, until: float | None = None) -> dict[str, Any]:
    """Max |delta v| between ticks and RMS jerk of the fastest joint, up to `until`.

    The `_moving` variants leave out STOP decelerations (from a stop's first tick to
    standstill), whose onset is a step in acceleration by design, so what remains
    is the smoothness of the speed changes between moves.
    """
    if trace is None or trace.t.size < 3:
        return {
            k: None for k in ("max_dv", "max_accel", "rms_jerk", "max_dv_moving", "rms_jerk_moving")
        }
    n = trace.t.size if until is None else int(np.searchsorted(trace.t, until, side="right"))
    n = max(n, 3)
    joint = int(np.argmax(np.abs(trace.qd).max(axis=0)))
    v = trace.qd[:n, joint]
    dv = np.abs(np.diff(v))
    jerk = np.diff(v, 2) * trace.rate_hz**2
    keep = ~_stopping(trace, n)
    keep_dv = keep[:-1] & keep[1:]
    keep_jerk = keep_dv[:-1] & keep[2:]
    steps = _reissue_steps(trace)
    return {
        "reissues_moving": len(steps),
        "reissue_step_max": max(steps, default=0.0),
        "reissue_step_mean": float(np.mean(steps)) if steps else 0.0,
        "max_dv": float(dv.max()),
        "max_accel": float(dv.max() * trace.rate_hz),
        "rms_jerk": float(math.sqrt(np.mean(jerk**2))),
        "max_dv_moving": float(dv[keep_dv].max()) if keep_dv.any() else 0.0,
        "rms_jerk_moving": float(math.sqrt(np.mean(jerk[keep_jerk] ** 2)))
        if keep_jerk.any()
        else 0.0,
    }


def _reissue_steps(trace: ArmTrace) -> list[float]:
    """The speed change each re-issue of a running move asks for (rad/s).

    Speed half-way through the re-issued move (or when the next command lands)
    minus the speed when it took effect; moves from standstill are not re-issues.
    """
    speed, t = trace.speed, trace.t
    moves = [e for e in trace.effects if e.mode not in ("stop", "halt")]
    later = [e.t_effect for e in trace.effects]
    steps = []
    for e in moves:
        k = int(np.searchsorted(t, e.t_effect - 1e-9))
        if k >= t.size or speed[k] < 1e-3 or e.duration is None:
            continue
        nxt = min((x for x in later if x > e.t_effect + 1e-9), default=math.inf)
        mid = min(e.t_effect + e.duration / 2, nxt)
        j = min(int(np.searchsorted(t, mid - 1e-9)), t.size - 1)
        steps.append(float(abs(speed[j] - speed[k])))
    return steps


def _stopping(trace: ArmTrace, n: int) -> np.ndarray:
    """Ticks from each STOP's effect until the arm stands still (plus one tick)."""
    mask = np.zeros(n, bool)
    speed = trace.speed[:n]
    for effect in trace.effects:
        if effect.mode not in ("stop", "halt"):
            continue
        k = int(np.searchsorted(trace.t[:n], effect.t_effect - 1e-9))
        still = np.nonzero(speed[k:] < 1e-9)[0]
        end = k + (int(still[0]) if still.size else n - k) + 2
        mask[max(k - 1, 0) : min(end, n)] = True
    return mask


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None
