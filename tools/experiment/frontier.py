"""`fencekit experiment FILE --frontier`: OE against CAR over a grid of methods and settings.

Every point of the grid (a method of the file with one choice from each `frontier.axes`
entry) runs on three kinds of scene, always with **no reaction budget** (the arm must be
at rest at the instant a person's box reaches the critical zone): the file's own scene
(the paper's), `frontier.runs` Monte-Carlo scenes (the same for every point), and the
prediction sweep's walks (`frontier.sweep`: speeds x detector latencies x miss rates, and a
near miss per speed and latency). Per point: OE on the file's scene, CAR per scene counted
over the encounters where stopping in time is physically possible (the bound per
encounter, below), smoothness, and the cost of false stops in the near misses. The Pareto
front is taken over (OE on the file's scene, CAR over every possible encounter); a point is
*safe* only with CAR 100 % on every scene. See docs/EXPERIMENT.md, "The productivity
frontier".

The bound per encounter: from the moment someone is in view (the truth's attention
interval that contains the entry; the walk's D / v in the sweep) the arm needs one frame
period + the detector's latency + the command delay and a tick + its stop from the cruise
speed of a d_normal leg. An encounter with less lead than that cannot be met by an arm
moving at full speed when the person appears; it is reported and left out of CAR.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from fencekit.config import ConfigError, parse_config
from fencekit.types import Mode

from .prediction import WalkConfig, arm_numbers, goal, needed_s

if TYPE_CHECKING:
    from . import Experiment, Method, RunResult

Scene = Literal["paper", "monte-carlo", "sweep"]
SCENES: tuple[Scene, ...] = ("paper", "monte-carlo", "sweep")
MARK_START = "<!-- frontier:start (written by fencekit experiment --frontier) -->"
MARK_END = "<!-- frontier:end -->"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FrontierSweep(_Model):
    """The prediction sweep's walks for the frontier (a smaller grid than --sweep-prediction)."""

    speeds_m_s: list[float] = Field(default_factory=lambda: [1.0, 1.6, 2.0], min_length=1)
    px_per_m: float = Field(320.0, gt=0, allow_inf_nan=False)
    latencies_ms: list[float] = Field(default_factory=lambda: [0.0, 100.0, 200.0], min_length=1)
    miss_rates: list[float] = Field(default_factory=lambda: [0.0, 0.1], min_length=1)
    runs: int = Field(1, ge=1, le=100, description="detector seeds per cell with misses")
    cycles: int = Field(2, ge=1, le=100, description="A -> B -> A cycles per walk")
    walk: WalkConfig = Field(default_factory=WalkConfig)

    @model_validator(mode="after")
    def _valid(self) -> FrontierSweep:
        if not all(0 <= m <= 1 for m in self.miss_rates):
            raise ValueError("miss_rates must lie in [0, 1]")
        if not all(math.isfinite(v) and v > 0 for v in self.speeds_m_s):
            raise ValueError("speeds_m_s must be > 0")
        return self


class FrontierConfig(_Model):
    methods: list[str] | None = Field(None, description="method ids; default every method")
    axes: dict[str, dict[str, dict[str, Any]]] = Field(
        default_factory=dict,
        description="axis name -> {choice label: overrides}; each point takes one choice per "
        "axis (in order, merged over the method like a method over base)",
    )
    scenes: list[Scene] = Field(default_factory=lambda: list(SCENES), min_length=1)
    runs: int = Field(10, ge=0, le=1000, description="Monte-Carlo scenes per point")
    seed: int = 1
    scene_overrides: dict[str, dict[str, dict[str, Any]]] = Field(
        default_factory=dict,
        description="scene (paper, monte-carlo, sweep) -> method id -> overrides: the scene's "
        "own calibration (e.g. the approach zoner's px_per_m, separation's homography)",
    )
    sweep: FrontierSweep = Field(default_factory=FrontierSweep)
    docs: str | None = Field(
        None,
        description="a markdown file (relative to this file) whose frontier block is rewritten",
    )
    figure: str | None = Field(None, description="also write the figure here (relative)")

    @model_validator(mode="after")
    def _scenes(self) -> FrontierConfig:
        for scene in self.scene_overrides:
            if scene not in SCENES:
                raise ValueError(f"scene_overrides: unknown scene {scene!r}; scenes: {SCENES}")
        return self


@dataclasses.dataclass
class Point:
    id: str
    name: str
    base: str
    choices: dict[str, str]
    methods: dict[str, Method]
    """The point's method per scene (scene overrides applied)."""


# --- the grid --------------------------------------------------------------------------


def points(exp: Experiment) -> list[Point]:
    """Every method x one choice per axis, validated; errors name the YAML path."""
    from . import Method, merge

    fr = exp.spec.frontier
    assert fr is not None
    errors: list[str] = []
    ids = [m.id for m in exp.methods]
    for k, ident in enumerate(fr.methods or []):
        if ident not in ids:
            errors.append(
                f"frontier.methods[{k}]: unknown method id {ident!r}; ids: {', '.join(ids)}"
            )
    for scene, by_method in fr.scene_overrides.items():
        for ident in by_method:
            if ident not in ids:
                errors.append(f"frontier.scene_overrides.{scene}.{ident}: unknown method id")
    if errors:
        raise ConfigError(errors)
    chosen = [m for m in exp.methods if fr.methods is None or m.id in fr.methods]
    axes = list(fr.axes.items())
    out: list[Point] = []
    for method in chosen:
        for combo in itertools.product(*[list(choices.items()) for _, choices in axes]):
            labels = {name: label for (name, _), (label, _) in zip(axes, combo, strict=True)}
            tree = method.tree
            for _label, overrides in combo:
                tree = merge(tree, overrides)
            ident = "-".join([method.id, *[_slug(label) for label in labels.values()]])
            name = " / ".join([method.name, *labels.values()])
            per: dict[str, Method] = {}
            for scene in SCENES:
                extra = fr.scene_overrides.get(scene, {}).get(method.id, {})
                scene_tree = merge(tree, extra) if extra else tree
                try:
                    config = parse_config(scene_tree, exp.registry)
                except ConfigError as exc:
                    where = ", ".join(f"frontier.axes.{a}.{c}" for a, c in labels.items())
                    errors.extend(
                        f"{where or 'frontier'} on method {method.id}: {e}" for e in exc.errors
                    )
                    break
                per[scene] = Method(ident, name, None, scene_tree, config)
            else:
                out.append(Point(ident, name, method.id, labels, per))
    if errors:
        raise ConfigError(sorted(set(errors)))
    seen = [p.id for p in out]
    if len(set(seen)) != len(seen):
        raise ConfigError(
            ["frontier.axes: two points have the same id; give choices distinct labels"]
        )
    return out


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "x"


def grid_runs(exp: Experiment, n_points: int) -> int:
    fr = exp.spec.frontier
    assert fr is not None
    per = 0
    if "paper" in fr.scenes:
        per += 1
    if "monte-carlo" in fr.scenes:
        per += fr.runs
    if "sweep" in fr.scenes:
        sw = fr.sweep
        cells = len(sw.speeds_m_s) * len(sw.latencies_ms)
        per += cells * sum(1 if m == 0 else sw.runs for m in sw.miss_rates)
        per += cells * (sw.walk.near_miss_px is not None)
    return per * n_points


# --- one point on every scene ------------------------------------------------------------


def encounter_bounds(
    run: RunResult, fps: float, latency_s: float, needed_full_s: float
) -> list[dict[str, Any]]:
    """Per critical encounter: how long someone was in view before it, and whether an arm at
    full speed when they appeared could be at rest at the entry."""
    out = []
    for enc, detail in zip(run.critical, run.metrics["car"].get("detail", []), strict=False):
        lead = next(
            (
                enc.start - a.start
                for a in run.attention
                if a.start <= enc.start + 1e-9 <= a.end + 2e-9
            ),
            0.0,
        )
        out.append(
            {
                "start": round(enc.start, 4),
                "lead_s": round(lead, 4),
                "needed_s": round(needed_full_s, 4),
                "possible": lead >= needed_full_s - 1e-9,
                "avoided": bool(detail["avoided"]),
            }
        )
    return out


def _needed(exp: Experiment, method: Method, fps: float, latency_s: float) -> float:
    return needed_s(fps, latency_s, arm_numbers(method.config))


def _fps(run: RunResult) -> float:
    """The scene's frame rate, from the frame times the run logged."""
    t = np.asarray(run.log.t)
    return 1.0 / float(np.median(np.diff(t))) if t.size > 1 else 30.0


def _latency_s(config: Any) -> float:
    """The scene's simulated delay (the scenario source's latency_s; 0 for other sources)."""
    source = config.stages["source"].settings
    return float(getattr(source, "latency_s", 0.0) or 0.0)


def _car(bounds: list[dict[str, Any]]) -> dict[str, Any]:
    possible = [b for b in bounds if b["possible"]]
    avoided = sum(b["avoided"] for b in possible)
    return {
        "encounters": len(bounds),
        "possible": len(possible),
        "avoided": avoided,
        "car": avoided / len(possible) if possible else None,
        "impossible_avoided": sum(b["avoided"] for b in bounds if not b["possible"]),
    }


def run_point(exp: Experiment, point: Point, progress: Callable[[int], None]) -> dict[str, Any]:
    """A point on every scene of `frontier.scenes`, with no reaction budget."""
    from . import random_scene, randomised, run_method

    fr = exp.spec.frontier
    assert fr is not None
    exp0 = dataclasses.replace(exp, spec=exp.spec.model_copy(update={"reaction_budget_s": 0.0}))
    row: dict[str, Any] = {"id": point.id, "name": point.name, "base": point.base, **point.choices}
    row["choices"] = dict(point.choices)
    if "paper" in fr.scenes:
        method = point.methods["paper"]
        run = run_method(exp0, method)
        m = run.metrics
        fps = _fps(run)
        needed = _needed(exp0, method, fps, _latency_s(method.config))
        bounds = encounter_bounds(run, fps, 0.0, needed)
        ideal = m["oe"]["ideal_s"]
        critical = sum(c.end - c.start for c in run.critical)
        row["paper"] = {
            "oe": m["oe"]["oe"],
            "completed": m["oe"]["completed"],
            "oe_bound": ideal / (ideal + critical) if critical else 1.0,
            "critical_s": critical,
            "stop_s": m["stops"]["total_s"],
            "stops": m["stops"]["count"],
            "slow_s": m["slow"]["total_s"],
            "smoothness": {
                k: m["smoothness"][k]
                for k in ("max_dv", "max_dv_moving", "rms_jerk_moving", "reissue_step_max")
            },
            "bounds": bounds,
            **_car(bounds),
        }
        progress(1)
    if "monte-carlo" in fr.scenes and fr.runs:
        method = point.methods["monte-carlo"]
        bounds, oes, max_dv = [], [], []
        for r in range(fr.runs):
            rng = np.random.default_rng([fr.seed, r])
            scene = random_scene(exp0, fr.seed * 100_003 + r)
            miss = float(rng.uniform(*exp.spec.monte_carlo.miss_rate))
            detector = {"seed": int(rng.integers(2**31)), "miss_rate": miss}
            config = randomised(exp0, method, scene, detector, {}, "frontier monte-carlo")
            run = run_method(exp0, method, config)
            fps = _fps(run)
            needed = _needed(exp0, method, fps, _latency_s(config))
            bounds += encounter_bounds(run, fps, 0.0, needed)
            oe = run.metrics["oe"]
            oes.append(oe["oe"] if oe["completed"] else None)
            max_dv.append(run.metrics["smoothness"]["max_dv"])
            progress(1)
        done = [v for v in oes if v is not None]
        row["monte_carlo"] = {
            "runs": fr.runs,
            "oe_mean": float(np.mean(done)) if done else None,
            "oe_std": float(np.std(done, ddof=1)) if len(done) > 1 else 0.0,
            "completed": len(done),
            "max_dv": max((v for v in max_dv if v is not None), default=None),
            **_car(bounds),
        }
    if "sweep" in fr.scenes:
        row["sweep"] = _sweep(exp0, point, progress)
    return row


def _sweep(exp0: Experiment, point: Point, progress: Callable[[int], None]) -> dict[str, Any]:
    from . import SweepConfig
    from .prediction import sweep_prediction

    fr = exp0.spec.frontier
    assert fr is not None
    s = fr.sweep
    sweep = SweepConfig(
        miss_rates=s.miss_rates,
        methods=[point.id],
        runs=s.runs,
        speeds_m_s=s.speeds_m_s,
        px_per_m=s.px_per_m,
        latencies_ms=s.latencies_ms,
        walk=s.walk,
        horizon="needed",
    )
    spec = exp0.spec.model_copy(update={"cycles": s.cycles, "sweep": sweep})
    exp_s = dataclasses.replace(exp0, spec=spec, methods=[point.methods["sweep"]])
    result = sweep_prediction(exp_s, s.runs, progress)
    score = goal(result)[point.id]
    possible = {(b["speed_m_s"], b["latency_ms"]) for b in result["bounds"] if b["possible"]}
    cells = [p for p in result["points"] if (p["speed_m_s"], p["latency_ms"]) in possible]
    encounters = sum(p["encounters"] for p in cells)
    avoided = sum(p["avoided"] for p in cells)
    oes = [p["oe"] for p in result["points"] if p["oe"] is not None]
    near = result["near_miss"]
    return {
        "cells": len(result["points"]),
        "possible_cells": score["possible_cells"],
        "car_100_cells": score["car_100"],
        "failed": score["failed"],
        "possible": encounters,
        "avoided": avoided,
        "encounters": sum(p["encounters"] for p in result["points"]),
        "car": avoided / encounters if encounters else None,
        "oe_mean": float(np.mean(oes)) if oes else None,
        "near_miss": {
            "runs": len(near),
            "false_stops": sum(n["stops"] for n in near),
            "stop_s": sum(n["stop_s"] for n in near),
            "oe_mean": float(np.mean([n["oe"] for n in near if n["oe"] is not None]))
            if any(n["oe"] is not None for n in near)
            else None,
        },
        "points": result["points"],
        "bounds": result["bounds"],
        "near": near,
    }


# --- the front -----------------------------------------------------------------------------


def car_all(row: dict[str, Any]) -> float | None:
    """CAR over every physically possible encounter of every scene the point ran on."""
    possible = avoided = 0
    for scene in ("paper", "monte_carlo", "sweep"):
        if scene in row:
            possible += row[scene]["possible"]
            avoided += row[scene]["avoided"]
    return avoided / possible if possible else None


def is_safe(row: dict[str, Any]) -> bool:
    """CAR 100 % on every scene that has a possible encounter (and at least one does)."""
    cars = [row[s]["car"] for s in ("paper", "monte_carlo", "sweep") if s in row]
    known = [c for c in cars if c is not None]
    return bool(known) and all(c == 1.0 for c in known)


def pareto(rows: list[dict[str, Any]]) -> list[str]:
    """Ids of the points no other point beats on both OE (the file's scene) and CAR."""
    scored = [
        (r["id"], r["paper"]["oe"], r["car_all"])
        for r in rows
        if r.get("paper", {}).get("oe") is not None and r["car_all"] is not None
    ]
    front = []
    for ident, oe, car in scored:
        beaten = any(
            o >= oe and c >= car and (o > oe or c > car) for other, o, c in scored if other != ident
        )
        if not beaten:
            front.append(ident)
    return front


def run_frontier(
    exp: Experiment, pts: list[Point], progress: Callable[[int], None]
) -> dict[str, Any]:
    rows = [run_point(exp, p, progress) for p in pts]
    for row in rows:
        row["car_all"] = car_all(row)
        row["safe"] = is_safe(row)
    front = set(pareto(rows))
    for row in rows:
        row["front"] = row["id"] in front
    fr = exp.spec.frontier
    assert fr is not None
    return {"scenes": list(fr.scenes), "runs": fr.runs, "seed": fr.seed, "points": rows}


# --- reporting ------------------------------------------------------------------------------


def _pct(v: float | None, digits: int = 1) -> str:
    if v is None:
        return "n/a"
    return f"{100 * v:.0f} %" if v in (0.0, 1.0) else f"{100 * v:.{digits}f} %"


def _car_text(scene: dict[str, Any] | None) -> str:
    if scene is None:
        return "-"
    text = f"{_pct(scene['car'])} ({scene['avoided']}/{scene['possible']})"
    if scene["encounters"] != scene["possible"]:
        text += f" +{scene['encounters'] - scene['possible']} imp."
    return text


def markdown(result: dict[str, Any]) -> str:
    """The frontier table: one row per point, front first, then by OE."""
    rows = sorted(
        result["points"],
        key=lambda r: (not r["front"], -(r.get("paper", {}).get("oe") or 0.0)),
    )
    head = [
        "point",
        "front",
        "safe",
        "OE paper",
        "bound",
        "CAR paper",
        "CAR Monte-Carlo",
        "CAR sweep (possible cells)",
        "OE MC",
        "OE sweep",
        "near miss: false STOPs (s)",
        "max abs dv",
        "max abs dv moving",
        "RMS jerk moving",
    ]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        paper, mc, sw = r.get("paper"), r.get("monte_carlo"), r.get("sweep")
        sm = (paper or {}).get("smoothness", {})
        cells = f" [{sw['car_100_cells']}/{sw['possible_cells']} cells]" if sw else ""
        near = sw["near_miss"] if sw else None
        out.append(
            "| "
            + " | ".join(
                [
                    f"{r['name']} (`{r['id']}`)",
                    "**front**" if r["front"] else "",
                    "yes" if r["safe"] else "no",
                    _pct(paper["oe"]) if paper else "-",
                    _pct(paper["oe_bound"]) if paper else "-",
                    _car_text(paper),
                    _car_text(mc),
                    _car_text(sw) + cells,
                    _pct(mc["oe_mean"]) if mc else "-",
                    _pct(sw["oe_mean"]) if sw else "-",
                    f"{near['false_stops']} ({near['stop_s']:.1f})" if near else "-",
                    "n/a" if sm.get("max_dv") is None else f"{sm['max_dv']:.5f}",
                    "n/a" if sm.get("max_dv_moving") is None else f"{sm['max_dv_moving']:.5f}",
                    "n/a" if sm.get("rms_jerk_moving") is None else f"{sm['rms_jerk_moving']:.2f}",
                ]
            )
            + " |"
        )
    return "\n".join(out)


def figure(result: dict[str, Any], path: Path) -> Path:
    """Left: OE on the file's scene against CAR over every possible encounter, the front
    joined. Right: the safe points only, OE on the file's scene against OE over the
    Monte-Carlo scenes (where CAR cannot tell them apart)."""
    from .plots import _pyplot

    plt = _pyplot()
    rows = [r for r in result["points"] if r.get("paper", {}).get("oe") is not None]
    fig, (ax, right) = plt.subplots(1, 2, figsize=(13, 5.5))
    for r in rows:
        x, y = 100 * r["paper"]["oe"], 100 * (r["car_all"] or 0.0)
        colour = "#2e7d32" if r["safe"] else "#c62828"
        ax.scatter(
            [x],
            [y],
            s=90 if r["front"] else 30,
            marker="*" if r["front"] else "o",
            facecolors=colour if r["safe"] else "none",
            edgecolors=colour,
            zorder=3,
        )
        if r["front"] or not r["safe"]:
            ax.annotate(r["id"], (x, y), fontsize=7, xytext=(4, -10), textcoords="offset points")
    front = sorted((r for r in rows if r["front"]), key=lambda r: r["paper"]["oe"])
    if len(front) > 1:
        ax.plot(
            [100 * r["paper"]["oe"] for r in front],
            [100 * (r["car_all"] or 0.0) for r in front],
            "k--",
            lw=1,
            label="Pareto front",
        )
    for b in sorted({round(r["paper"]["oe_bound"], 6) for r in rows}):
        for a in (ax, right):
            a.axvline(100 * b, color="grey", lw=1, ls=":", label=f"OE bound {100 * b:.1f} %")
    ax.scatter([], [], marker="*", s=90, color="#2e7d32", label="on the front")
    ax.scatter([], [], color="#2e7d32", label="safe: CAR 100 % on every scene")
    ax.scatter([], [], facecolors="none", edgecolors="#c62828", label="not safe")
    ax.set_xlabel("OE on the paper's scene (%)")
    ax.set_ylabel("CAR, no reaction budget, every possible encounter (%)")
    ax.set_title("OE against collision avoidance, every point")
    ax.legend(fontsize=7, loc="center left")
    safe = [r for r in rows if r["safe"] and r.get("monte_carlo", {}).get("oe_mean") is not None]
    for r in safe:
        x, y = 100 * r["paper"]["oe"], 100 * r["monte_carlo"]["oe_mean"]
        right.scatter(
            [x],
            [y],
            s=90 if r["front"] else 30,
            marker="*" if r["front"] else "o",
            color="#2e7d32",
            zorder=3,
        )
        right.annotate(r["id"], (x, y), fontsize=6, xytext=(4, 2), textcoords="offset points")
    right.set_xlabel("OE on the paper's scene (%)")
    right.set_ylabel("mean OE over the Monte-Carlo scenes (%)")
    right.set_title("the safe points")
    for a in (ax, right):
        a.grid(alpha=0.3)
    fig.suptitle("The productivity frontier (CAR with no reaction budget)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_docs(doc: Path, text: str) -> None:
    """Replace the block between the frontier markers of `doc` with `text`."""
    body = doc.read_text(encoding="utf-8")
    start, end = body.find(MARK_START), body.find(MARK_END)
    if start < 0 or end < start:
        raise ConfigError([f"frontier.docs: {doc} has no block {MARK_START} ... {MARK_END}"])
    body = body[: start + len(MARK_START)] + "\n" + text + "\n" + body[end:]
    doc.write_text(body, encoding="utf-8")


def check_invariants(result: dict[str, Any]) -> list[str]:
    """What the front promises; an empty list when it holds (the test asserts this)."""
    problems = []
    rows = result["points"]
    for r in rows:
        cars = [r[s]["car"] for s in ("paper", "monte_carlo", "sweep") if s in r]
        if r["safe"] and any(c is not None and c < 1.0 for c in cars):
            problems.append(f"{r['id']}: called safe with CAR {cars}")
        paper = r.get("paper")
        if paper and paper["oe"] is not None and paper["oe"] > paper["oe_bound"] + 1e-9:
            problems.append(
                f"{r['id']}: OE {paper['oe']:.4f} above the bound {paper['oe_bound']:.4f}"
            )
    front = {r["id"] for r in rows if r["front"]}
    scored = [
        r for r in rows if r.get("paper", {}).get("oe") is not None and r["car_all"] is not None
    ]
    for r in scored:
        beaten = [
            o["id"]
            for o in scored
            if o["paper"]["oe"] >= r["paper"]["oe"]
            and o["car_all"] >= r["car_all"]
            and (o["paper"]["oe"] > r["paper"]["oe"] or o["car_all"] > r["car_all"])
        ]
        if (r["id"] in front) == bool(beaten):
            problems.append(f"{r['id']}: front {r['id'] in front} but beaten by {beaten}")
    return problems


def mode_name(level: int) -> str:
    return str(Mode(level))
