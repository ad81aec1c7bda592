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
import json
import os
import statistics
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fencekit.types import FencekitError

from .common import build_plugin, cpu_name

FLOOR = 0.25
"""Detectors run at this tau; boxes above each threshold are then the boxes at that tau
(NMS only removes a box for a better one, so it never removes the best box above tau)."""
THRESHOLDS = (0.65, 0.5)
MATCH_IOU = 0.5
REFERENCE = "onnxruntime f32"


@dataclass(frozen=True)
class Setting:
    """One runtime/precision on one of the shared models."""

    name: str
    model: str
    runtime: str
    precision: str

    def options(self, shared: Path, **extra: Any) -> dict[str, Any]:
        return {
            "model": shared / "models" / self.model,
            "runtime": self.runtime,
            "precision": self.precision,
            **extra,
        }


SETTINGS = (
    Setting(REFERENCE, "yolov8n_f32.onnx", "onnxruntime", "f32"),
    Setting("onnxruntime int8", "yolov8n_int8.onnx", "onnxruntime", "f32"),
    Setting("openvino f32", "yolov8n_f32.onnx", "openvino", "f32"),
    Setting("openvino bf16", "yolov8n_f32.onnx", "openvino", "bf16"),
    Setting("openvino f16", "yolov8n_f32.onnx", "openvino", "f16"),
    Setting("openvino int8 f32", "yolov8n_int8.onnx", "openvino", "f32"),
    Setting("openvino int8 bf16", "yolov8n_int8.onnx", "openvino", "bf16"),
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

    for path in sorted((shared / "video").iterdir()):
        if path.suffix in (".mp4", ".gif"):
            yield path.name, video(path)
    yield "images/ (10 photos and frames)", images(sorted((shared / "images").iterdir()))


# --- accuracy ---


def people(det: Any, tensor: npt.NDArray[np.float32], shape: tuple[int, ...]) -> list[list[float]]:
    """Person boxes above FLOOR as [x1, y1, x2, y2, score], best first."""
    found = det.postprocess(det.run(tensor), shape)
    return [[d.x1, d.y1, d.x2, d.y2, d.score] for d in found if d.class_id == 0]


def iou(a: list[float], b: list[float]) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def record(shared: Path) -> dict[str, Any]:
    """Per clip, per frame, per setting: the person boxes above FLOOR."""
    dets = build(SETTINGS, shared, tau=FLOOR)
    ref = dets[REFERENCE]
    out: dict[str, Any] = {}
    for clip, frames in clips(shared):
        per: dict[str, list[Any]] = {name: [] for name in dets}
        for px in frames:
            tensor = ref.preprocess(px)  # every setting reads this same tensor
            for name, det in dets.items():
                per[name].append(people(det, tensor, px.shape))
        out[clip] = per
        print(f"{clip}: {len(per[REFERENCE])} frames", file=sys.stderr, flush=True)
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


def accuracy(shared: Path) -> dict[str, Any]:
    raw = record(shared)
    table = {
        str(tau): {
            clip: {name: compare(frames, name, tau) for name in frames}
            for clip, frames in raw.items()
        }
        for tau in THRESHOLDS
    }
    return {"table": table, "raw": raw}


def accuracy_markdown(result: dict[str, Any]) -> str:
    lines = []
    for tau, clips_ in result["table"].items():
        lines += [
            f"person score > {tau}; agreement, lost/extra and IoU against {REFERENCE}:",
            "",
            "| clip | setting | frames with a person (recall) | agreement | lost / extra "
            "| boxes matched (IoU >= 0.5) | IoU mean / min | max best-score diff |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for clip, rows in clips_.items():
            for name, r in rows.items():
                matched = r["boxes_ref"] - r["boxes_unmatched"]
                iou_text = "—" if r["iou_mean"] is None else f"{r['iou_mean']} / {r['iou_min']}"
                lines.append(
                    f"| {clip} | {name} | {r['with_person']}/{r['frames']} ({r['recall']:.1%}) | "
                    f"{r['agreement']:.1%} | {r['lost']} / {r['extra']} | "
                    f"{matched}/{r['boxes_ref']} | {iou_text} | {r['best_score_diff_max']} |"
                )
        lines.append("")
    return "\n".join(lines)


def machine() -> dict[str, Any]:
    import onnxruntime

    info: dict[str, Any] = {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "onnxruntime": onnxruntime.__version__,
        "load_average": [round(v, 2) for v in os.getloadavg()],
        "date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"),
    }
    try:
        import openvino

        info["openvino"] = openvino.__version__
        core = openvino.Core()
        info["openvino_cpu"] = list(core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
    except ImportError:
        info["openvino"] = None
    return info


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=default_shared())
    parser.add_argument("--accuracy", action="store_true", help="compare every frame instead")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    for model in {s.model for s in SETTINGS}:
        if not (args.shared / "models" / model).is_file():
            raise SystemExit(f"needs {args.shared / 'models' / model} (pass --shared)")
    result: dict[str, Any] = {"machine": machine()}
    if args.accuracy:
        result["accuracy"] = accuracy(args.shared)
        text = accuracy_markdown(result["accuracy"])
    else:
        raise SystemExit("speed: not yet")
    result["machine"]["load_average_end"] = [round(v, 2) for v in os.getloadavg()]
    if args.json:
        args.json.write_text(json.dumps(result) + "\n")
    print(text)


if __name__ == "__main__":
    main()
