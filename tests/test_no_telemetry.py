"""fencekit makes no network connection at run time: the usage telemetry that OpenVINO and
onnxruntime start on their own is off in every process that imports fencekit."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from scene_model import build_scene_model, write_scene
from test_registry import install_fake_dist

from fencekit import LIBRARY_OPT_OUTS

WATCH = """
import atexit, json, sys
WATCHED = {"socket.connect", "socket.getaddrinfo", "socket.gethostbyname", "socket.sendto",
           "socket.sendmsg", "urllib.Request"}
seen = []
def watch(event, args):
    if event in WATCHED:
        seen.append([event, repr(args)[:160]])
        if BLOCK:
            raise PermissionError("blocked by the test")
sys.addaudithook(watch)
atexit.register(lambda: print(json.dumps(seen)))  # registered first, so it runs last
"""
"""Records (and with BLOCK refuses) every name lookup, connect, send and urllib request,
printed after the interpreter's own exit handlers (telemetry flushes at exit)."""

RUN = """
import sys, time
from fencekit.cli import main
sys.argv = ["fencekit", "run", sys.argv[1], "--max-frames", "12"]
try:
    main()
except SystemExit as exc:
    assert exc.code in (0, None), exc.code
time.sleep(1.0)  # a send queued to a daemon thread during the run goes out by now
"""

PLUGIN = """
import openvino  # at load time, before fencekit builds any detector
from fencekit import hookimpl
from fencekit.registry import PluginSettings

@hookimpl
def register_zoners(register):
    register("ov-loaded-first", object, PluginSettings)
"""


def isolated(home: Path, code: str, *args: str, block: bool, **env_extra: str) -> list[object]:
    """`code` in a fresh interpreter under the WATCH hook, with an empty `home` (no consent
    file, so OpenVINO's telemetry assumes consent) and none of the opt-outs or CI markers
    (openvino-telemetry keeps quiet in CI jobs; a user's cell is not one)."""
    home.mkdir()
    quiet = {*LIBRARY_OPT_OUTS, "CI", "TF_BUILD", "JENKINS_URL"}
    env = {k: v for k, v in os.environ.items() if k not in quiet}
    env.update({"HOME": str(home), "FENCEKIT_LOAD_PLUGINS": "", **env_extra})
    source = f"BLOCK = {block}\n{WATCH}\n{code}"
    out = subprocess.run(
        [sys.executable, "-c", source, *args], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    seen: list[object] = json.loads(out.stdout.splitlines()[-1])
    return seen


def test_the_hazard_is_real_and_the_watch_sees_it(tmp_path: Path) -> None:
    """Without fencekit, `import openvino` makes a request within a second (refused here by
    the hook, so nothing leaves): the watch below would see a regression."""
    pytest.importorskip("openvino", reason="needs the openvino extra (CI installs it)")
    seen = isolated(tmp_path / "home", "import openvino, time\ntime.sleep(2.0)", block=True)
    assert any("google-analytics" in str(event) for event in seen), seen


@pytest.mark.parametrize(
    ("runtime", "plugin_imports_openvino"),
    [("openvino", False), ("openvino", True), ("onnxruntime", False)],
    ids=["openvino", "openvino-imported-by-a-plugin-first", "onnxruntime"],
)
def test_a_run_opens_no_connection_and_writes_nothing_home(
    tmp_path: Path, runtime: str, plugin_imports_openvino: bool
) -> None:
    """`fencekit run` with the simulated arm: no name lookup, connect or send from fencekit or
    a library it loads, nothing written under ~ (onnxruntime's telemetry keeps a device id
    and an event queue there, from native threads the audit hook cannot see)."""
    if runtime == "openvino":
        pytest.importorskip("openvino", reason="needs the openvino extra (CI installs it)")
    model = build_scene_model(tmp_path / "scene.onnx")
    frames = write_scene(tmp_path / "frames", [False, True, True, False] * 3)
    config = tmp_path / "run.yaml"
    config.write_text(
        f"source: {{plugin: images, path: {frames}}}\n"
        f"detector: {{plugin: yolov8-onnx, model: {model}, runtime: {runtime}}}\n"
        "robot: {plugin: sim}\n"
        f"telemetry: {{summary: false, events: {tmp_path / 'events.jsonl'}}}\n"
    )
    plugin: dict[str, str] = {}
    if plugin_imports_openvino:
        install_fake_dist(tmp_path / "site", "fk-ov", {"ov": "fk_ov"}, {"fk_ov": PLUGIN})
        plugin = {"PYTHONPATH": str(tmp_path / "site"), "FENCEKIT_LOAD_PLUGINS": "fk-ov"}
    code = RUN + "\nassert ('fk_ov' in sys.modules) is " + str(plugin_imports_openvino)
    home = tmp_path / "home"
    assert isolated(home, code, str(config), block=False, **plugin) == []
    assert sorted(p.name for p in home.rglob("*")) == [], "nothing is written to the home"
    assert len((tmp_path / "events.jsonl").read_text().splitlines()) >= 12  # it did run
