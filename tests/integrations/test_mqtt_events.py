"""Events on MQTT against a real mosquitto on loopback: what a plant's dashboard sees of a cell,
and that nothing on the broker can move or release the arm.

Each test starts Debian's mosquitto (/usr/sbin/mosquitto, the `mosquitto` package) on a free
loopback port with a config of its own; without it the tests skip and say so.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, rule, run_state_machine_as_test

from fencekit.config import parse_config
from fencekit.errors import ConfigError
from fencekit.integrations import observers_for
from fencekit.integrations.mqtt import MqttConfig, MqttEvents
from fencekit.observers import RunContext
from fencekit.pipeline import Pipeline
from fencekit.results import FrameResult
from fencekit.types import Decision, Detection, Frame, Mode, RobotState, ZoneHit

paho = pytest.importorskip("paho.mqtt.client", reason="the mqtt extra (paho-mqtt) is not installed")

MOSQUITTO = Path("/usr/sbin/mosquitto")
WAIT_S = 30.0
"""How long a test waits for something that must happen (never a speed assertion)."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Broker:
    """A real mosquitto on 127.0.0.1:`port`, as root if the test runs as root (`user root`:
    otherwise it drops to the mosquitto user, which cannot read the test's tmp files)."""

    def __init__(self, folder: Path, port: int, secured: list[str] | None = None):
        self.port = port
        self.conf = folder / "mosquitto.conf"
        self.log = folder / "mosquitto.log"
        lines = [f"listener {port} 127.0.0.1", "persistence false"]
        lines += secured if secured is not None else ["allow_anonymous true"]
        if os.geteuid() == 0:
            lines.insert(0, "user root")
        self.conf.write_text("\n".join(lines) + "\n")
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        with self.log.open("ab") as out:
            self.proc = subprocess.Popen(
                [str(MOSQUITTO), "-c", str(self.conf)], stdout=out, stderr=subprocess.STDOUT
            )
        deadline = time.monotonic() + WAIT_S
        while True:
            assert self.proc.poll() is None, self.log.read_text()
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                return
            except OSError:
                assert time.monotonic() < deadline, "mosquitto did not listen"
                time.sleep(0.05)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)


@pytest.fixture
def broker(tmp_path):
    if not MOSQUITTO.exists():
        pytest.skip(
            "needs Debian's mosquitto (apt-get install mosquitto; .ci/apt-packages-plant.txt)"
        )
    b = Broker(tmp_path, free_port())
    b.start()
    yield b
    b.stop()


@dataclass
class Message:
    topic: str
    payload: str
    retain: bool

    def json(self) -> Any:
        return json.loads(self.payload)


@dataclass
class Listener:
    """A plain paho client subscribed to `<prefix>/#` that keeps what it receives."""

    port: int
    prefix: str
    messages: list[Message] = field(default_factory=list)
    changed: threading.Condition = field(default_factory=threading.Condition)

    tls: dict[str, str] | None = None
    """With TLS and a user: {"ca_certs": ..., "username": ..., "password": ...}."""

    def __post_init__(self) -> None:
        self.client = paho.Client(paho.CallbackAPIVersion.VERSION2)
        if self.tls is not None:
            self.client.tls_set(ca_certs=self.tls["ca_certs"])
            self.client.username_pw_set(self.tls["username"], self.tls["password"])
        self.client.on_message = self._on_message
        subscribed = threading.Event()
        self.client.on_subscribe = lambda *args: subscribed.set()
        self.client.connect("127.0.0.1", self.port, keepalive=30)
        self.client.subscribe(f"{self.prefix}/#", qos=1)
        self.client.loop_start()
        assert subscribed.wait(WAIT_S)

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        with self.changed:
            self.messages.append(Message(msg.topic, msg.payload.decode(), bool(msg.retain)))
            self.changed.notify_all()

    def wait_for(self, predicate: Any, what: str) -> Message:
        deadline = time.monotonic() + WAIT_S
        with self.changed:
            while True:
                found = next((m for m in self.messages if predicate(m)), None)
                if found is not None:
                    return found
                left = deadline - time.monotonic()
                assert left > 0, f"no {what} within {WAIT_S} s; got {self.topics()}"
                self.changed.wait(left)

    def on(self, name: str) -> list[Message]:
        with self.changed:
            return [m for m in self.messages if m.topic == f"{self.prefix}/{name}"]

    def topics(self) -> list[str]:
        with self.changed:
            return [f"{m.topic} {m.payload[:80]}" for m in self.messages[-20:]]

    def publish(self, topic: str, payload: str) -> None:
        self.client.publish(topic, payload, qos=1).wait_for_publish(WAIT_S)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def cell_config(tmp_path: Path, mqtt: dict[str, Any], people: bool, duration: float) -> dict:
    """A scenario (a person in the critical zone from 0.5 s to 1.5 s, or nobody), the
    simulated detector and the log robot writing its commands to robot.jsonl."""
    walk = [{"size": [80, 200], "path": [[0.5, 320, 200], [1.5, 320, 200]]}]
    return {
        "source": {
            "plugin": "scenario",
            "duration": duration,
            "fps": 30,
            "width": 640,
            "height": 360,
            "people": walk if people else [],
        },
        "detector": {"plugin": "simulated"},
        "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
        "telemetry": {"summary": False, "mqtt": mqtt},
    }


def robot_log(tmp_path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (tmp_path / "robot.jsonl").read_text().splitlines()]


def test_mode_changes_faults_and_zones_arrive_and_a_clean_exit_leaves_stop_and_stopped(
    tmp_path, registry, broker
):
    prefix = "plant/cell1"
    listener = Listener(broker.port, prefix)
    config = parse_config(
        cell_config(tmp_path, {"port": broker.port, "topic_prefix": prefix}, True, 3.0), registry
    )
    (mqtt,) = observers_for(config)
    assert isinstance(mqtt, MqttEvents)
    pipeline = Pipeline(config, observers=[mqtt])
    run = threading.Thread(target=pipeline.run)
    run.start()
    run.join(WAIT_S * 2)
    assert not run.is_alive()
    listener.wait_for(
        lambda m: m.topic.endswith("/available") and m.payload == "stopped", "stopped"
    )

    changes = [m.json() for m in listener.on("events") if m.json()["type"] == "mode"]
    assert [(c["before"], c["after"]) for c in changes][:2] == [
        (None, "normal"),
        ("normal", "stop"),
    ]
    assert all({"reason", "frame", "t_capture", "time"} <= c.keys() for c in changes)
    assert changes[1]["t_capture"] == pytest.approx(0.5, abs=0.05)
    critical = [m.payload for m in listener.on("zones/critical")]
    assert critical[:3] == ["0", "1", "0"], critical
    assert [m.payload for m in listener.on("available")] == ["online", "stopped"]
    final = listener.on("mode")[-1].json()
    assert final["mode"] == "stop" and final["reason"] == "run ended"
    listener.close()

    late = Listener(broker.port, prefix)  # connects after the run: the retained state
    late.wait_for(lambda m: m.topic.endswith("/available") and m.payload == "stopped", "stopped")
    mode = late.wait_for(lambda m: m.topic.endswith("/mode"), "retained mode")
    assert mode.retain and mode.json()["mode"] == "stop"
    assert late.wait_for(lambda m: m.topic.endswith("/zones/critical"), "zone").payload == "0"
    late.close()


def start_cell_process(tmp_path: Path, broker: Broker, prefix: str, keepalive: int):
    """`fencekit run --realtime` of a long empty scene, publishing under `prefix`."""
    config = tmp_path / "cell.yaml"
    mqtt = {"port": broker.port, "topic_prefix": prefix, "keepalive_s": keepalive}
    config.write_text(yaml.safe_dump(cell_config(tmp_path, mqtt, False, 600.0)))
    return subprocess.Popen(
        [sys.executable, "-m", "fencekit", "-q", "run", "--realtime", str(config)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def test_a_sigkilled_fencekit_reads_offline_within_the_keepalive_bound_and_mode_is_retained(
    tmp_path, broker
):
    prefix, keepalive = "plant/cell2", 2
    proc = start_cell_process(tmp_path, broker, prefix, keepalive)
    try:
        watcher = Listener(broker.port, prefix)
        watcher.wait_for(lambda m: m.topic.endswith("/mode"), "a mode from the running cell")
        late = Listener(broker.port, prefix)  # connects while the cell runs
        mode = late.wait_for(lambda m: m.topic.endswith("/mode") and m.retain, "retained mode")
        assert mode.json()["mode"] == "normal" and mode.json()["d"] == 5.0
        available = late.wait_for(lambda m: m.topic.endswith("/available"), "available")
        assert available.payload == "online" and available.retain
        late.close()
        proc.send_signal(signal.SIGKILL)
        proc.wait(WAIT_S)
        killed = time.monotonic()
        offline = watcher.wait_for(lambda m: m.payload == "offline", "the last will")
        assert time.monotonic() - killed <= 1.5 * keepalive + 1.0  # the broker's bound, +1 s
        assert offline.topic == f"{prefix}/available"
        watcher.close()
        after = Listener(broker.port, prefix)
        available = after.wait_for(lambda m: m.topic.endswith("/available"), "available")
        assert available.payload == "offline" and available.retain
        after.close()
    finally:
        proc.kill()
        proc.communicate()


def test_a_sigterm_ends_fencekit_with_stopped_and_a_retained_stop(tmp_path, broker):
    prefix = "plant/cell6"
    proc = start_cell_process(tmp_path, broker, prefix, 2)
    try:
        watcher = Listener(broker.port, prefix)
        watcher.wait_for(lambda m: m.topic.endswith("/mode"), "a mode from the running cell")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(WAIT_S) == 0, proc.communicate()[1]
        watcher.wait_for(lambda m: m.payload == "stopped", "stopped")
        watcher.close()
        after = Listener(broker.port, prefix)
        available = after.wait_for(lambda m: m.topic.endswith("/available"), "available")
        assert available.payload == "stopped" and available.retain
        mode = after.wait_for(lambda m: m.topic.endswith("/mode"), "the retained mode")
        assert mode.json()["mode"] == "stop" and mode.json()["reason"] == "run ended"
        after.close()
        commands = [r["command"] for r in robot_log(tmp_path) if "command" in r]
        assert commands[-1]["mode"] == "stop"
    finally:
        proc.kill()
        proc.communicate()


def test_an_inbound_release_is_refused_and_logged_and_a_stop_holds_the_arm_in_stop(
    tmp_path, registry, broker, caplog
):
    prefix = "plant/cell3"
    listener = Listener(broker.port, prefix)
    mqtt = {"port": broker.port, "topic_prefix": prefix, "commands": True}
    config = parse_config(cell_config(tmp_path, mqtt, False, 600.0), registry)
    (observer,) = observers_for(config)
    assert isinstance(observer, MqttEvents)
    pipeline = Pipeline(config, realtime=True, observers=[observer])
    run = threading.Thread(target=pipeline.run)
    caplog.set_level(logging.WARNING, logger="fencekit.mqtt")
    run.start()
    try:
        listener.wait_for(lambda m: m.payload == "online", "online")
        listener.wait_for(lambda m: m.topic.endswith("/mode"), "a mode")
        for release in ("release", "normal", '{"command": "release"}', "RESUME"):
            listener.publish(f"{prefix}/set", release)
        refusals = [
            listener.wait_for(
                lambda m, n=n: (
                    m.topic.endswith("/events")
                    and m.json()["type"] == "command"
                    and m.json()["accepted"] is False
                    and len([x for x in listener.on("events") if x.json()["type"] == "command"])
                    >= n
                ),
                "refusals",
            )
            for n in range(1, 5)
        ]
        assert refusals and not pipeline.gate.holds
        refused = [r for r in caplog.records if "refused command" in r.getMessage()]
        assert len(refused) == 4, [r.getMessage() for r in caplog.records]
        assert all(r.levelno == logging.WARNING for r in refused)

        listener.publish(f"{prefix}/set", "stop")
        listener.wait_for(
            lambda m: m.topic.endswith("/mode") and m.json()["mode"] == "stop", "STOP"
        )
        listener.wait_for(
            lambda m: m.topic.endswith("/events") and m.json().get("accepted") is True, "accepted"
        )
        listener.publish(f"{prefix}/set", "release")  # and a release after the stop: refused too
        listener.wait_for(
            lambda m: (
                m.topic.endswith("/events")
                and m.json().get("accepted") is False
                and len([x for x in listener.on("events") if x.json().get("accepted") is False])
                == 5
            ),
            "the fifth refusal",
        )
        deadline = time.monotonic() + WAIT_S
        seen = pipeline.stats.frames
        while pipeline.stats.frames < seen + 10:  # frames go on being decided, all STOP
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        pipeline.request_stop("test over")
        run.join(WAIT_S)
        listener.close()
    assert pipeline.gate.holds == (f"mqtt: stop command from {prefix}/set",)
    records = robot_log(tmp_path)
    halt = next(i for i, r in enumerate(records) if "stop held" in r.get("halt", ""))
    assert all(r["command"]["mode"] == "stop" for r in records[halt:] if "command" in r)
    assert any(r["command"]["mode"] == "normal" for r in records[:halt] if "command" in r)


def test_frames_are_decided_while_the_broker_is_away_and_the_cell_reconnects(tmp_path, registry):
    if not MOSQUITTO.exists():
        pytest.skip(
            "needs Debian's mosquitto (apt-get install mosquitto; .ci/apt-packages-plant.txt)"
        )
    prefix = "plant/cell4"
    broker = Broker(tmp_path, free_port())  # not started yet: nothing listens on the port
    mqtt = {"port": broker.port, "topic_prefix": prefix, "reconnect_max_s": 1}
    config = parse_config(cell_config(tmp_path, mqtt, False, 600.0), registry)
    (observer,) = observers_for(config)
    pipeline = Pipeline(config, realtime=True, observers=[observer])
    run = threading.Thread(target=pipeline.run)
    run.start()
    try:
        deadline = time.monotonic() + WAIT_S
        while pipeline.stats.frames < 30:  # a second of frames with no broker at all
            assert run.is_alive() and time.monotonic() < deadline
            time.sleep(0.05)
        assert isinstance(observer, MqttEvents) and not observer.connected.is_set()
        broker.start()
        listener = Listener(broker.port, prefix)
        mode = listener.wait_for(lambda m: m.topic.endswith("/mode"), "the mode after reconnecting")
        assert mode.json()["mode"] == "normal"
        assert (
            listener.wait_for(lambda m: m.topic.endswith("/available"), "online").payload
            == "online"
        )
        listener.close()
    finally:
        pipeline.request_stop("test over")
        run.join(WAIT_S)
        broker.stop()
    assert observer.failed is None


class Holds:
    """What an observer did to the run: the reasons it held STOP for."""

    def __init__(self) -> None:
        self.reasons: list[str] = []

    def context(self, config: Any) -> RunContext:
        return RunContext(config, None, None, self.reasons.append)  # type: ignore[arg-type]


COMMAND = st.one_of(
    st.text(max_size=40),
    st.sampled_from(["release", "normal", "slow", "resume", "start", "reset", "STOP ", "stopp"]),
    st.builds(lambda c: json.dumps({"command": c}), st.text(max_size=12)),
)


@settings(max_examples=150, deadline=None)
@given(payload=COMMAND)
@example(payload="stop")
@example(payload=" Stop\n")
@example(payload='{"command": "stop"}')
@example(payload='{"command": "release"}')
@example(payload="release")
@example(payload="")
def test_only_a_stop_command_does_anything_and_all_it_can_do_is_hold_stop(registry, payload):
    config = parse_config(cell_config(Path("/nonexistent"), {}, False, 1.0), registry)
    holds = Holds()
    observer = MqttEvents(MqttConfig(commands=True))
    observer.run = holds.context(config)
    message = paho.MQTTMessage(topic=b"fencekit/set")
    message.payload = payload.encode()
    observer._on_message(None, None, message)
    try:
        body = json.loads(payload)
    except ValueError:
        body = None
    said = body["command"] if isinstance(body, dict) and "command" in body else payload
    if isinstance(said, str) and said.strip().lower() == "stop":
        assert holds.reasons == ["mqtt: stop command from fencekit/set"]
        assert observer.commands_refused == 0
    else:
        assert holds.reasons == [] and observer.commands_refused == 1


@pytest.mark.parametrize(
    ("mqtt", "line"),
    [
        ({"topic_prefix": "plant/+/cell"}, "telemetry.mqtt.topic_prefix: "),
        ({"topic_prefix": "plant//cell"}, "telemetry.mqtt.topic_prefix: "),
        ({"command_topic": "plant/#"}, "telemetry.mqtt.command_topic: "),
        ({"password": "secret-only"}, "telemetry.mqtt: a password needs a username"),
        ({"port": 0}, "telemetry.mqtt.port: must be >= 1, got 0"),
        ({"tls": {"ca_certs": "/nonexistent/ca.pem"}}, "telemetry.mqtt.tls.ca_certs: no such file"),
        ({"tls": {"certfile": __file__}}, "telemetry.mqtt.tls: certfile and keyfile go together"),
        ({"qos": 2}, "telemetry.mqtt.qos: unknown key"),
    ],
)
def test_a_bad_mqtt_setting_is_one_line_naming_its_yaml_path(registry, mqtt, line):
    with pytest.raises(ConfigError) as caught:
        parse_config(cell_config(Path("/nonexistent"), mqtt, False, 1.0), registry)
    (error,) = caught.value.errors
    assert error.startswith(line) and "\n" not in error, error


def test_the_password_is_masked_when_the_config_is_printed(registry, tmp_path):
    mqtt = {"username": "cell1", "password": "hunter2-but-longer"}
    config = parse_config(cell_config(tmp_path, mqtt, False, 1.0), registry)
    printed = yaml.safe_dump(config.as_dict())
    assert "hunter2" not in printed and "'**********'" in printed
    assert config.telemetry.mqtt is not None
    assert config.telemetry.mqtt.password is not None
    assert config.telemetry.mqtt.password.get_secret_value() == "hunter2-but-longer"


def tls_files(folder: Path) -> tuple[Path, Path, Path]:
    """A CA and a server certificate it signed for 127.0.0.1 (PEM), and the server's key."""
    pytest.importorskip("cryptography", reason="cryptography makes the test's certificates")
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    def name(common: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common)])

    now = dt.datetime.now(dt.UTC)
    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder()
        .subject_name(name("fencekit test CA"))
        .issuer_name(name("fencekit test CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    server = (
        x509.CertificateBuilder()
        .subject_name(name("127.0.0.1"))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    paths = folder / "ca.pem", folder / "server.pem", folder / "server.key"
    paths[0].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths[1].write_bytes(server.public_bytes(serialization.Encoding.PEM))
    paths[2].write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    return paths


def test_over_tls_with_a_user_the_cell_publishes_and_a_wrong_password_is_refused(
    tmp_path, registry, caplog
):
    if not MOSQUITTO.exists():
        pytest.skip(
            "needs Debian's mosquitto (apt-get install mosquitto; .ci/apt-packages-plant.txt)"
        )
    ca, cert, key = tls_files(tmp_path)
    passwords = tmp_path / "passwd"
    subprocess.run(
        ["mosquitto_passwd", "-b", "-c", str(passwords), "cell5", "a long test password"],
        check=True,
        capture_output=True,
    )
    secured = [
        f"cafile {ca}",
        f"certfile {cert}",
        f"keyfile {key}",
        "allow_anonymous false",
        f"password_file {passwords}",
    ]
    broker = Broker(tmp_path, free_port(), secured)
    broker.start()
    prefix = "plant/cell5"
    user = {"ca_certs": str(ca), "username": "cell5", "password": "a long test password"}
    try:
        listener = Listener(broker.port, prefix, tls=user)
        mqtt = {"port": broker.port, "topic_prefix": prefix, "tls": {"ca_certs": str(ca)}}
        mqtt |= {"username": "cell5", "password": "a long test password"}
        config = parse_config(cell_config(tmp_path, mqtt, True, 2.0), registry)
        Pipeline(config, observers=observers_for(config)).run()
        listener.wait_for(lambda m: m.payload == "stopped", "stopped over TLS")
        events = [c.json()["after"] for c in listener.on("events")]
        assert events[:2] == ["normal", "stop"], listener.topics()
        listener.close()

        caplog.set_level(logging.WARNING, logger="fencekit.mqtt")
        mqtt["password"] = "not the password"
        config = parse_config(cell_config(tmp_path, mqtt, True, 2.0), registry)
        (refused,) = observers_for(config)
        assert isinstance(refused, MqttEvents)
        pipeline = Pipeline(config, realtime=True, observers=[refused])
        summary = pipeline.run()
        assert summary["frames"] == 60 and not refused.connected.is_set()
        assert any("refused the connection" in r.getMessage() for r in caplog.records)
    finally:
        broker.stop()


FAULTS = ["detector raised ValueError: bad", "source stalled for 0.3 s", "robot: timeout"]


def frame_result(index: int, mode: Mode, faults: list[str], zone: str | None) -> FrameResult:
    person = Detection(300.0, 100.0, 340.0, 300.0, 0.9)
    hits = [] if zone is None else [ZoneHit(person, zone, Mode.STOP)]
    return FrameResult(
        Frame(None, index, index / 30),  # type: ignore[arg-type]
        index / 30,
        [person] if zone else [],
        hits,
        Decision(mode, f"{mode} for {index} frames"),
        None,
        RobotState(t=index / 30),
        faults,
    )


class Publisher(RuleBasedStateMachine):
    """Any sequence of frames (modes, faults, people in zones) through a publisher connected
    to the real broker: the events chain (each `before` is the last `after`), one per change,
    in order, and the retained zones end at the last frame's counts."""

    port = 0
    listener: Listener
    config: Any = None

    def __init__(self) -> None:
        super().__init__()
        self.prefix = f"machine/{uuid.uuid4().hex[:8]}"
        self.observer = MqttEvents(MqttConfig(port=self.port, topic_prefix=self.prefix))
        self.observer.start(Holds().context(self.config))
        self.frames = 0
        self.modes: list[tuple[str | None, str]] = []
        self.faults: list[set[str]] = [set()]
        self.zones: dict[str, int] = {}
        self.last: Mode | None = None

    @rule(
        mode=st.sampled_from(list(Mode)),
        faults=st.lists(st.sampled_from(FAULTS), max_size=2, unique=True),
        zone=st.sampled_from([None, "critical", "attention-left"]),
    )
    def frame(self, mode: Mode, faults: list[str], zone: str | None) -> None:
        self.observer.observe(frame_result(self.frames, mode, faults, zone))
        self.frames += 1
        if mode != self.last:
            self.modes.append((None if self.last is None else str(self.last), str(mode)))
            self.last = mode
        if set(faults) != self.faults[-1]:
            self.faults.append(set(faults))
        for name in set(self.zones) | ({zone} if zone else set()):
            self.zones[name] = int(name == zone)

    def teardown(self) -> None:
        self.observer.close()
        mine = self.prefix + "/"
        self.listener.wait_for(
            lambda m: m.topic == mine + "available" and m.payload == "stopped", "stopped"
        )
        events = [m.json() for m in self.listener.messages if m.topic == mine + "events"]
        assert [(e["before"], e["after"]) for e in events if e["type"] == "mode"] == self.modes
        seen = [set(e["after"]) for e in events if e["type"] == "fault"]
        assert [set(), *seen] == self.faults
        assert [e["frame"] for e in events] == sorted(e["frame"] for e in events)
        for name, people in self.zones.items():
            counts = [m.payload for m in self.listener.messages if m.topic == f"{mine}zones/{name}"]
            assert counts[-1] == str(people), (name, counts)
        assert self.observer.dropped == 0 and self.observer.failed is None


def test_any_sequence_of_frames_publishes_chained_ordered_events(broker, registry):
    Publisher.port = broker.port
    Publisher.listener = Listener(broker.port, "machine")
    Publisher.config = parse_config(cell_config(Path("/nonexistent"), {}, False, 1.0), registry)
    try:
        run_state_machine_as_test(
            Publisher, settings=settings(max_examples=12, stateful_step_count=25, deadline=None)
        )
    finally:
        Publisher.listener.close()
