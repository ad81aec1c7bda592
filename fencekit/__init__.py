"""fencekit: camera-based virtual fences for collaborative robots, as plugins."""

import pluggy

__version__ = "0.1.0"

hookimpl = pluggy.HookimplMarker("fencekit")
"""Decorate a plugin module's `register_*` functions with this."""

__all__ = ["__version__", "hookimpl"]
