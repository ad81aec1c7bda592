"""`fencekit experiment CONFIG`: compare methods on one scene, as in the paper's Table I.

An experiment file names a scene (a `scenario` file or any `source`), a `base`
pipeline config and a list of `methods`, each a set of overrides of base sections.
Every method's config goes through `parse_config`, so its errors name YAML paths
such as `methods[1].optimizer.beta`. Each method runs the real Pipeline on the
simulated clock; metrics (docs/METRICS.md) come from the per-frame results and the
arm's 500 Hz trace. See docs/EXPERIMENT.md.
"""

from __future__ import annotations

import json
import logging
import math
import re
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import click
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from fencekit import hookimpl
from fencekit.config import (
    PLAIN_SECTIONS,
    PLUGIN_SECTIONS,
    SECTION_DEFAULTS,
    Config,
    ConfigError,
    format_errors,
    parse_config,
    read_yaml,
)
from fencekit.errors import user_errors
from fencekit.pipeline import Pipeline, build_stages
from fencekit.registry import Registry, load_registry
from fencekit.types import FencekitError, Mode, Zoner

from .frontier import FrontierConfig
from .frontier import points as frontier_points
from .metrics import (
    ArmTrace,
    FrameLog,
    Interval,
    TruthAt,
    collision_avoidance,
    entries,
    latency,
    operational_efficiency,
    phases,
    smoothness,
    truth_intervals,
)
from .prediction import WalkConfig, grid_size, sweep_prediction, walk_errors
from .prediction import markdown as prediction_markdown

PAPER_NOTE = "paper: UR16e + Jetson Orin Nano (GPU), real camera and person"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PaperRow(_Model):
    """The paper's Table I row for a method, printed beside ours (percent, ms, percent)."""

    oe: float | None = None
    sl_ms: float | None = None
    car: float | None = None


Range = tuple[float, float]


class MonteCarloConfig(_Model):
    """Random scenes for `--runs N`: people walking in and out, detector miss rates."""

    duration_s: float = Field(
        120.0, gt=0, description="people enter within the first 70 % of this and then leave"
    )
    width: int = Field(1280, gt=0, le=16384)
    height: int = Field(720, gt=0, le=16384)
    fps: float = Field(30.0, gt=0, le=1000)
    people: tuple[int, int] = Field((1, 3), description="people per scene, min and max")
    stops: tuple[int, int] = Field((1, 3), description="places each person stops at")
    dwell_s: Range = (1.0, 8.0)
    speed_px_s: Range = (200.0, 500.0)
    miss_rate: Range = Field((0.0, 0.10), description="detector miss rate, uniform per run")

    @model_validator(mode="after")
    def _ordered(self) -> MonteCarloConfig:
        for name in ("people", "stops", "dwell_s", "speed_px_s", "miss_rate"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be [min, max] with 0 <= min <= max")
        if self.miss_rate[1] > 1:
            raise ValueError("miss_rate must lie in [0, 1]")
        return self


class SweepConfig(_Model):
    """`--sweep-miss`: collision avoidance as the miss rate grows, per stop_release_s;
    `--sweep-prediction`: CAR and OE per walking speed x detector latency x miss rate."""

    miss_rates: list[float] = Field(
        default_factory=lambda: [0.0, 0.05, 0.1, 0.2, 0.3], min_length=1
    )
    stop_release_s: list[float] = Field(default_factory=lambda: [0.0, 1.0], min_length=1)
    methods: list[str] | None = Field(None, description="method ids; default every method")
    runs: int = Field(
        4,
        ge=1,
        le=1000,
        description="random scenes per point (--sweep-miss); detector seeds per cell with misses "
        "(--sweep-prediction); --runs overrides",
    )
    speeds_m_s: list[float] = Field(
        default_factory=lambda: [0.5, 1.0, 1.6, 2.0],
        min_length=1,
        description="--sweep-prediction: walking speeds (ISO 13855 assumes 1.6 m/s)",
    )
    px_per_m: float = Field(320.0, description="image scale on the walking line, px per metre")
    latencies_ms: list[float] = Field(
        default_factory=lambda: [0.0, 50.0, 100.0, 200.0, 300.0],
        min_length=1,
        description="simulated detector latency, ms: the scenario source's latency_s, so it "
        "is in every frame's age",
    )
    walk: WalkConfig = Field(default_factory=WalkConfig)
    horizon: Literal["auto", "needed", "method"] = Field(
        "needed",
        description="auto: a predicting tracker's horizon_s is auto (the measured latency) with "
        "stopping_time_s = the bound's needed time less the latency + horizon_margin_frames; "
        "needed: horizon_s is set per cell to the bound's needed time + horizon_margin_frames; "
        "method: as the method says",
    )
    horizon_margin_frames: float = Field(1.0, ge=0, le=100, allow_inf_nan=False)
    horizon_scale: dict[str, float] = Field(
        default_factory=dict,
        description="per method id: horizon_s = scale x needed + margin (default scale 1)",
    )

    @model_validator(mode="after")
    def _valid(self) -> SweepConfig:
        if not all(0 <= m <= 1 for m in self.miss_rates):
            raise ValueError("miss_rates must lie in [0, 1]")
        if not all(r >= 0 for r in self.stop_release_s):
            raise ValueError("stop_release_s values must be >= 0")
        return self


class ExperimentConfig(_Model):
    name: str = "experiment"
    scenario: str | None = Field(None, description="scenario file, relative to this file")
    source: dict[str, Any] | str | None = Field(None, description="any source section instead")
    cycles: int = Field(6, ge=1, le=1000, description="A -> B -> A cycles to complete")
    time_limit_s: float | None = Field(
        None, gt=0, allow_inf_nan=False, description="simulated seconds; default 4x the ideal"
    )
    reaction_budget_s: float = Field(0.5, ge=0, allow_inf_nan=False)
    standstill_rad_s: float = Field(1e-3, gt=0, allow_inf_nan=False)
    truth_zoner: dict[str, Any] | str = Field(
        "vertical-three", description="the physical zones for ground truth (a zoner section)"
    )
    base: dict[str, Any] = Field(default_factory=dict)
    methods: list[dict[str, Any]] = Field(min_length=1)
    pairs: list[tuple[str, str]] = Field(default_factory=list)
    events: bool = Field(False, description="write each method's events (changes) to the output")
    monte_carlo: MonteCarloConfig = Field(default_factory=MonteCarloConfig)
    sweep: SweepConfig = Field(default_factory=SweepConfig)
    frontier: FrontierConfig | None = Field(
        None, description="--frontier: the grid of methods and settings (docs/EXPERIMENT.md)"
    )


@dataclass
class Method:
    id: str
    name: str
    paper: PaperRow | None
    tree: dict[str, Any]
    config: Config


@dataclass
class Experiment:
    spec: ExperimentConfig
    methods: list[Method]
    truth_zoner: Zoner
    registry: Registry
    path: Path
    via_scenario: bool

    @property
    def legs(self) -> int:
        return 2 * self.spec.cycles

    def time_limit(self, method: Method) -> float:
        ideal = self.legs * method.config.motion.d_normal
        return self.spec.time_limit_s or 4 * ideal


@dataclass
class RunResult:
    method: Method
    log: FrameLog
    trace: ArmTrace | None
    metrics: dict[str, Any]
    attention: list[Interval] = field(default_factory=list)
    critical: list[Interval] = field(default_factory=list)


# --- configuration -------------------------------------------------------------------


def load_experiment(path: str | Path, registry: Registry) -> Experiment:
    """Read and validate an experiment file and every method's pipeline config."""
    path = Path(path)
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError([f"{path}: an experiment file must be a mapping"])
    try:
        spec = ExperimentConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_errors(exc)) from None
    errors: list[str] = []
    base, via_scenario = _base_tree(spec, path, errors)
    if errors:
        raise ConfigError(errors)
    try:
        parse_config(base, registry)
    except ConfigError as exc:
        raise ConfigError([_base_path(line, via_scenario) for line in exc.errors]) from None
    methods = [
        m for i, raw in enumerate(spec.methods) if (m := _method(i, raw, base, registry, errors))
    ]
    zoner = _truth_zoner(spec, registry, errors)
    _check_ids(spec, methods, errors)
    if errors:
        raise ConfigError(errors)
    assert zoner is not None
    return Experiment(spec, methods, zoner, registry, path, via_scenario)


def _base_tree(
    spec: ExperimentConfig, path: Path, errors: list[str]
) -> tuple[dict[str, Any], bool]:
    if (spec.scenario is None) == (spec.source is None):
        errors.append("scenario: give exactly one of `scenario` (a scenario file) or `source`")
        return {}, False
    if "source" in spec.base:
        errors.append("base.source: the scene is given at the top level (`scenario` or `source`)")
    if spec.scenario is not None:
        scene = Path(spec.scenario)
        scene = scene if scene.is_absolute() else path.parent / scene
        source: Any = {"plugin": "scenario", "path": str(scene)}
    else:
        source = spec.source
    tree = {"source": source, **spec.base}
    plugin = source if isinstance(source, str) else (source or {}).get("plugin")
    tree.setdefault("robot", {"plugin": "sim"})
    if plugin == "scenario":
        tree.setdefault("detector", {"plugin": "simulated"})
        tree.setdefault("runtime", {"capture_thread": False})
    return tree, spec.scenario is not None


def _base_path(line: str, via_scenario: bool) -> str:
    if line.startswith("source"):
        return "scenario" + line[len("source") :] if via_scenario else line
    return f"base.{line}"


def _method(
    i: int, raw: dict[str, Any], base: dict[str, Any], registry: Registry, errors: list[str]
) -> Method | None:
    where = f"methods[{i}]"
    overrides = {k: v for k, v in raw.items() if k not in ("name", "id", "paper")}
    name = raw.get("name")
    if not isinstance(name, str) or not name.strip():
        errors.append(f"{where}.name: required, a label for the table")
        return None
    paper = None
    if raw.get("paper") is not None:
        try:
            paper = PaperRow.model_validate(raw["paper"])
        except ValidationError as exc:
            errors.extend(format_errors(exc, (where, "paper")))
    tree = merge(base, overrides)
    try:
        config = parse_config(tree, registry)
    except ConfigError as exc:
        for line in exc.errors:
            section = re.split(r"[.:]", line, maxsplit=1)[0]
            errors.append(f"{where}.{line}" if section in overrides else _base_path(line, False))
        return None
    ident = str(raw.get("id") or _slug(name))
    return Method(ident, name, paper, tree, config)


def merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Base sections with a method's overrides: keys merge unless the plugin changes."""
    out = dict(base)
    for section, value in overrides.items():
        if section in PLUGIN_SECTIONS:
            current = _as_section(out.get(section, SECTION_DEFAULTS.get(section)))
            new = _as_section(value)
            same = isinstance(new, dict) and new.get(
                "plugin", current.get("plugin")
            ) == current.get("plugin")
            out[section] = {**current, **new} if same and isinstance(current, dict) else value
        elif section in PLAIN_SECTIONS and isinstance(value, dict):
            out[section] = {**(out.get(section) or {}), **value}
        else:
            out[section] = value
    return out


def _as_section(value: Any) -> Any:
    if isinstance(value, str):
        return {"plugin": value}
    return {} if value is None else value


def _truth_zoner(spec: ExperimentConfig, registry: Registry, errors: list[str]) -> Zoner | None:
    value = _as_section(spec.truth_zoner)
    info = registry.get("zoners", str(value.get("plugin")))
    if info is None:
        errors.append(
            f"truth_zoner.plugin: unknown zoner {value.get('plugin')!r}; "
            f"installed: {', '.join(registry.names('zoners'))}"
        )
        return None
    try:
        settings = info.settings_model.model_validate(
            {k: v for k, v in value.items() if k != "plugin"}
        )
    except ValidationError as exc:
        errors.extend(format_errors(exc, ("truth_zoner",)))
        return None
    zoner: Zoner = info.build(settings)
    return zoner


def _check_ids(spec: ExperimentConfig, methods: list[Method], errors: list[str]) -> None:
    ids = [m.id for m in methods]
    for ident in {i for i in ids if ids.count(i) > 1}:
        errors.append(f"methods: id {ident!r} is used twice; give each method a distinct `id`")
    for k, pair in enumerate(spec.pairs):
        for side in pair:
            if methods and side not in ids:
                errors.append(f"pairs[{k}]: unknown method id {side!r}; ids: {', '.join(ids)}")
    for k, ident in enumerate(spec.sweep.methods or []):
        if methods and ident not in ids:
            errors.append(f"sweep.methods[{k}]: unknown method id {ident!r}; ids: {', '.join(ids)}")
    for ident, scale in spec.sweep.horizon_scale.items():
        if methods and ident not in ids:
            errors.append(f"sweep.horizon_scale.{ident}: unknown method id; ids: {', '.join(ids)}")
        elif not (math.isfinite(scale) and scale > 0):
            errors.append(f"sweep.horizon_scale.{ident}: must be > 0, got {scale:g}")


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-") or "method"


# --- running ---------------------------------------------------------------------------


def run_method(exp: Experiment, method: Method, config: Config | None = None) -> RunResult:
    """One pipeline run until the arm completes its cycles, the source ends or the limit."""
    config = config or method.config
    stages = build_stages(config)
    truth_at: TruthAt | None = getattr(stages.source, "truth_at", None)
    log = FrameLog(exp.truth_zoner, truth_at)
    limit = exp.time_limit(method)
    pipeline = Pipeline(config, stages=stages)
    scene_end = float(getattr(stages.source, "people_until", 0.0))

    def on_frame(result: Any) -> None:
        log(result)
        if result.robot.legs_completed >= exp.legs and result.now >= scene_end:
            pipeline.request_stop(f"{exp.spec.cycles} cycles complete")
        elif result.now >= limit:
            pipeline.request_stop(f"time limit {limit:g} s reached")

    pipeline.on_frame = on_frame
    summary = pipeline.run()
    trace = _trace(stages.robot)
    result = RunResult(method, log, trace, {})
    result.metrics = measure(exp, config, result, truth_at)
    result.metrics["end"] = summary.get("end")
    return result


def _trace(robot: object) -> ArmTrace | None:
    get = getattr(robot, "trace", None)
    trace = get() if callable(get) else None
    return trace if isinstance(trace, ArmTrace) else None


def measure(
    exp: Experiment, config: Config, run: RunResult, truth_at: TruthAt | None
) -> dict[str, Any]:
    log, trace = run.log, run.trace
    t_end = log.t[-1] if log.t else 0.0
    oe = operational_efficiency(trace, exp.legs, config.motion.d_normal, t_end)
    out: dict[str, Any] = {"oe": oe}
    if log.has_truth:
        run.attention = truth_intervals(log, truth_at, Mode.SLOW)
        run.critical = truth_intervals(log, truth_at, Mode.STOP)
        out["car"] = collision_avoidance(
            run.critical, trace, exp.spec.reaction_budget_s, exp.spec.standstill_rad_s
        )
        out["latency"] = latency(log, trace, entries(log, truth_at))
    else:
        out["car"] = {"car": None, "encounters": None, "reason": "no ground truth"}
        out["latency"] = {"sl_ms": None, "reason": "no ground truth"}
    compute = np.asarray(log.compute_ms) if log.compute_ms else np.zeros(1)
    out["compute_ms"] = {
        "mean": float(compute.mean()),
        "p99": float(np.percentile(compute, 99)),
    }
    out["stops"] = phases(log, Mode.STOP)
    out["slow"] = phases(log, Mode.SLOW)
    out["smoothness"] = smoothness(trace, oe["t_complete"])
    out["commands"] = [c.as_dict() for c in log.commands]
    out["d_sequence"] = [round(c.duration, 4) for c in log.commands if c.duration is not None]
    out["legs"] = [round(t, 4) for t in trace.legs] if trace else []
    out["frames"] = len(log.t)
    out["config_sha256"] = config.sha256
    return out


@contextmanager
def _quiet_pipeline() -> Iterator[None]:
    """The pipeline logs every mode change; an experiment prints a table instead."""
    logger = logging.getLogger("fencekit")
    previous = logger.level
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
        logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(previous)


def run_all(exp: Experiment, out: Path | None = None) -> list[RunResult]:
    results = []
    for method in exp.methods:
        config = method.config
        if out is not None and exp.spec.events:
            config = config.with_telemetry(
                events=str(out / f"events-{method.id}.jsonl"), every="change"
            )
        results.append(run_method(exp, method, config))
    return results


# --- Monte-Carlo and the miss-rate sweep ---------------------------------------------


def random_scene(exp: Experiment, seed: int) -> dict[str, Any]:
    """A seeded random scenario source section (people walking in and out)."""
    info = exp.registry.get("sources", "scenario")
    generate: Callable[..., list[dict[str, Any]]] | None = getattr(
        info.factory if info else None, "random_people", None
    )
    if generate is None:
        raise FencekitError("monte-carlo: needs the `scenario` source plugin (random_people)")
    mc = exp.spec.monte_carlo
    width, height = mc.width, mc.height
    people = generate(
        seed,
        duration=mc.duration_s,
        width=width,
        height=height,
        people=mc.people,
        stops=mc.stops,
        dwell_s=mc.dwell_s,
        speed_px_s=mc.speed_px_s,
    )
    return {
        "plugin": "scenario",
        "people": people,
        "duration": max(mc.duration_s, exp.time_limit(exp.methods[0])),
        "width": width,
        "height": height,
        "fps": mc.fps,
    }


def randomised(
    exp: Experiment,
    method: Method,
    scene: dict[str, Any],
    detector: dict[str, Any],
    extra: dict[str, Any],
    label: str = "monte-carlo",
) -> Config:
    tree = merge(method.tree, {"detector": detector, **extra}) | {"source": scene}
    if _as_section(tree.get("detector")).get("plugin") != "simulated":
        raise FencekitError(f"{label}: method {method.id!r} must use the simulated detector")
    try:
        return parse_config(tree, exp.registry)
    except ConfigError as exc:
        raise ConfigError([f"{label}, method {method.id}: {e}" for e in exc.errors]) from None


def monte_carlo(
    exp: Experiment, runs: int, seed: int, progress: Callable[[int], None]
) -> dict[str, Any]:
    """Every method on the same N random scenes and detector seeds; mean and spread."""
    per: dict[str, list[dict[str, Any]]] = {m.id: [] for m in exp.methods}
    for r in range(runs):
        rng = np.random.default_rng([seed, r])
        scene = random_scene(exp, seed * 100_003 + r)
        miss = float(rng.uniform(*exp.spec.monte_carlo.miss_rate))
        detector = {"seed": int(rng.integers(2**31)), "miss_rate": miss}
        for method in exp.methods:
            config = randomised(exp, method, scene, detector, {})
            metrics = run_method(exp, method, config).metrics
            per[method.id].append(_brief(metrics) | {"miss_rate": miss, "run": r})
            progress(1)
    return {
        "runs": runs,
        "seed": seed,
        "methods": {m.id: {"name": m.name, **_spread(per[m.id])} for m in exp.methods},
        "paired_oe": _paired(per),
        "per_run": per,
    }


def _paired(per: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """OE of each method minus each earlier one, scene by scene (same scenes, same seeds)."""
    ids = list(per)
    out = []
    for i, a in enumerate(ids):
        for b in ids[i + 1 :]:
            diff = np.array(
                [
                    rb["oe"] - ra["oe"]
                    for ra, rb in zip(per[a], per[b], strict=True)
                    if ra["oe"] is not None and rb["oe"] is not None
                ]
            )
            if diff.size:
                out.append(
                    {
                        "a": a,
                        "b": b,
                        "mean": float(diff.mean()),
                        "std": float(diff.std(ddof=1)) if diff.size > 1 else 0.0,
                        "b_better": int((diff > 1e-9).sum()),
                        "b_worse": int((diff < -1e-9).sum()),
                        "n": int(diff.size),
                    }
                )
    return out


def sweep_miss(
    exp: Experiment, runs: int, seed: int, progress: Callable[[int], None]
) -> dict[str, Any]:
    """Pooled CAR per (method, stop_release_s, miss rate) over the same random scenes."""
    sw = exp.spec.sweep
    chosen = [m for m in exp.methods if sw.methods is None or m.id in sw.methods]
    points = []
    for method in chosen:
        for release in sw.stop_release_s:
            for miss in sw.miss_rates:
                avoided = encounters = restarts = 0
                for r in range(runs):
                    scene = random_scene(exp, seed * 100_003 + r)
                    detector = {"seed": seed + r, "miss_rate": miss}
                    extra = {"policy": {"stop_release_s": release}}
                    car = run_method(exp, method, randomised(exp, method, scene, detector, extra))
                    avoided += car.metrics["car"]["avoided"] or 0
                    encounters += car.metrics["car"]["encounters"] or 0
                    restarts += car.metrics["car"].get("restarts") or 0
                    progress(1)
                points.append(
                    {
                        "method": method.id,
                        "stop_release_s": release,
                        "miss_rate": miss,
                        "encounters": encounters,
                        "avoided": avoided,
                        "restarts": restarts,
                        "car": avoided / encounters if encounters else None,
                    }
                )
    return {"runs": runs, "seed": seed, "points": points}


def _brief(m: dict[str, Any]) -> dict[str, Any]:
    return {
        "oe": m["oe"]["oe"],
        "completed": m["oe"]["completed"],
        "car": m["car"]["car"],
        "encounters": m["car"]["encounters"],
        "avoided": m["car"]["avoided"],
        "sl_ms": m["latency"]["sl_ms"],
        "stops": m["stops"]["count"],
        "stop_s": m["stops"]["total_s"],
        "slow_s": m["slow"]["total_s"],
        "max_dv": m["smoothness"]["max_dv"],
        "max_dv_moving": m["smoothness"]["max_dv_moving"],
        "rms_jerk": m["smoothness"]["rms_jerk"],
        "rms_jerk_moving": m["smoothness"]["rms_jerk_moving"],
        "reissue_step_max": m["smoothness"]["reissue_step_max"],
        "restarts": m["car"].get("restarts"),
    }


_SPREAD_KEYS = (
    "oe",
    "car",
    "sl_ms",
    "stops",
    "stop_s",
    "slow_s",
    "max_dv",
    "max_dv_moving",
    "rms_jerk",
    "rms_jerk_moving",
    "reissue_step_max",
)


def _spread(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in _SPREAD_KEYS:
        values = np.array([r[key] for r in rows if r[key] is not None], dtype=float)
        out[key] = (
            {
                "mean": float(values.mean()),
                "std": float(values.std(ddof=1)) if values.size > 1 else 0.0,
                "min": float(values.min()),
                "max": float(values.max()),
                "n": int(values.size),
            }
            if values.size
            else None
        )
    out["restarts"] = sum(r["restarts"] or 0 for r in rows)
    encounters = sum(r["encounters"] or 0 for r in rows)
    avoided = sum(r["avoided"] or 0 for r in rows)
    out["car_pooled"] = avoided / encounters if encounters else None
    out["encounters"] = encounters
    out["completed"] = sum(bool(r["completed"]) for r in rows)
    return out


# --- reporting -------------------------------------------------------------------------


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f} %"


def _num(value: float | None, fmt: str = "{:.1f}", missing: str = "n/a") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return missing
    return fmt.format(value)


def _oe(oe: dict[str, Any]) -> str:
    if oe["completed"]:
        return _pct(oe["oe"])
    return f"n/a ({oe['legs']}/{oe['legs_target']} legs)"


def table(results: list[RunResult]) -> str:
    """Our numbers beside the paper's Table I, plus the extra metrics."""
    head = (
        "method",
        "OE",
        "paper",
        "SL ms",
        "paper",
        "CAR",
        "paper",
        "stops (s)",
        "slow (s)",
        "max|dv|",
        "RMS jerk",
        "jerk, moving",
        "re-issue dv",
    )
    rows = [head]
    for r in results:
        m, p = r.metrics, r.method.paper or PaperRow()
        car = m["car"]
        car_text = _pct(car["car"])
        if car.get("encounters"):
            restarts = f", {car['restarts']} restarts" if car.get("restarts") else ""
            car_text += f" ({car['avoided']}/{car['encounters']}{restarts})"
        rows.append(
            (
                r.method.name,
                _oe(m["oe"]),
                _num(p.oe, "{:.1f} %", "-"),
                _num(m["latency"]["sl_ms"]),
                _num(p.sl_ms, "{:.1f}", "-"),
                car_text,
                _num(p.car, "{:.0f} %", "-"),
                f"{m['stops']['count']} ({m['stops']['total_s']:.1f})",
                f"{m['slow']['count']} ({m['slow']['total_s']:.1f})",
                _num(m["smoothness"]["max_dv"], "{:.5f}"),
                _num(m["smoothness"]["rms_jerk"], "{:.2f}"),
                _num(m["smoothness"]["rms_jerk_moving"], "{:.2f}"),
                _num(m["smoothness"]["reissue_step_max"], "{:.3f}"),
            )
        )
    widths = [max(len(str(row[k])) for row in rows) for k in range(len(head))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    notes = [
        "OE = ideal time (legs x d_normal) / time to complete them (n/a: not completed).",
        "SL = true zone entry -> first control tick of the answering command (simulated time)"
        " + this machine's pipeline compute; " + PAPER_NOTE + ".",
        "CAR over critical-zone encounters (avoided/encounters). max|dv|: rad/s per 2 ms tick;"
        " RMS jerk: rad/s^3, fastest joint; 'moving' leaves out STOP decelerations;"
        " re-issue dv: largest speed change a re-issue of a running move asked for (rad/s).",
    ]
    return "\n".join([*lines, "", *notes])


def mc_table(mc: dict[str, Any]) -> str:
    lines = [f"Monte-Carlo: {mc['runs']} random scenes, seed {mc['seed']} (mean ± std)"]
    for ident, s in mc["methods"].items():
        parts = [f"  {s['name']:<18}"]
        for key, label, scale, fmt in (
            ("oe", "OE", 100, "{:.1f}±{:.1f} %"),
            ("sl_ms", "SL", 1, "{:.1f}±{:.1f} ms"),
            ("stop_s", "stop", 1, "{:.1f}±{:.1f} s"),
            ("rms_jerk_moving", "jerk(moving)", 1, "{:.2f}±{:.2f}"),
        ):
            v = s[key]
            parts.append(
                f"{label} "
                + ("n/a" if v is None else fmt.format(v["mean"] * scale, v["std"] * scale))
            )
        parts.append(f"CAR {_pct(s['car_pooled'])} of {s['encounters']} ({s['restarts']} restarts)")
        lines.append("  ".join(parts) + f"  [{ident}]")
    for p in mc.get("paired_oe", []):
        lines.append(
            f"  OE {p['b']} - {p['a']}: {100 * p['mean']:+.1f} ± {100 * p['std']:.1f} points"
            f" (better in {p['b_better']}, worse in {p['b_worse']} of {p['n']} scenes)"
        )
    return "\n".join(lines)


def sweep_table(sweep: dict[str, Any]) -> str:
    lines = [f"CAR vs miss rate ({sweep['runs']} scenes per point):"]
    for p in sweep["points"]:
        head = f"  {p['method']:<16} stop_release_s {p['stop_release_s']:<4g}"
        count = f"({p['avoided']}/{p['encounters']}, {p['restarts']} restarts)"
        lines.append(f"{head} miss {p['miss_rate']:<5g} CAR {_pct(p['car'])} {count}")
    return "\n".join(lines)


def write_results(
    exp: Experiment, out: Path, results: list[RunResult], extra: dict[str, Any]
) -> Path:
    data = {
        "experiment": exp.spec.name,
        "config": str(exp.path),
        "cycles": exp.spec.cycles,
        "reaction_budget_s": exp.spec.reaction_budget_s,
        "methods": [
            {
                "id": r.method.id,
                "name": r.method.name,
                "paper": r.method.paper.model_dump() if r.method.paper else None,
                "config": r.method.config.as_dict(),
                "truth": {
                    "attention_or_worse": [[i.start, i.end] for i in r.attention],
                    "critical": [[i.start, i.end] for i in r.critical],
                },
                **r.metrics,
            }
            for r in results
        ],
        **extra,
    }
    path = out / "results.json"
    path.write_text(json.dumps(data, indent=1, default=_json_default), encoding="utf-8")
    return path


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


# --- the command -----------------------------------------------------------------------


def _default_out() -> Path:
    return Path("runs") / time.strftime("experiment-%Y%m%d-%H%M%S")


def experiment_command() -> click.Command:
    """The `fencekit experiment CONFIG` command."""

    @click.command("experiment")
    @click.argument("config_path", metavar="CONFIG", type=click.Path(dir_okay=False))
    @click.option("--out", "out_dir", type=click.Path(file_okay=False), help="Output folder.")
    @click.option("--runs", type=click.IntRange(min=0), default=0, help="Monte-Carlo scenes.")
    @click.option("--seed", type=int, default=1, show_default=True, help="Monte-Carlo seed.")
    @click.option("--sweep-miss", is_flag=True, help="CAR vs detector miss rate (config: sweep).")
    @click.option(
        "--sweep-prediction",
        is_flag=True,
        help="CAR and OE vs walking speed x detector latency x miss rate, with the physical "
        "bound per cell (config: sweep; writes prediction-sweep.md and .png).",
    )
    @click.option(
        "--frontier",
        "frontier",
        is_flag=True,
        help="OE against CAR (no reaction budget) for every point of `frontier:` on the "
        "paper's scene, Monte-Carlo scenes and the sweep's walks; the Pareto front "
        "(writes frontier.md, frontier.png; rewrites frontier.docs' block if set).",
    )
    @click.option("--time-limit", type=click.FloatRange(min=0, min_open=True), help="Sim seconds.")
    @click.option("--no-figures", is_flag=True, help="Skip the PNG figures.")
    def experiment(
        config_path: str,
        out_dir: str | None,
        runs: int,
        seed: int,
        sweep_miss: bool,
        sweep_prediction: bool,
        frontier: bool,
        time_limit: float | None,
        no_figures: bool,
    ) -> None:
        """Run every method of the experiment CONFIG and compare them (docs/EXPERIMENT.md).

        Prints OE, SL and CAR beside the paper's Table I, writes results.json and figures
        to --out (default runs/experiment-<timestamp>). --runs N adds N random scenes;
        --sweep-miss adds collision avoidance vs detector miss rate; --sweep-prediction adds
        CAR and OE per walking speed, detector latency and miss rate for the `sweep.methods`
        (e.g. examples/prediction-sweep.yaml: zone+QP, with tracking, with prediction),
        with the physical bound per cell.
        """
        user_errors(_experiment)(
            config_path,
            out_dir,
            runs,
            seed,
            sweep_miss,
            time_limit,
            no_figures,
            sweep_prediction,
            frontier,
        )

    return experiment


def _experiment(
    config_path: str,
    out_dir: str | None,
    runs: int,
    seed: int,
    sweep: bool,
    time_limit: float | None,
    no_figures: bool,
    predict_sweep: bool = False,
    frontier: bool = False,
) -> None:
    registry = load_registry()
    for problem in registry.errors:
        click.echo(f"warning: {problem}", err=True)
    exp = load_experiment(config_path, registry)
    if time_limit is not None:
        exp.spec = exp.spec.model_copy(update={"time_limit_s": time_limit})
    if predict_sweep and (problems := walk_errors(exp)):
        raise ConfigError(problems)
    grid = None
    if frontier:
        if exp.spec.frontier is None:
            raise ConfigError(["frontier: --frontier needs a `frontier:` section in the file"])
        grid = frontier_points(exp)
    out = Path(out_dir) if out_dir else _default_out()
    out.mkdir(parents=True, exist_ok=True)
    extra: dict[str, Any] = {}
    with _quiet_pipeline():
        results = run_all(exp, out)
        n = len(results)
        click.echo(f"{exp.spec.name}: {n} method{'s' * (n != 1)}, {exp.spec.cycles} cycles")
        click.echo(table(results))
        if runs:
            extra["monte_carlo"] = _with_bar(
                "Monte-Carlo",
                runs * len(exp.methods),
                lambda tick: monte_carlo(exp, runs, seed, tick),
            )
            click.echo("\n" + mc_table(extra["monte_carlo"]))
        if sweep:
            n = runs or exp.spec.sweep.runs
            chosen = [
                m
                for m in exp.methods
                if exp.spec.sweep.methods is None or m.id in exp.spec.sweep.methods
            ]
            total = (
                n
                * len(chosen)
                * len(exp.spec.sweep.miss_rates)
                * len(exp.spec.sweep.stop_release_s)
            )
            extra["sweep_miss"] = _with_bar(
                "miss-rate sweep", total, lambda tick: sweep_miss(exp, n, seed, tick)
            )
            click.echo("\n" + sweep_table(extra["sweep_miss"]))
        if predict_sweep:
            n = runs or exp.spec.sweep.runs
            started = time.perf_counter()
            result = _with_bar(
                "prediction sweep",
                grid_size(exp, n),
                lambda tick: sweep_prediction(exp, n, tick),
            )
            result["wall_s"] = round(time.perf_counter() - started, 1)
            extra["sweep_prediction"] = result
            text = prediction_markdown(result)
            (out / "prediction-sweep.md").write_text(text + "\n", encoding="utf-8")
            click.echo(f"\nCAR and OE vs speed, latency, miss rate ({result['wall_s']:g} s):")
            click.echo(text)
        if grid is not None:
            extra["frontier"] = _frontier(exp, grid, out, no_figures)
    if not no_figures:
        from . import plots

        extra["figures"] = [str(p) for p in plots.write_all(exp, results, extra, out)]
    write_results(exp, out, results, extra)
    click.echo(f"\nresults and figures: {out}")


def _frontier(exp: Experiment, grid: list[Any], out: Path, no_figures: bool) -> dict[str, Any]:
    from . import frontier as fr

    started = time.perf_counter()
    result = _with_bar(
        "frontier",
        fr.grid_runs(exp, len(grid)),
        lambda tick: fr.run_frontier(exp, grid, tick),
    )
    result["wall_s"] = round(time.perf_counter() - started, 1)
    text = fr.markdown(result)
    (out / "frontier.md").write_text(text + "\n", encoding="utf-8")
    click.echo(f"\nThe frontier: {len(grid)} points ({result['wall_s']:g} s)")
    click.echo(text)
    spec = exp.spec.frontier
    assert spec is not None
    if not no_figures:
        fr.figure(result, out / "frontier.png")
        if spec.figure:
            fr.figure(result, exp.path.parent / spec.figure)
    if spec.docs:
        fr.write_docs(exp.path.parent / spec.docs, text)
    for problem in fr.check_invariants(result):
        click.echo(f"warning: frontier: {problem}", err=True)
    return result


def _with_bar(
    label: str, total: int, work: Callable[[Callable[[int], None]], dict[str, Any]]
) -> dict[str, Any]:
    with click.progressbar(length=total, label=label, file=sys.stderr) as bar:
        return work(bar.update)


@hookimpl
def register_commands(cli: click.Group) -> None:
    cli.add_command(experiment_command())
