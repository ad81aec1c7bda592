"""Tiny YOLOv8-shaped ONNX models with known outputs, built with the `onnx` helper API.

The output is a constant (1, 4+nc, N) tensor plus `0 * mean(input)`, so the real input path
(preprocess -> session.run) runs while the decoded boxes are known exactly. The score rows
go through Sigmoid (like an Ultralytics export, scores are probabilities) or not (logits).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

LOW_SCORE = 1e-4
COCO_HEAD = {0: "person", 1: "bicycle", 2: "car", 3: "motorcycle"}


@dataclass(frozen=True)
class FakeBox:
    """One anchor: a box in input pixels, its best class and score, and other class scores."""

    cx: float
    cy: float
    w: float
    h: float
    class_id: int = 0
    score: float = 0.9
    others: dict[int, float] = field(default_factory=dict)


PERSON = FakeBox(320, 320, 100, 200, 0, 0.9)
"""A person in the middle of a 640x640 input."""


def coco_names(num_classes: int = 80) -> dict[int, str]:
    return {i: COCO_HEAD.get(i, f"name{i}") for i in range(num_classes)}


def output_array(boxes: Sequence[FakeBox], num_classes: int = 80, anchors: int = 32) -> np.ndarray:
    """The (1, 4+nc, N) probabilities the model is meant to produce."""
    out = np.full((1, 4 + num_classes, anchors), LOW_SCORE, np.float32)
    out[0, :4] = 1.0
    for i, b in enumerate(boxes):
        out[0, :4, i] = (b.cx, b.cy, b.w, b.h)
        out[0, 4 + b.class_id, i] = b.score
        for cls, score in b.others.items():
            out[0, 4 + cls, i] = score
    return out


def _logit(p: np.ndarray) -> np.ndarray:
    return np.log(p / (1.0 - p)).astype(np.float32)


def build_model(
    path: Path,
    boxes: Sequence[FakeBox] = (),
    *,
    num_classes: int = 80,
    anchors: int = 32,
    input_hw: tuple[int, int] | None = (640, 640),
    sigmoid: bool = True,
    identity_tail: bool = False,
    names: dict[int, str] | str | None = "coco",
    imgsz: str | None = None,
    nan_on_black: bool = False,
    transpose_output: bool = False,
    flatten_output: bool = False,
    channels: int = 3,
) -> Path:
    """Write a model whose output encodes `boxes`; `input_hw=None` makes H and W dynamic."""
    probs = output_array(boxes, num_classes, anchors)
    hw: list[int | str] = list(input_hw) if input_hw else ["height", "width"]
    zero_op = (
        helper.make_node("Div", ["zero", "mean3"], ["z"])
        if nan_on_black
        else helper.make_node("Mul", ["mean3", "zero"], ["z"])
    )
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["mean4"], axes=[1, 2, 3], keepdims=1),
        helper.make_node("Reshape", ["mean4", "shape3"], ["mean3"]),
        zero_op,
        helper.make_node("Add", ["boxes_const", "z"], ["boxes"]),
        helper.make_node("Add", ["scores_const", "z"], ["logits"]),
    ]
    scores = "logits"
    if sigmoid:
        nodes.append(helper.make_node("Sigmoid", ["logits"], ["probs"]))
        scores = "probs"
    rows = 4 + num_classes
    out_shape = [1, rows, anchors]
    head = "head" if identity_tail or transpose_output or flatten_output else "output0"
    nodes.append(helper.make_node("Concat", ["boxes", scores], [head], axis=1))
    if identity_tail:
        nodes.append(helper.make_node("Identity", [head], ["output0"]))
    if transpose_output:
        nodes.append(helper.make_node("Transpose", [head], ["output0"], perm=[0, 2, 1]))
        out_shape = [1, anchors, rows]
    if flatten_output:
        nodes.append(helper.make_node("Flatten", [head], ["output0"], axis=1))
        out_shape = [1, rows * anchors]
    inits = [
        numpy_helper.from_array(np.array([1, 1, 1], np.int64), "shape3"),
        numpy_helper.from_array(np.zeros((1, 1, 1), np.float32), "zero"),
        numpy_helper.from_array(probs[:, :4], "boxes_const"),
        numpy_helper.from_array(_logit(probs[:, 4:]), "scores_const"),
    ]
    graph = helper.make_graph(
        nodes,
        "fake_yolov8",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, channels, *hw])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, out_shape)],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = {"stride": "32", "task": "detect"}
    if names == "coco":
        meta["names"] = repr(coco_names(num_classes))
    elif isinstance(names, dict):
        meta["names"] = repr(names)
    elif isinstance(names, str):
        meta["names"] = names
    if imgsz is not None:
        meta["imgsz"] = imgsz
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))
