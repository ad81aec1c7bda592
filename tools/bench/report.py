"""Render `fencekit bench` results as a dated measurement file, docs/measurements/bench-DATE.md.

docs/PERFORMANCE.md is the reference (what each figure means, the targets); it is written by hand.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

SECTION_DAY = "## 8. Memory over a simulated day"
SECTION_RUNTIMES = "## 9. Runtimes side by side: onnxruntime and OpenVINO"
KEPT_SECTIONS = {"day": SECTION_DAY, "runtimes": SECTION_RUNTIMES}
"""Sections a run without them keeps from the previous report (key in the results: heading)."""
PAPER_SL_MS = {"immediate stop": 31.4, "zone-based": 32.7, "zone-based + SQP": 33.2}


def _row(*cells: object) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _stat(s: dict[str, Any]) -> str:
    return f"{s['p50']:.3f} / {s['p99']:.3f} (mean {s['mean']:.3f}, n={s['n']})"


def _header(r: dict[str, Any], model: Path, video: Path) -> list[str]:
    m = r["machine"]
    return [
        f"# `fencekit bench` ({r['date'][:10]})",
        "",
        f"CPU: **{m['cpu']}**, {m['cores']} cores. What each figure means and its target:",
        "docs/PERFORMANCE.md. Benchmarks, never timed assertions in tests.",
        "",
        f"Measured {r['date']} with `{r['command']}` (all numbers below come from that one run;",
        "a new run writes a new file).",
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
        "`fencekit run` replaying the video end to end (decode included, inline as replays do",
        "by default; every stage; per-frame events written). The two alternate in rounds of "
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
    fast = s["solvers"]["cvxpy-osqp (fast)"]
    ok = fast["median_us"] <= 50 and fast["speedup_vs_slsqp"] >= 10
    lines = [
        "## 4. Duration solver",
        "",
        f"{s['steps']} solves each: half the paper's run replayed move by move, half random",
        "(d_des, d_prev) around [4, 11] s so the bounds are active too. The default `cvxpy-osqp`",
        "builds the QP once in CVXPY and then only updates OSQP's vectors and warm-starts.",
        f"Default path: median **{fast['median_us']:.1f} us**, "
        f"**{fast['speedup_vs_slsqp']:.1f}x** SLSQP ({'meets' if ok else 'MISSES'} <= 50 us and "
        ">= 10x); the closed form is the floor.",
        "",
        _row(
            "solver",
            "median us",
            "p99 us",
            "vs SLSQP",
            "max abs(d - closed form)",
            "failures",
            "build ms",
        ),
        _row(*["---"] * 7),
    ]
    for name, v in s["solvers"].items():
        lines.append(
            _row(
                name,
                f"{v['median_us']:.1f}",
                f"{v['p99_us']:.1f}",
                f"{v['speedup_vs_slsqp']:.1f}x",
                f"{v['max_abs_err_vs_closed_form']:.1e}",
                v["failures"],
                f"{v['build_ms']:.1f}",
            )
        )
    return [*lines, ""]


def _ur(r: dict[str, Any]) -> list[str]:
    u = r.get("ur")
    if not u:
        return []
    if "skipped" in u:
        return ["## 6. UR backend against the emulator", "", f"skipped: {u['skipped']}", ""]
    stop = u["stop_to_standstill"]
    lines = [
        "## 6. UR backend against the emulator",
        "",
        "The real ur_rtde client against `fencekit emulate-ur` on loopback: from `execute()` to",
        "the emulated controller holding the new program or slider value (stamped with the",
        "system-wide monotonic clock in the emulator's process). Loopback only; a real network",
        "and controller add their own. Not safety figures.",
        "",
        _row("measurement", "p50 ms", "p99 ms", "max ms", "n"),
        _row(*["---"] * 5),
    ]
    for key, label in (
        ("reissue_execute_to_controller", "decision -> movej on the controller"),
        ("speed_slider_execute_to_controller", "decision -> speed slider value"),
    ):
        v = u[key]
        lines.append(_row(label, v["p50_ms"], v["p99_ms"], v["max_ms"], v["n"]))
    still = stop["standstill"]
    return [
        *lines,
        "",
        f"STOP to standstill on the emulated arm (stopj at {stop['stop_deceleration_rad_s2']} "
        f"rad/s^2 from cruise speed, n={still['n']}): p50 {still['p50_ms']} ms, max "
        f"{still['max_ms']} ms, against the kinematic floor |v|/a = {stop['kinematic_floor_ms']}"
        f" ms; braking distance of the lead joint {stop['braking_distance_lead_joint_rad']} rad.",
        "",
    ]


def _memory(r: dict[str, Any]) -> list[str]:
    m = r.get("memory")
    if not m:
        return []
    return [
        "## 7. Memory over a long replay",
        "",
        f"The video looped for {m['replay_minutes']:g} minutes of frames ({m['frames']} frames),",
        "the whole pipeline with the real model, RSS sampled every 100 frames.",
        "",
        _row("RSS at start", "RSS at end", "peak during the soak", "slope, second half"),
        _row(*["---"] * 4),
        _row(
            f"{m['rss_start_mb']} MB",
            f"{m['rss_end_mb']} MB",
            f"{m['peak_rss_mb']} MB",
            f"{m['slope_mb_per_1000_frames_second_half']} MB / 1000 frames",
        ),
        "",
    ]


def _sweep(r: dict[str, Any]) -> list[str]:
    sweep = r.get("ort_sweep")
    if not sweep:
        return []
    best = sweep["confirmed"][0]
    keys = ("intra_op_threads", "execution_mode", "graph_optimization", "allow_spinning")
    header = ("intra-op threads", "execution mode", "graph opt", "spinning")
    lines = [
        "## 5. onnxruntime settings on this machine",
        "",
        "Each setting timed on whole 1280x720 frames (preprocess + `session.run` + postprocess),",
        "because busy-waiting worker threads (`allow_spinning`) speed up the run but take the",
        "cores from the work around it. One pass over all 24 combinations, then the four fastest",
        "again in three alternating rounds. Only the int8 model is at hand; no float model was",
        "compared.",
        "",
        f"**Best: {', '.join(f'{k} {best[k]}' for k in keys)}** (median frame p50 "
        f"{best['p50_median']:.1f} ms). The detector's defaults are intra_op_threads 2,",
        "sequential, graph optimisation all, spinning on.",
        "",
        _row(*header, "frame p50 ms, three rounds", "median"),
        _row(*["---"] * 6),
    ]
    for row in sweep["confirmed"]:
        rounds = ", ".join(f"{v:.1f}" for v in row["p50_rounds"])
        lines.append(_row(*(row[k] for k in keys), rounds, f"{row['p50_median']:.1f}"))
    lines += [
        "",
        "First pass:",
        "",
        _row(*header, "frame p50 / p99 ms", "session.run p50 ms"),
        _row(*["---"] * 6),
    ]
    for row in sweep["first_pass"]:
        frame = f"{row['frame']['p50']} / {row['frame']['p99']}"
        lines.append(_row(*(row[k] for k in keys), frame, row["session_run"]["p50"]))
    return [*lines, ""]


def render_report(r: dict[str, Any], model: Path, video: Path) -> str:
    parts = [
        *_header(r, model, video),
        *_throughput(r),
        *_overhead(r),
        *_latency(r),
        *_solver(r),
        *_sweep(r),
        *_ur(r),
        *_memory(r),
        *(day_section(r["day"]) if "day" in r else []),
        *(runtimes_section(r["runtimes"]) if "runtimes" in r else []),
    ]
    return "\n".join(parts).rstrip() + "\n"


def day_section(r: dict[str, Any], provenance: str = "") -> list[str]:
    """Section 8: RSS over a simulated day, and what RunStats keeps per 100,000 frames.

    `provenance` says when and how it was measured, when the file's header does not.
    """
    s, rs = r["soak"], r["runstats"]
    old, new = rs["every_sample_bytes"], rs["histogram_bytes"]
    return [
        SECTION_DAY,
        "",
        *([provenance, ""] if provenance else []),
        f"{s['frames']:,} frames ({s['frames'] / 36_000:.1f} h at 10 fps) through the real",
        "`Pipeline`: a scripted person crossing the frame and back once a minute (`scenario`),",
        "the `simulated` detector, the real zoner, policy and `cvxpy-osqp` QP, the `log` robot",
        "and an fsynced audit log in a temporary folder, no event file. RSS sampled every",
        f"{s['sample_every']:,} frames; the slope is a least-squares fit after the first tenth.",
        f"The run took {s['wall_s']:,} s ({s['fps']} frames/s on a machine shared with other work:",
        f"not a speed figure), issued {s['commands']:,} commands ({s['mode_changes']:,} mode",
        f"changes) and wrote {s['audit_kb']:,} KB of audit log.",
        "",
        _row("RSS first sample", "after warm-up", "at the end", "peak", "slope"),
        _row(*["---"] * 5),
        _row(
            f"{s['rss_first_mb']} MB",
            f"{s['rss_after_warmup_mb']} MB",
            f"{s['rss_end_mb']} MB",
            f"{s['rss_peak_mb']} MB",
            f"{s['slope_mb_per_100k_frames']} MB / 100k frames",
        ),
        "",
        f"What `RunStats` keeps for {rs['frames']:,} frames of {rs['stages']} stage timings",
        "(tracemalloc, bytes still allocated afterwards):",
        "",
        _row("RunStats timings", f"bytes kept after {rs['frames']:,} frames"),
        _row("---", "---"),
        _row("every sample in a list (before)", f"{old:,}"),
        _row("log-spaced histograms (now)", f"{new:,}"),
        "",
        f"The lists grew by {old / rs['frames']:.0f} bytes a frame "
        f"({old / rs['frames'] * 864_000 / 2**20:.0f} MiB a day at 10 fps); the histograms are a",
        "fixed 11 KB per stage whatever the length of the run (1,384 bins of 1 % relative width",
        "from 1 us to 10^9 ms; quantiles within 1 % + 0.5 us of numpy.percentile, see",
        "`fencekit/telemetry.py` and `tests/core/test_telemetry.py`).",
        "",
        *_day_control(r.get("control")),
    ]


def _day_control(c: dict[str, Any] | None) -> list[str]:
    """The soak with every timing kept, as RunStats did: proof that it sees such a leak."""
    if not c:
        return []
    return [
        f"Control, to show the soak sees such a leak: the same soak for {c['frames']:,} frames",
        "with RunStats keeping every sample as it used to grew from",
        f"{c['rss_after_warmup_mb']} MB to {c['rss_end_mb']} MB, a slope of",
        f"**{c['slope_mb_per_100k_frames']} MB / 100k frames**.",
        "",
    ]


def runtimes_section(r: dict[str, Any], provenance: str = "") -> list[str]:
    """Section 9: every detector runtime and precision on the same frames, side by side in
    the pipeline too, then throughput against a bare loop (issue 11)."""
    if "skipped" in r:
        return [SECTION_RUNTIMES, "", f"Skipped: {r['skipped']}", ""]
    from .runtimes import speed_markdown

    load, best, m = r["load_average"], r["fastest_accurate"], r.get("machine", {})
    lat = r.get("latency") or r["end_to_end"]
    paper = PAPER_SL_MS["immediate stop"]
    accurate = r.get("accurate", [best])
    below = [n for n in accurate if n in lat and lat[n]["capture_to_command_ms"]["p50"] < paper]
    c50 = lat[best]["capture_to_command_ms"]["p50"]
    machine = (
        f"{m.get('cpu', '?')}, {m.get('cores', '?')} cores, onnxruntime "
        f"{m.get('onnxruntime', '?')}, OpenVINO {m.get('openvino', '?')}"
    )
    rounds = r["inference"]["rows"][best]["rounds"]
    return [
        SECTION_RUNTIMES,
        "",
        *([provenance, ""] if provenance else []),
        f"Machine: {machine}. Load average (1 / 5 / 15 min) {load['start']} at the start,",
        f"{load['end']} at the end: the machine is shared, so compare the settings within this",
        "table (measured in alternating rounds), not with another run's absolute numbers.",
        "",
        "`python -m fencekit_tools.bench.runtimes`: yolov8n from ../shared on every runtime,",
        "precision and input size, `intra_op_threads` 2 for all. *ms per inference*: the same",
        f"five letterboxed frames, settings in a rotating order for {rounds} rounds after a",
        "warm-up, median of the per-round medians (for a checked setting: run, decode",
        "and the reference's run when unsure). *Frames lost*: frames of the shared footage",
        "(1498) where onnxruntime f32 at 640x640, the reference, has a person above 0.65 and",
        "the setting has",
        "none (`--accuracy`, docs/DETECTOR.md). The pipeline columns: every setting's",
        "pipeline stepped one 1280x720 frame at a time in rotating rounds; *overhead* is the",
        "step minus inference; *capture-to-command* is prepare (which the capture thread runs",
        "during the previous frame's inference in a live pipeline) plus the whole step.",
        "Then, for the fastest accurate setting and the fastest of all, `fencekit run` on the",
        "office video (capture thread with prepare, and decoding inline) against two loops of",
        "the same runtime, in alternating rounds: the *bare loop* runs pre-made tensors of the",
        "same frames (the runtime alone), the *video loop* is what an application writes",
        "without fencekit (read the video on one FFmpeg thread, letterbox, run, decode, in",
        "one thread). The bare loop leaves nothing else to do on the cores the runtime uses;",
        "the video loop's gap to it is the cost of getting frames at all. *Gap between",
        "inferences*: from one inference's end to the next one's start in the pipeline, the",
        "part of a frame it does not overlap (decode, policy, control, hand-offs): inference /",
        "(inference + gap) is about the most the pipeline can reach against the bare loop",
        "(docs/DETECTOR.md, where a frame's time goes).",
        "The pipeline columns use frames with a person well above tau, where a checked",
        "setting never re-runs; on the shared footage it re-ran 1-2 % of the frames, which",
        "then take both runs (its tail: docs/DETECTOR.md, checked against the reference).",
        "",
        speed_markdown(r),
        "",
        f"Accurate (no frame lost, at 0.65 and at 0.5): {', '.join(accurate)}. Fastest of them",
        f"by ms per inference: **{best}**, capture-to-command p50 **{c50} ms**; accurate and",
        f"below the paper's {paper} ms (Jetson Orin Nano GPU) in this run: "
        f"{', '.join(below) if below else 'none'}.",
        "",
    ]


def _section_pattern(heading: str) -> re.Pattern[str]:
    return re.compile(rf"^{re.escape(heading)}\n.*?(?=^## |\Z)", re.M | re.S)


def section_of(text: str, heading: str) -> str | None:
    """A section of a report, which a `fencekit bench` run that skips it keeps."""
    found = _section_pattern(heading).search(text)
    return found.group(0) if found else None


def with_section(text: str, heading: str, section: str) -> str:
    """The report with that section replaced (or appended), the others kept."""
    pattern, section = _section_pattern(heading), section.rstrip() + "\n"
    if pattern.search(text):
        return pattern.sub(lambda _: section + "\n", text).rstrip() + "\n"
    return text.rstrip() + "\n\n" + section


def day_section_of(text: str) -> str | None:
    """The simulated-day section of a report, which `fencekit bench` without --day keeps."""
    return section_of(text, SECTION_DAY)


def with_day_section(text: str, section: str) -> str:
    """The report with its simulated-day section replaced (or appended), the others kept."""
    return with_section(text, SECTION_DAY, section)
