"""The summary table and the figure: how the configs differ, recording by recording.

Each config is compared with the reference config (the manifest's `reference`, or its
first) on the same recording: the frames whose mode differs, the clip time it differs
for (mode time is counted from a frame to the next, as `fencekit run`'s summary counts
it), where it first differs, and the zones people were in on the frames that differ
(in either config).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .store import CellResult

MODES = ("normal", "slow", "stop")
COLOURS = {"normal": "#4caf50", "slow": "#ffb300", "stop": "#e53935", "none": "#bdbdbd"}
MAX_FIGURE_RECORDINGS = 16


@dataclass(frozen=True)
class Difference:
    recording: str
    config: str
    frames: int
    """Frames the two configs ran whose modes differ, plus frames only one of them ran."""
    seconds: float
    first_t: float | None
    zones: list[str]


def mode_frames(result: CellResult) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: the mode's index in MODES, and the index of its segment."""
    segments = result.of("segment")
    counts = np.array([s["frames"] for s in segments], dtype=np.int64)
    codes = np.array([MODES.index(s["mode"]) for s in segments], dtype=np.int8)
    index = np.arange(len(segments))
    return np.repeat(codes, counts), np.repeat(index, counts)


def _steps(result: CellResult) -> tuple[np.ndarray, np.ndarray, float]:
    segments = result.of("segment")
    starts = np.array([s["t"] for s in segments], dtype=float)
    codes = np.array([MODES.index(s["mode"]) for s in segments], dtype=np.int8)
    end = result.summary.get("t_last")
    return (
        starts,
        codes,
        float(end) if end is not None else (float(starts[-1]) if len(starts) else 0.0),
    )


def _seconds_differing(a: CellResult, b: CellResult) -> tuple[float, float | None]:
    """Clip time the two modes differ, on both configs' timeline; and when it first does."""
    spans = _differing_spans(a, b)
    seconds = round(sum(width for _, width in spans), 6)
    return seconds, (spans[0][0] if spans else None)


def difference(recording: str, config: str, ref: CellResult, other: CellResult) -> Difference:
    modes_r, seg_r = mode_frames(ref)
    modes_o, seg_o = mode_frames(other)
    n = min(len(modes_r), len(modes_o))
    differ = modes_r[:n] != modes_o[:n]
    frames = int(differ.sum()) + abs(len(modes_r) - len(modes_o))
    zones: set[str] = set()
    segs_r, segs_o = ref.of("segment"), other.of("segment")
    for i, j in set(zip(seg_r[:n][differ].tolist(), seg_o[:n][differ].tolist(), strict=True)):
        zones.update(segs_r[i]["zones"])
        zones.update(segs_o[j]["zones"])
    seconds, first = _seconds_differing(ref, other)
    return Difference(recording, config, frames, seconds, first, sorted(zones))


def differences(
    results: dict[tuple[str, str], CellResult],
    recordings: Sequence[str],
    configs: Sequence[str],
    reference: str,
) -> list[Difference]:
    out = []
    for rec in recordings:
        ref = results.get((rec, reference))
        if ref is None or ref.summary["status"] != "ok":
            continue
        for cfg in configs:
            other = results.get((rec, cfg))
            if cfg == reference or other is None or other.summary["status"] != "ok":
                continue
            out.append(difference(rec, cfg, ref, other))
    return out


def _row(cells: Sequence[object]) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _table(head: Sequence[str], rows: list[Sequence[object]]) -> list[str]:
    return [_row(head), _row(["---"] * len(head)), *(_row(r) for r in rows)]


def summary_markdown(
    name: str,
    results: dict[tuple[str, str], CellResult],
    recordings: Sequence[str],
    configs: Sequence[str],
    reference: str,
    lost: Sequence[str] = (),
) -> str:
    """Per config over every recording, then each config against the reference."""
    lines = [f"# Replay `{name}`: {len(recordings)} recordings x {len(configs)} configs", ""]
    rows: list[Sequence[object]] = []
    for cfg in configs:
        mine = [r for (_, c), r in results.items() if c == cfg]
        ok = [r for r in mine if r.summary["status"] == "ok"]
        per_mode = {m: sum(r.summary["time_per_mode_s"].get(m, 0.0) for r in ok) for m in MODES}
        rows.append(
            (
                f"`{cfg}`" + (" (reference)" if cfg == reference else ""),
                f"{len(ok)}/{len(recordings)}",
                sum(r.summary["frames"] for r in ok),
                *(f"{per_mode[m]:.1f}" for m in MODES),
                sum(r.summary["mode_changes"] for r in ok),
                sum(r.summary["fault_frames"] for r in ok),
            )
        )
    head = ("config", "cells ok", "frames", "normal s", "slow s", "stop s", "mode changes")
    lines += _table((*head, "fault frames"), rows)
    diffs = differences(results, recordings, configs, reference)
    lines += ["", f"Against `{reference}`, on the same recording:", ""]
    lines += _table(
        ("recording", "config", "frames differing", "s differing", "first at s", "zones"),
        [
            (
                f"`{d.recording}`",
                f"`{d.config}`",
                d.frames,
                f"{d.seconds:.2f}",
                "-" if d.first_t is None else f"{d.first_t:.2f}",
                ", ".join(d.zones) or "-",
            )
            for d in diffs
        ]
        or [("-", "-", "-", "-", "-", "-")],
    )
    failed = [
        f"- `{rec}` x `{cfg}`: {r.summary.get('error')}"
        for (rec, cfg), r in sorted(results.items())
        if r.summary["status"] != "ok"
    ]
    if failed or lost:
        lines += ["", "Cells without a decision record:", "", *failed, *(f"- {x}" for x in lost)]
    return "\n".join(lines) + "\n"


def write_figure(
    path: Path,
    results: dict[tuple[str, str], CellResult],
    recordings: Sequence[str],
    configs: Sequence[str],
    reference: str,
) -> Path:
    """Total time per mode per config; then each recording's modes over time, per config,
    with a black band where a config's mode differs from the reference's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = list(recordings[:MAX_FIGURE_RECORDINGS])
    rows = len(configs)
    height = 1.5 + 0.4 * rows + len(shown) * (0.4 * rows + 0.7)
    fig = plt.figure(figsize=(10, min(height, 60)))
    grid = fig.add_gridspec(1 + len(shown), 1, height_ratios=[rows + 1] + [rows + 1] * len(shown))
    totals = fig.add_subplot(grid[0])
    for y, cfg in enumerate(configs):
        left = 0.0
        for mode in MODES:
            seconds = sum(
                r.summary["time_per_mode_s"].get(mode, 0.0)
                for (_, c), r in results.items()
                if c == cfg and r.summary["status"] == "ok"
            )
            totals.barh(y, seconds, left=left, color=COLOURS[mode], label=mode if y == 0 else None)
            left += seconds
    totals.set_yticks(range(rows), labels=configs)
    totals.set_ylim(rows - 0.5, -0.5)
    totals.set_xlabel("clip time per mode, all recordings (s)")
    totals.legend(loc="lower left", bbox_to_anchor=(0, 1.0), fontsize=8, ncols=3, frameon=False)
    totals.set_title(
        f"black under a bar: where its mode differs from {reference}'s", fontsize=8, loc="right"
    )
    for k, rec in enumerate(shown):
        ax = fig.add_subplot(grid[1 + k])
        ref = results.get((rec, reference))
        ref_ok = ref is not None and ref.summary["status"] == "ok"
        for y, cfg in enumerate(configs):
            result = results.get((rec, cfg))
            if result is None or result.summary["status"] != "ok":
                ax.text(0, y, "  no result", va="center", fontsize=7)
                continue
            starts, codes, end = _steps(result)
            stops = np.append(starts[1:], end)
            ax.broken_barh(
                list(zip(starts, np.maximum(stops - starts, 0.0), strict=True)),
                (y - 0.4, 0.6),
                facecolors=[COLOURS[MODES[c]] for c in codes],
            )
            if ref_ok and cfg != reference:
                assert ref is not None
                ax.broken_barh(_differing_spans(ref, result), (y + 0.25, 0.15), facecolors="black")
        ax.set_yticks(range(rows), labels=configs, fontsize=7)
        ax.set_ylim(rows - 0.5, -0.5)
        ax.set_title(rec, fontsize=9, loc="left")
        ax.tick_params(axis="x", labelsize=7)
    fig.axes[-1].set_xlabel("clip time (s)")
    if len(recordings) > len(shown):
        fig.suptitle(f"first {len(shown)} of {len(recordings)} recordings", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _differing_spans(a: CellResult, b: CellResult) -> list[tuple[float, float]]:
    sa, ca, ea = _steps(a)
    sb, cb, eb = _steps(b)
    if not len(sa) or not len(sb):
        return []
    end = min(ea, eb)
    points = np.unique(np.concatenate([sa, sb, [end]]))
    points = points[(points >= max(sa[0], sb[0])) & (points <= end)]
    if len(points) < 2:
        return []
    left = points[:-1]
    differ = (
        ca[np.searchsorted(sa, left, side="right") - 1]
        != cb[np.searchsorted(sb, left, side="right") - 1]
    )
    return [
        (float(x), float(w)) for x, w in zip(left[differ], np.diff(points)[differ], strict=True)
    ]


def summary_json(
    results: dict[tuple[str, str], CellResult],
    recordings: Sequence[str],
    configs: Sequence[str],
    reference: str,
) -> dict[str, Any]:
    return {
        "reference": reference,
        "cells": [
            {
                "recording": rec,
                "config": cfg,
                **{k: v for k, v in r.summary.items() if k != "kind"},
                "decisions_sha256": r.decisions_sha256,
                "wall_s": r.timings.get("wall_s"),
            }
            for (rec, cfg), r in sorted(results.items())
        ],
        "differences": [d.__dict__ for d in differences(results, recordings, configs, reference)],
    }
