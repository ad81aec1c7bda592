"""Benchmarks that `fencekit bench` runs; each module has `run(...) -> dict`."""

from __future__ import annotations

import platform
from pathlib import Path
from typing import Any

from fencekit.registry import load_registry


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo, for benchmark reports."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def build_plugin(kind: str, name: str, **options: Any) -> Any:
    """A plugin built by name through the registry, as the pipeline builds it."""
    info = load_registry().get(kind, name)
    if info is None:
        raise LookupError(f"{kind} plugin {name!r} is not installed")
    return info.build(info.settings_model.model_validate(options))
