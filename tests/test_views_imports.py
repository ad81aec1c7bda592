"""The views cost nothing unless asked for: no import of them, cv2 or prometheus-client."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("fencekit.views", "cv2", "prometheus_client", "playwright")


def loaded_after(code: str) -> set[str]:
    script = f"import sys\n{code}\nprint('\\n'.join(sorted(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, cwd=ROOT
    )
    return set(out.stdout.split())


def test_the_core_and_the_cli_load_no_view():
    loaded = loaded_after("import fencekit.pipeline, fencekit.config, fencekit.cli")
    assert not {m for m in loaded if m.startswith(HEAVY)}


def test_a_pipeline_without_video_or_web_builds_no_view():
    code = """
from fencekit.config import parse_config
from fencekit.pipeline import Pipeline
from fencekit.registry import load_registry
walk = [{"size": [10, 10], "path": [[0, 5, 5], [1, 6, 6]]}]
data = {"source": {"plugin": "scenario", "people": walk}, "detector": "simulated"}
config = parse_config(data, load_registry())
Pipeline(config)
"""
    loaded = loaded_after(code)
    assert not {m for m in loaded if m.startswith(("fencekit.views", "prometheus_client"))}
