"""yolov8-onnx on OpenVINO beside onnxruntime: which runtime and precision, and the same people.

The fixture models (tests/onnx_fixture.py) exercise the OpenVINO path without ../shared; the
agreement with onnxruntime on the real float model needs ../shared (or FENCEKIT_SHARED).
"""

from __future__ import annotations

import logging
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnx
import pytest
from conftest import SHARED, modules_loaded_by, top_level
from fencekit_plugins.detectors import _runtimes
from fencekit_plugins.detectors._runtimes import OnnxRuntime, OpenVinoRuntime, choose_runtime
from fencekit_plugins.detectors.yolov8_onnx import (
    MODEL_ENV,
    PreparedInput,
    YoloV8Detector,
    YoloV8Settings,
)
from fencekit_tools.bench.runtimes import REFERENCE, SETTINGS, iou
from onnx import TensorProto, helper, numpy_helper
from onnx_fixture import PERSON, FakeBox

from fencekit.types import FencekitError, Frame, Mode, StageFault

openvino = pytest.importorskip("openvino", reason="needs the openvino extra (CI installs it)")

INSTALL_LINE = "runtime openvino needs pip install 'fencekit[openvino]'"


@pytest.fixture(autouse=True)
def _no_model_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(MODEL_ENV, raising=False)


@pytest.fixture(scope="module")
def quantized(models: Callable[..., Path]) -> Path:
    """The fixture model with a DynamicQuantizeLinear -> ConvInteger branch, as in an
    int8-quantized export; the branch adds 0 so the output stays the same."""
    model = onnx.load(str(models()))
    g = model.graph
    for node in g.node:  # z = 0 * mean(input) becomes z0 + 0 * mean(ConvInteger(...))
        if list(node.output) == ["z"]:
            node.output[0] = "z0"
    g.initializer.append(numpy_helper.from_array(np.ones((1, 3, 1, 1), np.uint8), "w_q"))
    g.node.extend(
        [
            helper.make_node("DynamicQuantizeLinear", ["images"], ["x_q", "x_s", "x_zp"]),
            helper.make_node("ConvInteger", ["x_q", "w_q", "x_zp"], ["conv_i"]),
            helper.make_node("Cast", ["conv_i"], ["conv_f"], to=TensorProto.FLOAT),
            helper.make_node("ReduceMean", ["conv_f"], ["conv_m"], keepdims=0),
            helper.make_node("Mul", ["conv_m", "zero"], ["z_q"]),
            helper.make_node("Add", ["z0", "z_q"], ["z"]),
        ]
    )
    model = _toposort(model)
    onnx.checker.check_model(model)
    path = models().with_name("quantized.onnx")
    onnx.save(model, str(path))
    return path


def _toposort(model: onnx.ModelProto) -> onnx.ModelProto:
    """ONNX needs nodes in order; the branch was appended after its consumers."""
    known = {i.name for i in model.graph.input} | {i.name for i in model.graph.initializer}
    pending, ordered = list(model.graph.node), []
    while pending:
        ready = [n for n in pending if all(i in known or not i for i in n.input)]
        assert ready, "cycle in the fixture graph"
        for n in ready:
            ordered.append(n)
            known.update(n.output)
            pending.remove(n)
    del model.graph.node[:]
    model.graph.node.extend(ordered)
    return model


def detector(path: Path, **kw: Any) -> YoloV8Detector:
    return YoloV8Detector(YoloV8Settings(model=path, **kw))


def _frame(h: int = 720, w: int = 1280, value: int = 60) -> Frame:
    return Frame(np.full((h, w, 3), value, np.uint8), 0, 0.0)


def _without_openvino(monkeypatch: pytest.MonkeyPatch) -> None:
    """As if the extra were not installed: `import openvino` raises ImportError."""
    monkeypatch.setitem(sys.modules, "openvino", None)


def _cpu_with(monkeypatch: pytest.MonkeyPatch, capabilities: list[str]) -> None:
    """OpenVINO reporting these CPU optimization capabilities (e.g. a CPU without BF16)."""
    real = openvino.Core

    class Core(real):  # type: ignore[misc, valid-type]
        def get_property(self, device: str, name: str) -> Any:
            if name == "OPTIMIZATION_CAPABILITIES":
                return capabilities
            return super().get_property(device, name)

    monkeypatch.setattr(openvino, "Core", Core)


# --- which runtime -----------------------------------------------------------------------


def test_auto_runs_a_float_graph_on_openvino(models: Any, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="fencekit.detector"):
        det = detector(models())
    assert isinstance(det.runtime, OpenVinoRuntime)
    assert det.runtime_reason == "auto: float graph and openvino is installed"
    (line,) = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert "runtime openvino (auto: float graph and openvino is installed), device CPU" in line
    assert f"precision {det.runtime.precision} (" in line and "threads" in line


def test_auto_keeps_a_quantized_graph_on_onnxruntime(
    quantized: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.INFO, logger="fencekit.detector"):
        det = detector(quantized)
    assert isinstance(det.runtime, OnnxRuntime)
    assert det.runtime_reason == (
        "auto: quantized graph (ConvInteger, DynamicQuantizeLinear), which OpenVINO runs slower"
    )
    assert "runtime onnxruntime (auto: quantized graph" in caplog.text
    assert "providers ['CPUExecutionProvider'], threads intra 2 inter 0" in caplog.text
    (d,) = det.detect(_frame())
    assert d.score == pytest.approx(0.9, abs=1e-5)


def test_auto_without_openvino_falls_back_to_onnxruntime(
    models: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    _without_openvino(monkeypatch)
    det = detector(models())
    assert isinstance(det.runtime, OnnxRuntime)
    assert det.runtime_reason == "auto: float graph, but openvino is not installed"


def test_auto_on_a_file_that_is_no_onnx_graph_uses_onnxruntime(models: Any, tmp_path: Path) -> None:
    import onnxruntime as ort

    ort_file = tmp_path / "model.ort"  # onnxruntime's own format: OpenVINO cannot read it
    opts = ort.SessionOptions()
    opts.optimized_model_filepath = str(ort_file)
    opts.add_session_config_entry("session.save_model_format", "ORT")
    ort.InferenceSession(str(models()), opts, providers=["CPUExecutionProvider"])
    det = detector(ort_file)
    assert isinstance(det.runtime, OnnxRuntime)
    assert det.runtime_reason == "auto: the file is not an ONNX protobuf graph"


@pytest.mark.parametrize(
    ("runtime", "expected"), [("onnxruntime", OnnxRuntime), ("openvino", OpenVinoRuntime)]
)
def test_explicit_runtime_wins(quantized: Path, runtime: str, expected: type) -> None:
    det = detector(quantized, runtime=runtime)
    assert isinstance(det.runtime, expected) and det.runtime_reason == "set in the config"
    (d,) = det.detect(_frame())
    assert d.score == pytest.approx(0.9, abs=1e-5)


def test_choose_runtime_rule() -> None:
    assert choose_runtime("auto", "auto", {"Conv", "Sigmoid"})[0] == "openvino"
    assert choose_runtime("auto", "auto", {"Conv", "QuantizeLinear"})[0] == "onnxruntime"
    assert choose_runtime("auto", "auto", None)[0] == "onnxruntime"
    assert choose_runtime("onnxruntime", "auto", {"Conv"})[0] == "onnxruntime"


def test_onnxruntime_stays_the_reference(models: Any) -> None:
    assert YoloV8Settings.model_fields["runtime"].default == "auto"
    assert next(s for s in SETTINGS if s.name == REFERENCE).runtime == "onnxruntime"
    reference = detector(models(), runtime="onnxruntime")
    assert reference.session is reference.runtime.session  # type: ignore[attr-defined]
    assert reference.session.get_providers() == ["CPUExecutionProvider"]
    with pytest.raises(AttributeError, match="runs on openvino, not onnxruntime"):
        _ = detector(models()).session


# --- the missing extra -------------------------------------------------------------------


@pytest.mark.parametrize(
    "options", [{"runtime": "openvino"}, {"runtime": "auto", "precision": "bf16"}]
)
def test_missing_openvino_is_one_clear_line(
    models: Any, monkeypatch: pytest.MonkeyPatch, options: dict[str, str]
) -> None:
    _without_openvino(monkeypatch)
    with pytest.raises(FencekitError) as err:
        detector(models(), **options)
    message = str(err.value)
    assert message.startswith(f"detector.runtime: {INSTALL_LINE}")
    assert "\n" not in message and not isinstance(err.value, ImportError)


def test_building_the_plugin_imports_no_runtime() -> None:
    code = (
        "import fencekit_plugins.detectors.yolov8_onnx\n"
        "from fencekit.registry import load_registry\n"
        "load_registry()\n"
    )
    assert top_level(modules_loaded_by(code)) & {"openvino", "onnxruntime"} == set()


# --- precision ---------------------------------------------------------------------------


@pytest.mark.parametrize("precision", ["f32", "bf16", "f16"])
def test_precision_is_what_openvino_compiled(models: Any, precision: str) -> None:
    wanted = {"f32": "FP32", "bf16": "BF16", "f16": "FP16"}[precision]
    if wanted not in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        pytest.skip(f"this CPU has no {precision}")
    det = detector(models(), runtime="openvino", precision=precision)
    hint = det.runtime.compiled.get_property("INFERENCE_PRECISION_HINT")  # type: ignore[attr-defined]
    assert str(hint.get_type_name()) == precision
    (d,) = det.detect(_frame())
    assert d.score == pytest.approx(0.9, abs=2e-3)


@pytest.mark.parametrize("precision", ["bf16", "f16"])
def test_a_precision_the_cpu_lacks_is_refused(
    models: Any, monkeypatch: pytest.MonkeyPatch, precision: str
) -> None:
    _cpu_with(monkeypatch, ["FP32", "INT8"])
    with pytest.raises(FencekitError, match=rf"detector.precision: {precision} is not supported "):
        detector(models(), runtime="openvino", precision=precision)


def test_auto_precision_is_f32_even_with_native_bf16(
    models: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """bf16 lost people on the shared footage (docs/DETECTOR.md): auto never picks it."""
    _cpu_with(monkeypatch, ["FP32", "BF16", "FP16", "INT8"])
    det = detector(models(), runtime="openvino")
    assert det.runtime.precision == "f32"  # type: ignore[attr-defined]
    hint = det.runtime.compiled.get_property("INFERENCE_PRECISION_HINT")  # type: ignore[attr-defined]
    assert str(hint.get_type_name()) == "f32"
    assert "precision f32 (auto: bf16 lost people" in det.runtime.describe()


@pytest.mark.parametrize("precision", ["bf16", "f16"])
def test_onnxruntime_refuses_a_lower_precision(models: Any, precision: str) -> None:
    with pytest.raises(FencekitError, match=rf"detector.precision: {precision} needs runtime"):
        detector(models(), runtime="onnxruntime", precision=precision)


# --- check_margin: a lower precision, its unsure frames run again in f32 ----------------


def _checked(models: Any, monkeypatch: pytest.MonkeyPatch, score: float) -> YoloV8Detector:
    _cpu_with(monkeypatch, ["FP32", "BF16", "FP16", "INT8"])
    box = FakeBox(320, 320, 100, 200, 0, score)
    return detector(models((box,)), runtime="openvino", precision="bf16", check_margin=0.1)


def _shifted(det: YoloV8Detector, by: float) -> None:
    """The lower precision errs: its person scores come out `by` higher than f32's."""
    run = det.runtime.run

    def erring(tensor: Any) -> Any:
        out = np.array(run(tensor))
        out[0, 4] += by
        return out

    det.runtime.run = erring  # type: ignore[method-assign]


def test_check_margin_keeps_a_sure_frame_in_the_lower_precision(
    models: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    det = _checked(models, monkeypatch, 0.9)
    assert det.reference is not None and det.reference.input_size == det.input_size
    assert det.reference.runtime.precision == "f32"  # type: ignore[attr-defined]
    (d,) = det.detect(_frame())
    assert d.score == pytest.approx(0.9, abs=2e-3) and det.checked_frames == 0


@pytest.mark.parametrize(
    ("f32_score", "error", "found"),
    [
        (0.67, -0.06, 1),  # the lower precision says 0.61 (no one): f32 finds the person
        (0.62, +0.06, 0),  # it says 0.68 (someone): f32 says no one
        (0.70, +0.02, 1),  # 0.72, within the margin: f32's box and score are the answer
    ],
)
def test_check_margin_answers_in_f32_near_tau(
    models: Any, monkeypatch: pytest.MonkeyPatch, f32_score: float, error: float, found: int
) -> None:
    det = _checked(models, monkeypatch, f32_score)
    _shifted(det, error)
    got = det.detect(_frame())
    assert len(got) == found and det.checked_frames == 1
    assert [d.score for d in got] == pytest.approx([f32_score] * found, abs=2e-3)


def test_check_margin_leaves_an_empty_frame_alone(
    models: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    det = _checked(models, monkeypatch, 0.3)
    assert det.detect(_frame()) == [] and det.checked_frames == 0


@pytest.mark.parametrize(
    "kw",
    [
        {"runtime": "onnxruntime"},
        {"runtime": "openvino", "precision": "f32"},
        {"runtime": "openvino", "precision": "f32", "input_size": [640, 640]},
    ],
)
def test_check_margin_needs_something_to_check_on_openvino(
    tmp_path: Path, kw: dict[str, Any]
) -> None:
    """f32 at the model's own size is the reference itself: there is nothing to check."""
    square = anchor_head_model(tmp_path / "square.onnx", 640, 640)
    with pytest.raises(FencekitError, match=r"detector.check_margin: .* needs runtime openvino"):
        detector(square, check_margin=0.1, **kw)


# --- the OpenVINO path decodes like the reference ----------------------------------------


@pytest.mark.parametrize("resize", ["letterbox", "stretch"])
@pytest.mark.parametrize("sigmoid", [True, False], ids=["probabilities", "logits"])
def test_openvino_f32_decodes_as_onnxruntime(models: Any, resize: str, sigmoid: bool) -> None:
    edge = FakeBox(620, 150, 80, 40, 0, 0.8)
    path = models((PERSON, edge), sigmoid=sigmoid)
    ov_det = detector(path, runtime="openvino", precision="f32", resize=resize)
    reference = detector(path, runtime="onnxruntime", resize=resize)
    assert ov_det.score_mode == reference.score_mode
    for frame in (_frame(), _frame(1080, 810), _frame(640, 640)):
        got, ref = ov_det.detect(frame), reference.detect(frame)
        assert [(d.class_id, d.label) for d in got] == [(d.class_id, d.label) for d in ref]
        flat = [v for d in got for v in (d.x1, d.y1, d.x2, d.y2, d.score)]
        assert flat == pytest.approx([v for d in ref for v in (d.x1, d.y1, d.x2, d.y2, d.score)])


def test_openvino_nan_is_a_stage_fault(models: Any) -> None:
    det = detector(models(nan_on_black=True), runtime="openvino", resize="stretch")
    assert len(det.detect(_frame(value=10))) == 1
    with pytest.raises(StageFault, match="NaN/Inf"):
        det.detect(_frame(value=0))


def test_openvino_dynamic_input_uses_imgsz(models: Any) -> None:
    det = detector(models(input_hw=None, imgsz="[320, 480]"), runtime="openvino")
    assert det.input_size == (320, 480) and det.names is not None and det.names[0] == "person"


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"transpose_output": True}, r"80 classes.*\[1, 4\+nc, N\]"),
        ({"flatten_output": True}, r"expected output \[1, 4\+nc, N\]"),
        ({"channels": 1}, r"expected one image input of shape \[1, 3, H, W\]"),
    ],
    ids=["transposed", "rank2", "gray"],
)
def test_openvino_startup_failures_say_what_was_expected(
    models: Any, kw: dict[str, Any], match: str
) -> None:
    with pytest.raises(FencekitError, match=match):
        detector(models(**kw), runtime="openvino")


def test_openvino_on_a_broken_file(tmp_path: Path, models: Any) -> None:
    broken = tmp_path / "t.onnx"
    broken.write_bytes(models().read_bytes()[:300])
    with pytest.raises(FencekitError, match="not a loadable ONNX model"):
        detector(broken, runtime="openvino")


# --- input_size: a smaller network input (the anchor grid of a static export rewritten) ---


def anchor_head_model(path: Path, h: int, w: int) -> Path:
    """A static h x w model with a YOLOv8 head's baked anchor grid: per anchor of strides 8,
    16, 32, its cell's mean brightness g decides the person score sigmoid(20 (g - 0.5)); the
    box is centred on the anchor (anchors * strides) and 2 strides wide. Like an Ultralytics
    export, the grid is three constants (centres [1, 2, N], strides [1, N], N in a Reshape)."""
    anchors, strides = _runtimes.anchor_grid(h, w)
    n = anchors.shape[2]
    nodes, pooled = [], []
    for s in _runtimes.YOLO_STRIDES:
        nodes += [
            helper.make_node(
                "AveragePool", ["images"], [f"p{s}"], kernel_shape=[s, s], strides=[s, s]
            ),
            helper.make_node("Reshape", [f"p{s}", "flat"], [f"r{s}"]),
        ]
        pooled.append(f"r{s}")
    nodes += [
        helper.make_node("Concat", pooled, ["feat"], axis=2),
        helper.make_node("Reshape", ["feat", "dfl_shape"], ["feat_n"]),
        helper.make_node("ReduceMean", ["feat_n"], ["g"], axes=[1], keepdims=1),
        helper.make_node("Mul", ["g", "zero"], ["g0"]),
        helper.make_node("Add", ["anchors", "g0"], ["centres"]),
        helper.make_node("Mul", ["centres", "strides"], ["xy"]),
        helper.make_node("Add", ["two", "g0"], ["cells"]),
        helper.make_node("Mul", ["cells", "strides"], ["wh"]),
        helper.make_node("Concat", ["xy", "wh"], ["boxes"], axis=1),
        helper.make_node("Sub", ["g", "half"], ["gc"]),
        helper.make_node("Mul", ["gc", "gain"], ["logit"]),
        helper.make_node("Sigmoid", ["logit"], ["score"]),
        helper.make_node("Concat", ["boxes", "score"], ["output0"], axis=1),
    ]
    consts = {
        "flat": np.array([1, 3, -1], np.int64),
        "dfl_shape": np.array([1, 3, n], np.int64),
        "anchors": anchors,
        "strides": strides,
        "zero": np.array(0.0, np.float32),
        "two": np.full((1, 2, 1), 2.0, np.float32),
        "half": np.array(0.5, np.float32),
        "gain": np.array(20.0, np.float32),
    }
    graph = helper.make_graph(
        nodes,
        "anchor_head",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, h, w])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 5, n])],
        [numpy_helper.from_array(v, k) for k, v in consts.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.helper.set_model_props(model, {"names": "{0: 'person'}"})
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _block(value: int = 255, h: int = 720, w: int = 1280) -> Frame:
    px = np.zeros((h, w, 3), np.uint8)
    px[200:520, 300:700] = value
    return Frame(px, 0, 0.0)


def test_input_size_rewrites_the_anchor_grid_like_a_native_export(tmp_path: Path) -> None:
    """640x640 export, input_size [384, 640] on OpenVINO == the same head exported at 384x640
    on onnxruntime: the same raw output on the same tensor and the same detections."""
    square = anchor_head_model(tmp_path / "square.onnx", 640, 640)
    native = anchor_head_model(tmp_path / "rect.onnx", 384, 640)
    rewritten = detector(square, runtime="openvino", precision="f32", input_size=[384, 640])
    reference = detector(native, runtime="onnxruntime")
    assert rewritten.input_size == reference.input_size == (384, 640)
    assert rewritten._output_shape == reference._output_shape == (1, 5, 5040)
    frame = _block()
    tensor = reference.preprocess(frame.pixels)
    np.testing.assert_allclose(rewritten.run(tensor), reference.run(tensor), atol=1e-4)
    got, ref = rewritten.detect(frame), reference.detect(frame)
    assert ref and [d.label for d in got] == [d.label for d in ref]
    flat = [v for d in got for v in (d.x1, d.y1, d.x2, d.y2, d.score)]
    assert flat == pytest.approx(
        [v for d in ref for v in (d.x1, d.y1, d.x2, d.y2, d.score)], abs=1e-3
    )
    for d in got:  # on the block, not where a stale 640x640 grid would put it
        assert (
            300 - 64 <= (d.x1 + d.x2) / 2 <= 700 + 64 and 200 - 64 <= (d.y1 + d.y2) / 2 <= 520 + 64
        )


def test_input_size_of_the_model_itself_changes_nothing(tmp_path: Path) -> None:
    square = anchor_head_model(tmp_path / "square.onnx", 640, 640)
    plain = detector(square, runtime="openvino", precision="f32")
    same = detector(square, runtime="openvino", precision="f32", input_size=[640, 640])
    frame = _block()
    assert same.detect(frame) == plain.detect(frame) != []


def _smaller_checked(tmp_path: Path, tau: float = 0.65) -> YoloV8Detector:
    """f32 at 384x640 of a 640x640 export, its unsure frames checked at 640x640."""
    square = anchor_head_model(tmp_path / "square.onnx", 640, 640)
    return detector(
        square,
        runtime="openvino",
        precision="f32",
        input_size=[384, 640],
        check_margin=0.1,
        tau=tau,
    )


def _run_shapes(det: YoloV8Detector) -> list[tuple[int, ...]]:
    """The shapes of the tensors `det` runs."""
    shapes: list[tuple[int, ...]] = []
    run = det.run

    def spied(tensor: Any) -> Any:
        shapes.append(tensor.shape)
        return run(tensor)

    det.run = spied  # type: ignore[method-assign]
    return shapes


def test_check_margin_of_a_smaller_input_asks_the_model_at_its_own_size(tmp_path: Path) -> None:
    det = _smaller_checked(tmp_path)
    assert det.input_size == (384, 640) and det.reference is not None
    assert det.reference.input_size == (640, 640) and det.reference.reference is None
    assert det.reference.runtime.precision == "f32"  # type: ignore[attr-defined]
    shapes = _run_shapes(det.reference)
    assert det.detect(_block()) != [] and det.checked_frames == 0 and shapes == []
    assert det.detect(_block(0)) == [] and det.checked_frames == 0 and shapes == []


def test_check_margin_says_what_checks_it_in_one_line(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.INFO, logger="fencekit.detector"):
        _smaller_checked(tmp_path)
    start, check = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert "input 384x640" in start and "640x640" not in start
    assert "within 0.1 of tau 0.65" in check and "f32 at 640x640" in check


@pytest.mark.parametrize(("tau", "found"), [(0.6, 1), (0.7, 0)])
def test_check_margin_of_a_smaller_input_answers_with_the_reference_near_tau(
    tmp_path: Path, tau: float, found: int
) -> None:
    """The block scores 0.643 at either size. The smaller input is made to err towards the
    other side of tau, within the margin, so alone it would decide otherwise: the frame is run
    at 640x640 (letterboxed for it) and the reference's detections are the answer."""
    det = _smaller_checked(tmp_path, tau)
    assert det.reference is not None
    frame = _block(135)
    expected = det.reference.detect(frame)
    _shifted(det, -0.06 if found else +0.08)
    shapes = _run_shapes(det.reference)
    got = det.detect(frame)
    assert shapes == [(1, 3, 640, 640)] and det.checked_frames == 1
    assert len(got) == len(expected) > 0 if found else got == expected == []
    assert got == expected


def test_input_size_without_an_anchor_grid_is_refused(models: Any) -> None:
    with pytest.raises(FencekitError, match=r"detector.input_size: \[384, 640\].*no YOLOv8 anchor"):
        detector(models(), runtime="openvino", input_size=[384, 640])


def test_input_size_of_a_static_export_needs_openvino(tmp_path: Path) -> None:
    square = anchor_head_model(tmp_path / "square.onnx", 640, 640)
    with pytest.raises(FencekitError, match=r"detector.input_size: .* needs runtime openvino"):
        detector(square, runtime="onnxruntime", input_size=[384, 640])


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_input_size_of_a_dynamic_export_is_used_as_it_is(models: Any, runtime: str) -> None:
    det = detector(models(input_hw=None), runtime=runtime, input_size=[384, 640])
    assert det.input_size == (384, 640) and len(det.detect(_frame())) == 1


@pytest.mark.parametrize("size", [[380, 640], [0, 640], [384, 640, 3], [8192, 640]])
def test_input_size_must_be_a_grid_of_32(models: Any, size: list[int]) -> None:
    with pytest.raises(ValueError, match="input_size"):
        YoloV8Settings(model=models(), input_size=size)


# --- the real float model on ../shared: the same people ----------------------------------

IMAGES = SHARED / "images"
MARGIN = {"yolov8n_f32.onnx": 0.01, "yolov8n_int8.onnx": 0.03}
"""A reference score this close to tau may fall either side. The int8 graph quantizes its
activations too, so its scores move further (a 0.529 person in parking scores < 0.5)."""
FLOOR = 0.3

needs_shared = pytest.mark.skipif(
    not all((SHARED / "models" / s.model).is_file() for s in SETTINGS) or not IMAGES.is_dir(),
    reason=f"needs the shared models and images in {SHARED} (set FENCEKIT_SHARED)",
)


@pytest.fixture(scope="module")
def found() -> Iterator[Callable[[str], dict[str, list[list[float]]]]]:
    """Person boxes above FLOOR per image, for one setting; each setting is built once."""
    frames = {p.name: cv2.imread(str(p)) for p in sorted(IMAGES.iterdir())}
    cache: dict[str, dict[str, list[list[float]]]] = {}

    def run(name: str) -> dict[str, list[list[float]]]:
        if name not in cache:
            setting = next(s for s in SETTINGS if s.name == name)
            try:
                det = YoloV8Detector(YoloV8Settings(**setting.options(SHARED, tau=FLOOR)))
            except FencekitError as exc:
                pytest.skip(str(exc))
            cache[name] = {
                image: [
                    [d.x1, d.y1, d.x2, d.y2, d.score]
                    for d in det.detect(Frame(px, 0, 0.0))
                    if d.class_id == 0
                ]
                for image, px in frames.items()
            }
        return cache[name]

    yield run


@needs_shared
@pytest.mark.parametrize("tau", [0.65, 0.5])
@pytest.mark.parametrize(
    "setting", [s.name for s in SETTINGS if s.name != REFERENCE and s.input_size is None]
)
def test_every_runtime_finds_the_reference_people_on_the_shared_images(
    found: Callable[[str], dict[str, list[list[float]]]], setting: str, tau: float
) -> None:
    reference, got = found(REFERENCE), found(setting)
    margin = MARGIN[next(s.model for s in SETTINGS if s.name == setting)]
    for image, ref_boxes in reference.items():
        sure = [b for b in ref_boxes if b[4] > tau + margin]
        maybe = [b for b in ref_boxes if b[4] > tau - margin]
        kept = [b for b in got[image] if b[4] > tau]
        assert bool(sure) <= bool(kept) <= bool(maybe), (image, sure, kept)
        for box in sure:
            best = max((iou(box, b) for b in kept), default=0.0)
            assert best >= 0.9, (image, box, kept)
        for box in kept:
            assert max((iou(box, b) for b in maybe), default=0.0) >= 0.5, (image, box, maybe)


@needs_shared
@pytest.mark.parametrize("tau", [0.65, 0.5])
@pytest.mark.parametrize("setting", [s for s in SETTINGS if s.check_margin], ids=str)
def test_a_checked_setting_decides_as_the_reference_on_the_shared_images(
    found: Callable[[str], dict[str, list[list[float]]]], setting: Any, tau: float
) -> None:
    """check_margin checks near its own tau, so it runs at the threshold under test. A frame
    it is sure of keeps its own boxes: another input size places them a little differently
    (IoU >= 0.881 with the reference's on every shared frame, docs/DETECTOR.md)."""
    least_iou = 0.9 if setting.input_size is None else 0.8
    try:
        det = YoloV8Detector(YoloV8Settings(**setting.options(SHARED, tau=tau)))
    except FencekitError as exc:
        pytest.skip(str(exc))
    reference = found(REFERENCE)
    for image in reference:
        kept = det.detect(Frame(cv2.imread(str(IMAGES / image)), 0, 0.0))
        scores = [b[4] for b in reference[image]]
        margin = MARGIN["yolov8n_f32.onnx"]  # f32's own decision, up to another CPU's rounding
        sure, maybe = any(v > tau + margin for v in scores), any(v > tau - margin for v in scores)
        assert sure <= bool(kept) <= maybe, (image, scores, kept)
        for d in kept:
            box = [d.x1, d.y1, d.x2, d.y2]
            assert max(iou(box, b) for b in reference[image]) >= least_iou, (image, box)


@needs_shared
def test_auto_on_the_shared_models() -> None:
    f32 = detector(SHARED / "models" / "yolov8n_f32.onnx")
    int8 = detector(SHARED / "models" / "yolov8n_int8.onnx")
    assert isinstance(f32.runtime, OpenVinoRuntime) and isinstance(int8.runtime, OnnxRuntime)
    assert "ConvInteger" in int8.runtime_reason
    assert f32.runtime.precision == _runtimes.AUTO_PRECISION == "f32"  # type: ignore[attr-defined]


# --- the capture thread prepares the next frame ------------------------------------------


def _pipeline(models: Any, tmp_path: Path, capture_thread: bool) -> tuple[Any, list[Any]]:
    """Six gray 640x360 frames through the whole pipeline, and every frame's result."""
    from fencekit.config import parse_config
    from fencekit.pipeline import Pipeline
    from fencekit.registry import load_registry

    for i in range(6):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), np.full((360, 640, 3), 40 + i, np.uint8))
    data = {
        "source": {"plugin": "images", "path": str(tmp_path / "*.png"), "fps": 10},
        "detector": {"plugin": "yolov8-onnx", "model": str(models()), "runtime": "openvino"},
        "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
        "telemetry": {"events": str(tmp_path / "events.jsonl"), "summary": False},
        "runtime": {"capture_thread": capture_thread},
    }
    results: list[Any] = []
    return Pipeline(parse_config(data, load_registry()), on_frame=results.append), results


def _spy(det: Any) -> dict[str, list[Any]]:
    """Record the thread prepare ran on, what detect was handed and every own letterbox."""
    seen: dict[str, list[Any]] = {"prepare": [], "detect": [], "preprocess": []}
    prepare, detect, preprocess = det.prepare, det.detect, det.preprocess

    def spy_prepare(pixels: Any) -> Any:
        seen["prepare"].append(threading.current_thread().name)
        return prepare(pixels)

    def spy_detect(frame: Frame) -> Any:
        seen["detect"].append(frame.prepared)
        return detect(frame)

    def spy_preprocess(pixels: Any) -> Any:
        seen["preprocess"].append(1)
        return preprocess(pixels)

    det.prepare, det.detect, det.preprocess = spy_prepare, spy_detect, spy_preprocess
    return seen


def test_the_capture_thread_prepares_each_frame(models: Any, tmp_path: Path) -> None:
    pipeline, results = _pipeline(models, tmp_path, capture_thread=True)
    seen = _spy(pipeline.stages.detector)
    pipeline.run()
    assert seen["prepare"] == ["fencekit-capture"] * 6
    assert all(isinstance(p, PreparedInput) for p in seen["detect"]) and len(seen["detect"]) == 6
    assert seen["preprocess"] == []  # detect used the prepared tensors
    assert [len(r.detections) for r in results] == [1] * 6
    assert not any(r.faults for r in results)


def test_without_the_capture_thread_detect_letterboxes_itself(models: Any, tmp_path: Path) -> None:
    pipeline, results = _pipeline(models, tmp_path, capture_thread=False)
    seen = _spy(pipeline.stages.detector)
    pipeline.run()
    assert seen["prepare"] == [] and seen["detect"] == [None] * 6
    assert len(seen["preprocess"]) == 6
    assert [len(r.detections) for r in results] == [1] * 6


def test_a_failing_prepare_is_a_fault_of_its_frame(models: Any, tmp_path: Path) -> None:
    pipeline, results = _pipeline(models, tmp_path, capture_thread=True)
    det = pipeline.stages.detector
    prepare, calls = det.prepare, []

    def flaky(pixels: Any) -> Any:
        calls.append(1)
        if len(calls) == 3:
            raise StageFault("yolov8-onnx: injected prepare failure")
        return prepare(pixels)

    det.prepare = flaky
    pipeline.run()
    faults = [r.faults for r in results]
    cause = "detector 'yolov8-onnx' raised StageFault: yolov8-onnx: injected prepare failure"
    assert faults[2] == [cause] and results[2].decision.mode == Mode.STOP
    assert not any(faults[:2]) and results[2].detections == []


def test_detect_ignores_a_prepared_input_that_is_not_its_own(models: Any) -> None:
    det, other = detector(models()), detector(models(), runtime="onnxruntime")
    seen = _spy(det)
    pixels = np.full((720, 1280, 3), 60, np.uint8)
    for prepared in (other.prepare(pixels), det.prepare(pixels.copy()), det.prepare(pixels)):
        (d,) = det.detect(Frame(pixels, 0, 0.0, prepared=prepared))
        assert d.score == pytest.approx(0.9, abs=2e-3)
    assert len(seen["preprocess"]) == 2  # the third was its own, for these very pixels
