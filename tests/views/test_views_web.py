"""The web view: read-only, loopback or a token, and no browser can hold up the control loop."""

from __future__ import annotations

import http.client
import json
import socket
import threading
import time
import urllib.request

import pytest
from prometheus_client import REGISTRY
from prometheus_client.parser import text_string_to_metric_families
from view_doubles import TOKEN, decisions, recorded, request, scenario, watched

from fencekit.config import ConfigError
from fencekit.pipeline import Pipeline
from fencekit.views.hub import Views
from fencekit.views.metrics import default_cell


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A whole (fast) run with the web view on and a fault injected; the server still up."""
    tmp = tmp_path_factory.mktemp("web")
    inject = [{"stage": "detector", "kind": "raise", "at_frame": 10, "frames": 2}]
    config = scenario(tmp, inject=inject, web={"port": 0})
    pipeline, views = watched(config)
    results = recorded(pipeline)
    pipeline.run()
    deadline = time.monotonic() + 10
    while views.status().get("frame") != results[-1].frame.index and time.monotonic() < deadline:
        time.sleep(0.05)
    yield views, results
    views.close()


def test_status_is_the_newest_frame_as_json(finished):
    views, results = finished
    status, headers, body = request(views.url + "status")
    assert status == 200 and headers["Content-Type"] == "application/json"
    state = json.loads(body)
    last = results[-1]
    assert state["frame"] == last.frame.index and state["mode"] == str(last.decision.mode)
    assert state["published"] == len(results) and state["disabled"] == {}
    assert {"d", "inference_ms", "fps", "frame_age_s", "faults", "reason"} <= set(state)


def test_metrics_parse_with_prometheus_own_parser(finished):
    views, results = finished
    status, headers, body = request(views.url + "metrics")
    assert status == 200 and headers["Content-Type"].startswith("text/plain")
    families = {f.name: f for f in text_string_to_metric_families(body.decode())}
    value = {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for f in families.values()
        for s in f.samples
    }
    assert families["fencekit_stage_latency_seconds"].type == "histogram"
    stages = {s.labels["stage"] for s in families["fencekit_stage_latency_seconds"].samples}
    assert {"detect", "zone", "policy", "control"} <= stages
    cell = (("cell", default_cell()),)
    shared, main = (("camera", ""), *cell), (("camera", "main"), *cell)
    count = value[("fencekit_stage_latency_seconds_count", (*shared, ("stage", "control")))]
    assert count == len(results)
    assert value[("fencekit_stage_latency_seconds_count", (*main, ("stage", "detect")))] > 0
    assert value[("fencekit_frames_total", cell)] == len(results)
    assert value[("fencekit_mode", cell)] == int(results[-1].decision.mode)
    detections = sum(len(r.detections) for r in results)
    assert value[("fencekit_detections_total", main)] == detections
    assert value[("fencekit_faults_total", (*main, ("stage", "detector")))] >= 2
    assert ("fencekit_dropped_frames_total", (*main, ("where", "capture"))) in value
    assert ("fencekit_watchdog_trips_total", cell) in value
    assert families["fencekit_mode"].type == "gauge"


def test_metrics_live_in_a_registry_of_their_own(finished, tmp_path):
    assert not any(m.name.startswith("fencekit") for m in REGISTRY.collect())
    other = Views(scenario(tmp_path, web={"port": 0}).telemetry, *_stages(tmp_path))
    try:
        families = text_string_to_metric_families(request(other.url + "metrics")[2].decode())
        frames = next(f for f in families if f.name == "fencekit_frames")
        assert frames.samples[0].value == 0, "a second pipeline starts from zero"
    finally:
        other.close()


def _stages(tmp_path):
    """A zoner and a source for views without a pipeline."""
    config = scenario(tmp_path)
    return config.stages["zoner"].build(), config.stages["source"].build()


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "PATCH"])
@pytest.mark.parametrize("path", ["/", "/status", "/metrics", "/stream.mjpg", "/events", "/robot"])
def test_read_only_every_method_but_get_is_refused(finished, method, path):
    views, _ = finished
    before = views.status()
    status, headers, _ = request(views.url.rstrip("/") + path, method)
    assert status == 405 and headers["Allow"] == "GET"
    assert views.status() is before, "nothing changed"


def test_a_host_header_that_is_not_loopback_is_refused(finished):
    views, _ = finished
    status, _, _ = request(views.url + "status", headers={"Host": "attacker.example:80"})
    assert status == 403


def test_the_page_has_every_part_and_runs_only_its_own_script(finished):
    views, _ = finished
    status, headers, body = request(views.url)
    page = body.decode()
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    for part in ('id="banner"', 'id="stream"', 'id="chart"', 'id="events"', "EventSource"):
        assert part in page
    assert "script-src 'sha256-" in headers["Content-Security-Policy"]
    assert "http://" not in page and "https://" not in page, "no network at run time"


def test_a_token_is_required_when_configured(tmp_path):
    config = scenario(tmp_path, web={"port": 0, "token": TOKEN})
    views = Views(config.telemetry, *_stages(tmp_path))
    try:
        url = views.url + "status"
        status, headers, _ = request(url)
        assert status == 401 and headers["WWW-Authenticate"].startswith("Bearer")
        assert request(url, headers={"Authorization": "Bearer wrong-token-0123456789"})[0] == 401
        assert request(url, headers={"Authorization": f"Bearer {TOKEN}"})[0] == 200
        assert request(f"{url}?token={TOKEN}")[0] == 200, "a browser puts it in the URL"
        assert request(views.url + "status", "POST")[0] == 401, "refused before anything else"
    finally:
        views.close()


def test_serving_other_machines_needs_the_setting_and_a_token(tmp_path):
    with pytest.raises(ConfigError) as no_setting:
        scenario(tmp_path, web={"host": "0.0.0.0"})
    assert no_setting.value.errors[0].startswith("telemetry.web.host: '0.0.0.0' is not a loopback")
    with pytest.raises(ConfigError) as no_token:
        scenario(tmp_path, web={"host": "0.0.0.0", "allow_remote": True})
    assert no_token.value.errors == [
        "telemetry.web.token: required to serve a non-loopback host ('0.0.0.0')"
    ]
    with pytest.raises(ConfigError) as short:
        scenario(tmp_path, web={"token": "short-secret"})
    assert "short-secret" not in short.value.errors[0], "a token is never echoed"
    shown = scenario(tmp_path, web={"token": TOKEN}).as_dict()["telemetry"]["web"]
    assert shown["token"] == "**********", "nor printed by `fencekit validate --print`"


def test_on_all_interfaces_without_the_token_it_is_401(tmp_path):
    config = scenario(
        tmp_path, web={"host": "0.0.0.0", "allow_remote": True, "token": TOKEN, "port": 0}
    )
    views = Views(config.telemetry, *_stages(tmp_path))
    try:
        port = views.web.port
        assert request(f"http://127.0.0.1:{port}/status")[0] == 401
        assert request(f"http://127.0.0.1:{port}/metrics")[0] == 401
        assert request(f"http://127.0.0.1:{port}/status?token={TOKEN}")[0] == 200
    finally:
        views.close()


class StreamReader(threading.Thread):
    """A browser reading the MJPEG stream (or the events) until the server ends it."""

    def __init__(self, url: str, marker: bytes):
        super().__init__(daemon=True)
        self.url, self.marker, self.parts, self.status = url, marker, 0, None
        self.start()

    def run(self) -> None:
        parts = urllib.parse.urlsplit(self.url)
        conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=20)
        try:
            conn.request("GET", parts.path)
            response = conn.getresponse()
            self.status = response.status
            while chunk := response.read1(65536):
                self.parts += chunk.count(self.marker)
        except OSError:
            pass
        finally:
            conn.close()


def stalled_client(url: str) -> socket.socket:
    """Asks for the stream and never reads a byte."""
    parts = urllib.parse.urlsplit(url)
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((parts.hostname, parts.port))
    sock.sendall(f"GET /stream.mjpg HTTP/1.1\r\nHost: {parts.netloc}\r\n\r\n".encode())
    return sock


def test_twenty_browsers_and_a_stalled_one_do_not_touch_the_control_loop(tmp_path):
    plain = Pipeline(scenario(tmp_path / "plain", duration=3.0, size=(1280, 720)))
    expected = recorded(plain)
    plain.run()

    web = {"port": 0, "fps": 20, "jpeg_quality": 95}
    config = scenario(tmp_path, duration=3.0, size=(1280, 720), web=web)
    pipeline, views = watched(config, realtime=True)
    results = recorded(pipeline)
    stalled = [stalled_client(views.url) for _ in range(2)]
    streams = [StreamReader(views.url + "stream.mjpg", b"--fencekitframe") for _ in range(20)]
    events = [StreamReader(views.url + "events", b"event: status") for _ in range(3)]
    try:
        summary = pipeline.run()
        served = views.status()
    finally:
        views.close()
        for sock in stalled:
            sock.close()
    for reader in streams + events:
        reader.join(10)

    assert decisions(results) == decisions(expected), "the same frames, in order, same decisions"
    assert summary["faults"] == {} and pipeline.watchdog_trips == 0, "no trip, no late frame"
    assert all(r.status == 200 and r.parts >= 2 for r in streams), [r.parts for r in streams]
    assert all(r.status == 200 and r.parts >= 2 for r in events)
    assert served["clients"] == 25 and served["stream_dropped"] > 0, served
    assert served["lost"] == 0 and served["disabled"] == {}


def test_beyond_max_clients_a_browser_is_told_to_come_back(tmp_path):
    config = scenario(tmp_path, web={"port": 0, "max_clients": 2})
    views = Views(config.telemetry, *_stages(tmp_path))
    held = [stalled_client(views.url) for _ in range(2)]
    try:
        deadline = time.monotonic() + 5
        while views.web.clients() < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        status, headers, _ = request(views.url + "stream.mjpg")
        assert status == 503 and headers["Retry-After"] == "5"
        assert request(views.url + "status")[0] == 200, "plain requests are still served"
    finally:
        for sock in held:
            sock.close()
        views.close()


def test_events_replay_the_recent_changes_once_then_the_status(finished):
    views, _ = finished
    parts = urllib.parse.urlsplit(views.url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=5)
    conn.request("GET", "/events")
    response = conn.getresponse()
    assert response.getheader("Content-Type") == "text/event-stream"
    text = b""
    while b"event: status" not in text:
        text += response.read1(65536)
    conn.close()
    changes = [
        json.loads(block.split("data: ", 1)[1])
        for block in text.decode().split("\n\n")
        if block.startswith("event: change")
    ]
    frames = [c["frame"] for c in changes]
    assert frames == sorted(set(frames)), "in order, none twice"
    assert {"normal", "slow", "stop"} <= {c["mode"] for c in changes}
    assert any("detector" in f for c in changes for f in c["faults"]), "the injected fault"


def test_silent_connections_cannot_pile_up_threads(tmp_path):
    from fencekit.views.web import connection_limit

    config = scenario(tmp_path, web={"port": 0, "max_clients": 2})
    views = Views(config.telemetry, *_stages(tmp_path))
    limit = connection_limit(config.telemetry.web)
    silent = [socket.create_connection(("127.0.0.1", views.web.port)) for _ in range(limit)]
    try:
        deadline = time.monotonic() + 5
        while views.web.httpd.connections._value > 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        threads = threading.active_count()
        with pytest.raises((ConnectionError, http.client.RemoteDisconnected)):
            request(views.url + "status")
        assert threading.active_count() <= threads, "the extra connection got no thread"
        for sock in silent[:4]:
            sock.close()
        deadline = time.monotonic() + 5
        while views.web.httpd.connections._value == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert request(views.url + "status")[0] == 200, "served again once they are gone"
    finally:
        for sock in silent:
            sock.close()
        views.close()
