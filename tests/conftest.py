"""Shared fixtures: where ../shared is, and a hermetic plugin environment."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FENCEKIT_SHARED", ROOT.parent / "shared")).resolve()

# Third-party plugins installed on the machine must not change what the tests see.
os.environ.setdefault("FENCEKIT_LOAD_PLUGINS", "")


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
