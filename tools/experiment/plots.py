"""PNG figures for `fencekit experiment` (matplotlib, headless Agg backend)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from . import Experiment, RunResult

MODE_COLOURS = {0: "#4caf50", 1: "#ffb300", 2: "#e53935"}
MODE_NAMES = {0: "normal", 1: "slow", 2: "stop"}


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_all(
    exp: Experiment, results: list[RunResult], extra: dict[str, Any], out: Path
) -> list[Path]:
    """Every figure the experiment has data for; returns the files written."""
    by_id = {r.method.id: r for r in results}
    written = [speed_figure(results, out / "speed.png", f"{exp.spec.name}: every method")]
    for a, b in exp.spec.pairs:
        pair = [by_id[a], by_id[b]]
        title = (
            f"velocity with and without smoothing: {by_id[a].method.name} vs {by_id[b].method.name}"
        )
        written.append(speed_figure(pair, out / f"pair-{a}-vs-{b}.png", title))
    written.append(modes_figure(results, out / "modes.png"))
    if "monte_carlo" in extra:
        written.append(mc_figure(extra["monte_carlo"], out / "monte-carlo.png"))
    if "sweep_miss" in extra:
        written.append(sweep_figure(extra["sweep_miss"], out / "car-vs-miss.png"))
    if "sweep_prediction" in extra:
        written.append(prediction_figure(extra["sweep_prediction"], out / "prediction-sweep.png"))
    return written


def _shade(ax: Axes, run: RunResult) -> None:
    for iv in run.attention:
        ax.axvspan(iv.start, iv.end, color="#ffe082", alpha=0.45, lw=0)
    for iv in run.critical:
        ax.axvspan(iv.start, iv.end, color="#ef9a9a", alpha=0.6, lw=0)


def _d_steps(run: RunResult, t_end: float) -> tuple[np.ndarray, np.ndarray]:
    cmds = run.log.commands
    t = np.array([c.t for c in cmds] + [t_end])
    d = np.array([np.nan if c.duration is None else c.duration for c in cmds] + [np.nan])
    if cmds:
        d[-1] = d[-2]
    return t, d


def speed_figure(runs: Sequence[RunResult], path: Path, title: str) -> Path:
    """Fastest-joint speed and the commanded d over time, zones shaded (truth)."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(runs), 1, figsize=(11, 2.6 * len(runs) + 0.6), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, run in zip(axes, runs, strict=True):
        _shade(ax, run)
        t_end = run.log.t[-1] if run.log.t else 0.0
        if run.trace is not None and run.trace.t.size:
            step = max(1, run.trace.t.size // 6000)
            ax.plot(run.trace.t[::step], run.trace.speed[::step], color="#1565c0", lw=1.2)
            t_end = max(t_end, float(run.trace.t[-1]))
        ax.set_ylabel("joint speed\n(rad/s)")
        ax.set_title(run.method.name, loc="left", fontsize=10)
        twin = ax.twinx()
        t, d = _d_steps(run, t_end)
        twin.step(t, d, where="post", color="#6a1b9a", lw=1.0, ls="--")
        twin.set_ylabel("d (s)", color="#6a1b9a")
        twin.set_ylim(0, 12)
        for leg in run.trace.legs if run.trace else []:
            ax.axvline(leg, color="0.6", lw=0.5, ls=":")
        ax.set_ylim(bottom=0)
    axes[-1].set_xlabel("time (s); shaded: person in attention (yellow) / critical (red) zone")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _runs(t: Sequence[float], values: Sequence[int]) -> list[tuple[float, float, int]]:
    out: list[tuple[float, float, int]] = []
    if not t:
        return out
    start, current = t[0], values[0]
    for ti, v in zip(t[1:], values[1:], strict=True):
        if v != current:
            out.append((start, ti - start, current))
            start, current = ti, v
    period = (t[-1] - t[0]) / max(len(t) - 1, 1)
    out.append((start, t[-1] + period - start, current))
    return out


def modes_figure(runs: Sequence[RunResult], path: Path) -> Path:
    """A timeline of the decided mode per method, under the true zone level."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(11, 0.7 * (len(runs) + 1) + 1.2))
    rows = []
    if runs and runs[0].log.has_truth:
        rows.append(("truth (zone level)", runs[0].log.t, runs[0].log.truth_level))
    rows += [(r.method.name, r.log.t, r.log.mode) for r in runs]
    for k, (_, t, values) in enumerate(reversed(rows)):
        for start, width, mode in _runs(t, values):
            ax.broken_barh([(start, width)], (k - 0.35, 0.7), color=MODE_COLOURS[mode])
    ax.set_yticks(range(len(rows)), [name for name, _, _ in reversed(rows)])
    ax.set_xlabel("time (s)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in MODE_COLOURS.values()]
    ax.legend(
        handles,
        MODE_NAMES.values(),
        loc="lower right",
        bbox_to_anchor=(1.0, 1.0),
        ncol=3,
        fontsize=8,
        frameon=False,
    )
    ax.set_title("mode per frame", loc="left", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def mc_figure(mc: dict[str, Any], path: Path) -> Path:
    """Operational efficiency over the random scenes, one box per method."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    names = [s["name"] for s in mc["methods"].values()]
    data = [
        [100 * r["oe"] for r in mc["per_run"][ident] if r["oe"] is not None]
        for ident in mc["methods"]
    ]
    ax.boxplot(data)
    ax.set_xticks(range(1, len(names) + 1), names)
    ax.set_ylabel("operational efficiency (%)")
    ax.set_title(f"Monte-Carlo, {mc['runs']} random scenes", loc="left", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sweep_figure(sweep: dict[str, Any], path: Path) -> Path:
    """CAR and restarts per encounter vs detector miss rate, per stop_release_s."""
    plt = _pyplot()
    fig, (ax, ax_r) = plt.subplots(1, 2, figsize=(11, 4))
    keys = sorted({(p["method"], p["stop_release_s"]) for p in sweep["points"]})
    for method, release in keys:
        pts = [
            p for p in sweep["points"] if (p["method"], p["stop_release_s"]) == (method, release)
        ]
        x = [100 * p["miss_rate"] for p in pts]
        y = [np.nan if p["car"] is None else 100 * p["car"] for p in pts]
        per = [p["restarts"] / p["encounters"] if p["encounters"] else np.nan for p in pts]
        label = f"{method}, stop_release_s={release:g}"
        ax.plot(x, y, marker="o", label=label)
        ax_r.plot(x, per, marker="o", label=label)
    ax.set_xlabel("detector miss rate (%)")
    ax.set_ylabel("collision avoidance rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    ax.set_title(f"CAR vs miss rate ({sweep['runs']} scenes per point)", loc="left", fontsize=10)
    ax_r.set_xlabel("detector miss rate (%)")
    ax_r.set_ylabel("move commands during an encounter")
    ax_r.set_title("restarts per critical-zone encounter", loc="left", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def prediction_figure(sweep: dict[str, Any], path: Path) -> Path:
    """CAR per miss rate and OE (no misses) vs walking speed, one column per detector latency.

    Methods are lines; speeds where the physical bound makes CAR impossible are shaded.
    """
    plt = _pyplot()
    latencies = sorted({b["latency_ms"] for b in sweep["bounds"]})
    misses = sorted({p["miss_rate"] for p in sweep["points"]})
    rows: list[tuple[str, float]] = [("car", m) for m in misses] + [("oe", misses[0])]
    if sweep.get("near_miss"):
        rows.append(("near", 0.0))
    near = {(p["method"], p["speed_m_s"], p["latency_ms"]): p for p in sweep.get("near_miss", [])}
    fig, axes = plt.subplots(
        len(rows),
        len(latencies),
        figsize=(3.2 * len(latencies) + 0.8, 2.3 * len(rows) + 0.8),
        sharex=True,
        sharey="row",
        squeeze=False,
    )
    at = {
        (p["method"], p["speed_m_s"], p["latency_ms"], p["miss_rate"]): p for p in sweep["points"]
    }
    speeds = sorted({b["speed_m_s"] for b in sweep["bounds"]})
    styles = ["o-", "s--", "^-", "d:", "v-."]
    for c, latency in enumerate(latencies):
        bounds = [b for b in sweep["bounds"] if b["latency_ms"] == latency]
        # The fastest speed at which stopping in time is possible: v = D / needed.
        needed = bounds[0]["needed_s"]
        v_max = sweep["critical_edge_px"] / needed / sweep["px_per_m"]
        for r, (metric, miss) in enumerate(rows):
            ax = axes[r][c]
            lo, hi = speeds[0] - 0.1, speeds[-1] + 0.1
            if v_max < hi and metric != "near":
                ax.axvspan(max(v_max, lo), hi, color="0.85", lw=0)
                ax.axvline(v_max, color="0.4", lw=0.8, ls="--")
            for k, (ident, name) in enumerate(sweep["methods"].items()):
                y = []
                for s in speeds:
                    if metric == "near":
                        value = near[(ident, s, latency)]["oe"]
                    else:
                        value = at[(ident, s, latency, miss)][metric]
                    y.append(np.nan if value is None else 100 * value)
                # earlier methods drawn larger, so lines that coincide (CAR 0) stay visible
                size = max(8 - 2.5 * k, 3)
                ax.plot(speeds, y, styles[k % len(styles)], label=name, ms=size, lw=1.2)
            ax.set_xlim(lo, hi)
            if metric == "car":
                ax.set_ylim(-5, 105)
            if r == 0:
                ax.set_title(f"latency {latency:g} ms", fontsize=10)
            if c == 0:
                label = f"{metric.upper()} (%)\nmiss {100 * miss:g} %"
                if metric == "near":
                    label = f"OE (%), near miss\n({sweep['near_miss_px']:g} px short)"
                ax.set_ylabel(label)
            if r == len(rows) - 1:
                ax.set_xlabel("walking speed (m/s)")
    axes[0][0].legend(fontsize=7, loc="lower left")
    fig.suptitle(
        f"Prediction sweep: shaded = CAR impossible (available D/v < needed), "
        f"D = {sweep['critical_edge_px']:g} px at {sweep['px_per_m']:g} px/m, "
        f"reaction budget {sweep['reaction_budget_s']:g} s",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
