"""Person recall of yolov8-onnx on the shared footage: letterbox vs stretch, and its overhead.

For every video in <shared>/video (*.mp4, *.gif) and each resize mode, the fraction of frames
with at least one person above a score threshold (0.5 as in SOURCES.md, and the paper's 0.65).
Then the framework's own cost per 1280x720 frame: preprocess and postprocess, timed apart from
the inference. Every runtime and precision side by side: fencekit_tools.bench.runtimes.

    python -m fencekit_tools.bench.recall [--shared DIR] [--runtime R] [--json out.json]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt
import onnxruntime

from .common import build_plugin, cpu_name

RESIZES: tuple[Literal["letterbox", "stretch"], ...] = ("letterbox", "stretch")
THRESHOLDS = (0.5, 0.65)
FLOOR = 0.25
"""Detectors run at this tau; a frame's best person score then answers every threshold above."""


def default_shared() -> Path:
    env = os.environ.get("FENCEKIT_SHARED")
    return Path(env) if env else Path(__file__).resolve().parents[3] / "shared"


def frames(path: Path) -> Iterator[npt.NDArray[np.uint8]]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise SystemExit(f"cannot open {path}")
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                return
            yield np.asarray(frame, dtype=np.uint8)
    finally:
        cap.release()


def best_person_score(det: Any, frame: npt.NDArray[np.uint8]) -> float:
    raw = det.run(det.preprocess(frame))
    return max((d.score for d in det.postprocess(raw, frame.shape)), default=0.0)


def recall(model: Path, shared: Path, runtime: str) -> list[dict[str, Any]]:
    dets = {
        r: build_plugin(
            "detectors", "yolov8-onnx", model=model, resize=r, tau=FLOOR, runtime=runtime
        )
        for r in RESIZES
    }
    rows = []
    videos = sorted(p for p in (shared / "video").iterdir() if p.suffix in (".mp4", ".gif"))
    for path in videos:
        best: dict[str, list[float]] = {r: [] for r in RESIZES}
        size = ""
        for frame in frames(path):
            size = f"{frame.shape[1]}x{frame.shape[0]}"
            for resize, det in dets.items():
                best[resize].append(best_person_score(det, frame))
        for mode, scores in best.items():
            row: dict[str, Any] = {
                "video": path.name,
                "size": size,
                "frames": len(scores),
                "resize": mode,
            }
            for thr in THRESHOLDS:
                row[f"recall@{thr}"] = round(sum(s > thr for s in scores) / len(scores), 4)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def _median_ms(fn: Callable[[], object], n: int) -> float:
    fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return round(statistics.median(times) * 1e3, 3)


def overhead(model: Path, shared: Path, runtime: str) -> list[dict[str, Any]]:
    """Median ms per 1280x720 frame at the default settings (zidane.jpg: two people)."""
    read = cv2.imread(str(shared / "images" / "zidane.jpg"))
    if read is None or read.shape[:2] != (720, 1280):
        read = np.random.default_rng(0).integers(0, 256, (720, 1280, 3), np.uint8)
    image: npt.NDArray[np.uint8] = np.asarray(read, dtype=np.uint8)
    rows = []
    for resize in RESIZES:
        det = build_plugin("detectors", "yolov8-onnx", model=model, resize=resize, runtime=runtime)
        tensor = det.preprocess(image)
        raw = det.run(tensor).copy()  # OpenVINO reuses its output buffer
        pre = _median_ms(partial(det.preprocess, image), 500)
        post = _median_ms(partial(det.postprocess, raw, image.shape), 500)
        run = _median_ms(partial(det.run, tensor), 30)
        rows.append(
            {
                "resize": resize,
                "preprocess_ms": pre,
                "postprocess_ms": post,
                "framework_ms": round(pre + post, 3),
                "session_run_ms": run,
                "runtime": det.runtime.describe(),
                "detections": len(det.postprocess(raw, image.shape)),
            }
        )
    return rows


def machine() -> str:
    return f"{cpu_name()}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}"


def markdown(result: dict[str, Any]) -> str:
    lines = [
        f"{result['date']}, {result['machine']}, onnxruntime {result['onnxruntime']}, "
        f"OpenCV {result['opencv']}, model {result['model']}",
        "",
        "| video | frames | resize | person > 0.5 | person > 0.65 |",
        "|---|---|---|---|---|",
    ]
    for r in result["recall"]:
        lines.append(
            f"| {r['video']} ({r['size']}) | {r['frames']} | {r['resize']} | "
            f"{r['recall@0.5']:.1%} | {r['recall@0.65']:.1%} |"
        )
    lines += [
        "",
        "| resize | preprocess | postprocess | framework total | session.run |",
        "|---|---|---|---|---|",
    ]
    for r in result["overhead"]:
        lines.append(
            f"| {r['resize']} | {r['preprocess_ms']} ms | {r['postprocess_ms']} ms | "
            f"{r['framework_ms']} ms | {r['session_run_ms']} ms |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=default_shared())
    parser.add_argument("--model", type=Path, help="default: <shared>/models/yolov8n_int8.onnx")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--overhead-only", action="store_true")
    parser.add_argument(
        "--runtime",
        choices=("auto", "onnxruntime", "openvino"),
        default="auto",
        help="detector.runtime (auto keeps the int8 model on onnxruntime)",
    )
    args = parser.parse_args(argv)
    model = args.model or args.shared / "models" / "yolov8n_int8.onnx"
    if not model.is_file():
        raise SystemExit(f"needs the model {model} (pass --shared or --model)")
    result: dict[str, Any] = {
        "date": datetime.date.today().isoformat(),
        "machine": machine(),
        "onnxruntime": onnxruntime.__version__,
        "opencv": cv2.__version__,
        "model": model.name,
        "overhead": overhead(model, args.shared, args.runtime),
        "recall": [] if args.overhead_only else recall(model, args.shared, args.runtime),
    }
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    print(markdown(result))


if __name__ == "__main__":
    main()
