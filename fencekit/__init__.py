"""fencekit: camera-based virtual fences for collaborative robots, as plugins."""

import os

import pluggy

__version__ = "0.1.0"

LIBRARY_OPT_OUTS = {"OPENVINO_TELEMETRY_OPTOUT": "1", "ORT_DISABLE_TELEMETRY": "1"}
"""fencekit opens no network connection at run time but those its config names, and two
libraries it loads report their usage on their own unless told not to: OpenVINO sends a
Google Analytics event when imported, onnxruntime queues Microsoft telemetry from native
threads (each also writes under ~). Set here, before any plugin loads or either is imported."""
os.environ.update(LIBRARY_OPT_OUTS)

hookimpl = pluggy.HookimplMarker("fencekit")
"""Decorate a plugin module's `register_*` functions with this."""

__all__ = ["__version__", "hookimpl"]
