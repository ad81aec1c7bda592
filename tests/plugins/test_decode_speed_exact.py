"""yolov8-onnx decoding, made faster, gives exactly what the decoding before it gave.

`reference_decode` is a frozen copy of `YoloV8Detector._decode` (with its `_to_frame` and
`nms`) as of commit 0fd483e, before the decode was rewritten to make fewer numpy calls.
Every input, generated or from the real model, must give the same Detection list (floats
compared bit for bit) or the same StageFault message.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import SHARED, shared_path
from fencekit_plugins.detectors.yolov8_onnx import MODEL_ENV, YoloV8Detector, YoloV8Settings
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fencekit.types import Detection, StageFault

# --- the frozen reference (0fd483e) ------------------------------------------------------


def reference_nms(boxes: Any, scores: Any, classes: Any, iou: float) -> list[int]:
    if classes.size and classes.min() != classes.max():
        boxes = boxes + (classes.astype(np.float32) * (float(boxes.max()) + 1.0))[:, None]
    x1, y1, x2, y2 = boxes.T
    areas = np.maximum(x2 - x1, 0) * np.maximum(y2 - y1, 0)
    order = np.argsort(-scores, kind="stable")
    if order.size == 1:
        return [int(order[0])]
    keep: list[int] = []
    while order.size:
        i, rest = int(order[0]), order[1:]
        keep.append(i)
        iw = np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest])
        ih = np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest])
        inter = np.maximum(iw, 0) * np.maximum(ih, 0)
        union = np.maximum(areas[i] + areas[rest] - inter, 1e-9)
        order = rest[inter / union <= iou]
    return keep


def _reference_non_finite(out: Any) -> StageFault:
    bad_boxes = int((~np.isfinite(out[:4])).sum())
    bad_scores = int((~np.isfinite(out[4:])).sum())
    return StageFault(
        f"yolov8-onnx: model output has NaN/Inf: {bad_boxes} in boxes, {bad_scores} in scores"
    )


def _reference_to_frame(det: YoloV8Detector, cxcywh: Any, frame_shape: tuple[int, ...]) -> Any:
    h, w = int(frame_shape[0]), int(frame_shape[1])
    geo = det.geometry(h, w)
    column = lambda *v: np.array(v, np.float32)[:, None]  # noqa: E731
    offset = column(geo.left, geo.top, geo.left, geo.top)
    scale = column(geo.scale_x, geo.scale_y, geo.scale_x, geo.scale_y)
    limit = column(w, h, w, h)
    centre, half = cxcywh[:2], cxcywh[2:] / 2
    corners = np.concatenate([centre - half, centre + half])
    corners -= offset
    corners /= scale
    np.clip(corners, 0, limit, out=corners)
    return corners.T


def reference_decode(
    det: YoloV8Detector, raw_output: object, frame_shape: tuple[int, ...], tau_raw: float
) -> list[Detection]:
    """`_decode` as it was, reading only the detector's settings, shape, mode and names."""
    classes = det.settings.classes
    single_class = len(set(classes)) == 1
    wanted_rows: Any = 4 + classes[0] if single_class else np.unique(classes) + 4
    class_mask = np.zeros(det.num_classes, bool)
    class_mask[classes] = True

    out = raw_output if isinstance(raw_output, np.ndarray) else np.asarray(raw_output)
    if out.shape != det._output_shape or out.dtype.kind != "f":
        raise StageFault(
            f"yolov8-onnx: model output {list(out.shape)} {out.dtype}, expected "
            f"{list(det._output_shape)} float"
        )
    out = out[0]
    wanted = out[wanted_rows]
    if not math.isfinite(wanted.min()):
        raise _reference_non_finite(out)
    above = wanted > tau_raw
    idx = np.flatnonzero(above if single_class else above.any(axis=0))
    if idx.size == 0:
        return []
    columns = out[:, idx]
    if not np.isfinite(columns).all():
        raise _reference_non_finite(out)
    candidates = columns[4:]
    if det.score_mode == "probabilities" and (candidates.max() > 1.0 or candidates.min() < 0.0):
        raise StageFault(
            f"yolov8-onnx: scores outside [0, 1] ({candidates.min():.3g}.."
            f"{candidates.max():.3g}) from a model whose scores are probabilities"
        )
    cls = candidates.argmax(axis=0)
    best = candidates[cls, np.arange(idx.size)]
    keep = class_mask[cls] & (best > tau_raw)
    if not keep.any():
        return []
    cls, best = cls[keep], best[keep]
    conf = best.astype(np.float64)
    if det.score_mode == "logits":
        conf = 1.0 / (1.0 + np.exp(-conf))
    boxes = _reference_to_frame(det, columns[:4, keep].astype(np.float32, copy=False), frame_shape)
    kept = reference_nms(boxes, conf.astype(np.float32), cls, det.settings.nms_iou)
    found = []
    for i in kept:
        class_id = int(cls[i])
        label = (det.names or {}).get(class_id, f"class{class_id}")
        x1, y1, x2, y2 = (float(v) for v in boxes[i])
        found.append(Detection(x1, y1, x2, y2, float(conf[i]), class_id, label))
    return found


# --- comparing the two -------------------------------------------------------------------


def _outcome(decode: Callable[[], list[Detection]]) -> list[tuple[Any, ...]] | str:
    """The detections with every float as its exact hex, or the fault's message."""
    try:
        found = decode()
    except StageFault as exc:
        return f"StageFault: {exc}"
    return [
        (*(float(v).hex() for v in (d.x1, d.y1, d.x2, d.y2, d.score)), d.class_id, d.label)
        for d in found
    ]


def assert_same(det: YoloV8Detector, raw: object, frame_shape: tuple[int, ...]) -> None:
    for tau_raw in {det._tau_raw, det._check_low}:
        expected = _outcome(lambda: reference_decode(det, raw, frame_shape, tau_raw))  # noqa: B023
        got = _outcome(lambda: det._decode(raw, frame_shape, tau_raw))  # noqa: B023
        assert got == expected
    assert _outcome(lambda: det.postprocess(raw, frame_shape)) == _outcome(
        lambda: reference_decode(det, raw, frame_shape, det._tau_raw)
    )


# --- generated outputs -------------------------------------------------------------------


@pytest.fixture(autouse=True)
def _no_model_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(MODEL_ENV, raising=False)


@dataclass(frozen=True)
class Case:
    """One generated raw output and the detector settings it is decoded with."""

    nc: int = 80
    n: int = 8400
    mode: str = "probabilities"
    resize: str = "letterbox"
    classes: tuple[int, ...] = (0,)
    tau: float = 0.65
    frame: tuple[int, int] = (720, 1280)
    seed: int = 0
    candidates: int = 10
    spread: float = 0.2
    rivals: float = 0.3
    ties: bool = False
    exact: str = ""
    specials: tuple[tuple[str, float], ...] = ()
    dtype: str = "float32"
    fortran: bool = False
    margin: float = 0.0


CLASSES = {1: [(0,)], 2: [(0,), (1,), (0, 1)], 80: [(0,), (2,), (0, 0), (0, 2, 5), (5, 0)]}
PLACES = ("box", "box_candidate", "wanted", "other", "other_candidate", "score_candidate")
SPECIALS = (math.nan, math.inf, -math.inf, 1.5, -0.25, 3e38, 1.0, 0.0, -0.0)


@st.composite
def cases(draw: st.DrawFn) -> Case:
    nc = draw(st.sampled_from([1, 2, 80]))
    return Case(
        nc=nc,
        n=draw(st.sampled_from([1, 40, 8400])),
        mode=draw(st.sampled_from(["probabilities", "logits"])),
        resize=draw(st.sampled_from(["letterbox", "stretch"])),
        classes=draw(st.sampled_from(CLASSES[nc])),
        tau=draw(st.sampled_from([0.65, 0.5, 0.9, 1.0])),
        frame=draw(st.sampled_from([(720, 1280), (432, 768), (1, 3840), (1080, 1920)])),
        seed=draw(st.integers(0, 2**32 - 1)),
        candidates=draw(st.sampled_from([0, 1, 2, 3, 10, 40, 500])),
        spread=draw(st.sampled_from([1e-6, 0.01, 0.2])),
        rivals=draw(st.sampled_from([0.0, 0.3, 1.0])),
        ties=draw(st.booleans()),
        exact=draw(st.sampled_from(["", "at", "below", "above"])),
        specials=tuple(
            draw(
                st.lists(st.tuples(st.sampled_from(PLACES), st.sampled_from(SPECIALS)), max_size=2)
            )
        ),
        dtype=draw(st.sampled_from(["float32"] * 6 + ["float16", "float64"])),
        fortran=draw(st.booleans()),
        margin=draw(st.sampled_from([0.0, 0.1])),
    )


def _raw(case: Case, tau_raw: float) -> np.ndarray:
    """A (1, 4+nc, n) output: low scores, `candidates` columns scored around tau with rival
    classes near them, boxes in clusters (some off the frame, some in the pad)."""
    rng = np.random.default_rng(case.seed)
    nc, n = case.nc, case.n
    logits = case.mode == "logits"
    out = np.empty((4 + nc, n), np.float64)
    out[:2] = rng.uniform(-100, 740, (2, n))
    out[2:4] = rng.uniform(0, 400, (2, n))
    low = rng.uniform(0, 0.3, (nc, n))
    out[4:] = np.log(low / (1 - low)) if logits else low
    k = min(case.candidates, n)
    cols = rng.choice(n, k, replace=False)
    centre = 0.0 if math.isinf(tau_raw) else tau_raw
    for j, col in enumerate(cols):
        cls = int(rng.choice(case.classes)) if rng.random() < 0.8 else int(rng.integers(nc))
        out[4 + cls, col] = centre + rng.uniform(-case.spread, case.spread)
        for rival in rng.choice(nc, min(nc, 3), replace=False):
            if rng.random() < case.rivals:
                out[4 + rival, col] = centre + rng.uniform(-case.spread, case.spread)
        if case.ties and j:
            out[:, col] = out[:, cols[j - 1]]
            out[:4, col] += rng.integers(0, 2) * rng.uniform(0, 30, 4)
        if case.ties and rng.random() < 0.5:
            out[4 + int(rng.integers(nc)), col] = out[4 + cls, col]
    if not logits:
        np.clip(out[4:], 0.0, 1.0, out=out[4:])
    out = out.astype(case.dtype)
    if case.exact and k:
        at = out.dtype.type(tau_raw)
        step = {"at": 0, "below": -1, "above": 1}[case.exact]
        value = np.nextafter(at, out.dtype.type(step * np.inf)) if step else at
        out[4 + case.classes[0], cols[0]] = value
    for place, value in case.specials:
        _put(out, rng, cols, case, place, value)
    if case.fortran:
        out = np.asfortranarray(out)
    return out[None]


def _put(
    out: np.ndarray, rng: np.random.Generator, cols: Any, case: Case, place: str, value: float
) -> None:
    col = int(rng.choice(cols)) if len(cols) and place.endswith("candidate") else 0
    if not place.endswith("candidate"):
        col = int(rng.integers(case.n))
    others = [c for c in range(case.nc) if c not in case.classes] or [case.classes[0]]
    row = {
        "box": int(rng.integers(4)),
        "box_candidate": int(rng.integers(4)),
        "wanted": 4 + int(rng.choice(case.classes)),
        "other": 4 + int(rng.choice(others)),
        "other_candidate": 4 + int(rng.choice(others)),
        "score_candidate": 4 + int(rng.integers(case.nc)),
    }[place]
    with np.errstate(over="ignore"):
        out[row, col] = value


@lru_cache(maxsize=24)
def _detector(model: Path, case: Case) -> YoloV8Detector:
    return YoloV8Detector(
        YoloV8Settings(
            model=model,
            runtime="onnxruntime",
            score_mode=case.mode,  # type: ignore[arg-type]
            resize=case.resize,  # type: ignore[arg-type]
            classes=list(case.classes),
            tau=case.tau,
        )
    )


@pytest.fixture(scope="module")
def decoder(models: Any) -> Iterator[Callable[[Case], YoloV8Detector]]:
    """A detector for a case's settings: a fixture model of its shape, the settings applied."""

    def make(case: Case) -> YoloV8Detector:
        model = models((), num_classes=case.nc, anchors=case.n)
        key = Case(case.nc, case.n, case.mode, case.resize, case.classes, case.tau)
        det = _detector(model, key)
        det._check_low = _margin_low(det, case.margin)
        return det

    yield make
    _detector.cache_clear()


def _margin_low(det: YoloV8Detector, margin: float) -> float:
    """The lower threshold `check_margin` decodes at (only the threshold; no check runtime)."""
    from fencekit_plugins.detectors.yolov8_onnx import _raw_threshold

    tau = det.settings.tau
    return _raw_threshold(max(tau - margin, 1e-6), det.score_mode == "logits")


EDGES = [
    Case(),
    Case(candidates=0),
    Case(candidates=1),
    Case(candidates=500, spread=0.2, rivals=1.0),
    Case(candidates=500, ties=True),
    Case(exact="at"),
    Case(exact="at", mode="logits"),
    Case(exact="above", mode="logits", candidates=1),
    Case(exact="below", candidates=1),
    Case(ties=True, rivals=1.0, spread=1e-6),
    Case(ties=True, candidates=3, classes=(0, 2, 5)),
    Case(classes=(5, 0), rivals=1.0),
    Case(classes=(0, 0)),
    Case(nc=1, n=40, candidates=3),
    Case(nc=2, n=40, classes=(0, 1), candidates=40, rivals=1.0),
    Case(resize="stretch", frame=(432, 768)),
    Case(frame=(1, 3840), candidates=40),
    Case(specials=(("box", math.nan),)),
    Case(specials=(("box_candidate", math.nan),)),
    Case(specials=(("box_candidate", math.inf),), candidates=1),
    Case(specials=(("box_candidate", 3e38),), candidates=1),
    Case(specials=(("wanted", math.nan),)),
    Case(specials=(("wanted", math.inf),), candidates=0),
    Case(specials=(("wanted", -math.inf),), candidates=0),
    Case(specials=(("other", math.nan),)),
    Case(specials=(("other_candidate", math.nan),), candidates=1),
    Case(specials=(("other_candidate", -math.inf),), candidates=1),
    Case(specials=(("score_candidate", 1.5),)),
    Case(specials=(("score_candidate", -0.25),), candidates=1),
    Case(specials=(("score_candidate", 1.5),), mode="logits"),
    Case(specials=(("score_candidate", 1.0),), candidates=3),
    Case(specials=(("score_candidate", 0.0),), candidates=3),
    Case(specials=(("score_candidate", -0.0),), candidates=3),
    Case(tau=0.9, spread=0.2, candidates=10, rivals=1.0),
    Case(tau=1.0, mode="logits"),
    Case(tau=1.0, specials=(("wanted", math.inf),), mode="logits"),
    Case(dtype="float16", candidates=3),
    Case(dtype="float64", candidates=3, mode="logits"),
    Case(fortran=True, candidates=3, classes=(0, 2, 5)),
    Case(margin=0.1, candidates=10),
]


@settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(case=cases())
def test_decode_is_the_reference_on_generated_outputs(
    decoder: Callable[[Case], YoloV8Detector], case: Case
) -> None:
    det = decoder(case)
    assert_same(det, _raw(case, det._tau_raw), (*case.frame, 3))


for _edge in EDGES:
    test_decode_is_the_reference_on_generated_outputs = example(case=_edge)(
        test_decode_is_the_reference_on_generated_outputs
    )


@pytest.mark.parametrize("case", EDGES, ids=repr)
def test_decode_is_the_reference_on_the_edges(
    decoder: Callable[[Case], YoloV8Detector], case: Case
) -> None:
    """The edges again, each with a few seeds, so each one runs whatever hypothesis draws."""
    for seed in range(4):
        det = decoder(case)
        one = replace(case, seed=seed)
        assert_same(det, _raw(one, det._tau_raw), (*case.frame, 3))


def test_a_wrong_output_is_the_same_fault(decoder: Callable[[Case], YoloV8Detector]) -> None:
    det = decoder(Case(n=40))
    good = _raw(Case(n=40), det._tau_raw)
    for raw in (good.astype(np.int32), good[:, :-1], good[0], good.tolist(), "text"):
        assert_same(det, raw, (720, 1280, 3))


@dataclass
class _Outputs:
    """A list of real raw outputs with the frame shape they came from."""

    shape: tuple[int, ...] = (720, 1280, 3)
    raws: list[np.ndarray] = field(default_factory=list)


REAL = [
    ("onnxruntime", None, 0.65),
    ("onnxruntime", None, 0.25),
    ("openvino", None, 0.65),
    ("openvino", (384, 640), 0.65),
    ("openvino", (384, 640), 0.25),
]


@pytest.mark.parametrize(("runtime", "input_size", "tau"), REAL)
def test_decode_is_the_reference_on_the_real_model(
    runtime: str, input_size: tuple[int, int] | None, tau: float
) -> None:
    """~100 frames of the shared video through yolov8n f32: the same detections."""
    model = shared_path("models", "yolov8n_f32.onnx")
    shared_path("video", "one-by-one-person-detection.mp4")
    if runtime == "openvino":
        pytest.importorskip("openvino", reason="needs the openvino extra (CI installs it)")
    from fencekit_tools.bench import runtimes as bench

    det = YoloV8Detector(
        YoloV8Settings(
            model=model,
            runtime=runtime,  # type: ignore[arg-type]
            precision="f32",
            input_size=input_size,
            tau=tau,
        )
    )
    found = 0
    for start in (0, 300, 600, 900):
        for px in bench.read_frames(SHARED, 25, start=start):
            raw = det.run(det.preprocess(px))
            assert_same(det, raw, px.shape)
            found += len(reference_decode(det, raw, px.shape, det._tau_raw))
    assert found > 0


# --- the float32 scalar NMS and box mapping, on exact ties ---------------------------------

grid_boxes = st.lists(
    st.tuples(*[st.integers(0, 12)] * 4).map(
        lambda b: (min(b[0], b[2]), min(b[1], b[3]), max(b[0], b[2]), max(b[1], b[3]))
    ),
    min_size=1,
    max_size=12,
)


@settings(max_examples=300, deadline=None)
@given(
    boxes=grid_boxes,
    scores=st.lists(st.sampled_from([0.5, 0.7, 0.9, 0.7000001]), min_size=12, max_size=12),
    iou=st.sampled_from([0.45, 0.5, 0.6, 0.25, 1 / 3, 1.0]),
)
@example(boxes=[(0, 0, 4, 1), (1, 0, 5, 1)], scores=[0.9] * 12, iou=0.6)
@example(boxes=[(0, 0, 2, 1), (1, 0, 3, 1), (0, 0, 0, 0)], scores=[0.7] * 12, iou=1 / 3)
def test_scalar_nms_is_nms_on_a_grid(
    boxes: list[tuple[int, ...]], scores: list[float], iou: float
) -> None:
    """Integer boxes give IoUs exactly at the threshold (3/5 against 0.6) and tied scores."""
    from fencekit_plugins.detectors.yolov8_onnx import _nms_one_class, nms

    array = np.array(boxes, np.float32)
    score32 = np.array(scores[: len(boxes)], np.float32)
    classes = np.zeros(len(boxes), np.intp)
    expected = reference_nms(array, score32, classes, iou)
    assert nms(array, score32, classes, iou) == expected
    scalars = [tuple(np.float32(v) for v in box) for box in boxes]
    assert _nms_one_class(scalars, score32.tolist(), np.float32(iou)) == expected


@pytest.mark.parametrize("resize", ["letterbox", "stretch"])
def test_a_negative_zero_corner_is_clipped_to_positive_zero(
    decoder: Callable[[Case], YoloV8Detector], resize: str
) -> None:
    """cx = -0.0 and w = 0 make x1 = -0.0, which np.clip's vector loop returns as +0.0."""
    case = Case(n=40, candidates=0, resize=resize)
    det = decoder(case)
    raw = _raw(case, det._tau_raw)
    raw[0, :4, 3] = (-0.0, -0.0, 0.0, 0.0)
    raw[0, 4, 3] = 0.9
    assert_same(det, raw, (640, 640, 3))
    assert_same(det, raw, (720, 1280, 3))
