"""fencekit makes no network connection at run time: OpenVINO's usage telemetry, which
`import openvino` starts on its own, is off whenever fencekit imports it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("openvino", reason="needs the openvino extra (CI installs it)")

PROBE = """
import json, threading
from fencekit_plugins.detectors._runtimes import import_openvino
import_openvino()
import openvino_telemetry
telemetry = openvino_telemetry.Telemetry()
print(json.dumps({
    "threads": sorted(t.name for t in threading.enumerate()),
    "may_send": bool(telemetry._send_allowed(force_send=True)),
}))
"""


def probe(home: Path, code: str = PROBE) -> dict[str, object]:
    """`code` in a fresh interpreter whose home has no OpenVINO consent file, so telemetry
    would assume consent, and whose environment does not opt out."""
    env = {k: v for k, v in os.environ.items() if k != "OPENVINO_TELEMETRY_OPTOUT"}
    env.update(HOME=str(home), FENCEKIT_LOAD_PLUGINS="")
    env.pop("CI", None)  # openvino-telemetry also keeps quiet in CI jobs; a user's cell is not one
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    result: dict[str, object] = json.loads(out.stdout.splitlines()[-1])
    return result


def test_fencekit_imports_openvino_with_telemetry_off(tmp_path: Path) -> None:
    result = probe(tmp_path)
    assert result["may_send"] is False
    assert not [t for t in result["threads"] if "telemetry" in str(t)]  # type: ignore[attr-defined]
    assert not (tmp_path / "intel").exists(), "nothing is written to the user's home either"
