"""Render `fencekit bench` results as docs/PERFORMANCE.md."""

from __future__ import annotations

from pathlib import Path
from typing import Any

PAPER_SL_MS = {"immediate stop": 31.4, "zone-based": 32.7, "zone-based + SQP": 33.2}


def _row(*cells: object) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _stat(s: dict[str, Any]) -> str:
    return f"{s['p50']:.3f} / {s['p99']:.3f} (mean {s['mean']:.3f}, n={s['n']})"


def _header(r: dict[str, Any], model: Path, video: Path) -> list[str]:
    m = r["machine"]
    return [
        "# Performance",
        "",
        f"Measured {r['date']} with `{r['command']}` (all numbers below come from that one run;",
        "regenerate this file with the same command). Benchmarks, never timed assertions in tests.",
        "",
        _row("machine", "value"),
        _row("---", "---"),
        *(_row(k, v) for k, v in m.items()),
        _row("model", f"`{model.name}`"),
        _row("video", f"`{video.name}`"),
        "",
    ]


def _throughput(r: dict[str, Any]) -> list[str]:
    t = r["throughput"]
    verdict = "meets" if t["ratio_median"] >= 0.95 else "MISSES"
    header = (
        "round",
        "ceiling frames/s",
        "fencekit frames/s",
        "ratio",
        "share of fencekit's time in session.run",
        "session.run p50 in fencekit, ms",
    )
    lines = [
        "## 1. Throughput: fencekit vs the raw onnxruntime loop",
        "",
        "Ceiling: `session.run` back to back on pre-made tensors of the same frames. fencekit:",
        "`fencekit run` replaying the video end to end (decode in its own thread, every stage,",
        "per-frame events written). The two alternate in rounds of "
        f"{t['frames_per_round']} frames so that both see the same machine (this VM's speed",
        "drifts by 10-20 % over minutes).",
        "",
        _row(*header),
        _row(*["---"] * len(header)),
    ]
    for i, row in enumerate(t["rounds"], 1):
        lines.append(
            _row(
                i,
                row["ceiling_fps"],
                row["fencekit_fps"],
                row["ratio"],
                row["run_share"],
                row["pipeline_session_run_p50_ms"],
            )
        )
    return [
        *lines,
        "",
        f"**Median ratio {t['ratio_median']}** (range {t['ratio_min']}-{t['ratio_max']}; "
        f"{verdict} the goal >= 0.95). Ceiling session.run p50 / p99 ms: "
        f"{_stat(t['ceiling_session_run_ms'])}.",
        "",
        "Share of fencekit's wall time spent inside `session.run`, median "
        f"**{t['run_share_median']}**. Measured on the same frames in the same process, it does",
        'not drift with the machine the way two separate loops do, and it answers "does the',
        'detector set the latency" directly (1.0 = the framework costs nothing).',
        "",
    ]


def _overhead(r: dict[str, Any]) -> list[str]:
    o = r["overhead"]
    med, p99 = o["overhead_ms"]["p50"], o["overhead_ms"]["p99"]
    ok = "meets" if med <= 2 and p99 <= 4 else "MISSES"
    return [
        "## 2. Framework overhead per 1280x720 frame",
        "",
        "Everything except decode and `session.run`: preprocessing (letterbox into a preallocated",
        "tensor), postprocessing (threshold first, then vectorised box maths and NMS), zoning,",
        "policy, solve, command, per-frame JSON event written to a file.",
        "",
        _row("what", "p50 / p99 ms"),
        _row("---", "---"),
        _row("**overhead**", f"**{_stat(o['overhead_ms'])}** ({ok} median <= 2, p99 <= 4)"),
        _row("session.run (for scale)", _stat(o["session_run_ms"])),
        "",
    ]


def _latency(r: dict[str, Any]) -> list[str]:
    o, stages = r["overhead"], r["throughput"]["stages"]
    lines = [
        "## 3. Latency: frame captured -> command issued",
        "",
        f"Per 1280x720 frame, capture -> command on the robot interface: "
        f"p50 / p99 **{_stat(o['capture_to_command_ms'])}** ms.",
        "The paper reports a system latency of 31.4 / 32.7 / 33.2 ms (immediate stop / zone-based",
        "/ zone-based + SQP) on a Jetson Orin Nano *GPU*; here the model runs on 2 CPU cores, so",
        "inference dominates and the framework adds the overhead above.",
        "",
        "Per-stage decomposition from the end-to-end replay (ms):",
        "",
        _row("stage", "mean", "p50", "p99"),
        _row("---", "---", "---", "---"),
    ]
    for name, s in stages.items():
        lines.append(_row(name, s["mean_ms"], s["p50_ms"], s["p99_ms"]))
    return [*lines, ""]


def _solver(r: dict[str, Any]) -> list[str]:
    s = r.get("solver", {})
    if "skipped" in s:
        return ["## 4. Duration solver", "", f"skipped: {s['skipped']}", ""]
    lines = ["## 4. Duration solver", "", "```", _dump(s), "```", ""]
    return lines


def _sweep(r: dict[str, Any]) -> list[str]:
    rows = r.get("ort_sweep")
    if not rows:
        return []
    best = rows[0]
    lines = [
        "## 5. onnxruntime settings on this machine",
        "",
        "Each setting timed on whole 1280x720 frames (preprocess + `session.run` + postprocess),",
        "because busy-waiting worker threads (`allow_spinning`) speed up the run but take the",
        "cores from the work around it. Only the int8 model is at hand; no float model was",
        f"compared. Best: intra_op_threads {best['intra_op_threads']}, execution_mode "
        f"{best['execution_mode']}, graph_optimization {best['graph_optimization']}, "
        f"allow_spinning {best['allow_spinning']}.",
        "",
        _row(
            "intra-op threads",
            "execution mode",
            "graph opt",
            "spinning",
            "frame p50 / p99 ms",
            "session.run p50 ms",
        ),
        _row("---", "---", "---", "---", "---", "---"),
    ]
    for row in rows:
        lines.append(
            _row(
                row["intra_op_threads"],
                row["execution_mode"],
                row["graph_optimization"],
                row["allow_spinning"],
                f"{row['frame']['p50']} / {row['frame']['p99']}",
                row["session_run"]["p50"],
            )
        )
    return [*lines, ""]


def _other(r: dict[str, Any], key: str, title: str) -> list[str]:
    if key not in r:
        return []
    return [f"## {title}", "", "```", _dump(r[key]), "```", ""]


def _dump(value: Any) -> str:
    import json

    return json.dumps(value, indent=2)


def render_report(r: dict[str, Any], model: Path, video: Path) -> str:
    parts = [
        *_header(r, model, video),
        *_throughput(r),
        *_overhead(r),
        *_latency(r),
        *_solver(r),
        *_sweep(r),
        *_other(r, "ur", "6. UR backend against the emulator"),
        *_other(r, "memory", "7. Memory over a long replay"),
    ]
    return "\n".join(parts).rstrip() + "\n"
