"""yolov8-onnx on every runtime and precision: does it find the same people, and how fast?

Accuracy (`--accuracy`): every frame of <shared>/video/* and every image in <shared>/images,
letterboxed once and run on every setting; the person decision (a person score > tau) and the
boxes are compared with onnxruntime on the float graph, the reference.

Speed (default): the same frames on every setting with the same threads, in alternating
rounds after a warm-up, median of the per-round medians; then, for the fastest setting that
agrees with the reference, the pipeline's throughput against a bare runtime loop on the same
frames, the framework overhead per frame and capture-to-command latency.

    python -m fencekit_tools.bench.runtimes [--accuracy] [--json out.json] [--shared DIR]
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fencekit.types import FencekitError, Frame

from .common import build_plugin, cpu_name

FLOOR = 0.25
"""Detectors run at this tau; boxes above each threshold are then the boxes at that tau
(NMS only removes a box for a better one, so it never removes the best box above tau)."""
THRESHOLDS = (0.65, 0.5)
MATCH_IOU = 0.5
REFERENCE = "onnxruntime f32"
ACCURATE = (
    REFERENCE,
    "openvino f32",
    "openvino f16",
    "openvino bf16 + f32 check",
    "openvino f32 384x640 + 640x640 check",
)
"""Settings that lost no person on any shared frame at 0.65 or 0.5 (docs/DETECTOR.md,
2026-12-16, and 2026-12-20 for the 384x640 check); 384x640 alone lost one."""


@dataclass(frozen=True)
class Setting:
    """One runtime/precision on one of the shared models."""

    name: str
    model: str
    runtime: str
    precision: str
    input_size: tuple[int, int] | None = None
    """None: the model's own 640x640; RECT: the 16:9 frame with 12 pad rows, not 140."""
    check_margin: float = 0.0
    """> 0: a frame with a person score this close to tau is run again in f32."""

    def options(self, shared: Path, **extra: Any) -> dict[str, Any]:
        size = {"input_size": list(self.input_size)} if self.input_size else {}
        check = {"check_margin": self.check_margin} if self.check_margin else {}
        return {
            "model": shared / "models" / self.model,
            "runtime": self.runtime,
            "precision": self.precision,
            **size,
            **check,
            **extra,
        }


OWN_SIZE = (640, 640)
"""The shared models' own input size."""
CHECK = 0.1
"""check_margin: against the reference, bf16's person scores err by <= 0.057 on the shared
footage, and 384x640's by <= 0.08 where either is above 0.4."""
RECT = (384, 640)
"""Ultralytics' rect letterbox for a 16:9 frame (640x360 plus 2 x 12 pad rows): every shared
clip is 16:9; 5040 anchors instead of 8400."""
SMALL = (224, 384)
"""A 16:9 frame at 384x216 (4 pad rows): about 20 ms per inference on a 2-core AVX2 CPU with no
bf16, where nothing accurate is that fast; it is here to load the framework at the frame rate
issue 11 names (~18 ms), and it is not offered as accurate."""


SETTINGS = (
    Setting(REFERENCE, "yolov8n_f32.onnx", "onnxruntime", "f32"),
    Setting("onnxruntime int8", "yolov8n_int8.onnx", "onnxruntime", "f32"),
    Setting("openvino f32", "yolov8n_f32.onnx", "openvino", "f32"),
    Setting("openvino bf16", "yolov8n_f32.onnx", "openvino", "bf16"),
    Setting("openvino f16", "yolov8n_f32.onnx", "openvino", "f16"),
    Setting("openvino int8 f32", "yolov8n_int8.onnx", "openvino", "f32"),
    Setting("openvino int8 bf16", "yolov8n_int8.onnx", "openvino", "bf16"),
    Setting("openvino f32 384x640", "yolov8n_f32.onnx", "openvino", "f32", RECT),
    Setting("openvino bf16 384x640", "yolov8n_f32.onnx", "openvino", "bf16", RECT),
    Setting("openvino f16 384x640", "yolov8n_f32.onnx", "openvino", "f16", RECT),
    Setting("openvino bf16 + f32 check", "yolov8n_f32.onnx", "openvino", "bf16", None, CHECK),
    Setting(
        "openvino f32 384x640 + 640x640 check", "yolov8n_f32.onnx", "openvino", "f32", RECT, CHECK
    ),
    Setting("openvino f32 224x384", "yolov8n_f32.onnx", "openvino", "f32", SMALL),
)


def default_shared() -> Path:
    env = os.environ.get("FENCEKIT_SHARED")
    return Path(env) if env else Path(__file__).resolve().parents[3] / "shared"


def build(settings: tuple[Setting, ...], shared: Path, **extra: Any) -> dict[str, Any]:
    """Detectors by setting name; a precision this CPU lacks is left out, with the reason."""
    dets: dict[str, Any] = {}
    for s in settings:
        try:
            dets[s.name] = build_plugin("detectors", "yolov8-onnx", **s.options(shared, **extra))
        except FencekitError as exc:
            print(f"{s.name}: skipped: {exc}", file=sys.stderr)
    return dets


def clips(shared: Path) -> Iterator[tuple[str, Iterator[npt.NDArray[np.uint8]]]]:
    """Every shared video, then the shared images as one clip."""
    import cv2

    def video(path: Path) -> Iterator[npt.NDArray[np.uint8]]:
        cap = cv2.VideoCapture(str(path))
        try:
            while True:
                ok, px = cap.read()
                if not ok:
                    return
                yield np.asarray(px, np.uint8)
        finally:
            cap.release()

    def images(paths: list[Path]) -> Iterator[npt.NDArray[np.uint8]]:
        for path in paths:
            px = cv2.imread(str(path))
            if px is not None:
                yield np.asarray(px, np.uint8)

    def listed(folder: str) -> list[Path]:
        return sorted((shared / folder).iterdir()) if (shared / folder).is_dir() else []

    for path in listed("video"):
        if path.suffix.lower() in (".mp4", ".gif"):
            yield path.name, video(path)
    stills = listed("images")
    if stills:
        yield f"images/ ({len(stills)} photos and frames)", images(stills)


# --- accuracy ---


def people(
    det: Any, tensor: npt.NDArray[np.float32], pixels: npt.NDArray[np.uint8]
) -> list[list[float]]:
    """Person boxes above FLOOR as [x1, y1, x2, y2, score], best first."""
    found = det.infer(tensor, pixels)
    return [[d.x1, d.y1, d.x2, d.y2, d.score] for d in found if d.class_id == 0]


def iou(a: list[float], b: list[float]) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def chosen(names: list[str] | None) -> tuple[Setting, ...]:
    """SETTINGS by name (the reference always), or all of them."""
    if not names:
        return SETTINGS
    unknown = set(names) - {s.name for s in SETTINGS}
    if unknown:
        raise SystemExit(f"unknown settings {sorted(unknown)}; known: {[s.name for s in SETTINGS]}")
    return tuple(s for s in SETTINGS if s.name == REFERENCE or s.name in names)


ROUNDS, FRAMES = 15, 60
"""Speed rounds per setting, and pipeline frames per round, unless told otherwise."""


def positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number >= 1")
    return value


def parse_input_size(text: str) -> tuple[int, int]:
    """'352x608' -> (352, 608): an input size as `detector.input_size` takes it (H, W)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected HxW, e.g. 352x608") from None
    if h <= 0 or w <= 0 or h % 32 or w % 32:
        raise argparse.ArgumentTypeError(f"{text!r}: H and W must be positive multiples of 32")
    return h, w


def openvino_f32_at(sizes: list[tuple[int, int]]) -> tuple[Setting, ...]:
    """openvino f32 at each input size: the SETTINGS entry where there is one (at OWN_SIZE,
    "openvino f32" itself), else a new setting."""
    known = {
        s.input_size or OWN_SIZE: s
        for s in SETTINGS
        if s.runtime == "openvino"
        and s.precision == "f32"
        and s.model == "yolov8n_f32.onnx"
        and not s.check_margin
    }
    return tuple(
        known.get((h, w))
        or Setting(f"openvino f32 {h}x{w}", "yolov8n_f32.onnx", "openvino", "f32", (h, w))
        for h, w in sizes
    )


def _checked_at(name: str, tau: float) -> str:
    return f"{name} @ {tau}"


def record(shared: Path, settings: tuple[Setting, ...] = SETTINGS) -> dict[str, Any]:
    """Per clip, per frame, per setting: the person boxes above FLOOR. A checked setting
    checks near its own tau, so it runs once per threshold, at that threshold."""
    plain = tuple(s for s in settings if not s.check_margin)
    dets = build(plain, shared, tau=FLOOR)
    for s in settings:
        if s.check_margin:
            for tau in THRESHOLDS:
                dets.update(build((replace(s, name=_checked_at(s.name, tau)),), shared, tau=tau))
    ref = dets[REFERENCE]
    out: dict[str, Any] = {"checked_frames": {}}
    before = {n: d.checked_frames for n, d in dets.items() if d.reference is not None}
    for clip, frames in clips(shared):
        per: dict[str, list[Any]] = {name: [] for name in dets}
        for px in frames:
            tensor = ref.preprocess(px)  # every setting of the same input size reads it
            for name, det in dets.items():
                own = tensor if det.input_size == ref.input_size else det.preprocess(px)
                per[name].append(people(det, own, px))
        if not per[REFERENCE]:
            print(f"{clip}: no frame could be read; left out", file=sys.stderr)
            continue
        out[clip] = per
        checked = {n: dets[n].checked_frames - ran for n, ran in before.items()}
        before = {n: dets[n].checked_frames for n in before}
        out["checked_frames"][clip] = checked
        print(
            f"{clip}: {len(per[REFERENCE])} frames, re-run on the reference: {checked}",
            file=sys.stderr,
        )
    return out


def compare(frames: dict[str, list[Any]], name: str, tau: float) -> dict[str, Any]:
    """Decision agreement, recall and box IoU of one setting against the reference."""
    ref_frames, got_frames = frames[REFERENCE], frames[name]
    agree = lost = extra = unmatched = 0
    ious: list[float] = []
    score_diffs: list[float] = []
    for ref_boxes, got_boxes in zip(ref_frames, got_frames, strict=True):
        ref = [b for b in ref_boxes if b[4] > tau]
        got = [b for b in got_boxes if b[4] > tau]
        agree += bool(ref) == bool(got)
        lost += bool(ref) and not got
        extra += bool(got) and not ref
        for box in ref:
            best = max((iou(box, g) for g in got_boxes), default=0.0)
            if best >= MATCH_IOU:
                ious.append(best)
            else:
                unmatched += 1
        best_ref = max((b[4] for b in ref_boxes), default=0.0)
        best_got = max((b[4] for b in got_boxes), default=0.0)
        score_diffs.append(abs(best_ref - best_got))
    n = len(ref_frames)
    return {
        "frames": n,
        "recall": round(sum(any(b[4] > tau for b in f) for f in got_frames) / n, 4),
        "with_person": sum(any(b[4] > tau for b in f) for f in got_frames),
        "agreement": round(agree / n, 4),
        "lost": lost,
        "extra": extra,
        "boxes_ref": len(ious) + unmatched,
        "boxes_unmatched": unmatched,
        "iou_mean": round(statistics.fmean(ious), 4) if ious else None,
        "iou_min": round(min(ious), 4) if ious else None,
        "best_score_diff_max": round(max(score_diffs), 4),
    }


MARGINS = (0.05, 0.1, 0.15, 0.2, 0.25)
"""check_margin values the accuracy report simulates for every setting a check could carry."""


def checkable(s: Setting) -> bool:
    """A setting `check_margin` accepts: the float model at a lower precision or a smaller
    input, with no check of its own (f32 at the model's own size is the reference)."""
    own_size = s.input_size in (None, OWN_SIZE)
    return (
        s.name != REFERENCE
        and s.model == "yolov8n_f32.onnx"
        and not s.check_margin
        and not (own_size and s.precision == "f32")
    )


def simulated_check(
    ref_frames: list[Any], got_frames: list[Any], tau: float, margin: float
) -> dict[str, int]:
    """What `check_margin: margin` would decide on recorded frames (boxes above FLOOR): a frame
    with a person score in (tau - m, tau + m] takes the reference's boxes (onnxruntime f32's
    here; the check's own reference, OpenVINO f32 at 640x640, decides exactly as it on the
    shared footage), any other its own. Recorded boxes stand for the check's decode at
    tau - m, because greedy NMS keeps the same boxes above any threshold >= FLOOR; that decode
    compares float32 scores with float32(tau - m), and the trust test is in float64."""
    if tau - margin < FLOOR:
        raise ValueError(f"tau {tau} - margin {margin} is below the recorded floor {FLOOR}")
    low = np.float32(tau - margin)
    lost = extra = rerun = 0
    for ref_boxes, got_boxes in zip(ref_frames, got_frames, strict=True):
        unsure = any(np.float32(b[4]) > low and b[4] <= tau + margin for b in got_boxes)
        rerun += unsure
        decided = any(b[4] > tau for b in (ref_boxes if unsure else got_boxes))
        found = any(b[4] > tau for b in ref_boxes)
        lost += found and not decided
        extra += decided and not found
    return {"frames": len(ref_frames), "lost": lost, "extra": extra, "rerun": rerun}


def margins(raw: dict[str, Any], settings: tuple[Setting, ...]) -> dict[str, Any]:
    """Per checkable setting, per tau, per margin: the check's decisions over every clip."""
    out: dict[str, Any] = {}
    if not raw:
        return out
    recorded = set.intersection(*(set(frames) for frames in raw.values()))
    for s in (s for s in settings if checkable(s) and s.name in recorded):
        for tau in THRESHOLDS:
            for m in (m for m in MARGINS if tau - m >= FLOOR):
                total = {"frames": 0, "lost": 0, "extra": 0, "rerun": 0}
                for frames in raw.values():
                    one = simulated_check(frames[REFERENCE], frames[s.name], tau, m)
                    total = {k: total[k] + one[k] for k in total}
                out.setdefault(s.name, {}).setdefault(str(tau), {})[str(m)] = total
    return out


def accuracy(shared: Path, settings: tuple[Setting, ...] = SETTINGS) -> dict[str, Any]:
    raw = record(shared, settings)
    checked = raw.pop("checked_frames")
    if not raw:
        raise SystemExit(
            f"--accuracy: no frames in {shared / 'video'} (*.mp4, *.gif) or {shared / 'images'}"
        )
    table: dict[str, Any] = {}
    for tau in THRESHOLDS:
        for clip, frames in raw.items():
            rows = table.setdefault(str(tau), {}).setdefault(clip, {})
            for s in settings:
                key = _checked_at(s.name, tau) if s.check_margin else s.name
                if key in frames:
                    view = {REFERENCE: frames[REFERENCE], s.name: frames[key]}
                    rows[s.name] = compare(view, s.name, tau)
                    if s.check_margin:
                        rows[s.name]["rerun_f32"] = checked[clip][key]
    return {
        "table": table,
        "raw": raw,
        "checked_frames": checked,
        "margins": margins(raw, settings),
    }


def lossless(path: Path) -> set[str]:
    """Settings that lost no person at any threshold on any clip of an --accuracy JSON."""
    table = json.loads(path.read_text())["accuracy"]["table"]
    names = {name for clips_ in table.values() for rows in clips_.values() for name in rows}
    return {
        n
        for n in names
        if all(rows[n]["lost"] == 0 for clips_ in table.values() for rows in clips_.values())
    }


def accuracy_markdown(result: dict[str, Any]) -> str:
    """Per threshold: a row per setting, a cell per clip: recall (agreement, lost / extra)."""
    lines = []
    for tau, by_clip in result["table"].items():
        clip_names = list(by_clip)
        lines += [
            f"person score > {tau}; each cell: recall (frames with a person) — agreement of the "
            f"decision with {REFERENCE}, frames lost / extra:",
            "",
            "| setting | "
            + " | ".join(c.split(" ")[0] for c in clip_names)
            + " | box IoU mean / min |",
            "|---|" + "---|" * (len(clip_names) + 1),
        ]
        for name in by_clip[clip_names[0]]:
            cells, ious, low = [], [], []
            for clip in clip_names:
                r = by_clip[clip][name]
                cells.append(
                    f"{r['recall']:.1%} — {r['agreement']:.1%}, {r['lost']} / {r['extra']}"
                )
                matched = r["boxes_ref"] - r["boxes_unmatched"]
                if r["iou_mean"] is not None:
                    ious.append((r["iou_mean"], matched))
                    low.append(r["iou_min"])
            total = sum(n for _, n in ious)
            mean = sum(m * n for m, n in ious) / total if total else float("nan")
            lines.append(
                f"| {name} | "
                + " | ".join(cells)
                + f" | {mean:.3f} / {min(low, default=float('nan')):.3f} |"
            )
        lines.append("")
    return "\n".join(lines + margins_markdown(result.get("margins", {})))


def margins_markdown(by_setting: dict[str, Any]) -> list[str]:
    """A row per setting and margin: frames lost / extra and re-run, at each threshold."""
    if not by_setting:
        return []
    taus = list(next(iter(by_setting.values())))
    lines = [
        "What `check_margin` would decide (simulated on the recorded boxes; frames lost / "
        f"extra against {REFERENCE}, frames re-run on the reference):",
        "",
        "| setting | check_margin | " + " | ".join(f"at {t}" for t in taus) + " |",
        "|---|---|" + "---|" * len(taus),
    ]
    for name, by_tau in by_setting.items():
        for m in dict.fromkeys(m for t in taus for m in by_tau[t]):
            cells = []
            for t in taus:
                r = by_tau[t].get(m)  # None: tau - m is below the recorded floor
                share = r["rerun"] / r["frames"] if r and r["frames"] else 0.0
                cells.append(
                    f"{r['lost']} / {r['extra']}, re-run {r['rerun']} ({share:.1%})" if r else "—"
                )
            lines.append(f"| {name} | {m} | " + " | ".join(cells) + " |")
    return [*lines, ""]


# --- speed ---

VIDEO = "one-by-one-person-detection.mp4"
HD = (720, 1280)


def read_frames(
    shared: Path, count: int, size: tuple[int, int] | None = None, start: int = 300
) -> list[Any]:
    """`count` frames of the shared office video from `start` on (at 300 a person is in view)."""
    import cv2

    cap = cv2.VideoCapture(str(shared / "video" / VIDEO))
    cap.set(cv2.CAP_PROP_POS_FRAMES, start)
    frames: list[Any] = []
    while len(frames) < count:
        ok, px = cap.read()
        if not ok:
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            continue
        frames.append(cv2.resize(px, (size[1], size[0])) if size else px)
    cap.release()
    return frames


def _cpu_s() -> float:
    """CPU seconds of this process so far, every thread (the runtime's included)."""
    t = os.times()
    return t.user + t.system


def _median_ms(seconds: list[float]) -> float:
    return round(statistics.median(seconds) * 1e3, 2)


def inference(shared: Path, rounds: int, per_round: int) -> dict[str, Any]:
    """ms per inference for every setting: the same letterboxed tensors, the same threads,
    settings in a rotating order every round after a warm-up; median of the round medians."""
    dets = build(SETTINGS, shared)
    ref = dets[REFERENCE]
    pixels = read_frames(shared, per_round)
    tensors = [ref.preprocess(px).copy() for px in pixels]
    own = {  # a setting with another input size gets its own letterbox of the same frames
        name: [det.preprocess(px).copy() for px in pixels]
        for name, det in dets.items()
        if det.input_size != ref.input_size
    }
    names = list(dets)
    for name, det in dets.items():
        for tensor in own.get(name, tensors)[:3]:
            det.run(tensor)
    per_setting: dict[str, list[float]] = {name: [] for name in names}
    for r in range(rounds):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            det, times = dets[name], []
            checked = det.reference is not None  # run, decode, the reference when unsure
            for tensor, px in zip(own.get(name, tensors), pixels, strict=True):
                t0 = time.perf_counter()
                det.infer(tensor, px) if checked else det.run(tensor)
                times.append(time.perf_counter() - t0)
            per_setting[name].append(statistics.median(times))
    rows = {}
    for name, medians in per_setting.items():
        rows[name] = {
            "ms": _median_ms(medians),
            "round_min_ms": round(min(medians) * 1e3, 2),
            "round_max_ms": round(max(medians) * 1e3, 2),
            "rounds": len(medians),
            "runtime": dets[name].runtime.describe(),
        }
    return {
        "rows": rows,
        "frames_per_round": per_round,
        "skipped": sorted(set(s.name for s in SETTINGS) - set(dets)),
    }


class EndToEnd:
    """One setting through `fencekit run` against a bare loop of the same runtime."""

    def __init__(self, setting: Setting, shared: Path, workdir: Path):
        self.setting, self.shared, self.workdir = setting, shared, workdir

    def config(self, capture_thread: bool = False) -> Any:
        from fencekit.config import parse_config
        from fencekit.registry import load_registry

        detector = {"plugin": "yolov8-onnx", **self.setting.options(self.shared)}
        detector["model"] = str(detector["model"])
        data = {
            "source": {"plugin": "video", "path": str(self.shared / "video" / VIDEO), "loop": True},
            "detector": detector,
            "robot": {"plugin": "log", "output": str(self.workdir / "robot.jsonl")},
            "telemetry": {"events": str(self.workdir / "events.jsonl"), "summary": False},
            "runtime": {"capture_thread": capture_thread},
        }
        return parse_config(data, load_registry())

    def bare(self, frames: int) -> tuple[float, float]:
        """Frames per second of the runtime alone on pre-made tensors of the frames the
        pipeline replays (the video from its start), and its CPU ms per frame."""
        from fencekit.pipeline import build_stages

        det: Any = build_stages(self.config()).detector
        pixels = read_frames(self.shared, frames, start=0)
        tensors = [det.preprocess(px).copy() for px in pixels]
        for tensor in tensors[:3]:  # warmed up, as the pipeline is
            det.run(tensor)
        t0, c0 = time.perf_counter(), _cpu_s()
        for tensor in tensors:
            det.run(tensor)
        return len(tensors) / (time.perf_counter() - t0), (_cpu_s() - c0) / len(tensors) * 1e3

    def video_loop(self, frames: int) -> tuple[float, float]:
        """The loop an application writes without fencekit, on the same video and runtime:
        read a frame (one FFmpeg thread, as the video source), letterbox, run, decode (with
        the check, for a checked setting), in one thread. Its fps and CPU ms per frame, timed
        from the first result to the last."""
        import cv2

        from fencekit.pipeline import build_stages

        det: Any = build_stages(self.config()).detector
        path = str(self.shared / "video" / VIDEO)
        cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
        try:
            done: list[tuple[float, float]] = []
            while len(done) <= frames:
                ok, px = cap.read()
                if not ok:
                    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                det.infer(det.preprocess(px), px)
                done.append((time.perf_counter(), _cpu_s()))
        finally:
            cap.release()
        return _per_frame(done)

    def pipeline(self, frames: int, capture_thread: bool) -> tuple[float, ...]:
        """Frames per second of the whole pipeline on the same video, decoding inline or in
        the capture thread (which then also runs the detector's prepare step), and its CPU
        ms per frame (every thread); timed from the first frame's result to the last, so
        start-up is not counted. Then the medians of the gap from one inference's end to the
        next one's start (the pipeline's serial share of a frame) and of the inference."""
        from fencekit.pipeline import Pipeline

        done: list[tuple[float, float]] = []
        pipeline = Pipeline(
            self.config(capture_thread),
            max_frames=frames + 1,
            on_frame=lambda _: done.append((time.perf_counter(), _cpu_s())),
        )
        detector: Any = pipeline.stages.detector
        detector.detect(Frame(read_frames(self.shared, 1)[0], 0, 0.0))
        runs: list[tuple[float, float]] = []
        detector.on_inference = lambda t0, t1: runs.append((t0, t1))
        pipeline.run()
        runs = runs[3:]  # warmed up
        gap = statistics.median(b[0] - a[1] for a, b in itertools.pairwise(runs))
        inference = statistics.median(b - a for a, b in runs)
        return (*_per_frame(done), gap * 1e3, inference * 1e3)

    def throughput(self, rounds: int, frames: int) -> dict[str, Any]:
        """Bare loop, video loop, pipeline decoding inline, pipeline with the capture thread,
        in short rounds (the shared machine's speed drifts within seconds), each round
        starting one mode later. Each pipeline is compared with both loops of its round."""
        modes: list[tuple[str, Callable[[], tuple[float, ...]]]] = [
            ("bare", lambda: self.bare(frames)),
            ("video", lambda: self.video_loop(frames)),
            ("inline", lambda: self.pipeline(frames, capture_thread=False)),
            ("thread", lambda: self.pipeline(frames, capture_thread=True)),
        ]
        rows = []
        for r in range(rounds):
            row = {}
            for mode, run in modes[r % 4 :] + modes[: r % 4]:
                fps, cpu_ms, *serial = run()
                row[f"{mode}_fps"], row[f"{mode}_cpu_ms"] = round(fps, 2), round(cpu_ms, 3)
                if serial:
                    row[f"{mode}_gap_ms"], row[f"{mode}_run_ms"] = (round(v, 3) for v in serial)
            rows.append(row)
        out: dict[str, Any] = {"rounds": rows, "frames_per_round": frames}
        for mode in ("video", "inline", "thread"):
            out[mode] = _against(rows, mode, "bare")
            if mode != "video":
                out[f"{mode}_vs_video"] = _against(rows, mode, "video")
                for key in ("gap_ms", "run_ms"):
                    out[mode][f"{key}_median"] = round(
                        statistics.median(r[f"{mode}_{key}"] for r in rows), 3
                    )
        for mode in ("bare", "video"):
            out[f"{mode}_fps_median"] = round(statistics.median(r[f"{mode}_fps"] for r in rows), 2)
        return out


def _per_frame(done: list[tuple[float, float]]) -> tuple[float, float]:
    """Frames per second and CPU ms per frame between the first and the last of `done`
    (wall and CPU seconds at each frame's result), so start-up is not counted."""
    (w0, c0), (w1, c1) = done[0], done[-1]
    frames = len(done) - 1
    return frames / (w1 - w0), (c1 - c0) / frames * 1e3


def _against(rows: list[dict[str, float]], mode: str, base: str) -> dict[str, float]:
    """`mode`'s fps over `base`'s, round by round, and its CPU ms per frame beyond `base`."""
    ratios = [r[f"{mode}_fps"] / r[f"{base}_fps"] for r in rows]
    extra = [r[f"{mode}_cpu_ms"] - r[f"{base}_cpu_ms"] for r in rows]
    return {
        "ratio_median": round(statistics.median(ratios), 3),
        "ratio_min": round(min(ratios), 3),
        "ratio_max": round(max(ratios), 3),
        "extra_cpu_ms_median": round(statistics.median(extra), 3),
    }


class Latency:
    """One setting's pipeline stepped one 1280x720 frame at a time, in rounds that alternate
    with the other settings': framework overhead (the step minus inference, the f32 check
    included in inference) and capture-to-command (prepare + the whole step)."""

    WARM = 5

    def __init__(self, e2e: EndToEnd):
        from fencekit.pipeline import Pipeline

        self.pipeline = Pipeline(e2e.config(), max_frames=10**9)
        self.det = det = self.pipeline.stages.detector
        self.runs: list[float] = []
        for runs in (det, getattr(det, "reference", None)):  # the check's runs are inference
            if runs is not None and hasattr(runs, "on_inference"):
                runs.on_inference = self._timed
        self.prepare = getattr(det, "prepare", None)
        self.pipeline.stages.robot.connect()
        self.index = 0
        self.overhead: list[float] = []
        self.latency: list[float] = []
        self.prepared: list[float] = []
        self.inference: list[float] = []

    def _timed(self, t0: float, t1: float) -> None:
        self.runs.append((t1 - t0) * 1e3)

    def step(self, frames: list[Any]) -> None:
        for px in frames:
            i, self.index = self.index, self.index + 1
            t0 = time.perf_counter()
            frame = Frame(px, i, i / 30.0, prepared=self.prepare(px) if self.prepare else None)
            t1 = time.perf_counter()
            before = len(self.runs)
            self.pipeline.step(frame)
            t2 = time.perf_counter()
            if i < self.WARM:
                continue
            inference = sum(self.runs[before:])
            self.overhead.append((t2 - t1) * 1e3 - inference)
            self.latency.append((t2 - t0) * 1e3)
            self.prepared.append((t1 - t0) * 1e3)
            self.inference.append(inference)

    def close(self) -> dict[str, Any]:
        self.pipeline.stages.robot.close()
        self.pipeline.events.close()
        return {
            "overhead_ms": _stats(self.overhead),
            "capture_to_command_ms": _stats(self.latency),
            "prepare_ms": _stats(self.prepared),
            "inference_ms": _stats(self.inference),
            "checked_frames": getattr(self.det, "checked_frames", 0),
        }


def latencies(
    settings: list[Setting], shared: Path, workdir: Path, rounds: int, per_round: int
) -> dict[str, Any]:
    """Every setting's latency on the same 1280x720 frames, settings in a rotating order."""
    frames = read_frames(shared, per_round, HD)
    probes = {s.name: Latency(EndToEnd(s, shared, workdir)) for s in settings}
    names = list(probes)
    for probe in probes.values():
        probe.step(frames[: Latency.WARM])
    for r in range(rounds):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            probes[name].step(frames)
    return {name: probe.close() for name, probe in probes.items()}


def _stats(values: list[float]) -> dict[str, float]:
    arr = np.asarray(values, float)
    return {
        "p50": round(float(np.percentile(arr, 50)), 3),
        "p99": round(float(np.percentile(arr, 99)), 3),
        "n": int(arr.size),
    }


def fastest_accurate(speed: dict[str, Any], accurate: set[str]) -> str:
    rows = speed["rows"]
    return min((n for n in rows if n in accurate), key=lambda n: rows[n]["ms"])


LOST = {
    "onnxruntime f32": 0,
    "onnxruntime int8": 2,
    "openvino f32": 0,
    "openvino bf16": 3,
    "openvino f16": 0,
    "openvino int8 f32": 2,
    "openvino int8 bf16": 2,
    "openvino f32 384x640": 1,
    "openvino bf16 384x640": 4,
    "openvino f16 384x640": 1,
    "openvino bf16 + f32 check": 0,
    "openvino f32 384x640 + 640x640 check": 0,
    "openvino f32 224x384": 21,
}
"""Frames of the shared footage (1498) where the setting has no person above 0.65 and the
reference has one (`--accuracy`, 2026-12-16, 2026-12-19 for 224x384 and 2026-12-20 for the
384x640 check, docs/DETECTOR.md); a checked setting checks at the threshold it runs at."""


def speed(
    shared: Path, rounds: int, accurate: set[str], pipeline_frames: int, pipeline_rounds: int = 16
) -> dict[str, Any]:
    """Every setting side by side (ms per inference, then capture-to-command and overhead in
    the pipeline, in alternating rounds), then the pipeline's throughput against a bare loop
    on the fastest accurate setting and on the fastest of all."""
    result: dict[str, Any] = {"machine": machine(), "inference": inference(shared, rounds, 5)}
    rows = result["inference"]["rows"]
    best = fastest_accurate(result["inference"], accurate)
    fastest = fastest_accurate(result["inference"], set(rows))
    with tempfile.TemporaryDirectory() as tmp:
        ran = [s for s in SETTINGS if s.name in rows]
        result["latency"] = latencies(ran, shared, Path(tmp), 6, max(pipeline_frames // 6, 5))
        for name in dict.fromkeys([best, fastest]):
            e2e = EndToEnd(next(s for s in SETTINGS if s.name == name), shared, Path(tmp))
            result.setdefault("end_to_end", {})[name] = {
                "throughput": e2e.throughput(pipeline_rounds, pipeline_frames),
                **result["latency"][name],
            }
    result["fastest_accurate"], result["fastest"] = best, fastest
    result["accurate"] = sorted(accurate)
    return result


def speed_markdown(result: dict[str, Any]) -> str:
    rows, lat = result["inference"]["rows"], result.get("latency", {})
    lines = [
        "| setting | ms per inference (median of round medians; min–max) | frames lost at 0.65 "
        "(of 1498) | inference in the pipeline p50 | overhead p50 / p99 | prepare p50 | "
        "capture-to-command p50 / p99 | frames re-run on the reference |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in sorted(rows.items(), key=lambda kv: kv[1]["ms"]):
        lost = result.get("lost", LOST).get(name, "?")
        cells = [f"{r['ms']} ({r['round_min_ms']}–{r['round_max_ms']})", str(lost)]
        e = lat.get(name)
        if e:
            o, c = e["overhead_ms"], e["capture_to_command_ms"]
            n = c["n"]
            cells += [
                f"{e['inference_ms']['p50']} ms",
                f"{o['p50']} / {o['p99']} ms",
                f"{e['prepare_ms']['p50']} ms",
                f"**{c['p50']}** / {c['p99']} ms",
                f"{e['checked_frames']} of {n + Latency.WARM}" if e["checked_frames"] else "—",
            ]
        else:
            cells += ["—"] * 5
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", *throughput_markdown(result.get("end_to_end", {}))]
    skipped = result["inference"].get("skipped") or []
    if skipped:
        capabilities = ", ".join(result.get("machine", {}).get("openvino_cpu") or ["?"])
        lines += [
            "",
            f"Not run: {', '.join(skipped)} (this CPU's OpenVINO capabilities: {capabilities}).",
        ]
    return "\n".join(lines)


def throughput_markdown(end_to_end: dict[str, Any]) -> list[str]:
    """Each pipeline (capture thread + prepare, decoding inline) over the bare loop and over
    the video loop of the same rounds: median (min–max), then CPU ms per frame beyond."""

    def cell(r: dict[str, float]) -> str:
        return f"{r['ratio_median']} ({r['ratio_min']}–{r['ratio_max']})"

    lines = [
        "| setting | fps: bare loop / video loop | video loop / bare | pipeline / bare: "
        "capture thread; inline | pipeline / video loop: capture thread; inline | CPU ms per "
        "frame beyond the bare loop: video loop; capture thread; inline | in the pipeline: "
        "inference p50; gap between inferences p50 (capture thread; inline) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, e in end_to_end.items():
        t = e["throughput"]
        v, th, il = t["video"], t["thread"], t["inline"]
        cpu = "; ".join(str(r["extra_cpu_ms_median"]) for r in (v, th, il))
        lines.append(
            f"| {name} | {t['bare_fps_median']} / {t['video_fps_median']} | {cell(v)} | "
            f"{cell(th)}; {cell(il)} | {cell(t['thread_vs_video'])}; "
            f"{cell(t['inline_vs_video'])} | {cpu} | {th['run_ms_median']}; "
            f"{th['gap_ms_median']} ms ({th['gap_ms_median'] / th['run_ms_median']:.1%}); "
            f"{il['run_ms_median']}; {il['gap_ms_median']} ms |"
        )
    return lines


def machine() -> dict[str, Any]:
    import onnxruntime

    info: dict[str, Any] = {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "onnxruntime": onnxruntime.__version__,
        "load_average": [round(v, 2) for v in os.getloadavg()],
        "date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"),
    }
    from fencekit_plugins.detectors._runtimes import import_openvino

    try:
        openvino = import_openvino()
    except FencekitError:
        info["openvino"] = None
    else:
        info["openvino"] = openvino.__version__
        core = openvino.Core()
        info["openvino_cpu"] = list(core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
    return info


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=default_shared())
    parser.add_argument("--accuracy", action="store_true", help="compare every frame instead")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument(
        "--rounds", type=positive, help=f"speed rounds per setting (default {ROUNDS})"
    )
    parser.add_argument(
        "--frames", type=positive, help=f"pipeline frames per round (default {FRAMES})"
    )
    parser.add_argument(
        "--accurate-from",
        type=Path,
        help="an --accuracy JSON: settings that lost no person anywhere may be the fastest "
        f"accurate one (default: {', '.join(ACCURATE)})",
    )
    parser.add_argument(
        "--input-size",
        nargs="+",
        type=parse_input_size,
        default=[],
        metavar="HxW",
        help="with --accuracy: also openvino f32 at these input sizes (e.g. 352x608), with "
        "the check_margin each would need",
    )
    parser.add_argument(
        "--settings",
        nargs="+",
        metavar="NAME",
        help=f"with --accuracy: only these settings (and {REFERENCE}); default: all",
    )
    args = parser.parse_args(argv)
    set_options = {"--" + k.replace("_", "-") for k, v in vars(args).items() if v not in (None, [])}
    speed_only = {"--rounds", "--frames", "--accurate-from"}
    accuracy_only = {"--settings", "--input-size"}
    if args.accuracy and (ignored := sorted(set_options & speed_only)):
        parser.error(f"{', '.join(ignored)}: for the speed run, not --accuracy")
    if not args.accuracy and (ignored := sorted(set_options & accuracy_only)):
        parser.error(f"{', '.join(ignored)}: only with --accuracy")
    settings: tuple[Setting, ...] = SETTINGS
    if args.accuracy:
        settings = tuple(dict.fromkeys(chosen(args.settings) + openvino_f32_at(args.input_size)))
    for model in {s.model for s in settings}:
        if not (args.shared / "models" / model).is_file():
            raise SystemExit(f"needs {args.shared / 'models' / model} (pass --shared)")
    result: dict[str, Any] = {"machine": machine()}
    if args.accuracy:
        result["accuracy"] = accuracy(args.shared, settings)
        text = accuracy_markdown(result["accuracy"])
    else:
        accurate = lossless(args.accurate_from) if args.accurate_from else set(ACCURATE)
        rounds = ROUNDS if args.rounds is None else args.rounds
        frames = FRAMES if args.frames is None else args.frames
        result["speed"] = speed(args.shared, rounds, accurate, frames)
        text = speed_markdown(result["speed"])
    result["machine"]["load_average_end"] = [round(v, 2) for v in os.getloadavg()]
    if args.json:
        args.json.write_text(json.dumps(result) + "\n")
    print(text)


if __name__ == "__main__":
    main()
