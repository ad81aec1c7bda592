"""A YOLOv8-shaped ONNX model whose one person is as present as the frame is bright.

Person score = sigmoid(20 * mean(pixels) - 10): a black frame is an empty cell, a white
frame has a person at the fixed box. Images on disk then script a scene that the real
onnxruntime detector path sees, with no ../shared needed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

ANCHORS = 8
CLASSES = 80


def build_scene_model(
    path: Path, cx: float = 320, cy: float = 320, w: float = 100, h: float = 300
) -> Path:
    boxes = np.ones((1, 4, ANCHORS), np.float32)
    boxes[0, :, 0] = (cx, cy, w, h)
    bias = np.full((1, CLASSES, ANCHORS), -20.0, np.float32)
    bias[0, 0, 0] = -10.0
    gain = np.zeros((1, CLASSES, ANCHORS), np.float32)
    gain[0, 0, 0] = 20.0
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["mean4"], axes=[1, 2, 3], keepdims=1),
        helper.make_node("Reshape", ["mean4", "shape3"], ["mean3"]),
        helper.make_node("Mul", ["mean3", "gain"], ["scaled"]),
        helper.make_node("Add", ["scaled", "bias"], ["logits"]),
        helper.make_node("Sigmoid", ["logits"], ["probs"]),
        helper.make_node("Concat", ["boxes", "probs"], ["output0"], axis=1),
    ]
    graph = helper.make_graph(
        nodes,
        "scene",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 640, 640])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 4 + CLASSES, ANCHORS])],
        [
            numpy_helper.from_array(np.array([1, 1, 1], np.int64), "shape3"),
            numpy_helper.from_array(gain, "gain"),
            numpy_helper.from_array(bias, "bias"),
            numpy_helper.from_array(boxes, "boxes"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    helper.set_model_props(
        model, {"names": repr({i: "person" if i == 0 else f"c{i}" for i in range(CLASSES)})}
    )
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def write_scene(folder: Path, people: list[bool], size: tuple[int, int] = (360, 640)) -> Path:
    """One PNG per frame: white where a person is present, black where the cell is empty."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, present in enumerate(people):
        pixels = np.full((*size, 3), 255 if present else 0, np.uint8)
        cv2.imwrite(str(folder / f"{i:05d}.png"), pixels)
    return folder
