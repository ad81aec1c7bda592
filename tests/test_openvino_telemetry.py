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


RUN = """
import json, sys, time
WATCHED = {"socket.connect", "socket.getaddrinfo", "socket.gethostbyname", "socket.sendto",
           "socket.sendmsg", "urllib.Request"}
seen = []
def watch(event, args):
    if event in WATCHED:
        seen.append([event, repr(args)[:160]])
sys.addaudithook(watch)
from fencekit.cli import main
sys.argv = ["fencekit", "run", sys.argv[1], "--max-frames", "12"]
try:
    main()
except SystemExit as exc:
    assert exc.code in (0, None), exc.code
finally:
    time.sleep(1.0)  # a send queued to a daemon thread during the run shows up by now
    print(json.dumps({"seen": seen, "plugin_loaded": "fk_ov" in sys.modules}))
"""


PLUGIN = """
import openvino  # at load time, before fencekit builds any detector
from fencekit import hookimpl
from fencekit.registry import PluginSettings

@hookimpl
def register_zoners(register):
    register("ov-loaded-first", object, PluginSettings)
"""


@pytest.mark.parametrize("plugin_imports_openvino", [False, True], ids=["fencekit", "plugin"])
def test_a_run_on_openvino_opens_no_connection(
    tmp_path: Path, plugin_imports_openvino: bool
) -> None:
    """`fencekit run` on OpenVINO with the simulated arm: no name lookup, connect or send, from
    fencekit or a library it loads (Python's audit events, in a fresh interpreter whose home
    has no OpenVINO consent file), also when a third-party plugin imports OpenVINO first."""
    from scene_model import build_scene_model, write_scene
    from test_registry import install_fake_dist

    model = build_scene_model(tmp_path / "scene.onnx")
    frames = write_scene(tmp_path / "frames", [False, True, True, False] * 3)
    config = tmp_path / "run.yaml"
    config.write_text(
        f"source: {{plugin: images, path: {frames}}}\n"
        f"detector: {{plugin: yolov8-onnx, model: {model}, runtime: openvino}}\n"
        "robot: {plugin: sim}\n"
        f"telemetry: {{summary: false, events: {tmp_path / 'events.jsonl'}}}\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("OPENVINO_TELEMETRY_OPTOUT", "CI")}
    env.update(HOME=str(tmp_path), FENCEKIT_LOAD_PLUGINS="")
    if plugin_imports_openvino:
        site = tmp_path / "site"
        install_fake_dist(site, "fk-ov", {"ov": "fk_ov"}, {"fk_ov": PLUGIN})
        env.update(PYTHONPATH=str(site), FENCEKIT_LOAD_PLUGINS="fk-ov")
    out = subprocess.run(
        [sys.executable, "-c", RUN, str(config)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.splitlines()[-1])
    assert result["seen"] == []
    assert result["plugin_loaded"] is plugin_imports_openvino
    assert len((tmp_path / "events.jsonl").read_text().splitlines()) >= 12  # it did run
