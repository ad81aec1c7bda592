"""Fleet metrics: every metric names its cell (and camera), the metrics port works without
the web page and never holds up the loop, and the real engines agree: promtool lints a
real scrape, a real Prometheus scrapes two cells and answers each one's mode and latency,
and the Grafana dashboard loads into Grafana's own dashboard model and asks only for what
fencekit exports."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import example, given, settings
from hypothesis import strategies as st
from prometheus_client.parser import text_string_to_metric_families
from view_doubles import TOKEN, scenario

from fencekit.config import ConfigError, MetricsConfig, parse_config
from fencekit.integrations import observers_for
from fencekit.integrations.metrics import MetricsObserver, MetricsServer
from fencekit.observers import RunContext
from fencekit.pipeline import FrameResult, Pipeline
from fencekit.registry import load_registry
from fencekit.types import Command, Decision, Detection, Frame, Mode, RobotState
from fencekit.views.metrics import (
    MAX_CAMERAS,
    MAX_FAULT_LABELS,
    PipelineMetrics,
    default_cell,
)

ROOT = Path(__file__).resolve().parents[2]
DASHBOARD = ROOT / "docs" / "grafana" / "fencekit.json"
FENCEKIT = Path(sys.executable).with_name("fencekit")
BOUND_S = 30.0
"""How long a poll of a real server waits before the test fails (never a timed assertion:
only a bound on waiting for something that must happen)."""


def samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def request(url: str, method: str = "GET", headers: dict[str, str] | None = None):
    req = urllib.request.Request(url, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=10) as reply:
            return reply.status, dict(reply.headers), reply.read()
    except urllib.error.HTTPError as exc:
        return exc.code, dict(exc.headers), exc.read()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --- the config ------------------------------------------------------------------------
def test_the_metrics_port_is_off_unless_asked_and_loopback_9108_when_it_is(tmp_path):
    assert scenario(tmp_path).telemetry.metrics is None
    assert observers_for(scenario(tmp_path)) == []
    config = scenario(tmp_path, metrics={})
    assert config.telemetry.metrics == MetricsConfig()
    assert (config.telemetry.metrics.host, config.telemetry.metrics.port) == ("127.0.0.1", 9108)
    observer = observers_for(config)[0]
    assert isinstance(observer, MetricsObserver)
    assert observer.metrics.cell == default_cell() == socket.gethostname()
    assert observer.cameras == ["main"], "a `source:` config's one camera is `main`"


def test_another_host_needs_allow_remote_and_a_token_each_one_line(tmp_path):
    with pytest.raises(ConfigError) as caught:
        scenario(tmp_path, metrics={"host": "0.0.0.0"})
    assert [e for e in caught.value.errors if e.startswith("telemetry.metrics.host: ")], (
        caught.value.errors
    )
    assert "telemetry.metrics.allow_remote: true" in "\n".join(caught.value.errors)
    with pytest.raises(ConfigError) as caught:
        scenario(tmp_path, metrics={"host": "0.0.0.0", "allow_remote": True})
    assert any(e.startswith("telemetry.metrics.token: required") for e in caught.value.errors)
    remote = {"host": "0.0.0.0", "allow_remote": True, "token": TOKEN}
    config = scenario(tmp_path, metrics=remote)
    shown = json.dumps(config.as_dict())
    assert TOKEN not in shown and "**********" in shown, "the token is masked in --print"


def test_a_cell_name_that_is_no_label_is_one_line_naming_it(tmp_path):
    with pytest.raises(ConfigError) as caught:
        scenario(tmp_path, cell="cell 4; drop")
    assert len(caught.value.errors) == 1 and caught.value.errors[0].startswith("telemetry.cell: ")
    assert scenario(tmp_path, cell="line-2.cell_4").telemetry.cell == "line-2.cell_4"


# --- the observer in a run ---------------------------------------------------------------
def two_cameras(tmp_path: Path, **telemetry: Any):
    """Two scenario cameras: someone walks through the door camera's zones, the bench camera
    sees no one; the bench camera's detector raises on frames 10 and 11."""
    one = scenario(tmp_path, **telemetry).as_dict()
    source = one.pop("source")
    quiet = {**source, "people": []}
    data: dict[str, Any] = {
        "cameras": {"door": {"source": source}, "bench": {"source": quiet}},
        "detector": "simulated",
        "policy": one["policy"],
        "robot": one["robot"],
        "telemetry": {"summary": False, **telemetry},
        "safety": {"watchdog_s": 1.0},
        "faults": {
            "inject": [
                {
                    "stage": "detector",
                    "kind": "raise",
                    "at_frame": 10,
                    "frames": 2,
                    "camera": "bench",
                }
            ]
        },
    }
    return parse_config(data, load_registry())


def test_every_metric_carries_its_cell_and_each_cameras_its_camera(tmp_path):
    config = two_cameras(tmp_path, cell="cell-7", metrics={"port": 0})
    observer = observers_for(config)[0]
    assert isinstance(observer, MetricsObserver)
    results: list[FrameResult] = []
    pipeline = Pipeline(config, observers=[observer], on_frame=results.append)
    pipeline.run()
    value = samples(observer.metrics.text().decode())
    assert observer.dropped == 0 and observer.failed is None
    for name, labels in value:
        assert dict(labels).get("cell") == "cell-7", name
    cell = (("cell", "cell-7"),)
    assert value[("fencekit_frames_total", cell)] == len(results) > 0
    assert value[("fencekit_mode", cell)] == int(results[-1].decision.mode)
    seen = Counter(camera for r in results for camera in r.camera_of)
    for camera in ("door", "bench"):
        labels = (("camera", camera), *cell)
        assert value[("fencekit_detections_total", labels)] == seen[camera]
        assert ("fencekit_frame_age_seconds", labels) in value
        assert ("fencekit_camera_online", labels) in value
        detect = ("fencekit_stage_latency_seconds_count", (*labels, ("stage", "detect")))
        assert value[detect] == sum(f"{camera}.detect" in r.timings_ms for r in results)
    assert seen["door"] > 0 and seen["bench"] == 0
    bench_faults = ("fencekit_faults_total", (("camera", "bench"), *cell, ("stage", "detector")))
    assert (
        value[bench_faults]
        == sum(c.startswith("camera bench: detector") for r in results for c in r.faults)
        >= 2
    )
    assert not [k for k in value if k[0] == "fencekit_faults_total" and ("camera", "door") in k[1]]
    stop = ("fencekit_commands_total", (*cell, ("mode", "stop")))
    assert value[stop] == sum(
        r.command is not None and r.command.mode == Mode.STOP for r in results
    )


def test_the_port_serves_a_run_and_closes_with_it(tmp_path):
    config = scenario(tmp_path, duration=2.0, cell="cell-port", metrics={"port": 0})
    observer = observers_for(config)[0]
    assert isinstance(observer, MetricsObserver)
    scraped: list[bytes] = []

    def scrape(result: FrameResult) -> None:
        if result.frame.index == 5 and observer.url is not None:
            scraped.append(request(observer.url + "metrics")[2])

    pipeline = Pipeline(config, observers=[observer], on_frame=scrape)
    pipeline.run()
    assert scraped and b'fencekit_frames_total{cell="cell-port"}' in scraped[0]
    assert observer.server is not None
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(observer.url + "metrics", timeout=2)


def test_a_port_in_use_switches_the_metrics_off_in_one_line_and_the_run_goes_on(tmp_path, caplog):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        config = scenario(tmp_path, duration=1.0, metrics={"port": port})
        pipeline = Pipeline(config, observers=observers_for(config))
        summary = pipeline.run()
    assert summary["frames"] == 20
    why = pipeline.observers.off["metrics"]
    assert f"telemetry.metrics: cannot listen on 127.0.0.1:{port}: " in why
    assert "\n" not in why


def test_a_stalled_metrics_thread_never_holds_up_the_loop(tmp_path):
    config = scenario(tmp_path, duration=2.0, metrics={"port": 0})
    observer = MetricsObserver(config)
    observer.capacity = 4
    observer._queue.maxsize = 4
    gate = threading.Event()
    record = observer.metrics.record

    def held(facts):
        gate.wait(30)
        record(facts)

    observer.metrics.record = held  # type: ignore[method-assign]
    results: list[FrameResult] = []

    def last(result: FrameResult) -> None:
        results.append(result)
        if len(results) == 40:
            gate.set()  # only after the whole run went by the stalled thread

    summary = Pipeline(config, observers=[observer], on_frame=last).run()
    assert summary["frames"] == len(results) == 40
    assert observer.dropped >= 40 - 4 - 1
    value = samples(observer.metrics.text().decode())
    metrics_dropped = ("camera", ""), ("cell", default_cell()), ("where", "metrics")
    assert value[("fencekit_dropped_frames_total", metrics_dropped)] == observer.dropped
    assert value[("fencekit_frames_total", (("cell", default_cell()),))] == 40 - observer.dropped


@dataclasses.dataclass(frozen=True)
class CountingContext(RunContext):
    """A run context that also gives the loop's own totals (dropped frames, trips)."""

    counts: Callable[[], tuple[int, int]] | None = None


def test_with_the_loops_totals_a_trip_shows_at_the_next_scrape_while_no_frame_comes(tmp_path):
    config = scenario(tmp_path, cell="cell-stalled", metrics={"port": 0})
    observer = MetricsObserver(config)
    totals = [0, 0]
    source, zoner = config.stages["source"].build(), config.stages["zoner"].build()
    context = CountingContext(config, source, zoner, lambda reason: None, lambda: (0, totals[1]))
    observer.start(context)
    try:
        assert observer.url is not None
        trips = ("fencekit_watchdog_trips_total", (("cell", "cell-stalled"),))
        assert samples(request(observer.url + "metrics")[2].decode())[trips] == 0
        totals[1] = 2  # the watchdog tripped twice; the loop is stalled: no frame comes
        assert samples(request(observer.url + "metrics")[2].decode())[trips] == 2
        assert samples(request(observer.url + "metrics")[2].decode())[trips] == 2, "once"
    finally:
        observer.close()
    assert observer.handled == 0


# --- the invariants ----------------------------------------------------------------------
CAMERAS = ["door", "bench"]
CAUSES = [
    "camera door: detector 'simulated' raised RuntimeError: boom",
    "camera bench: source: stale frame 3: 0.500 s old",
    "robot 'log' disconnected",
    "policy 'paper' returned nan",
    "stop held: mqtt: stop command",
]


@st.composite
def frame_results(draw: Any) -> list[FrameResult]:
    results = []
    index = dict.fromkeys(CAMERAS, 0)
    for _ in range(draw(st.integers(0, 12))):
        frames = {}
        for camera in CAMERAS:
            step = draw(st.sampled_from([1, 1, 1, 2, 5, -1, "reset"]))
            index[camera] = 0 if step == "reset" else max(index[camera] + int(step), 0)
            missing = draw(st.booleans()) and draw(st.booleans())
            shown = -1 if missing else index[camera]
            frames[camera] = Frame(np.zeros((0, 0, 3), np.uint8), shown, 0.0)
        people = draw(st.lists(st.sampled_from(CAMERAS), max_size=4))
        causes = draw(st.lists(st.sampled_from(CAUSES), max_size=3))
        if draw(st.booleans()):
            causes.append(f"watchdog: no frame completed for {draw(st.sampled_from([1.2, 1.5]))} s")
        stranger = draw(st.text("abcdefghijklmnopqrstuvwxyz", min_size=1, max_size=3))
        if draw(st.booleans()):
            causes.append(f"{stranger} went wrong")  # a stage no fencekit names
        mode = draw(st.sampled_from(list(Mode)))
        command = (
            Command(mode, None if mode == Mode.STOP else 5.0, "r", 0, 0.0)
            if draw(st.booleans())
            else None
        )
        timings = {"source": 1.0, "door.detect": 2.0, "bench.detect": 3.0, "policy": 0.1}
        results.append(
            FrameResult(
                frames["door"],
                1.0,
                [Detection(0, 0, 1, 1, 0.9) for _ in people],
                [],
                Decision(mode, "r"),
                command,
                RobotState(t=0.0),
                causes,
                timings,
                frames,
                people,
            )
        )
    return results


def _live_observer(config) -> MetricsObserver:
    observer = MetricsObserver(config)
    observer.live = True
    return observer


@settings(max_examples=60, deadline=None)
@given(results=frame_results())
@example(results=[])
def test_the_metrics_account_every_frame_cause_and_gap_within_bounded_labels(results):
    observer = _live_observer(invariant_config())
    trips, last_watchdog = 0, None
    gaps = Counter[str]()
    last_index: dict[str, int] = {}
    for r in results:
        observer.metrics.record(observer.facts(r))
        watchdog = next((c for c in r.faults if c.startswith("watchdog:")), None)
        trips += watchdog is not None and watchdog != last_watchdog
        last_watchdog = watchdog
        for camera, frame in r.cameras.items():
            if frame.index < 0:
                continue
            before = last_index.get(camera)
            if before is not None and frame.index > before + 1:
                gaps[camera] += frame.index - before - 1
            last_index[camera] = frame.index
        observer.metrics.count_trips(observer._trips)
    value = samples(observer.metrics.text().decode())
    cell = (("cell", "inv"),)
    assert value[("fencekit_frames_total", cell)] == len(results)
    faults = {k: v for k, v in value.items() if k[0] == "fencekit_faults_total"}
    assert sum(faults.values()) == sum(len(r.faults) for r in results)
    stages = {dict(k[1])["stage"] for k in faults}
    assert len(stages) <= MAX_FAULT_LABELS + 1
    cameras = {dict(k[1]).get("camera") for k in value if "camera" in dict(k[1])}
    assert cameras <= {*CAMERAS, "", "other"} and len(cameras) <= MAX_CAMERAS + 2
    for camera in CAMERAS:
        labels = (("camera", camera), *cell)
        assert value[("fencekit_detections_total", labels)] == sum(
            r.camera_of.count(camera) for r in results
        )
        dropped = value[("fencekit_dropped_frames_total", (*labels, ("where", "capture")))]
        assert dropped == gaps[camera]
    assert value[("fencekit_watchdog_trips_total", cell)] == trips
    mode = int(results[-1].decision.mode) if results else int(Mode.STOP)
    assert value[("fencekit_mode", cell)] == mode, "stop until the first frame is decided"
    door_faults = ("fencekit_faults_total", (("camera", "door"), *cell, ("stage", "detector")))
    assert value.get(door_faults, 0) == sum(r.faults.count(CAUSES[0]) for r in results)


@functools.cache
def invariant_config():
    """Two cameras, door and bench (nothing is opened: the robot's file is never written)."""
    return two_cameras(Path(tempfile.gettempdir()), cell="inv")


# --- the server's rules --------------------------------------------------------------------
@pytest.fixture
def served():
    metrics = PipelineMetrics("cell-http")
    server = MetricsServer(MetricsConfig(port=0), metrics)
    yield server
    server.close()


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "PATCH"])
def test_the_port_is_read_only(served, method):
    status, headers, _ = request(served.url + "metrics", method)
    assert status == 405 and headers["Allow"] == "GET"


def test_the_port_serves_metrics_and_nothing_else(served):
    status, headers, body = request(served.url + "metrics")
    assert status == 200 and headers["Content-Type"].startswith("text/plain")
    assert b'fencekit_mode{cell="cell-http"} 2.0' in body
    assert request(served.url + "status")[0] == 404


def test_a_host_header_that_is_not_loopback_is_refused(served):
    headers = {"Host": "attacker.example:9108"}
    assert request(served.url + "metrics", headers=headers)[0] == 403


def test_with_a_token_every_scrape_must_carry_it():
    server = MetricsServer(MetricsConfig(port=0, token=TOKEN), PipelineMetrics("cell-t"))
    try:
        assert request(server.url + "metrics")[0] == 401
        wrong = {"Authorization": "Bearer not-the-token-at-all"}
        assert request(server.url + "metrics", headers=wrong)[0] == 401
        right = {"Authorization": f"Bearer {TOKEN}"}
        assert request(server.url + "metrics", headers=right)[0] == 200
    finally:
        server.close()


# --- the dashboard -------------------------------------------------------------------------
def dashboard() -> dict[str, Any]:
    return json.loads(DASHBOARD.read_text())


def exprs() -> list[str]:
    return [t["expr"] for p in dashboard()["panels"] for t in p["targets"]]


def test_the_dashboard_loads_into_grafanas_own_dashboard_model_losing_nothing():
    sdk = pytest.importorskip(
        "grafana_foundation_sdk", reason="Grafana's dashboard model: pip install '.[metrics]'"
    )
    from grafana_foundation_sdk.cog import plugins, runtime
    from grafana_foundation_sdk.models import dashboard as model
    from grafana_foundation_sdk.models import prometheus

    plugins.register_default_plugins()
    data = dashboard()
    loaded = model.Dashboard.from_json(data)
    again = json.loads(json.dumps(loaded.to_json(), default=lambda o: o.to_json()))
    assert not list(_lost(data, again)), "keys Grafana's dashboard model does not have"
    panel_types = set(runtime.Runtime().panelcfg_variants)
    assert sdk and panel_types, "the SDK's panel plugins registered"
    ids = [p["id"] for p in data["panels"]]
    assert len(ids) == len(set(ids)) and data["uid"] and isinstance(data["schemaVersion"], int)
    for panel, typed in zip(data["panels"], loaded.panels, strict=True):
        assert panel["type"] in panel_types, panel["title"]
        grid = panel["gridPos"]
        assert all(isinstance(grid[k], int) for k in "hwxy") and grid["x"] + grid["w"] <= 24
        assert panel["datasource"] == {"type": "prometheus", "uid": "${datasource}"}
        refs = [t["refId"] for t in panel["targets"]]
        assert refs and len(refs) == len(set(refs)), panel["title"]
        assert all(isinstance(t, prometheus.Dataquery) for t in typed.targets), panel["title"]
    variables = {v["name"]: v for v in data["templating"]["list"]}
    assert variables["datasource"]["query"] == "prometheus"
    assert "fencekit_mode" in variables["cell"]["query"]["query"]


def test_the_dashboard_shows_modes_faults_latency_quantiles_frame_age_and_drops():
    queries = "\n".join(exprs())
    for needed in (
        "fencekit_mode",
        "fencekit_faults_total",
        "histogram_quantile(0.5, sum by (cell, le) (rate(fencekit_frame_latency_seconds_bucket",
        "histogram_quantile(0.99",
        "fencekit_frame_age_seconds",
        "fencekit_dropped_frames_total",
    ):
        assert needed in queries, needed
    assert all('cell=~"$cell"' in e for e in exprs()), "every panel follows the cell picker"


def _lost(a: Any, b: Any, path: str = "") -> Any:
    if isinstance(a, dict):
        for key, value in a.items():
            if not isinstance(b, dict) or key not in b:
                yield f"{path}.{key}"
            else:
                yield from _lost(value, b[key], f"{path}.{key}")
    elif isinstance(a, list):
        if not isinstance(b, list) or len(a) != len(b):
            yield path
        else:
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                yield from _lost(x, y, f"{path}[{i}]")


# --- the real engines: promtool, Prometheus, two fencekit runs -----------------------------
def cell_config(tmp_path: Path, cell: str, port: int, person: bool) -> Path:
    """A long scenario, paced in real time: someone stands in the critical zone of one cell;
    the other is empty but its detector fails on two early frames."""
    people = [{"size": [120, 300], "path": [[0, 160, 120], [600, 160, 120]]}] if person else []
    data = {
        "source": {
            "plugin": "scenario",
            "width": 320,
            "height": 180,
            "fps": 10,
            "duration": 600,
            "people": people,
        },
        "detector": "simulated",
        "policy": {"plugin": "paper", "t_buffer_s": 0.5, "stop_release_s": 0.25},
        "robot": {"plugin": "log", "output": str(tmp_path / f"{cell}-robot.jsonl")},
        "safety": {"watchdog_s": 2.0},  # a shared CPU must not trip it (3 frames: 0.3 s)
        "telemetry": {"summary": False, "cell": cell, "metrics": {"port": port}},
        "faults": {
            "inject": []
            if person
            else [{"stage": "detector", "kind": "raise", "at_frame": 3, "frames": 2}]
        },
    }
    path = tmp_path / f"{cell}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def poll(what: str, fn: Any) -> Any:
    """fn() until it returns something truthy, within BOUND_S."""
    deadline = time.monotonic() + BOUND_S
    while True:
        try:
            got = fn()
        except (OSError, ValueError):
            got = None
        if got:
            return got
        assert time.monotonic() < deadline, f"{what}: nothing within {BOUND_S:g} s"
        time.sleep(0.2)


@pytest.fixture(scope="module")
def two_cells(tmp_path_factory):
    """Two `fencekit run` processes, cells `cell-a` (someone in the critical zone: stop) and
    `cell-b` (no one: normal), each serving its metrics port."""
    tmp = tmp_path_factory.mktemp("fleet")
    cells = {"cell-a": free_port(), "cell-b": free_port()}
    runs = []
    for cell, port in cells.items():
        config = cell_config(tmp, cell, port, person=cell == "cell-a")
        log = (tmp / f"{cell}.log").open("w")
        runs.append(
            subprocess.Popen(
                [str(FENCEKIT), "run", str(config), "--realtime"],
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=tmp,
            )
        )
    try:
        for port in cells.values():
            url = f"http://127.0.0.1:{port}/metrics"
            poll(
                f"fencekit's metrics on {port}", lambda url=url: b"frames_total" in request(url)[2]
            )
        faulty = f"http://127.0.0.1:{cells['cell-b']}/metrics"  # its drill's faults, counted
        poll("cell-b's injected faults", lambda: b"\nfencekit_faults_total{" in request(faulty)[2])
        yield cells
    finally:
        for run in runs:
            run.send_signal(signal.SIGINT)
        for run in runs:
            try:
                run.wait(10)
            except subprocess.TimeoutExpired:
                run.kill()
                run.wait()


def scrape(port: int) -> str:
    return request(f"http://127.0.0.1:{port}/metrics")[2].decode()


def test_promtool_finds_nothing_to_lint_in_a_real_scrape(two_cells):
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool not installed (Debian's prometheus, .ci/apt-packages-metrics.txt)")
    for port in two_cells.values():
        text = scrape(port)
        checked = subprocess.run(
            [promtool, "check", "metrics"], input=text, capture_output=True, text=True, timeout=30
        )
        assert checked.returncode == 0 and checked.stdout + checked.stderr == "", checked


def test_every_metric_the_dashboard_asks_for_is_in_a_real_scrape(two_cells):
    names = {
        s.name
        for f in text_string_to_metric_families(scrape(two_cells["cell-b"]))
        for s in f.samples
    }
    asked = {name for e in exprs() for name in re.findall(r"\bfencekit_[a-z_]+", e)}
    assert asked and asked <= names, asked - names
    for e in exprs():
        assert re.search(r"\bfencekit_[a-z_]+", e), e


@pytest.fixture(scope="module")
def prometheus(two_cells, tmp_path_factory):
    """A real Prometheus on loopback scraping both cells every second."""
    binary = shutil.which("prometheus")
    if binary is None:
        pytest.skip("prometheus not installed (Debian's prometheus, .ci/apt-packages-metrics.txt)")
    tmp = tmp_path_factory.mktemp("prometheus")
    config = {
        "global": {"scrape_interval": "1s", "scrape_timeout": "1s", "evaluation_interval": "1s"},
        "scrape_configs": [
            {
                "job_name": "fencekit",
                "static_configs": [{"targets": [f"127.0.0.1:{p}" for p in two_cells.values()]}],
            }
        ],
    }
    (tmp / "prometheus.yml").write_text(yaml.safe_dump(config))
    port = free_port()
    log = (tmp / "prometheus.log").open("w")
    server = subprocess.Popen(
        [
            binary,
            f"--config.file={tmp / 'prometheus.yml'}",
            f"--storage.tsdb.path={tmp / 'data'}",
            f"--web.listen-address=127.0.0.1:{port}",
            "--log.level=warn",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=tmp,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        poll("prometheus ready", lambda: request(base + "/-/ready")[0] == 200)
        yield base
    finally:
        server.terminate()
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


def query(base: str, promql: str) -> list[dict[str, Any]]:
    url = f"{base}/api/v1/query?{urllib.parse.urlencode({'query': promql})}"
    status, _, body = request(url)
    answer = json.loads(body)
    assert status == 200 and answer["status"] == "success", (promql, answer)
    return list(answer["data"]["result"])


def by_cell(result: list[dict[str, Any]]) -> dict[str, float]:
    return {r["metric"]["cell"]: float(r["value"][1]) for r in result}


def test_prometheus_scrapes_two_cells_and_answers_each_ones_mode_and_latency(prometheus):
    modes = poll(
        "each cell's mode at Prometheus",
        lambda: (
            (m := by_cell(query(prometheus, "max by (cell) (fencekit_mode)")))
            == {"cell-a": 2.0, "cell-b": 0.0}
            and m
        ),
    )
    assert modes == {"cell-a": float(Mode.STOP), "cell-b": float(Mode.NORMAL)}
    rate = "rate(fencekit_frame_latency_seconds_bucket[5s])"
    p50 = f"histogram_quantile(0.5, sum by (cell, le) ({rate}))"
    latency = poll(
        "each cell's latency at Prometheus",
        lambda: (
            (m := by_cell(query(prometheus, p50))).keys() == {"cell-a", "cell-b"}
            and all(math.isfinite(v) for v in m.values())
            and m
        ),
    )
    assert all(0 < v < 2.5 for v in latency.values()), latency
    detector = 'sum by (cell) (fencekit_faults_total{stage="detector"})'
    faults = by_cell(query(prometheus, detector))
    assert faults.get("cell-b", 0) >= 2 and "cell-a" not in faults, faults


def test_every_dashboard_query_runs_on_prometheus_and_finds_data(prometheus):
    poll(
        "two scrapes of each cell",
        lambda: len(query(prometheus, "fencekit_mode[3s]")[0]["values"]) >= 3,
    )
    for expr in exprs():
        promql = expr.replace("$cell", "cell-a|cell-b").replace("$__rate_interval", "4s")
        result = poll(expr, lambda promql=promql: query(prometheus, promql))
        cells = {r["metric"].get("cell") for r in result}
        assert cells <= {"cell-a", "cell-b", None}, (expr, cells)


def test_docs_list_exactly_the_metrics_fencekit_exports():
    """docs/FLEET.md's table is the reference: a metric added or renamed without it fails."""
    text = (ROOT / "docs" / "FLEET.md").read_text()
    section = text.split("## Fleet metrics", 1)[1].split("\n## ", 1)[0]
    documented = set(re.findall(r"^\| `(fencekit_[a-z_]+)` \|", section, re.M))
    exported = set()
    for family in PipelineMetrics("docs").registry.collect():
        exported.add(f"{family.name}_total" if family.type == "counter" else family.name)
    assert documented == exported, (documented - exported, exported - documented)
