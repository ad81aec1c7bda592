"""The inference runtimes behind `yolov8-onnx`: onnxruntime (the reference) and OpenVINO.

A runtime only loads the .onnx file, says what its input, output and metadata are, and runs
one tensor; every step of the paper's pre/post-processing stays in the detector, so both
runtimes see the same tensor and are decoded by the same code. Neither library is imported
before a detector is built (fencekit's start-up must stay light).
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
import numpy.typing as npt

from fencekit.plugin import FencekitError, StageFault

if TYPE_CHECKING:
    import onnxruntime as ort
    import openvino as ov

RuntimeName = Literal["onnxruntime", "openvino"]
Precision = Literal["f32", "bf16", "f16"]
F32 = npt.NDArray[np.float32]

EXPORT_HINT = "export one with `yolo export model=yolov8n.pt format=onnx` (pip install ultralytics)"
OPENVINO_HINT = "runtime openvino needs pip install 'fencekit[openvino]'"

QUANTIZED_OPS = frozenset(
    {
        "ConvInteger",
        "MatMulInteger",
        "DynamicQuantizeLinear",
        "QLinearConv",
        "QLinearMatMul",
        "QuantizeLinear",
        "DequantizeLinear",
    }
)
"""Ops of an int8 graph. On this CPU OpenVINO runs the ConvInteger graph slower than
onnxruntime does (80 ms at f32 and bf16 against 70 ms on the Xeon of 2026-12-16,
docs/DETECTOR.md "Runtime and precision"), so
`auto` keeps such graphs on onnxruntime; QDQ graphs stay there too (one that NNCF wrote scored
every person near 0 on OpenVINO 2026.5, docs/DETECTOR.md)."""

AUTO_PRECISION: Precision = "f32"
AUTO_PRECISION_WHY = (
    "auto: bf16 lost people on the shared footage and f16 is slower here (docs/DETECTOR.md)"
)
"""`precision: auto` is f32. bf16 is 2.4x faster on this CPU (AMX) but missed a person the
float reference found in 3 frames of one-by-one at tau 0.65 (scores 0.66 -> 0.61); f16 lost
no one but runs slower than f32 here. A precision is only acceptable if it finds the same
people, so auto never lowers it."""

_CAPABILITY = {"f32": "FP32", "bf16": "BF16", "f16": "FP16"}


@dataclass(frozen=True)
class TensorInfo:
    name: str
    shape: list[Any]
    """Static dims as ints, dynamic ones as their name (or '?')."""
    float32: bool
    type_name: str


class Runtime(Protocol):
    """One loaded model on one runtime; `run` is called from one thread at a time."""

    name: RuntimeName
    inputs: list[TensorInfo]
    output_names: list[str]
    metadata: dict[str, str]

    def run(self, tensor: F32) -> npt.NDArray[Any]:
        """The first output for `tensor`; valid until the next call. Raises StageFault."""
        ...

    def describe(self) -> str:
        """For the log line: providers or device, precision, threads."""
        ...


def quantized_ops(op_types: Collection[str]) -> list[str]:
    return sorted(QUANTIZED_OPS.intersection(op_types))


def choose_runtime(
    setting: str, precision: str, op_types: Collection[str] | None
) -> tuple[RuntimeName, str]:
    """The runtime for `detector.runtime` and why; `op_types` is None when the graph is
    unreadable (e.g. an onnxruntime .ort file, which only onnxruntime loads)."""
    if setting == "onnxruntime":
        return "onnxruntime", "set in the config"
    if setting == "openvino":
        import_openvino()
        return "openvino", "set in the config"
    if op_types is None:
        return "onnxruntime", "auto: the file is not an ONNX protobuf graph"
    quantized = quantized_ops(op_types)
    if quantized:
        return "onnxruntime", (
            f"auto: quantized graph ({', '.join(quantized)}), which OpenVINO runs slower"
        )
    try:
        import_openvino()
    except FencekitError:
        if precision in ("bf16", "f16"):
            raise
        return "onnxruntime", "auto: float graph, but openvino is not installed"
    return "openvino", "auto: float graph and openvino is installed"


def import_openvino() -> Any:
    """The openvino module, or the one line that says how to install it (its usage telemetry
    is off: importing fencekit set OPENVINO_TELEMETRY_OPTOUT, fencekit.LIBRARY_OPT_OUTS)."""
    try:
        import openvino
    except (ImportError, OSError) as exc:
        raise FencekitError(f"detector.runtime: {OPENVINO_HINT} ({exc})") from None
    return openvino


@dataclass(frozen=True)
class RuntimeOptions:
    """What a runtime needs of the detector's settings (the detector builds it), so a
    runtime knows nothing of the YAML section it came from."""

    precision: Literal["auto", "f32", "bf16", "f16"]
    input_size: tuple[int, int] | None
    providers: tuple[str, ...]
    intra_op_threads: int
    inter_op_threads: int
    graph_optimization: Literal["disable", "basic", "extended", "all"]
    execution_mode: Literal["sequential", "parallel"]
    allow_spinning: bool


def open_runtime(name: RuntimeName, path: Path, settings: RuntimeOptions) -> Runtime:
    if name == "openvino":
        return OpenVinoRuntime(path, settings)
    if settings.precision not in ("auto", "f32"):
        raise FencekitError(
            f"detector.precision: {settings.precision} needs runtime openvino; onnxruntime "
            "runs the graph in its own precision (set detector.runtime: openvino)"
        )
    return OnnxRuntime(path, settings)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:200]


def not_loadable(path: Path, exc: BaseException) -> FencekitError:
    return FencekitError(
        f"detector.model: {path} is not a loadable ONNX model ({_first_line(exc)}); "
        f"expected a YOLOv8 ONNX export ({EXPORT_HINT})"
    )


# --- onnxruntime: the reference ---

_OPT_LEVELS = {
    "disable": "ORT_DISABLE_ALL",
    "basic": "ORT_ENABLE_BASIC",
    "extended": "ORT_ENABLE_EXTENDED",
    "all": "ORT_ENABLE_ALL",
}
_EXEC_MODES = {"sequential": "ORT_SEQUENTIAL", "parallel": "ORT_PARALLEL"}


class OnnxRuntime:
    """The model on onnxruntime, configured exactly as the paper's detector always was."""

    name: RuntimeName = "onnxruntime"

    def __init__(self, path: Path, s: RuntimeOptions):
        import onnxruntime as ort

        self.settings = s
        available = ort.get_available_providers()
        missing = [p for p in s.providers if p not in available]
        if missing:
            raise FencekitError(
                f"detector.providers: {missing} not available in this onnxruntime; "
                f"available: {available}"
            )
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = s.intra_op_threads
        opts.inter_op_num_threads = s.inter_op_threads
        opts.graph_optimization_level = getattr(
            ort.GraphOptimizationLevel, _OPT_LEVELS[s.graph_optimization]
        )
        opts.execution_mode = getattr(ort.ExecutionMode, _EXEC_MODES[s.execution_mode])
        opts.add_session_config_entry("session.intra_op.allow_spinning", str(int(s.allow_spinning)))
        try:
            self.session: ort.InferenceSession = ort.InferenceSession(
                str(path), sess_options=opts, providers=s.providers
            )
        except Exception as exc:  # onnxruntime raises its own RuntimeError subclasses
            raise not_loadable(path, exc) from None
        self.inputs = [
            TensorInfo(i.name, list(i.shape), i.type == "tensor(float)", i.type)
            for i in self.session.get_inputs()
        ]
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self._feed_name = self.inputs[0].name if self.inputs else ""
        self._fetch = self.output_names[:1]

    def run(self, tensor: F32) -> npt.NDArray[Any]:
        try:
            (out,) = self.session.run(self._fetch, {self._feed_name: tensor})
        except Exception as exc:
            raise StageFault(f"yolov8-onnx: onnxruntime failed: {exc}") from None
        return np.asarray(out)

    def describe(self) -> str:
        s = self.settings
        return (
            f"providers {self.session.get_providers()}, "
            f"threads intra {s.intra_op_threads} inter {s.inter_op_threads}"
        )


# --- OpenVINO ---


class OpenVinoRuntime:
    """The same .onnx file compiled by OpenVINO for the CPU, for latency (one stream)."""

    name: RuntimeName = "openvino"

    def __init__(self, path: Path, s: RuntimeOptions):
        self.core: ov.Core = import_openvino().Core()
        capabilities = self.core.get_property("CPU", "OPTIMIZATION_CAPABILITIES")
        self.capabilities = [str(c) for c in capabilities]
        self.precision, self.precision_reason = self._precision(s.precision)
        try:
            model = self.core.read_model(str(path))
        except Exception as exc:  # OpenVINO raises RuntimeError / its own GeneralFailure
            raise not_loadable(path, exc) from None
        if s.input_size is not None and model.inputs:
            resize_input(model, (s.input_size[0], s.input_size[1]), path)
        self.inputs = [_ov_tensor_info(port) for port in model.inputs]
        self.output_names = [port.get_any_name() for port in model.outputs]
        self.metadata = _ov_metadata(model)
        self.threads = s.intra_op_threads
        config: dict[str, Any] = {
            "INFERENCE_PRECISION_HINT": self.precision,
            "PERFORMANCE_HINT": "LATENCY",
            "NUM_STREAMS": 1,
        }
        if s.intra_op_threads:
            config["INFERENCE_NUM_THREADS"] = s.intra_op_threads
        if not self.inputs or not self.output_names:
            return  # the detector reports what is missing
        try:
            self.compiled = self.core.compile_model(model, "CPU", config)
        except Exception as exc:
            raise FencekitError(
                f"detector.runtime: OpenVINO cannot compile {path} ({_first_line(exc)}); "
                "set detector.runtime: onnxruntime"
            ) from None
        self.request = self.compiled.create_infer_request()
        self.threads = int(self.compiled.get_property("INFERENCE_NUM_THREADS"))

    def _precision(self, wanted: str) -> tuple[Precision, str]:
        if wanted == "auto":
            return AUTO_PRECISION, AUTO_PRECISION_WHY
        precision: Precision = wanted  # type: ignore[assignment]
        if _CAPABILITY[precision] not in self.capabilities:
            raise FencekitError(
                f"detector.precision: {precision} is not supported by this CPU (OpenVINO "
                f"capabilities: {', '.join(self.capabilities)}); use f32 or auto"
            )
        return precision, "set in the config"

    def run(self, tensor: F32) -> npt.NDArray[Any]:
        """The output array is the request's own buffer (no copy): it is read before the next
        run, because the detector decodes it at once and runs one frame at a time."""
        try:
            result = self.request.infer({0: tensor}, share_inputs=True, share_outputs=True)
        except Exception as exc:
            raise StageFault(f"yolov8-onnx: openvino failed: {_first_line(exc)}") from None
        return np.asarray(result[0])

    def describe(self) -> str:
        return (
            f"device CPU, precision {self.precision} "
            f"({self.precision_reason}), threads {self.threads}"
        )


YOLO_STRIDES = (8, 16, 32)


def anchor_grid(h: int, w: int) -> tuple[F32, F32]:
    """A YOLOv8 head's anchor centres [1, 2, N] (x, y in grid cells + 0.5) and strides [1, N]
    for an h x w input, as Ultralytics' make_anchors bakes them into a static export."""
    points, strides = [], []
    for stride in YOLO_STRIDES:
        gh, gw = h // stride, w // stride
        sy, sx = np.meshgrid(np.arange(gh) + 0.5, np.arange(gw) + 0.5, indexing="ij")
        points.append(np.stack([sx.ravel(), sy.ravel()]))
        strides.append(np.full(gh * gw, stride))
    return (
        np.concatenate(points, 1)[None].astype(np.float32),
        np.concatenate(strides)[None].astype(np.float32),
    )


def resize_input(model: Any, size: tuple[int, int], path: Path) -> None:
    """Reshape an OpenVINO model's image input to [1, 3, h, w] (`detector.input_size`).

    A dynamic input is only fixed. A static YOLOv8 export has its anchor grid baked in as
    constants for its own size (anchor centres [1, 2, N], strides [1, N], and N in the DFL
    reshapes); each is found by value, checked to be exactly the grid for the old size, and
    replaced by the grid for the new one. Anything else is refused, so the rewrite can never
    silently decode boxes on the wrong grid.
    """
    import openvino.opset13 as ops

    port = model.inputs[0]
    dims = [d.get_length() if d.is_static else None for d in port.get_partial_shape()]
    where = f"detector.input_size: {list(size)}"
    if len(dims) != 4:
        raise FencekitError(f"{where}: the input of {path} is not [1, 3, H, W]")
    old = (dims[2], dims[3])
    if old == size:
        return
    if None in old:
        model.reshape({port: [1, 3, *size]})
        return
    assert old[0] is not None and old[1] is not None
    old_anchors, old_strides = anchor_grid(old[0], old[1])
    new_anchors, new_strides = anchor_grid(*size)
    n_old = old_anchors.shape[2]
    grids, reshapes = [], []
    for op in model.get_ordered_ops():
        if op.get_type_name() != "Constant":
            continue
        value = op.get_data()
        if value.shape == old_anchors.shape and np.array_equal(value, old_anchors):
            grids.append((op, new_anchors.astype(value.dtype), np.zeros((1, 2, 1), value.dtype)))
        elif value.shape == old_strides.shape and np.array_equal(value, old_strides):
            grids.append((op, new_strides.astype(value.dtype), np.ones((1, 1), value.dtype)))
        elif _counts_anchors(op, value, n_old):
            reshapes.append((op, np.array([*value[:-1], -1], value.dtype)))
    kinds = {v.ndim for _, v, _ in grids}
    if kinds != {3, 2} or not reshapes:
        raise FencekitError(
            f"{where}: {path} has a static {old[0]}x{old[1]} input and no YOLOv8 anchor grid "
            "this detector can rewrite; export it at that size (yolo export imgsz=H,W) or "
            "with dynamic=True"
        )
    try:
        later = []
        for op, value in reshapes:  # -1: valid for the old and the new anchor count
            op.output(0).replace(ops.constant(value).output(0))
        for op, value, placeholder in grids:  # broadcasts against either count
            stand_in = ops.constant(placeholder)
            op.output(0).replace(stand_in.output(0))
            later.append((stand_in, value))
        model.reshape({port: [1, 3, *size]})
        for stand_in, value in later:
            stand_in.output(0).replace(ops.constant(value).output(0))
        model.validate_nodes_and_infer_types()
    except Exception as exc:
        raise FencekitError(f"{where}: cannot reshape {path} ({_first_line(exc)})") from None


def _counts_anchors(op: Any, value: npt.NDArray[Any], n: int) -> bool:
    """A Reshape's target shape whose last dim is the anchor count (the DFL head's)."""
    return (
        value.ndim == 1
        and 3 <= value.size <= 4
        and value.dtype.kind == "i"
        and value[-1] == n
        and all(t.get_node().get_type_name() == "Reshape" for t in op.output(0).get_target_inputs())
    )


def _ov_tensor_info(port: Any) -> TensorInfo:
    shape = [d.get_length() if d.is_static else "?" for d in port.get_partial_shape()]
    element = str(port.get_element_type().get_type_name())
    return TensorInfo(port.get_any_name(), shape, element == "f32", element)


def _ov_metadata(model: Any) -> dict[str, str]:
    """ONNX metadata_props, which OpenVINO keeps under rt_info['framework']."""
    info = model.get_rt_info()
    if "framework" not in info:
        return {}
    return {str(k): str(v.value) for k, v in info["framework"].items()}
