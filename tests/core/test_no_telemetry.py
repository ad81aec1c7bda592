"""fencekit makes no network connection at run time: the usage telemetry that OpenVINO and
onnxruntime start on their own is off in every process that imports fencekit."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from fake_dist import install_fake_dist
from scene_model import build_scene_model, write_scene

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

LINGER_S = 2.0
"""How long a process stays up after its work, for a send queued to a daemon thread to go
out (OpenVINO's went out 0.36 s after its import here)."""

RUN = f"""
import sys, time
from fencekit.cli import main
sys.argv = ["fencekit", "run", sys.argv[1], "--max-frames", "12"]
try:
    main()
except SystemExit as exc:
    assert exc.code in (0, None), exc.code
time.sleep({LINGER_S})
"""

QUIET = (
    *LIBRARY_OPT_OUTS,
    "ORT_RUNNING_UNIT_TESTS",
    *("CI", "TF_BUILD", "JENKINS_URL", "GITHUB_ACTIONS", "GITLAB_CI", "CIRCLECI", "TRAVIS"),
    *("CODEBUILD_BUILD_ID", "BUILDKITE", "TEAMCITY_VERSION", "APPVEYOR", "BITBUCKET_BUILD_NUMBER"),
)
"""Variables that keep either library quiet on their own: the opt-outs, and the CI markers
openvino-telemetry and onnxruntime 1.32 check (strings in its native library), so the
subprocess sees what a user's cell computer has: none of them."""

PLUGIN = """
import openvino  # at load time, before fencekit builds any detector
from fencekit import hookimpl
from fencekit.registry import PluginSettings

@hookimpl
def register_zoners(register):
    register("ov-loaded-first", object, PluginSettings)
"""


def isolated(
    home: Path, code: str, *args: str, block: bool, prefix: tuple[str, ...] = (), **env_extra: str
) -> list[object]:
    """`code` in a fresh interpreter under the WATCH hook, with an empty `home` (no consent
    file, so OpenVINO's telemetry assumes consent) and none of the opt-outs or CI markers
    (openvino-telemetry keeps quiet in CI jobs; a user's cell is not one)."""
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in QUIET}
    cache = {"XDG_CACHE_HOME": str(home / ".cache")}  # where onnxruntime keeps its queue
    env.update({"HOME": str(home), "FENCEKIT_LOAD_PLUGINS": "", **cache, **env_extra})
    source = f"BLOCK = {block}\n{WATCH}\n{code}"
    out = subprocess.run(
        [*prefix, sys.executable, "-c", source, *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    seen: list[object] = json.loads(out.stdout.splitlines()[-1])
    return seen


def test_the_hazard_is_real_and_the_watch_sees_it(tmp_path: Path) -> None:
    """Without fencekit, `import openvino` makes its request well within LINGER_S (refused
    here by the hook, so nothing leaves): the watch below would see a regression."""
    pytest.importorskip("openvino", reason="needs the openvino extra (CI installs it)")
    code = f"import openvino, time\ntime.sleep({LINGER_S})"
    seen = isolated(tmp_path / "home", code, block=True)
    assert any("google-analytics" in str(event) for event in seen), seen


NO_NETWORK = ("unshare", "--map-root-user", "--net")
"""A network namespace with no interface: nothing a native thread sends can leave."""


def test_onnxruntime_alone_keeps_a_telemetry_queue_in_the_home(tmp_path: Path) -> None:
    """The control for the home check below: onnxruntime without fencekit writes its device
    id and event queue there (run with no network at all, since its native send cannot be
    refused the way OpenVINO's is)."""
    if shutil.which("unshare") is None or subprocess.run([*NO_NETWORK, "true"]).returncode:
        pytest.skip("needs unshare with network namespaces, to run onnxruntime with no network")
    model = build_scene_model(tmp_path / "scene.onnx")
    code = (
        "import numpy, onnxruntime, time\n"
        f"session = onnxruntime.InferenceSession({str(model)!r})\n"
        "session.run(None, {'images': numpy.zeros((1, 3, 640, 640), numpy.float32)})\n"
        f"time.sleep({LINGER_S})"
    )
    home = tmp_path / "home"
    isolated(home, code, block=True, prefix=NO_NETWORK)
    assert (home / ".cache" / "Microsoft" / "DeveloperTools" / ".onnxruntime").is_dir()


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
    assert isolated(home, code, str(config), block=True, **plugin) == []
    assert sorted(p.name for p in home.rglob("*")) == [], "nothing is written to the home"
    assert len((tmp_path / "events.jsonl").read_text().splitlines()) >= 12  # it did run
