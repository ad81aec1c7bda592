"""yolov8-onnx: decoding on tiny ONNX models with known outputs, then the real model.

Tiny models (tests/onnx_fixture.py) always run. The real-model tests need ../shared (or
FENCEKIT_SHARED) and compare against tests/data/reference_boxes.json, recorded with
`python tests/plugins/test_detector_yolov8.py --record` and reviewed by eye.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import re
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from conftest import SHARED
from fencekit_plugins.detectors.yolov8_onnx import (
    MODEL_ENV,
    YoloV8Detector,
    YoloV8Settings,
    read_graph,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from onnx_fixture import PERSON, FakeBox, output_array
from pydantic import ValidationError

from fencekit.registry import load_registry
from fencekit.types import Detection, FencekitError, Frame, StageFault

HERE = Path(__file__).resolve().parents[1]  # tests/, whose data/ holds the reference boxes
REFERENCE = HERE / "data" / "reference_boxes.json"
PAD = 114 / 255

"""In a 640x640 input: corners (270, 220, 370, 420)."""


def _frame(h: int = 720, w: int = 1280, value: int = 60) -> Frame:
    return Frame(np.full((h, w, 3), value, np.uint8), 0, 0.0)


@pytest.fixture(autouse=True)
def _no_model_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(MODEL_ENV, raising=False)


def detector(path: Path, **kw: Any) -> YoloV8Detector:
    """On onnxruntime, the reference path (OpenVINO: tests/plugins/test_detector_runtimes.py)."""
    return YoloV8Detector(YoloV8Settings(model=path, **{"runtime": "onnxruntime", **kw}))


def boxes(dets: list[Detection]) -> list[tuple[float, ...]]:
    return [(d.x1, d.y1, d.x2, d.y2) for d in dets]


# --- decoding -----------------------------------------------------------------------------


@pytest.mark.parametrize("sigmoid", [True, False], ids=["probabilities", "logits"])
def test_letterbox_maps_boxes_back_to_frame_pixels(models: Any, sigmoid: bool) -> None:
    # 1280x720 -> gain 0.5, 640x360 image centred with 140 rows of pad above
    det = detector(models(sigmoid=sigmoid))
    (d,) = det.detect(_frame())
    assert boxes([d]) == [pytest.approx((540, 160, 740, 560), abs=1e-3)]
    assert d.score == pytest.approx(0.9, abs=1e-5)
    assert (d.class_id, d.label) == (0, "person")


def test_letterbox_portrait_frame(models: Any) -> None:
    # 810x1080 (bus.jpg): gain 640/1080, 480x640 image with 80 columns of pad on the left
    (d,) = detector(models()).detect(_frame(1080, 810))
    r = 640 / 1080
    assert boxes([d]) == [pytest.approx(((270 - 80) / r, 220 / r, (370 - 80) / r, 420 / r))]


def test_stretch_scales_each_axis(models: Any) -> None:
    (d,) = detector(models(), resize="stretch").detect(_frame())
    assert boxes([d]) == [pytest.approx((540, 220 * 720 / 640, 740, 420 * 720 / 640))]


def test_boxes_are_clipped_to_the_frame(models: Any) -> None:
    edge = FakeBox(620, 150, 80, 40, 0, 0.9)  # reaches past x=640 and into the top pad
    (d,) = detector(models((edge,))).detect(_frame())
    assert boxes([d]) == [pytest.approx((1160, 0, 1280, (170 - 140) / 0.5))]


def test_threshold_is_strict_and_applies_to_the_best_class(models: Any) -> None:
    cands = (
        FakeBox(100, 320, 40, 80, 0, 0.64),  # below tau
        FakeBox(200, 320, 40, 80, 0, 0.66),  # kept
        FakeBox(300, 320, 40, 80, 2, 0.9, others={0: 0.8}),  # person > tau, but best is car
        FakeBox(400, 320, 40, 80, 3, 0.7),
    )
    path = models(cands)
    found = detector(path).detect(_frame(640, 640))
    assert [(d.x1, round(d.score, 3)) for d in found] == [(180, 0.66)]
    several = detector(path, classes=[0, 2]).detect(_frame(640, 640))
    assert [(d.label, d.class_id) for d in several] == [("car", 2), ("person", 0)]
    assert detector(path, tau=0.95).detect(_frame(640, 640)) == []


def test_threshold_boundary_on_exact_values(models: Any) -> None:
    det = detector(models(), tau=0.5)
    raw = output_array([FakeBox(100, 100, 20, 20, 0, 0.5), FakeBox(300, 300, 20, 20, 0, 0.5001)])
    (d,) = det.postprocess(raw, (640, 640, 3))
    assert d.x1 == 290


def test_nms_keeps_best_box_per_class(models: Any) -> None:
    a = FakeBox(320, 320, 100, 200, 0, 0.9)
    b = FakeBox(330, 320, 100, 200, 0, 0.8)  # IoU 0.82 with a
    far = FakeBox(420, 320, 100, 200, 0, 0.7)  # IoU 0.0 with a, 0.18 with b
    car = FakeBox(322, 320, 100, 200, 2, 0.85)  # overlaps a, other class
    path = models((a, b, far, car))
    found = detector(path, classes=[0, 2]).detect(_frame(640, 640))
    assert [(d.label, round(d.score, 2)) for d in found] == [
        ("person", 0.9),
        ("car", 0.85),
        ("person", 0.7),
    ]
    loose = detector(path, nms_iou=0.9).detect(_frame(640, 640))
    assert [round(d.score, 2) for d in loose] == [0.9, 0.8, 0.7]


@settings(max_examples=60, deadline=None)
@given(
    h=st.integers(120, 1500),
    w=st.integers(120, 1500),
    fx=st.floats(0.05, 0.6),
    fy=st.floats(0.05, 0.6),
    fw=st.floats(0.05, 0.39),
    fh=st.floats(0.05, 0.39),
    stretch=st.booleans(),
)
def test_decoding_inverts_the_preprocessing_geometry(
    tiny_detectors: dict[str, YoloV8Detector],
    h: int,
    w: int,
    fx: float,
    fy: float,
    fw: float,
    fh: float,
    stretch: bool,
) -> None:
    det = tiny_detectors["stretch" if stretch else "letterbox"]
    x1, y1, x2, y2 = fx * w, fy * h, (fx + fw) * w, (fy + fh) * h
    geo = det.geometry(h, w)
    ix1, ix2 = x1 * geo.scale_x + geo.left, x2 * geo.scale_x + geo.left
    iy1, iy2 = y1 * geo.scale_y + geo.top, y2 * geo.scale_y + geo.top
    raw = output_array([FakeBox((ix1 + ix2) / 2, (iy1 + iy2) / 2, ix2 - ix1, iy2 - iy1)])
    (d,) = det.postprocess(raw, (h, w))
    assert boxes([d]) == [pytest.approx((x1, y1, x2, y2), abs=0.02)]


@pytest.fixture(scope="module")
def tiny_detectors(models: Any) -> dict[str, YoloV8Detector]:
    return {r: detector(models(), resize=r) for r in ("letterbox", "stretch")}


# --- preprocessing ------------------------------------------------------------------------


def test_preprocess_is_letterbox_rgb_unit_nchw(models: Any) -> None:
    det = detector(models())
    frame = np.zeros((720, 1280, 3), np.uint8)
    frame[..., 0] = 255  # pure blue in BGR
    t = det.preprocess(frame)
    assert (t.shape, t.dtype) == ((1, 3, 640, 640), np.float32)
    assert np.allclose(t[0, :, :140], PAD) and np.allclose(t[0, :, 500:], PAD)
    assert np.allclose(t[0, 2, 140:500], 1.0) and np.allclose(t[0, :2, 140:500], 0.0)


def test_preprocess_matches_an_independent_letterbox(models: Any) -> None:
    rng = np.random.default_rng(3)
    frame = rng.integers(0, 256, (431, 769, 3), np.uint8)
    r = min(640 / 431, 640 / 769)
    new_w, new_h = round(769 * r), round(431 * r)
    top, left = round((640 - new_h) / 2 - 0.1), round((640 - new_w) / 2 - 0.1)
    img = cv2.resize(frame, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    img = cv2.copyMakeBorder(
        img, top, 640 - new_h - top, left, 640 - new_w - left, cv2.BORDER_CONSTANT, value=(114,) * 3
    )
    expected = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).transpose(2, 0, 1)[None] / 255.0
    assert np.allclose(detector(models()).preprocess(frame), expected, atol=1e-6)
    stretched = cv2.resize(frame, (640, 640), interpolation=cv2.INTER_LINEAR)[..., ::-1]
    got = detector(models(), resize="stretch").preprocess(frame)
    assert np.allclose(got, stretched.transpose(2, 0, 1)[None] / 255.0, atol=1e-6)


def test_preprocess_reuses_one_tensor_and_repads_on_a_new_size(models: Any) -> None:
    det = detector(models())
    first = det.preprocess(np.zeros((720, 1280, 3), np.uint8))
    second = det.preprocess(np.zeros((1280, 720, 3), np.uint8))  # portrait: pad left/right
    assert first is second
    assert np.allclose(second[0, :, :, :140], PAD) and np.allclose(second[0, :, :, 500:], PAD)
    assert np.allclose(second[0, :, :140, 140:500], 0.0)  # old top pad overwritten by image
    flipped = np.zeros((720, 1280, 3), np.uint8)[:, ::-1]  # not C-contiguous
    assert det.preprocess(flipped).shape == (1, 3, 640, 640)


def test_prepare_gives_each_frame_in_flight_its_own_buffer(models: Any) -> None:
    det = detector(models())
    rng = np.random.default_rng(5)
    a, b = (rng.integers(0, 256, (720, 1280, 3), np.uint8) for _ in range(2))
    first, second = det.prepare(a), det.prepare(b)
    assert first.buffer is not second.buffer
    assert np.array_equal(first.buffer.tensor, det.preprocess(a))
    assert np.array_equal(second.buffer.tensor, det.preprocess(b))
    used = second.buffer
    del second  # the frame is gone: its buffer is reused, and repadded only for a new size
    third = det.prepare(np.zeros((1280, 720, 3), np.uint8))
    assert third.buffer is used and np.allclose(third.buffer.tensor[0, :, :, :140], PAD)
    with pytest.raises(StageFault, match="frame"):
        det.prepare(np.zeros((720, 1280), np.uint8))
    assert det.prepare(a).buffer is not first.buffer


# --- score mode, input size, metadata ------------------------------------------------------


@pytest.mark.parametrize(
    ("kw", "mode", "why"),
    [
        ({"sigmoid": True}, "probabilities", "Sigmoid"),
        (
            {"sigmoid": True, "identity_tail": True},
            "probabilities",
            "Identity <- Concat <- Sigmoid",
        ),
        ({"sigmoid": False}, "logits", "no Sigmoid"),
    ],
)
def test_score_mode_auto_reads_the_graph(
    models: Any, caplog: pytest.LogCaptureFixture, kw: dict[str, Any], mode: str, why: str
) -> None:
    with caplog.at_level(logging.INFO, logger="fencekit.detector"):
        det = detector(models(**kw))
    assert det.score_mode == mode and why in det.score_mode_reason
    (line,) = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    for part in (str(det.model_path), "640x640", f"score mode {mode}", why, "letterbox", "CPU"):
        assert part in line
    (d,) = det.detect(_frame())
    assert d.score == pytest.approx(0.9, abs=1e-5)


def test_explicit_score_mode_wins_and_is_checked(models: Any) -> None:
    as_logits = detector(models(sigmoid=True), score_mode="logits")  # the paper's extra sigmoid
    assert as_logits.score_mode_reason == "set in the config"
    (d,) = as_logits.detect(_frame())
    assert d.score == pytest.approx(1 / (1 + math.exp(-0.9)), abs=1e-5)
    with pytest.raises(FencekitError, match=r"probabilities.*score_mode: logits"):
        detector(models(sigmoid=False), score_mode="probabilities")


@pytest.mark.parametrize(("sigmoid", "mode"), [(True, "probabilities"), (False, "logits")])
def test_score_mode_falls_back_to_the_probe_without_a_protobuf_graph(
    models: Any, tmp_path: Path, sigmoid: bool, mode: str
) -> None:
    ort_file = tmp_path / "model.ort"  # onnxruntime's flatbuffer format: no ONNX protobuf
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    opts.optimized_model_filepath = str(ort_file)
    opts.add_session_config_entry("session.save_model_format", "ORT")
    ort.InferenceSession(str(models(sigmoid=sigmoid)), opts, providers=["CPUExecutionProvider"])
    det = detector(ort_file)
    assert det.score_mode == mode and "graph not readable" in det.score_mode_reason
    (d,) = det.detect(_frame())
    assert d.score == pytest.approx(0.9, abs=1e-5)


def test_read_graph_agrees_with_onnx(models: Any) -> None:
    path = models(identity_tail=True)
    producers, outputs = read_graph(path.read_bytes())
    graph = onnx.load(str(path)).graph
    assert outputs == [o.name for o in graph.output]
    expected = {out: (n.op_type, tuple(n.input)) for n in graph.node for out in n.output}
    assert {k: (v.op_type, v.inputs) for k, v in producers.items()} == expected


@pytest.mark.parametrize(
    ("kw", "size"),
    [
        ({"input_hw": (320, 320)}, (320, 320)),
        ({"input_hw": (320, 320), "imgsz": "[640, 640]"}, (320, 320)),
        ({"input_hw": None, "imgsz": "[320, 480]"}, (320, 480)),
        ({"input_hw": None, "imgsz": "416"}, (416, 416)),
        ({"input_hw": None}, (640, 640)),
    ],
)
def test_input_size_from_shape_then_imgsz(models: Any, kw: dict[str, Any], size: Any) -> None:
    det = detector(models(**kw))
    assert det.input_size == size
    assert det.preprocess(_frame().pixels).shape == (1, 3, *size)


def test_input_size_changes_the_mapping(models: Any) -> None:
    box = FakeBox(160, 160, 50, 100, 0, 0.9)  # 320x320 input: gain 0.25, 70 rows of pad
    (d,) = detector(models((box,), input_hw=(320, 320))).detect(_frame())
    assert boxes([d]) == [pytest.approx((540, (110 - 70) / 0.25, 740, (210 - 70) / 0.25))]


@pytest.mark.parametrize(
    ("names", "label"),
    [
        ("coco", "car"),
        (None, "class2"),
        ("['a', 'b', 'wagon'] + ['x'] * 77", "class2"),  # not a literal -> fallback
        (repr(["p", "b", "wagon", *["x"] * 77]), "wagon"),
    ],
)
def test_class_names_from_metadata(models: Any, names: Any, label: str) -> None:
    car = FakeBox(320, 320, 100, 200, 2, 0.9)
    (d,) = detector(models((car,), names=names), classes=[2]).detect(_frame())
    assert (d.class_id, d.label) == (2, label)


# --- start-up errors ------------------------------------------------------------------------


def test_model_not_set_says_how_to_get_one() -> None:
    with pytest.raises(FencekitError) as err:
        YoloV8Detector(YoloV8Settings())
    msg = str(err.value)
    assert "detector.model" in msg and MODEL_ENV in msg
    assert "yolo export model=yolov8n.pt format=onnx" in msg


def test_model_from_env(models: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(MODEL_ENV, str(models()))
    assert YoloV8Settings().model == models()
    assert YoloV8Detector(YoloV8Settings()).model_path == models()


def test_missing_model_file_is_caught_by_the_settings_and_at_start(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for path, what in ((tmp_path / "missing.onnx", "does not exist"), (tmp_path, "a directory")):
        with pytest.raises(ValidationError, match=f"{what}; expected a YOLOv8 ONNX file"):
            YoloV8Settings(model=path)
    monkeypatch.setenv(MODEL_ENV, str(tmp_path / "gone.onnx"))  # env default: checked at start
    with pytest.raises(FencekitError, match=r"detector.model: .*gone.onnx does not exist"):
        YoloV8Detector(YoloV8Settings())


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda d, m: _write(d / "t.onnx", m().read_bytes()[:300]), "not a loadable ONNX"),
        (lambda d, m: _write(d / "x.onnx", b"name: not a model\n" * 40), "not a loadable ONNX"),
        (lambda d, m: _write(d / "e.onnx", b""), "not a loadable ONNX"),
        (lambda d, m: m(transpose_output=True), r"80 classes.*\[1, 4\+nc, N\]"),
        (lambda d, m: m(flatten_output=True), r"expected output \[1, 4\+nc, N\]"),
        (lambda d, m: m(channels=1), r"expected one image input of shape \[1, 3, H, W\]"),
    ],
    ids=["truncated", "text", "empty", "transposed", "rank2", "gray"],
)
def test_startup_failures_say_what_was_expected(
    tmp_path: Path, models: Any, make: Callable[[Path, Any], Path], match: str
) -> None:
    with pytest.raises(FencekitError, match=match):
        detector(make(tmp_path, models))


def test_classes_and_providers_are_checked(models: Any) -> None:
    with pytest.raises(FencekitError, match=r"detector.classes: \[80\] out of range"):
        detector(models(), classes=[0, 80])
    with pytest.raises(FencekitError, match=r"NoSuchExecutionProvider.*available"):
        detector(models(), providers=["NoSuchExecutionProvider"])


@pytest.mark.parametrize(
    "bad",
    [
        {"tau": 0},
        {"tau": 1.2},
        {"classes": []},
        {"classes": [-1]},
        {"score_mode": "sigmoid"},
        {"resize": "crop"},
        {"nms_iou": 0},
        {"intra_op_threads": -1},
        {"graph_optimization": "max"},
        {"execution_mode": "async"},
        {"providers": []},
        {"threshold": 0.5},
    ],
)
def test_settings_reject_bad_values(bad: dict[str, Any]) -> None:
    with pytest.raises(ValidationError):
        YoloV8Settings.model_validate({"model": __file__, **bad})


def test_registered_under_its_name(models: Any) -> None:
    info = load_registry().get("detectors", "yolov8-onnx")
    assert info is not None and info.settings_model is YoloV8Settings
    built = info.build(info.settings_model.model_validate({"model": str(models()), "tau": 0.5}))
    assert isinstance(built, YoloV8Detector) and len(built.detect(_frame())) == 1


# --- run-time faults ------------------------------------------------------------------------


def test_nan_output_at_run_time_is_a_stage_fault(models: Any) -> None:
    det = detector(models(nan_on_black=True), resize="stretch")  # 0 / mean(input)
    assert len(det.detect(_frame(value=10))) == 1
    with pytest.raises(StageFault, match="NaN/Inf: 128 in boxes, 2560 in scores"):
        det.detect(_frame(value=0))


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda a: a[:, :, :16], r"output \[1, 84, 16\].*expected \[1, 84, 32\]"),
        (lambda a: a[0], r"output \[84, 32\]"),
        (lambda a: np.where(np.arange(32) == 3, np.inf, a), "NaN/Inf: 4 in boxes, 80 in scores"),
        (lambda a: a.astype(np.int32), "int32"),
        (lambda a: a * 2.0, r"scores outside \[0, 1\]"),
    ],
    ids=["anchors", "rank", "inf", "dtype", "not-probabilities"],
)
def test_wrong_output_is_a_stage_fault(
    tiny_detectors: dict[str, YoloV8Detector], mutate: Callable[[Any], Any], match: str
) -> None:
    raw = mutate(output_array([PERSON]))
    with pytest.raises(StageFault, match=match):
        tiny_detectors["letterbox"].postprocess(raw, (720, 1280))


@pytest.mark.parametrize(
    "pixels",
    [np.zeros((720, 1280), np.uint8), np.zeros((720, 1280, 3), np.float32), np.zeros((0, 5, 3))],
)
def test_a_bad_frame_is_a_stage_fault(
    tiny_detectors: dict[str, YoloV8Detector], pixels: Any
) -> None:
    with pytest.raises(StageFault, match="frame"):
        tiny_detectors["letterbox"].detect(Frame(pixels, 0, 0.0))


# --- the real model on ../shared -------------------------------------------------------------

REAL_MODEL = SHARED / "models" / "yolov8n_int8.onnx"
IMAGES = SHARED / "images"
MARGIN = 0.01
"""Reference scores this close to tau may fall either side on another CPU; not asserted."""

CONDITIONS: dict[str, dict[str, Any]] = {
    "default": {"resize": "letterbox", "tau": 0.65},
    "letterbox@0.5": {"resize": "letterbox", "tau": 0.5},
    "stretch@0.5": {"resize": "stretch", "tau": 0.5},
    "stretch@0.65": {"resize": "stretch", "tau": 0.65},
}

SOURCES_TABLE = {  # SOURCES.md: people at score > 0.5 and zones; measured with plain resize
    "bus.jpg": (4, {"left", "mid", "right"}),
    "zidane.jpg": (2, {"mid"}),  # SOURCES says "mid + right"; both boxes reach into the band
    "obo_f0300_mid.png": (1, {"mid"}),
    "obo_f1356_right-only.png": (1, {"right"}),
    "obo_f0000_empty-room_NOPERSON.png": (0, set()),
    "peopledet_f0008_left-only.png": (1, {"left"}),
    "worker_f0040_left-boundary.png": (1, {"mid"}),
    "kite_left-only.jpg": (3, {"left"}),
    "parking_mid-right.jpg": (8, {"mid", "right"}),
    "dog-bicycle-truck_NOPERSON.jpg": (0, set()),
}

needs_shared = pytest.mark.skipif(
    not REAL_MODEL.is_file(),
    reason=f"needs the shared model {REAL_MODEL} (set FENCEKIT_SHARED to the shared folder)",
)


def zone(d: Detection, width: int) -> str:
    """Overlap rule: in critical if the x-range touches [W/4, 3W/4] at all."""
    if d.x2 >= width / 4 and d.x1 <= 3 * width / 4:
        return "mid"
    return "left" if d.x2 < width / 4 else "right"


def iou(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union


@pytest.fixture(scope="module")
def real() -> Iterator[dict[str, Any]]:
    """One detector per condition; raw outputs are shared between conditions of one resize."""
    dets = {name: detector(REAL_MODEL, **kw) for name, kw in CONDITIONS.items()}
    frames = {name: _read(IMAGES / name) for name in SOURCES_TABLE}
    raws: dict[tuple[str, str], Any] = {}

    def found(condition: str, image: str) -> list[Detection]:
        det, pixels = dets[condition], frames[image]
        key = (det.settings.resize, image)
        if key not in raws:
            raws[key] = det.session.run(None, {det.input_name: det.preprocess(pixels)})[0]
        return det.postprocess(raws[key], pixels.shape)

    yield {"found": found, "frames": frames, "dets": dets}


def _read(path: Path) -> np.ndarray:
    pixels = cv2.imread(str(path))
    if pixels is None:
        raise FileNotFoundError(path)
    return pixels


def _reference() -> dict[str, Any]:
    return dict(json.loads(REFERENCE.read_text()))


@needs_shared
def test_real_model_reads_as_probabilities(real: dict[str, Any]) -> None:
    det = real["dets"]["default"]
    assert (det.input_size, det.num_classes, det.names[0]) == ((640, 640), 80, "person")
    assert det.score_mode == "probabilities" and "Sigmoid" in det.score_mode_reason


@needs_shared
@pytest.mark.parametrize("condition", list(CONDITIONS))
@pytest.mark.parametrize("image", list(SOURCES_TABLE))
def test_real_model_matches_reference(real: dict[str, Any], condition: str, image: str) -> None:
    tau = CONDITIONS[condition]["tau"]
    refs = _reference()["images"][image][str(CONDITIONS[condition]["resize"])]
    sure = [r for r in refs if r["score"] > tau + MARGIN]
    maybe = [r for r in refs if r["score"] > tau - MARGIN]
    found = real["found"](condition, image)
    assert len(sure) <= len(found) <= len(maybe), [d.as_dict() for d in found]
    need = 0.9 if image in ("bus.jpg", "zidane.jpg") else 0.5
    for ref in sure:
        best = max((iou(tuple(ref["box"]), b) for b in boxes(found)), default=0.0)
        assert best >= need, (ref, [d.as_dict() for d in found])


@needs_shared
@pytest.mark.parametrize("image", list(SOURCES_TABLE))
def test_sources_table_counts_and_zones(real: dict[str, Any], image: str) -> None:
    """SOURCES.md's counts hold at its own setting: plain resize, score > 0.5."""
    count, zones = SOURCES_TABLE[image]
    found = real["found"]("stretch@0.5", image)
    width = real["frames"][image].shape[1]
    assert len(found) == count
    assert {zone(d, width) for d in found} == zones
    if image == "parking_mid-right.jpg":
        assert sorted(zone(d, width) for d in found).count("mid") == 7


@needs_shared
def test_default_settings_on_bus_and_zidane(real: dict[str, Any]) -> None:
    """At the defaults the three whole people in bus.jpg are found; the fourth, cut by the
    left edge, scores 0.31 under letterbox (0.59 stretched) and is missed."""
    bus = real["found"]("default", "bus.jpg")
    assert sorted(zone(d, 810) for d in bus) == ["mid", "mid", "right"]
    assert len(real["found"]("default", "zidane.jpg")) == 2
    for image in ("obo_f0000_empty-room_NOPERSON.png", "dog-bicycle-truck_NOPERSON.jpg"):
        for condition in CONDITIONS:
            assert real["found"](condition, image) == []


# --- recording the reference ------------------------------------------------------------------


def _cpu_name() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or "unknown CPU"
    return next(
        (ln.split(":", 1)[1].strip() for ln in text.splitlines() if "model name" in ln), "?"
    )


def record_reference(tau: float = 0.3) -> None:
    """Write every person box above `tau` per image and resize mode into the reference JSON."""
    import datetime
    import hashlib

    import onnxruntime

    out: dict[str, Any] = {
        "model": REAL_MODEL.name,
        "sha256": hashlib.sha256(REAL_MODEL.read_bytes()).hexdigest(),
        "recorded": datetime.date.today().isoformat(),
        "machine": f"{_cpu_name()}, {os.cpu_count()} cores, {platform.machine()}",
        "onnxruntime": onnxruntime.__version__,
        "opencv": cv2.__version__,
        "recorded_at_tau": tau,
        "note": "person boxes (class 0) in frame pixels after NMS 0.45; filter by score for a "
        "threshold. Reviewed by eye against the images.",
        "images": {},
    }
    dets = {r: detector(REAL_MODEL, resize=r, tau=tau) for r in ("letterbox", "stretch")}
    for image in SOURCES_TABLE:
        pixels = _read(IMAGES / image)
        entry: dict[str, Any] = {"size": [pixels.shape[1], pixels.shape[0]]}
        for resize, det in dets.items():
            found = det.detect(Frame(pixels, 0, 0.0))
            entry[resize] = [{"box": d.as_dict()["box"], "score": round(d.score, 4)} for d in found]
        out["images"][image] = entry
    text = json.dumps(out, indent=1)
    text = re.sub(r"\[\s+([-\d.,\s]+?)\s+\]", lambda m: "[" + " ".join(m[1].split()) + "]", text)
    text = re.sub(r"\{\s+(\"box\": \[[^]]*\],)\s+(\"score\": [\d.]+)\s+\}", r"{\1 \2}", text)
    REFERENCE.parent.mkdir(exist_ok=True)
    REFERENCE.write_text(text + "\n")
    print(f"wrote {REFERENCE}")


if __name__ == "__main__" and "--record" in sys.argv:
    record_reference()
