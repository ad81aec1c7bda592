"""Shared fixtures: where ../shared is, and a hermetic plugin environment."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from fencekit import LIBRARY_OPT_OUTS

pytest.register_assert_rewrite("hostile_values")  # its assertion helpers explain a failure

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FENCEKIT_SHARED", ROOT.parent / "shared")).resolve()

# Third-party plugins installed on the machine must not change what the tests see.
os.environ.setdefault("FENCEKIT_LOAD_PLUGINS", "")
# Importing fencekit, above and before any test module imports onnxruntime or openvino, has
# switched off their telemetry for this process (tests/core/test_no_telemetry.py).
assert LIBRARY_OPT_OUTS.items() <= os.environ.items()


def modules_loaded_by(code: str) -> set[str]:
    """Every module a fresh interpreter holds after running `code`: the import-cost guards
    (what start-up, a plugin module or the pytest plugin may not pull in) ask this."""
    program = f"{code}\nimport sys\nprint('\\n'.join(sys.modules))"
    out = subprocess.run(
        [sys.executable, "-c", program], capture_output=True, text=True, check=True, timeout=120
    )
    return set(out.stdout.split())


def top_level(modules: set[str]) -> set[str]:
    return {m.split(".")[0] for m in modules}


def shared_path(*parts: str) -> Path:
    """A file in ../shared, or skip the test saying what is missing."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs {path} (the shared test data beside the project; set FENCEKIT_SHARED)")
    return path


@pytest.fixture(scope="session")
def registry():
    from fencekit.registry import load_registry

    return load_registry()


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Build (and cache) a tiny YOLOv8-shaped ONNX model by its keyword arguments."""
    from onnx_fixture import PERSON, build_model

    root = tmp_path_factory.mktemp("onnx")
    cache = {}

    def make(boxes=(PERSON,), **kw):
        key = repr((boxes, sorted(kw.items())))
        if key not in cache:
            cache[key] = build_model(root / f"m{len(cache)}.onnx", boxes, **kw)
        return cache[key]

    return make
