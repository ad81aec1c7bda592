"""The views cost nothing unless asked for: no import of them, cv2 or prometheus-client."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("fencekit.views", "cv2", "prometheus_client", "playwright")
PROGRAM = """
import sys
import fencekit.pipeline, fencekit.config, fencekit.cli
print(" ".join(sys.modules))
from fencekit.config import parse_config
from fencekit.pipeline import Pipeline
from fencekit.registry import load_registry
walk = [{"size": [10, 10], "path": [[0, 5, 5], [1, 6, 6]]}]
data = {"source": {"plugin": "scenario", "people": walk}, "detector": "simulated"}
Pipeline(parse_config(data, load_registry()))
print(" ".join(sys.modules))
"""


def test_the_core_the_cli_and_a_pipeline_without_video_or_web_load_no_view():
    out = subprocess.run(
        [sys.executable, "-c", PROGRAM], capture_output=True, text=True, check=True, cwd=ROOT
    )
    imported, built = (line.split() for line in out.stdout.splitlines())
    assert not [m for m in imported if m.startswith(HEAVY)]
    assert not [m for m in built if m.startswith(("fencekit.views", "prometheus_client"))]
