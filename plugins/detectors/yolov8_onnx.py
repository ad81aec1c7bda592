"""YOLOv8 ONNX person detector: the paper's pre/post-processing on onnxruntime or OpenVINO.

Frame -> letterbox (default) or stretch to the model's input size, BGR->RGB, /255, NCHW
float32 -> the runtime (_runtimes.py) -> (1, 4+nc, N): cx, cy, w, h in input pixels, then nc
class scores. A candidate is kept when its best class is in `classes` and its best score >
tau; boxes go back to frame pixels, are clipped to the frame, and then pass a per-class NMS.

Whether the scores are probabilities or logits is read from the graph (the output's score
path ends in Sigmoid or not) with a small protobuf reader, so `onnx` is not a run-time
dependency; a probe run on a gray frame cross-checks the answer at start-up. The same
reader tells a float graph from an int8 one for `runtime: auto`.
"""

from __future__ import annotations

import ast
import logging
import math
import os
import time
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import Field, field_validator

from fencekit.plugin import (
    Detection,
    Detector,
    FencekitError,
    Frame,
    PluginSettings,
    Register,
    StageFault,
    hookimpl,
)

from ._runtimes import (
    EXPORT_HINT,
    OnnxRuntime,
    Runtime,
    RuntimeOptions,
    choose_runtime,
    open_runtime,
)

log = logging.getLogger("fencekit.detector")

MODEL_ENV = "FENCEKIT_MODEL"
PAD_VALUE = 114
DEFAULT_IMGSZ = (640, 640)

ScoreMode = Literal["auto", "probabilities", "logits"]
F32 = npt.NDArray[np.float32]


def _model_from_env() -> Path | None:
    raw = os.environ.get(MODEL_ENV, "").strip()
    return Path(raw) if raw else None


class YoloV8Settings(PluginSettings):
    """Settings of the `yolov8-onnx` detector (the paper's defaults)."""

    model: Path | None = Field(
        default_factory=_model_from_env,
        description=f"YOLOv8 ONNX file; defaults to ${MODEL_ENV} when set",
    )
    tau: float = Field(
        default=0.65, gt=0, le=1, description="keep a candidate when best score > tau"
    )
    classes: list[Annotated[int, Field(ge=0)]] = Field(
        default_factory=lambda: [0], min_length=1, description="class ids to keep (0 = person)"
    )
    score_mode: ScoreMode = Field(
        default="auto",
        description="auto: probabilities if the output's score path ends in Sigmoid, "
        "else logits (a sigmoid is applied)",
    )
    resize: Literal["letterbox", "stretch"] = Field(
        default="letterbox",
        description="letterbox: keep aspect, pad 114, centred; stretch: the paper's plain resize",
    )
    nms_iou: float = Field(default=0.45, gt=0, le=1, description="NMS IoU threshold, after tau")
    input_size: tuple[int, int] | None = Field(
        default=None,
        description="network input [h, w], multiples of 32; null = the model's own (640x640). "
        "[384, 640] holds a 16:9 frame with 12 pad rows instead of 140 (Ultralytics' rect "
        "inference), 40% less work; a static export is rewritten for it on openvino only",
    )
    runtime: Literal["auto", "onnxruntime", "openvino"] = Field(
        default="auto",
        description="auto: openvino when it is installed and the model is a float graph "
        "(an int8 ConvInteger graph runs slower on it), else onnxruntime (the reference)",
    )
    precision: Literal["auto", "f32", "bf16", "f16"] = Field(
        default="auto",
        description="openvino inference precision; auto = f32, because bf16 lost people on the "
        "shared footage (docs/DETECTOR.md); onnxruntime runs the graph as it is (auto or f32)",
    )
    check_margin: float = Field(
        default=0.0,
        ge=0,
        lt=1,
        description="openvino, with bf16/f16 or an input_size other than the model's own: a "
        "frame with a person score within this margin of tau is run again on the reference "
        "(f32 at the model's own input size) and its result is used, so the person decision is "
        "the reference's whenever this setting errs by less (bf16 <= 0.057, 384x640 <= 0.08 "
        "near tau on the shared footage); 0 = off",
    )
    providers: list[str] = Field(
        default_factory=lambda: ["CPUExecutionProvider"],
        min_length=1,
        description="onnxruntime execution providers, in order of preference",
    )
    intra_op_threads: int = Field(
        default=2,
        ge=0,
        description="threads for one inference (openvino: INFERENCE_NUM_THREADS); "
        "0 = the runtime's default",
    )
    inter_op_threads: int = Field(default=0, ge=0, description="onnxruntime; 0 = its default")
    graph_optimization: Literal["disable", "basic", "extended", "all"] = Field(
        default="all", description="onnxruntime graph optimisation level"
    )
    execution_mode: Literal["sequential", "parallel"] = Field(
        default="sequential", description="onnxruntime execution mode"
    )
    allow_spinning: bool = Field(
        default=True,
        description="onnxruntime worker threads busy-wait after a run (faster run, but they "
        "compete with the rest of the frame on few cores)",
    )

    def runtime_options(self) -> RuntimeOptions:
        """The settings a runtime reads (the runtimes know nothing of this section)."""
        return RuntimeOptions(
            self.precision,
            self.input_size,
            tuple(self.providers),
            self.intra_op_threads,
            self.inter_op_threads,
            self.graph_optimization,
            self.execution_mode,
            self.allow_spinning,
        )

    @field_validator("input_size")
    @classmethod
    def _input_size_is_a_grid(cls, value: tuple[int, int] | None) -> tuple[int, int] | None:
        if value is not None and not all(32 <= v <= 4096 and v % 32 == 0 for v in value):
            raise ValueError(f"must be [h, w], each a multiple of 32 in 32..4096, got {value}")
        return value

    @field_validator("model")
    @classmethod
    def _model_is_a_file(cls, value: Path | None) -> Path | None:
        """`fencekit validate` catches a wrong path; loading the file waits for the detector."""
        if value is not None:
            problem = _missing_model(value.expanduser())
            if problem:
                raise ValueError(problem)
        return value


def _missing_model(path: Path) -> str | None:
    if path.is_file():
        return None
    what = "is a directory" if path.is_dir() else "does not exist"
    return f"{path} {what}; expected a YOLOv8 ONNX file ({EXPORT_HINT})"


# --- a minimal ONNX protobuf reader: just enough to follow the output back to its ops ---

_PASS_THROUGH = {
    "Identity",
    "Reshape",
    "Transpose",
    "Squeeze",
    "Unsqueeze",
    "Flatten",
    "Cast",
    "QuantizeLinear",
    "DequantizeLinear",
}
_SIGMOIDS = {"Sigmoid", "QLinearSigmoid"}


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise ValueError("truncated varint")
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, pos
        shift += 7


def _fields(buf: memoryview) -> Iterator[tuple[int, memoryview | None]]:
    """(field number, bytes of a length-delimited field or None) for every field."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            _, pos = _varint(buf, pos)
            yield number, None
        elif wire == 2:
            size, pos = _varint(buf, pos)
            if pos + size > len(buf):
                raise ValueError("truncated field")
            yield number, buf[pos : pos + size]
            pos += size
        elif wire in (1, 5):
            pos += 8 if wire == 1 else 4
            yield number, None
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
    if pos != len(buf):
        raise ValueError("truncated message")


@dataclass(frozen=True)
class _Node:
    op_type: str
    inputs: tuple[str, ...]


def _read_node(buf: memoryview) -> tuple[_Node, list[str]]:
    """NodeProto: input = 1, output = 2, op_type = 4."""
    text: dict[int, list[str]] = {1: [], 2: [], 4: []}
    for number, value in _fields(buf):
        if value is not None and number in text:
            text[number].append(bytes(value).decode())
    op = text[4][0] if text[4] else ""
    return _Node(op, tuple(text[1])), text[2]


def read_graph(data: bytes) -> tuple[dict[str, _Node], list[str]]:
    """Producer of every tensor and the graph's output names, from ONNX ModelProto bytes."""
    graph = next((v for n, v in _fields(memoryview(data)) if n == 7 and v is not None), None)
    if graph is None:
        raise ValueError("no graph in the file")
    producers: dict[str, _Node] = {}
    outputs: list[str] = []
    for number, value in _fields(graph):
        if value is None:
            continue
        if number == 1:
            node, outs = _read_node(value)
            producers.update(dict.fromkeys(outs, node))
        elif number == 12:
            name = next((bytes(v).decode() for n, v in _fields(value) if n == 1 and v), "")
            outputs.append(name)
    return producers, outputs


def trace_score_mode(producers: dict[str, _Node], output: str) -> tuple[str, str]:
    """Probabilities when the output's score path ends in Sigmoid, else logits, with why.

    Shape-only ops are followed through; at a Concat the last input is followed, because the
    class scores are the last rows of a YOLOv8 head (boxes first).
    """
    name, path = output, []
    for _ in range(64):
        node = producers.get(name)
        if node is None:
            break
        path.append(node.op_type)
        if node.op_type in _SIGMOIDS:
            return "probabilities", f"the score path ends in {' <- '.join(path)}"
        if node.op_type == "Concat" and node.inputs:
            name = node.inputs[-1]
        elif node.op_type in _PASS_THROUGH and node.inputs:
            name = node.inputs[0]
        else:
            break
    chain = " <- ".join(path) or "no node"
    return "logits", f"no Sigmoid on the score path ({chain})"


# --- geometry ---


@dataclass(frozen=True)
class Geometry:
    """How a frame of one size maps into the input tensor and back."""

    scale_x: float
    scale_y: float
    left: int
    top: int
    new_w: int
    new_h: int


def letterbox_geometry(h: int, w: int, in_h: int, in_w: int) -> Geometry:
    """Ultralytics LetterBox(auto=False, center=True): one gain, centred pad."""
    r = min(in_h / h, in_w / w)
    new_w, new_h = max(1, round(w * r)), max(1, round(h * r))  # a 3840x1 frame stays 1 row
    left = round((in_w - new_w) / 2 - 0.1)
    top = round((in_h - new_h) / 2 - 0.1)
    return Geometry(r, r, left, top, new_w, new_h)


def stretch_geometry(h: int, w: int, in_h: int, in_w: int) -> Geometry:
    return Geometry(in_w / w, in_h / h, 0, 0, in_w, in_h)


def nms(boxes: F32, scores: F32, classes: npt.NDArray[np.intp], iou: float) -> list[int]:
    """Greedy per-class NMS (a box is dropped when IoU > iou with a better box of its class)."""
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


FEW_BOXES = 16
"""Up to this many boxes of one class go back to the frame and through NMS as float32
scalars in Python, which costs less than numpy calls right after an inference."""
_ZERO, _TWO, _EPSILON = np.float32(0), np.float32(2), np.float32(1e-9)


_Box32 = tuple[np.float32, np.float32, np.float32, np.float32]


def _nms_one_class(boxes: list[_Box32], scores: list[float], iou: np.float32) -> list[int]:
    """`nms` of a few boxes of one class in numpy float32 scalars, op for op (`scores` are
    float32 values, `iou` the threshold as float32, as numpy compares it with a float32
    array): a few boxes cost less this way than in numpy calls."""
    areas = [_positive(x2 - x1) * _positive(y2 - y1) for x1, y1, x2, y2 in boxes]
    order = sorted(range(len(boxes)), key=lambda i: -scores[i])
    keep: list[int] = []
    while order:
        i, rest = order[0], order[1:]
        keep.append(i)
        x1, y1, x2, y2 = boxes[i]
        order = []
        for r in rest:
            rx1, ry1, rx2, ry2 = boxes[r]
            iw = (x2 if x2 < rx2 else rx2) - (x1 if x1 > rx1 else rx1)
            ih = (y2 if y2 < ry2 else ry2) - (y1 if y1 > ry1 else ry1)
            inter = _positive(iw) * _positive(ih)
            union = areas[i] + areas[r] - inter
            if inter / (union if union > _EPSILON else _EPSILON) <= iou:
                order.append(r)
    return keep


def _positive(value: np.float32) -> np.float32:
    return value if value > _ZERO else _ZERO


def _clip(value: np.float32, limit: np.float32) -> np.float32:
    value = value if value > _ZERO else _ZERO
    return value if value < limit else limit


# --- model inspection ---


def _parse_literal(meta: dict[str, str], key: str) -> Any:
    raw = meta.get(key)
    if raw is None:
        return None
    try:
        return ast.literal_eval(raw)
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        log.warning("model metadata %r is not a python literal: %.60r; ignored", key, raw)
        return None


def _class_names(meta: dict[str, str]) -> dict[int, str] | None:
    names = _parse_literal(meta, "names")
    if isinstance(names, list | tuple):
        names = dict(enumerate(names))
    if isinstance(names, dict) and all(isinstance(k, int) for k in names):
        return {int(k): str(v) for k, v in names.items()}
    if names is not None:
        log.warning("model metadata 'names' is not a dict or list of names; using class<N>")
    return None


def _imgsz(meta: dict[str, str]) -> tuple[int, int] | None:
    value = _parse_literal(meta, "imgsz")
    if isinstance(value, int):
        value = [value, value]
    if (
        isinstance(value, list | tuple)
        and len(value) == 2
        and all(isinstance(v, int) and v > 0 for v in value)
    ):
        return int(value[0]), int(value[1])
    return None


def _input_size(shape: list[Any], meta: dict[str, str], where: str) -> tuple[int, int]:
    """[1, 3, H, W] with H, W from the shape, else metadata imgsz, else 640x640. A configured
    `input_size` reaches here as the shape (the runtime resized the graph) or, for a dynamic
    input, through `meta`."""
    batch_ok = len(shape) == 4 and (shape[0] == 1 or not isinstance(shape[0], int))
    if not (batch_ok and shape[1] == 3):
        raise FencekitError(
            f"{where}: expected one image input of shape [1, 3, H, W] (RGB, NCHW), got {shape}"
        )
    h, w = shape[2], shape[3]
    if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0:
        return h, w
    return _imgsz(meta) or DEFAULT_IMGSZ


def _frame_error(pixels: object) -> str | None:
    if not isinstance(pixels, np.ndarray):
        return f"frame pixels are a {type(pixels).__name__}, expected a numpy array"
    if pixels.ndim != 3 or pixels.shape[2] != 3 or pixels.dtype != np.uint8:
        return f"expected an HxWx3 uint8 BGR frame, got shape {pixels.shape} {pixels.dtype}"
    if pixels.shape[0] == 0 or pixels.shape[1] == 0:
        return f"empty frame {pixels.shape}"
    return None


def _float32(values: list[float]) -> list[float]:
    """Rounded to float32, as `astype(np.float32)` rounds them."""
    return np.array(values, np.float32).tolist()


def _raw_threshold(tau: float, logits: bool) -> float:
    """tau on the model's own scale: as a logit when the model outputs logits."""
    if not logits:
        return tau
    return math.inf if tau >= 1 else math.log(tau / (1 - tau))


class InputBuffer:
    """One input tensor and the scratch images that fill it; the pad is written once per size."""

    def __init__(self, input_size: tuple[int, int]):
        self.tensor: F32 = np.empty((1, 3, *input_size), np.float32)
        self.size: tuple[int, int] | None = None
        self.resized: npt.NDArray[np.uint8] = np.empty((0, 0, 3), np.uint8)
        self.planes: list[npt.NDArray[np.uint8]] = []


@dataclass(frozen=True, eq=False)
class PreparedInput:
    """A frame's input tensor made by `YoloV8Detector.prepare`, carried with the frame."""

    detector: YoloV8Detector
    pixels: npt.NDArray[np.uint8]
    buffer: InputBuffer


class YoloV8Detector:
    """YOLOv8 ONNX on onnxruntime or OpenVINO, letterboxed; the paper's default detector."""

    def __init__(self, settings: YoloV8Settings, *, is_reference: bool = False):
        """`is_reference`: built as another detector's `check_margin` reference, whose start
        line says what this one is (f32 at the model's own size), so this one logs none."""
        self.settings = settings
        self.model_path = self._model_path(settings)
        self._graph = self._read_graph(self.model_path)
        ops = None if isinstance(self._graph, str) else {n.op_type for n in self._graph.values()}
        runtime, self.runtime_reason = choose_runtime(settings.runtime, settings.precision, ops)
        self.runtime: Runtime = open_runtime(runtime, self.model_path, settings.runtime_options())
        where = f"detector.model: {self.model_path}"
        inp = self.runtime.inputs
        if len(inp) != 1 or not inp[0].float32:
            found = [(i.name, i.shape, i.type_name) for i in inp]
            raise FencekitError(
                f"{where}: expected one float32 image input [1, 3, H, W], got {found}"
            )
        if not self.runtime.output_names:
            raise FencekitError(f"{where}: the model has no outputs")
        meta = self.runtime.metadata
        self.input_name: str = inp[0].name
        self.output_name: str = self.runtime.output_names[0]
        self.input_size = _input_size(list(inp[0].shape), meta, where)
        wanted = settings.input_size
        if wanted is not None and self.input_size != tuple(wanted):
            if all(isinstance(d, int) for d in inp[0].shape[2:]):
                raise FencekitError(
                    f"detector.input_size: {list(wanted)} needs runtime openvino, which rewrites "
                    f"the anchor grid of a static export; {self.model_path} has a static input "
                    f"{list(inp[0].shape)} (or export it with imgsz={wanted[0]},{wanted[1]})"
                )
            self.input_size = (int(wanted[0]), int(wanted[1]))
        self.names = _class_names(meta)
        self._geometry_fn = (
            letterbox_geometry if settings.resize == "letterbox" else stretch_geometry
        )
        self._geometries: dict[tuple[int, int], Geometry] = {}
        self._input = InputBuffer(self.input_size)
        self._spare: list[InputBuffer] = []
        """Buffers of prepared frames that are gone, for `prepare` to reuse."""
        probe = self._probe(where)
        self.num_classes = probe.shape[1] - 4
        self._output_shape = probe.shape
        self._check_classes(where)
        self.score_mode, self.score_mode_reason = self._score_mode(probe[0, 4:], where)
        logits = self.score_mode == "logits"
        tau = settings.tau
        self._tau_raw = _raw_threshold(tau, logits)
        margin = settings.check_margin
        self._check_low = _raw_threshold(max(tau - margin, 1e-6), logits)
        self._check_high = tau + margin
        self._class_mask = np.zeros(self.num_classes, bool)
        self._class_mask[settings.classes] = True
        self._classes = np.asarray(settings.classes, np.intp)
        self._single_class = len(set(settings.classes)) == 1
        first = 4 + settings.classes[0]
        self._wanted_rows: Any = first if self._single_class else np.unique(self._classes) + 4
        """A row index (a view, no copy) for one class, else the rows of every wanted class."""
        self._nms_iou = np.float32(settings.nms_iou)
        self._unmaps: dict[tuple[int, int], tuple[F32, F32, F32]] = {}
        self._unmap_scalar_cache: dict[tuple[int, int], tuple[tuple[np.float32, ...], ...]] = {}
        self.on_inference: Callable[[float, float], None] | None = None
        """Told (start, end) in perf_counter seconds of every inference, when set: how the
        benchmarks time the runtime inside a running pipeline."""
        self.reference: YoloV8Detector | None = self._open_reference(runtime)
        """The f32 detector at the model's own input size that `check_margin` asks."""
        self.checked_frames = 0
        """Frames that `check_margin` ran again on the reference (for benchmarks)."""
        if not is_reference:
            self._log_start()

    # --- start-up ---

    @staticmethod
    def _model_path(settings: YoloV8Settings) -> Path:
        path = settings.model or _model_from_env()
        if path is None:
            raise FencekitError(
                f"detector.model is not set: set detector.model in the config or the {MODEL_ENV} "
                f"environment variable to a YOLOv8 ONNX file; {EXPORT_HINT}"
            )
        path = path.expanduser()
        problem = _missing_model(path)
        if problem:
            raise FencekitError(f"detector.model: {problem}")
        return path

    def _open_reference(self, runtime: str) -> YoloV8Detector | None:
        """The detector `check_margin` re-runs uncertain frames on (OpenVINO f32 at the
        model's own input size), or None."""
        s = self.settings
        if s.check_margin == 0:
            return None
        precision = getattr(self.runtime, "precision", "f32")
        if runtime == "openvino" and (precision != "f32" or s.input_size is not None):
            own_size_f32 = {
                "runtime": "openvino",
                "precision": "f32",
                "input_size": None,
                "check_margin": 0.0,
            }
            reference = YoloV8Detector(s.model_copy(update=own_size_f32), is_reference=True)
            if precision != "f32" or reference.input_size != self.input_size:
                return reference
        raise FencekitError(
            "detector.check_margin: checks this detector against f32 at the model's own input "
            "size, so it needs runtime openvino and precision bf16 or f16 or an input_size "
            f"other than the model's own (got {runtime} {precision}, input "
            f"{self.input_size[0]}x{self.input_size[1]})"
        )

    @staticmethod
    def _read_graph(path: Path) -> dict[str, _Node] | str:
        """The producer of every tensor, or why the file has no readable ONNX graph."""
        try:
            return read_graph(path.read_bytes())[0]
        except (ValueError, UnicodeDecodeError, OSError) as exc:
            return str(exc)

    @property
    def session(self) -> Any:
        """The onnxruntime session, for tools that time `session.run` on its own."""
        if not isinstance(self.runtime, OnnxRuntime):
            raise AttributeError(f"yolov8-onnx runs on {self.runtime.name}, not onnxruntime")
        return self.runtime.session

    def _probe(self, where: str) -> F32:
        """One run on a gray frame: checks the real output shape and warms the session up."""
        self._input.tensor.fill(PAD_VALUE / 255.0)
        self._input.size = None
        try:
            out = self.runtime.run(self._input.tensor)
        except StageFault as exc:
            raise FencekitError(f"{where}: a probe run failed: {exc}") from None
        ok = (
            out.ndim == 3
            and out.shape[0] == 1
            and out.shape[1] >= 5
            and out.shape[2] >= 1
            and np.issubdtype(out.dtype, np.floating)
        )
        if not ok:
            raise FencekitError(
                f"{where}: expected output [1, 4+nc, N] (YOLOv8: [1, 84, 8400]: cx, cy, w, h, "
                f"then class scores), got {list(out.shape)} {out.dtype}"
            )
        if self.names is not None and len(self.names) != out.shape[1] - 4:
            raise FencekitError(
                f"{where}: output {list(out.shape)} has {out.shape[1] - 4} class rows but the "
                f"metadata names {len(self.names)} classes; expected [1, 4+nc, N] "
                "(a transposed [1, N, 4+nc] export is not supported)"
            )
        if not np.isfinite(out).all():
            raise FencekitError(f"{where}: NaN/Inf in the output of a probe run on a gray frame")
        return out.astype(np.float32)  # a copy: the runtime may reuse its output buffer

    def _check_classes(self, where: str) -> None:
        bad = [c for c in self.settings.classes if c >= self.num_classes]
        if bad:
            raise FencekitError(
                f"detector.classes: {bad} out of range; {where} has {self.num_classes} classes "
                f"(0..{self.num_classes - 1})"
            )

    def _score_mode(self, probe_scores: F32, where: str) -> tuple[str, str]:
        in_unit = bool(probe_scores.min() >= 0.0 and probe_scores.max() <= 1.0)
        mode: str = self.settings.score_mode
        if mode == "auto":
            mode, reason = self._graph_score_mode(in_unit)
            reason = f"auto: {reason}"
        else:
            reason = "set in the config"
        if mode == "probabilities" and not in_unit:
            raise FencekitError(
                f"{where}: scores are treated as probabilities ({reason}) but a probe run gave "
                f"scores in [{probe_scores.min():.3g}, {probe_scores.max():.3g}]; "
                "set detector.score_mode: logits"
            )
        if mode == "logits" and in_unit and self.settings.score_mode == "auto":
            log.warning(
                "%s: no Sigmoid found but probe scores all lie in [0, 1]; if the model outputs "
                "probabilities set detector.score_mode: probabilities",
                self.model_path,
            )
        return mode, reason

    def _graph_score_mode(self, in_unit: bool) -> tuple[str, str]:
        if isinstance(self._graph, str):
            mode = "probabilities" if in_unit else "logits"
            where = "within" if in_unit else "outside"
            return mode, f"graph not readable ({self._graph}); probe scores {where} [0, 1]"
        return trace_score_mode(self._graph, self.output_name)

    def _log_start(self) -> None:
        s = self.settings
        resize = "letterbox (pad 114, centred)" if s.resize == "letterbox" else "stretch"
        log.info(
            "yolov8-onnx: model %s, input %dx%d (HxW), output %s, score mode %s (%s), "
            "resize %s, tau %g, classes %s, nms_iou %g, runtime %s (%s), %s",
            self.model_path,
            *self.input_size,
            list(self._output_shape),
            self.score_mode,
            self.score_mode_reason,
            resize,
            s.tau,
            s.classes,
            s.nms_iou,
            self.runtime.name,
            self.runtime_reason,
            self.runtime.describe(),
        )
        if self.reference is not None:
            log.info(
                "yolov8-onnx: a frame with a person score within %g of tau %g is run again in "
                "f32 at %dx%d, the model's own input size (check_margin)",
                s.check_margin,
                s.tau,
                *self.reference.input_size,
            )

    # --- per frame ---

    def geometry(self, h: int, w: int) -> Geometry:
        geo = self._geometries.get((h, w))
        if geo is None:
            geo = self._geometries[(h, w)] = self._geometry_fn(h, w, *self.input_size)
        return geo

    def preprocess(self, frame: npt.NDArray[np.uint8]) -> F32:
        """BGR uint8 HxWx3 -> the (reused) 1x3xHxW float32 RGB tensor in [0, 1]."""
        return self._fill(self._input, frame)

    def prepare(self, pixels: npt.NDArray[np.uint8]) -> PreparedInput:
        """The input tensor for `pixels`, made before `detect` needs it.

        The capture thread calls this for the next frame while the current one is in
        inference, so letterboxing is off the critical path. Each prepared frame has its own
        buffer, which goes back to a pool only when nothing holds the frame any more.
        """
        try:
            buffer = self._spare.pop()
        except IndexError:
            buffer = InputBuffer(self.input_size)
        try:
            self._fill(buffer, pixels)
        except BaseException:
            self._spare.append(buffer)
            raise
        prepared = PreparedInput(self, pixels, buffer)
        weakref.finalize(prepared, self._spare.append, buffer)
        return prepared

    def _fill(self, buffer: InputBuffer, frame: npt.NDArray[np.uint8]) -> F32:
        error = _frame_error(frame)
        if error:
            raise StageFault(f"yolov8-onnx: {error}")
        h, w = frame.shape[:2]
        geo = self.geometry(h, w)
        if buffer.size != (h, w):
            buffer.tensor.fill(PAD_VALUE / 255.0)
            buffer.resized = np.empty((geo.new_h, geo.new_w, 3), np.uint8)
            buffer.planes = [np.empty((geo.new_h, geo.new_w), np.uint8) for _ in range(3)]
            buffer.size = (h, w)
        import cv2

        src = frame if frame.flags.c_contiguous else np.ascontiguousarray(frame)
        cv2.resize(src, (geo.new_w, geo.new_h), dst=buffer.resized, interpolation=cv2.INTER_LINEAR)
        cv2.split(buffer.resized, buffer.planes)
        tensor = buffer.tensor
        region = tensor[0, :, geo.top : geo.top + geo.new_h, geo.left : geo.left + geo.new_w]
        for channel, plane in zip(region, reversed(buffer.planes), strict=True):  # BGR -> RGB
            np.multiply(plane, np.float32(1 / 255), out=channel)
        return tensor

    def run(self, tensor: F32) -> npt.NDArray[Any]:
        """The raw output; on OpenVINO it is valid until the next run."""
        timer = self.on_inference
        if timer is None:
            return self.runtime.run(tensor)
        t0 = time.perf_counter()
        try:
            return self.runtime.run(tensor)
        finally:
            timer(t0, time.perf_counter())

    def infer(self, tensor: F32, pixels: npt.NDArray[np.uint8]) -> list[Detection]:
        """Run and postprocess `tensor` (made from `pixels`), with the check when it is on.

        With `check_margin` m this detector's output is decoded at tau - m; if any person it
        keeps scores below tau + m, the frame is run on the reference (f32 at the model's own
        input size: the same tensor when that is this detector's size, else the pixels
        letterboxed for it) and that is the answer. Otherwise every kept score is > tau + m,
        nothing lies in [tau - m, tau + m], and the result is this detector's at tau (NMS
        keeps the same boxes above tau whatever lies below them). So when this detector errs
        by less than m the person decision is the reference's; bench.runtimes --accuracy
        measures that on every shared frame.
        """
        shape = pixels.shape
        if self.reference is None:
            return self.postprocess(self.run(tensor), shape)
        found = self._decode(self.run(tensor), shape, self._check_low)
        if all(d.score > self._check_high for d in found):
            return found
        self.checked_frames += 1
        ref = self.reference
        own = tensor if ref.input_size == self.input_size else ref.preprocess(pixels)
        return ref.postprocess(ref.run(own), shape)

    def _checked(self, raw: object) -> F32:
        out = raw if isinstance(raw, np.ndarray) else np.asarray(raw)
        if out.shape != self._output_shape or out.dtype.kind != "f":
            raise StageFault(
                f"yolov8-onnx: model output {list(out.shape)} {out.dtype}, expected "
                f"{list(self._output_shape)} float"
            )
        return out[0]

    @staticmethod
    def _non_finite(out: F32) -> StageFault:
        bad_boxes = int((~np.isfinite(out[:4])).sum())
        bad_scores = int((~np.isfinite(out[4:])).sum())
        return StageFault(
            f"yolov8-onnx: model output has NaN/Inf: {bad_boxes} in boxes, {bad_scores} in scores"
        )

    def postprocess(self, raw_output: object, frame_shape: tuple[int, ...]) -> list[Detection]:
        """(1, 4+nc, N) model output -> detections in frame pixels, best score first.

        The threshold runs first on the wanted classes' rows only; the argmax over all
        classes (the paper's "best class is a person") is taken for those few candidates.
        Every value that can change the answer is checked for NaN / Inf (a NaN score would
        otherwise compare as "no person"): the wanted rows by their minimum (NaN and -Inf
        propagate into it; +Inf passes the threshold), the candidates' columns in full.

        It runs right after the inference has evicted the caches, where each numpy call costs
        20-40 us, so it makes as few as it can: the wanted row is a view (one class) and is
        read twice (min, threshold) and the candidates' columns are gathered once. A few
        float32 candidates of one class (the usual frame) then go on as Python floats and
        float32 scalars (`_decode_few`), any others in numpy (`_decode_arrays`); both give bit
        for bit the decode before them (tests/plugins/test_decode_speed_exact.py).
        """
        return self._decode(raw_output, frame_shape, self._tau_raw)

    def _decode(
        self, raw_output: object, frame_shape: tuple[int, ...], tau_raw: float
    ) -> list[Detection]:
        out = self._checked(raw_output)
        idx = self._candidate_columns(out, tau_raw)
        if idx.size == 0:
            return []
        columns = out.take(idx, axis=1)
        if self._single_class and idx.size <= FEW_BOXES and columns.dtype == np.float32:
            return self._decode_few(out, columns, frame_shape)
        return self._decode_arrays(out, columns, frame_shape)

    def _candidate_columns(self, out: F32, tau_raw: float) -> npt.NDArray[np.intp]:
        """Columns where a wanted class scores > tau_raw, after the wanted rows' NaN/Inf check
        (their minimum: NaN and -Inf propagate into it; +Inf becomes a candidate)."""
        wanted = out[self._wanted_rows]
        if not math.isfinite(wanted.min()):
            raise self._non_finite(out)
        above = wanted > tau_raw
        return (above if self._single_class else above.any(axis=0)).nonzero()[0]

    def _decode_arrays(
        self, out: F32, columns: F32, frame_shape: tuple[int, ...]
    ) -> list[Detection]:
        """Any candidates, in numpy. A kept candidate's best score is > tau_raw without
        comparing again: it is at least the wanted score that made the column a candidate."""
        if not np.isfinite(columns).all():
            raise self._non_finite(out)
        candidates = columns[4:]
        if self.score_mode == "probabilities" and (
            candidates.max() > 1.0 or candidates.min() < 0.0
        ):
            raise self._out_of_range(candidates)
        cls = candidates.argmax(axis=0)
        best = candidates[cls, np.arange(cls.size)]
        keep = self._class_mask[cls]
        if not keep.any():
            return []
        cls, conf = cls[keep], self._confidences(best[keep].tolist())
        boxes = self._to_frame(columns[:4, keep].astype(np.float32, copy=False), frame_shape)
        kept = nms(boxes, np.array(conf, np.float32), cls, self.settings.nms_iou)
        return [self._detection(boxes[i].tolist(), conf[i], int(cls[i])) for i in kept]

    def _decode_few(self, out: F32, columns: F32, frame_shape: tuple[int, ...]) -> list[Detection]:
        """A few float32 candidates of one wanted class, the usual frame: as few numpy calls
        as `_decode_arrays` gives the same answer with, then Python floats (exact copies of
        float32 values) and float32 scalars.

        The scores' minimum and per-column maximum are NaN/Inf checks as well (NaN
        propagates into both, -Inf shows in the minimum, +Inf in a maximum); the box rows
        are summed as Python floats, which cannot overflow from float32 values. The best
        class is c when c's score is its column's maximum and every class before c scores
        less: argmax takes the first of tied maxima.
        """
        scores = columns[4:]
        low, top = scores.min(), scores.max(axis=0).tolist()
        cxcywh = columns[:4].T.tolist()
        high = max(top) if math.isfinite(low) else math.nan
        if not (math.isfinite(high) and math.isfinite(sum(map(sum, cxcywh)))):
            raise self._non_finite(out)
        if self.score_mode == "probabilities" and (high > 1.0 or low < 0.0):
            raise self._out_of_range(scores)
        c = self._wanted_rows - 4
        wanted = columns[self._wanted_rows].tolist()
        earlier = scores[:c].max(axis=0).tolist() if c else [-math.inf] * len(top)
        keep = [
            j for j, (w, t, e) in enumerate(zip(wanted, top, earlier, strict=True)) if w == t > e
        ]
        if not keep:
            return []
        conf = self._confidences([wanted[j] for j in keep])
        boxes = self._few_to_frame([cxcywh[j] for j in keep], frame_shape)
        nms_scores = conf if self.score_mode == "probabilities" else _float32(conf)
        kept = _nms_one_class(boxes, nms_scores, self._nms_iou)
        return [self._detection([float(v) for v in boxes[i]], conf[i], c) for i in kept]

    @staticmethod
    def _out_of_range(candidates: F32) -> StageFault:
        return StageFault(
            f"yolov8-onnx: scores outside [0, 1] ({candidates.min():.3g}.."
            f"{candidates.max():.3g}) from a model whose scores are probabilities"
        )

    def _confidences(self, best: list[float]) -> list[float]:
        """The kept scores as probabilities; logits go through the same float64 numpy sigmoid
        as ever (math.exp need not round as np.exp does)."""
        if self.score_mode != "logits":
            return best
        conf = np.array(best, np.float64)
        return (1.0 / (1.0 + np.exp(-conf))).tolist()

    def _few_to_frame(
        self, cxcywh: list[list[float]], frame_shape: tuple[int, ...]
    ) -> list[_Box32]:
        """`_to_frame` of a few boxes in numpy float32 scalars, op for op: cheaper than its
        numpy calls. The clip returns the bound when equal to it, as np.clip's vector loop
        does (+0.0 for -0.0)."""
        h, w = int(frame_shape[0]), int(frame_shape[1])
        (left, top, _, _), (scale_x, scale_y, _, _), (right, bottom, _, _) = self._unmap_scalars(
            h, w
        )
        boxes = []
        for cx_, cy_, w_, h_ in cxcywh:
            cx, cy = np.float32(cx_), np.float32(cy_)
            half_w, half_h = np.float32(w_) / _TWO, np.float32(h_) / _TWO
            boxes.append(
                (
                    _clip((cx - half_w - left) / scale_x, right),
                    _clip((cy - half_h - top) / scale_y, bottom),
                    _clip((cx + half_w - left) / scale_x, right),
                    _clip((cy + half_h - top) / scale_y, bottom),
                )
            )
        return boxes

    def _to_frame(self, cxcywh: F32, frame_shape: tuple[int, ...]) -> F32:
        """(4, k) cx, cy, w, h in input pixels -> (k, 4) x1, y1, x2, y2 in frame pixels."""
        h, w = int(frame_shape[0]), int(frame_shape[1])
        offset, scale, limit = self._unmap(h, w)
        centre, half = cxcywh[:2], cxcywh[2:] / np.float32(2)
        corners = np.concatenate([centre - half, centre + half])
        corners -= offset
        corners /= scale
        np.clip(corners, 0, limit, out=corners)
        return corners.T

    def _unmap(self, h: int, w: int) -> tuple[F32, F32, F32]:
        """Per frame size: the (4, 1) columns that undo the letterbox or stretch and clip."""
        maps = self._unmaps.get((h, w))
        if maps is None:
            geo = self.geometry(h, w)
            column = lambda *v: np.array(v, np.float32)[:, None]  # noqa: E731
            maps = self._unmaps[(h, w)] = (
                column(geo.left, geo.top, geo.left, geo.top),
                column(geo.scale_x, geo.scale_y, geo.scale_x, geo.scale_y),
                column(w, h, w, h),
            )
        return maps

    def _unmap_scalars(self, h: int, w: int) -> tuple[tuple[np.float32, ...], ...]:
        """`_unmap`'s columns as float32 scalars, for `_few_to_frame`."""
        maps = self._unmap_scalar_cache.get((h, w))
        if maps is None:
            maps = self._unmap_scalar_cache[(h, w)] = tuple(
                tuple(column[:, 0]) for column in self._unmap(h, w)
            )
        return maps

    def _detection(self, box: list[float], score: float, class_id: int) -> Detection:
        label = (self.names or {}).get(class_id, f"class{class_id}")
        x1, y1, x2, y2 = box
        return Detection(x1, y1, x2, y2, score, class_id, label)

    def detect(self, frame: Frame) -> list[Detection]:
        """Uses the frame's prepared tensor when it is this detector's for these pixels."""
        prepared = frame.prepared
        if (
            isinstance(prepared, PreparedInput)
            and prepared.detector is self
            and prepared.pixels is frame.pixels
        ):
            tensor = prepared.buffer.tensor
        else:
            tensor = self.preprocess(frame.pixels)
        return self.infer(tensor, frame.pixels)


@hookimpl
def register_detectors(register: Register[Detector]) -> None:
    register("yolov8-onnx", YoloV8Detector, YoloV8Settings)
