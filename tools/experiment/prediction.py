"""`fencekit experiment FILE --sweep-prediction`: CAR and OE vs walking speed, latency, misses.

One person walks straight at constant speed from outside the view (the left edge) into
the critical zone, stands there, and walks on out of the other side. For every walking
speed, simulated detector latency and miss rate in `sweep:`, every chosen method runs on
that scene (the same detector seeds for every method). The latency is the `scenario`
source's `latency_s`: each frame shows the scene that much before it arrives, so the delay
is in the frame's age, and `horizon_s: auto` (`sweep.horizon: auto`) sees it as it sees a
camera's. CAR is judged with the experiment's `reaction_budget_s` (0 in
examples/prediction-sweep.yaml: the arm must be at rest before the box reaches the critical
zone).

The physical bound: the person is visible from the moment the box's leading edge enters
the frame, D px before the critical zone, so `available = D / v`. Stopping needs
`needed = one frame period (sampling) + detector latency + the arm's command delay and
one control tick + its stopping time (cruise speed at d_normal / stop_decel)`. CAR with
no reaction budget is possible at all only when `available >= needed`. See
docs/EXPERIMENT.md, "Tracking and prediction".
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from fencekit.config import Config
from fencekit.types import Detection, FencekitError, Mode, Zoner

if TYPE_CHECKING:
    from . import Experiment, Method, RunResult


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class WalkConfig(_Model):
    """The sweep's scene: one person walking in from the left edge at the swept speed."""

    width: int = Field(1280, gt=0, le=16384, description="frame width, px")
    height: int = Field(720, gt=0, le=16384, description="frame height, px")
    fps: float = Field(60.0, gt=0, le=1000, allow_inf_nan=False, description="frames per second")
    size: tuple[float, float] = Field((160.0, 440.0), description="the person's box, w x h px")
    y: float = Field(420.0, allow_inf_nan=False, description="box centre y, px")
    entry_s: float = Field(
        3.0, gt=0, allow_inf_nan=False, description="when the box reaches the critical zone"
    )
    stand_x: float | None = Field(
        None, allow_inf_nan=False, description="box centre x where the person stands; W/2"
    )
    dwell_s: float = Field(2.0, ge=0, allow_inf_nan=False, description="standing time, s")
    near_miss_px: float | None = Field(
        100.0,
        ge=0,
        allow_inf_nan=False,
        description="also a near miss per speed and latency (miss rate 0): the person stops "
        "this far short of the critical zone at entry_s, stands dwell_s and walks back out; "
        "no encounter, so it measures what false stops cost (OE); null: none",
    )


@dataclass(frozen=True)
class ArmNumbers:
    """What the bound needs from the sim arm and the motion settings."""

    cruise_rad_s: float
    stop_decel: float
    delay_s: float

    @property
    def stop_s(self) -> float:
        return self.cruise_rad_s / self.stop_decel


def needed_s(fps: float, latency_s: float, arm: ArmNumbers) -> float:
    """Time from the person's first appearance to the arm at rest, at best.

    One frame period (the person may appear just after a frame), the detector latency,
    the command delay plus one control tick, and the stop from cruise speed.
    """
    return 1.0 / fps + latency_s + arm.delay_s + arm.stop_s


def after_latency_s(fps: float, arm: ArmNumbers) -> float:
    """The needed time less the latency (frame period, command delay, stop): what
    `sweep.horizon: auto` gives the tracker as `stopping_time_s`, for `horizon_s: auto` to
    add to the latency the pipeline measures."""
    return needed_s(fps, 0.0, arm)


def possible(available: float, needed: float) -> bool:
    """CAR with no reaction budget is physically possible (the exact boundary counts)."""
    return available >= needed - 1e-12


def arm_numbers(config: Config) -> ArmNumbers:
    """Cruise speed of a d_normal leg, stop deceleration, delay: from the sim arm's settings."""
    robot = config.stages["robot"]
    if robot.plugin.name != "sim":
        raise FencekitError(
            f"sweep: the prediction sweep needs the `sim` arm, got {robot.plugin.name!r}"
        )
    s: Any = robot.settings
    length = max(abs(p - q) for p, q in zip(s.a, s.b, strict=True))
    cruise = length / (config.motion.d_normal * (1.0 - s.ramp_fraction))
    return ArmNumbers(cruise, float(s.stop_decel), float(s.reaction_delay_s) + 1.0 / s.rate_hz)


def critical_edge_px(zoner: Zoner, walk: WalkConfig) -> float:
    """The leading-edge x at which the truth zoner first puts the walking box in STOP."""
    w, h = walk.size
    y1, y2 = walk.y - h / 2, walk.y + h / 2

    def stop(x2: float) -> bool:
        box = Detection(max(x2 - w, 0.0), y1, x2, y2, 1.0)
        hits = zoner.zones([box], walk.width, walk.height)
        return max((hit.level for hit in hits), default=Mode.NORMAL) >= Mode.STOP

    stand = walk.width / 2 if walk.stand_x is None else walk.stand_x
    lo, hi = 1e-6, stand + w / 2
    if not stop(hi):
        raise FencekitError(
            "sweep.walk.stand_x: the truth zoner does not put the standing person in STOP"
        )
    if stop(lo):
        return 0.0
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if stop(mid) else (mid, hi)
    return hi


def near_miss_people(walk: WalkConfig, speed_px_s: float, edge_px: float) -> list[dict[str, Any]]:
    """In from the left edge, stopping near_miss_px short of the critical zone at entry_s,
    standing dwell_s, then back out through the left edge at the same speed."""
    w, _ = walk.size
    short = walk.near_miss_px or 0.0
    stop = edge_px - short - w / 2  # the box centre where it stands
    t1 = walk.entry_s
    t0 = t1 - (edge_px - short) / speed_px_s
    t2 = t1 + walk.dwell_s
    t3 = t2 + (edge_px - short) / speed_px_s
    path = [[t0, -w / 2, walk.y], [t1, stop, walk.y], [t2, stop, walk.y], [t3, -w / 2, walk.y]]
    return [_person(walk, path)]


def _person(walk: WalkConfig, path: list[list[float]]) -> dict[str, Any]:
    return {
        "name": "walker",
        "size": list(walk.size),
        "path": [[round(v, 6) for v in p] for p in path],
    }


def walk_people(walk: WalkConfig, speed_px_s: float, edge_px: float) -> list[dict[str, Any]]:
    """The scene's one person: in from the left edge, critical at entry_s, stands, walks out."""
    w, _ = walk.size
    stand = walk.width / 2 if walk.stand_x is None else walk.stand_x
    t0 = walk.entry_s - edge_px / speed_px_s
    t1 = t0 + (stand + w / 2) / speed_px_s
    t2 = t1 + walk.dwell_s
    t3 = t2 + (walk.width + w / 2 - stand) / speed_px_s
    path = [
        [t0, -w / 2, walk.y],
        [t1, stand, walk.y],
        [t2, stand, walk.y],
        [t3, walk.width + w / 2, walk.y],
    ]
    return [_person(walk, path)]


def walk_errors(exp: Experiment) -> list[str]:
    """Checks of `sweep:` for the prediction sweep, each naming its YAML path."""
    sw = exp.spec.sweep
    walk = sw.walk
    errors = []
    for k, v in enumerate(sw.speeds_m_s):
        if not (math.isfinite(v) and v > 0):
            errors.append(f"sweep.speeds_m_s[{k}]: must be > 0, got {v:g}")
    for k, v in enumerate(sw.latencies_ms):
        if not (math.isfinite(v) and 0 <= v <= MAX_LATENCY_MS):
            errors.append(f"sweep.latencies_ms[{k}]: must be in [0, {MAX_LATENCY_MS:g}], got {v:g}")
    if not (math.isfinite(sw.px_per_m) and sw.px_per_m > 0):
        errors.append(f"sweep.px_per_m: must be > 0, got {sw.px_per_m:g}")
    if errors:
        return errors
    try:
        edge = critical_edge_px(exp.truth_zoner, walk)
    except FencekitError as exc:
        return [str(exc)]
    if walk.near_miss_px is not None and walk.near_miss_px >= edge:
        errors.append(
            f"sweep.walk.near_miss_px: must be less than the distance from the frame edge to "
            f"the critical zone ({edge:g} px), got {walk.near_miss_px:g}"
        )
    slowest = min(sw.speeds_m_s) * sw.px_per_m
    if walk.entry_s - edge / slowest < 0:
        errors.append(
            f"sweep.walk.entry_s: at {min(sw.speeds_m_s):g} m/s the person would appear before "
            f"t = 0 (needs entry_s >= {edge / slowest:.3f})"
        )
    return errors


def chosen_methods(exp: Experiment) -> list[Method]:
    ids = exp.spec.sweep.methods
    return [m for m in exp.methods if ids is None or m.id in ids]


def seeds_for(exp: Experiment, miss: float, runs: int) -> list[int]:
    """One run at miss rate 0 (deterministic), `runs` detector seeds otherwise."""
    return [0] if miss == 0 else list(range(runs))


def grid_size(exp: Experiment, runs: int) -> int:
    sw = exp.spec.sweep
    per_cell = sum(len(seeds_for(exp, m, runs)) for m in sw.miss_rates)
    per_cell += sw.walk.near_miss_px is not None
    return len(sw.speeds_m_s) * len(sw.latencies_ms) * per_cell * len(chosen_methods(exp))


def _predicts(method: Method) -> bool:
    tracker = method.tree.get("tracker")
    return (
        isinstance(tracker, dict) and bool(tracker.get("plugin")) and bool(tracker.get("predict"))
    )


MAX_LATENCY_MS = 5000.0
"""The scenario source's largest `latency_s`, in ms."""

REACTING_ZONERS = frozenset({"approach", "separation"})
"""Zoners whose `reaction_time_s` (frame period + latency + delay) the sweep sets per cell."""


def _reacts(method: Method) -> bool:
    return method.config.stages["zoner"].plugin.name in REACTING_ZONERS


def sweep_prediction(
    exp: Experiment,
    runs: int,
    progress: Callable[[int], None],
) -> dict[str, Any]:
    """Every chosen method in every (speed, latency, miss rate) cell; the bound per cell."""
    from . import randomised, run_method

    sw = exp.spec.sweep
    walk = sw.walk
    methods = chosen_methods(exp)
    arm = arm_numbers(methods[0].config)
    edge = critical_edge_px(exp.truth_zoner, walk)
    period = 1.0 / walk.fps
    points: list[dict[str, Any]] = []
    bounds: list[dict[str, Any]] = []
    near: list[dict[str, Any]] = []

    def source(people: list[dict[str, Any]], latency: float) -> dict[str, Any]:
        return {
            "plugin": "scenario",
            "people": people,
            "width": walk.width,
            "height": walk.height,
            "fps": walk.fps,
            "duration": exp.time_limit(methods[0]) + 1.0,
            "latency_s": latency,
        }

    for speed in sw.speeds_m_s:
        v = speed * sw.px_per_m
        for latency_ms in sw.latencies_ms:
            latency = latency_ms / 1000
            scene = source(walk_people(walk, v, edge), latency)
            near_scene = source(near_miss_people(walk, v, edge), latency)
            available, needed = edge / v, needed_s(walk.fps, latency, arm)
            margin = sw.horizon_margin_frames * period
            bounds.append(
                {
                    "speed_m_s": speed,
                    "latency_ms": latency_ms,
                    "available_s": available,
                    "needed_s": needed,
                    "possible": possible(available, needed),
                }
            )
            extras: dict[str, dict[str, Any]] = {}
            for method in methods:
                extras[method.id] = {}
                if sw.horizon == "needed" and _predicts(method) and not _reacts(method):
                    scale = sw.horizon_scale.get(method.id, 1.0)
                    extras[method.id]["tracker"] = {"horizon_s": round(scale * needed + margin, 6)}
                if sw.horizon == "auto" and _predicts(method) and not _reacts(method):
                    # the pipeline measures the latency (the frame's age carries the scenario's
                    # latency_s); the tracker adds what follows it, the same in every cell
                    extras[method.id]["tracker"] = {
                        "horizon_s": "auto",
                        "stopping_time_s": round(after_latency_s(walk.fps, arm) + margin, 6),
                    }
                if sw.horizon == "needed" and _reacts(method):
                    # the zoner's T_r: what the arm needs before its stop (frame, latency,
                    # delay); its tracker keeps the method's horizon (the zoner covers the rest)
                    extras[method.id]["zoner"] = {"reaction_time_s": round(needed - arm.stop_s, 6)}
            for miss in sw.miss_rates:
                for method in methods:
                    extra = extras[method.id]
                    cell: dict[str, Any] = {
                        "encounters": 0,
                        "avoided": 0,
                        "oe": [],
                        "margin_ms": [],
                    }
                    for seed in seeds_for(exp, miss, runs):
                        detector = {"seed": seed, "miss_rate": miss}
                        config = randomised(exp, method, scene, detector, extra, "prediction sweep")
                        _add(cell, run_method(exp, method, config), exp.spec.standstill_rad_s)
                        progress(1)
                    points.append(_point(method, speed, latency_ms, miss, cell, extra))
            if walk.near_miss_px is None:
                continue
            for method in methods:
                detector = {"seed": 0, "miss_rate": 0.0}
                config = randomised(
                    exp, method, near_scene, detector, extras[method.id], "prediction sweep"
                )
                m = run_method(exp, method, config).metrics
                progress(1)
                near.append(
                    {
                        "method": method.id,
                        "speed_m_s": speed,
                        "latency_ms": latency_ms,
                        "oe": m["oe"]["oe"] if m["oe"]["completed"] else None,
                        "stop_s": m["stops"]["total_s"],
                        "stops": m["stops"]["count"],
                        "encounters": m["car"]["encounters"],
                    }
                )
    return {
        "runs": runs,
        "px_per_m": sw.px_per_m,
        "critical_edge_px": edge,
        "fps": walk.fps,
        "arm": {
            "cruise_rad_s": arm.cruise_rad_s,
            "stop_decel": arm.stop_decel,
            "stop_s": arm.stop_s,
            "delay_s": arm.delay_s,
        },
        "reaction_budget_s": exp.spec.reaction_budget_s,
        "methods": {m.id: m.name for m in methods},
        "bounds": bounds,
        "points": points,
        "near_miss_px": walk.near_miss_px,
        "near_miss": near,
    }


def _add(cell: dict[str, Any], result: RunResult, standstill: float) -> None:
    car = result.metrics["car"]
    cell["encounters"] += car["encounters"] or 0
    cell["avoided"] += car["avoided"] or 0
    oe = result.metrics["oe"]
    cell["oe"].append(oe["oe"] if oe["completed"] else None)
    trace = result.trace
    for enc in result.critical:
        if trace is not None:
            cell["margin_ms"].append(rest_margin_ms(trace.t, trace.speed, enc.start, standstill))


def rest_margin_ms(t: np.ndarray, speed: np.ndarray, start: float, thr: float) -> float:
    """How long before the critical entry the arm was at rest (negative: after it)."""
    k0 = int(np.searchsorted(t, start))
    if k0 >= t.size:
        return math.nan
    if speed[k0] < thr:
        moving = np.nonzero(speed[:k0] >= thr)[0]
        last = float(t[moving[-1]]) if moving.size else 0.0
        return (start - last) * 1e3
    still = np.nonzero(speed[k0:] < thr)[0]
    return -(float(t[k0 + still[0]]) - start) * 1e3 if still.size else -math.inf


def _point(
    method: Method,
    speed: float,
    latency_ms: float,
    miss: float,
    cell: dict[str, Any],
    extra: dict[str, Any],
) -> dict[str, Any]:
    oes = [v for v in cell["oe"] if v is not None]
    margins = [m for m in cell["margin_ms"] if not math.isnan(m)]
    return {
        "method": method.id,
        "speed_m_s": speed,
        "latency_ms": latency_ms,
        "miss_rate": miss,
        "runs": len(cell["oe"]),
        "encounters": cell["encounters"],
        "avoided": cell["avoided"],
        "car": cell["avoided"] / cell["encounters"] if cell["encounters"] else None,
        "oe": float(np.mean(oes)) if oes else None,
        "completed": len(oes),
        "rest_margin_ms_min": min(margins) if margins else None,
        "horizon_s": extra.get("tracker", {}).get("horizon_s"),
        "stopping_time_s": extra.get("tracker", {}).get("stopping_time_s"),
    }


# --- reporting -------------------------------------------------------------------------


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.0f} %" if v in (0.0, 1.0) else f"{100 * v:.1f} %"


def _index(sweep: dict[str, Any]) -> dict[tuple[str, float, float, float], dict[str, Any]]:
    return {
        (p["method"], p["speed_m_s"], p["latency_ms"], p["miss_rate"]): p for p in sweep["points"]
    }


def goal(sweep: dict[str, Any]) -> dict[str, Any]:
    """Per method: in how many physically possible cells CAR is 100 %; the cells it is not."""
    at = _index(sweep)
    out: dict[str, Any] = {}
    misses = sorted({p["miss_rate"] for p in sweep["points"]})
    for ident in sweep["methods"]:
        possible_cells, met, failed = 0, 0, []
        for b in sweep["bounds"]:
            if not b["possible"]:
                continue
            for miss in misses:
                p = at[(ident, b["speed_m_s"], b["latency_ms"], miss)]
                possible_cells += 1
                if p["car"] == 1.0:
                    met += 1
                else:
                    failed.append([b["speed_m_s"], b["latency_ms"], miss])
        out[ident] = {"possible_cells": possible_cells, "car_100": met, "failed": failed}
    return out


def markdown(sweep: dict[str, Any]) -> str:
    """One markdown table per miss rate: the bound, CAR and OE per method, and ΔOE."""
    at = _index(sweep)
    ids = list(sweep["methods"])
    first, last = ids[0], ids[-1]
    bounds = {(b["speed_m_s"], b["latency_ms"]): b for b in sweep["bounds"]}
    px = sweep["px_per_m"]
    out = []
    for miss in sorted({p["miss_rate"] for p in sweep["points"]}):
        runs = max(p["runs"] for p in sweep["points"] if p["miss_rate"] == miss)
        out.append(
            f"Miss rate {100 * miss:g} % ({runs} detector seed{'s' * (runs != 1)} per cell):"
        )
        out.append("")
        head = ["speed m/s (px/s)", "latency ms", "available / needed ms", "bound"]
        head += [f"CAR {i}" for i in ids] + [f"OE {i}" for i in ids] + [f"ΔOE {last} − {first}"]
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "---|" * len(head))
        for (speed, latency), b in bounds.items():
            row = [
                f"{speed:g} ({speed * px:.0f})",
                f"{latency:g}",
                f"{1e3 * b['available_s']:.0f} / {1e3 * b['needed_s']:.0f}",
                "possible" if b["possible"] else "impossible",
            ]
            pts = [at[(i, speed, latency, miss)] for i in ids]
            row += [_pct(p["car"]) for p in pts]
            row += ["n/a" if p["oe"] is None else f"{100 * p['oe']:.1f} %" for p in pts]
            a, z = pts[0]["oe"], pts[-1]["oe"]
            row.append("n/a" if a is None or z is None else f"{100 * (z - a):+.1f}")
            out.append("| " + " | ".join(row) + " |")
        out.append("")
    if sweep.get("near_miss"):
        out += _near_table(sweep, ids)
    for ident, v in goal(sweep).items():
        cells = [f"{s:g} m/s {lat:g} ms miss {m:g}" for s, lat, m in v["failed"]]
        where = "; not in " + ", ".join(cells) if 0 < len(cells) <= 8 else ""
        out.append(
            f"- {ident}: CAR 100 % in {v['car_100']} of {v['possible_cells']} "
            f"physically possible cells{where}"
        )
    return "\n".join(out)


def _near_table(sweep: dict[str, Any], ids: list[str]) -> list[str]:
    """OE and STOP time when the person stops short of the critical zone (false stops)."""
    at = {(p["method"], p["speed_m_s"], p["latency_ms"]): p for p in sweep["near_miss"]}
    first, last = ids[0], ids[-1]
    out = [
        f"Near miss (the person stops {sweep['near_miss_px']:g} px short of the critical zone, "
        "stands, walks back; no encounter; miss rate 0):",
        "",
    ]
    head = ["speed m/s", "latency ms"]
    head += [f"OE {i}" for i in ids] + [f"STOP s {i}" for i in ids] + [f"ΔOE {last} − {first}"]
    out.append("| " + " | ".join(head) + " |")
    out.append("|" + "---|" * len(head))
    for b in sweep["bounds"]:
        key = (b["speed_m_s"], b["latency_ms"])
        pts = [at[(i, *key)] for i in ids]
        row = [f"{key[0]:g}", f"{key[1]:g}"]
        row += ["n/a" if p["oe"] is None else f"{100 * p['oe']:.1f} %" for p in pts]
        row += [f"{p['stop_s']:.1f}" for p in pts]
        a, z = pts[0]["oe"], pts[-1]["oe"]
        row.append("n/a" if a is None or z is None else f"{100 * (z - a):+.1f}")
        out.append("| " + " | ".join(row) + " |")
    out.append("")
    return out
