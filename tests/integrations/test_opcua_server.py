"""The PLC view on OPC UA: an asyncua client in another process reads the cell, sees Mode
change, cannot write anything, and its one method, RequestStop, holds the arm in STOP."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fencekit.config import parse_config
from fencekit.errors import ConfigError
from fencekit.integrations import observers_for
from fencekit.integrations.opcua import VARIABLES, OpcUaCell, OpcUaConfig
from fencekit.pipeline import Pipeline
from fencekit.types import Decision, Mode

asyncua = pytest.importorskip("asyncua", reason="the opcua extra (asyncua) is not installed")

from fencekit_tools.bench.plant import ClientProcess, wait_listening  # noqa: E402

WAIT_S = 60.0
"""How long a test waits for something that must happen (never a speed assertion)."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cell_config(tmp_path: Path, opcua: dict[str, Any]) -> dict[str, Any]:
    """A person in the critical zone from 0.5 s to 1.5 s of a long scene, the simulated
    detector, the log robot writing its commands to robot.jsonl."""
    walk = [{"size": [80, 200], "path": [[0.5, 320, 200], [1.5, 320, 200]]}]
    return {
        "source": {
            "plugin": "scenario",
            "duration": 600,
            "fps": 30,
            "width": 640,
            "height": 360,
            "people": walk,
        },
        "detector": {"plugin": "simulated"},
        "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
        "safety": {"watchdog_s": 30},  # the test holds the first frame until the client is in
        "telemetry": {"summary": False, "opcua": opcua},
    }


def test_a_client_in_another_process_sees_mode_change_and_request_stop_holds_the_arm(
    tmp_path, registry
):
    port = free_port()
    config = parse_config(cell_config(tmp_path, {"port": port}), registry)
    (cell,) = observers_for(config)
    assert isinstance(cell, OpcUaCell)
    pipeline = Pipeline(config, realtime=True, observers=[cell])
    gate = threading.Event()
    read = pipeline.stages.source.read
    pipeline.stages.source.read = lambda: gate.wait(WAIT_S) and read()  # type: ignore[method-assign]
    run = threading.Thread(target=pipeline.run)
    run.start()
    client = None
    try:
        wait_listening(port, WAIT_S)
        client = ClientProcess(f"opc.tcp://127.0.0.1:{port}/")
        ready = client.wait_for("ready", WAIT_S)
        assert ready["children"] == [
            "Faults", "Heartbeat", "Mode", "Reason", "RequestStop", "SpeedOverride", "Zones"
        ]  # fmt: skip
        refused = ("BadUserAccessDenied", "BadNotWritable")
        assert all(ready["writes"][name] in refused for name in VARIABLES), ready
        client.wait_for("subscribed", WAIT_S)
        first = len(client.seen)  # what came before is the value at subscription time
        gate.set()
        client.wait_for("mode", WAIT_S, since=first, value=int(Mode.NORMAL))
        entered = client.wait_for("mode", WAIT_S, since=first, value=int(Mode.STOP))
        assert entered["source"] is not None  # stamped when fencekit published it
        left = client.seen.index(entered)
        client.wait_for("mode", WAIT_S, since=left, value=int(Mode.NORMAL))  # person gone
        assert not pipeline.gate.holds
        sent = len(client.seen)
        client.send("stop")
        client.wait_for("called", WAIT_S, since=sent)
        assert pipeline.gate.holds == ("opcua: RequestStop called",)
        client.wait_for("mode", WAIT_S, since=sent, value=int(Mode.STOP))
        held_at = pipeline.stats.frames
        while pipeline.stats.frames < held_at + 15 and run.is_alive():
            threading.Event().wait(0.05)  # frames go on being decided, all STOP
        assert pipeline.stats.frames >= held_at + 15
    finally:
        gate.set()
        pipeline.request_stop("test over")
        run.join(WAIT_S)
        if client is not None:
            client.close()
    records = [json.loads(line) for line in (tmp_path / "robot.jsonl").read_text().splitlines()]
    halt = next(i for i, r in enumerate(records) if "stop held" in r.get("halt", ""))
    assert all(r["command"]["mode"] == "stop" for r in records[halt:] if "command" in r)
    assert any(r["command"]["mode"] == "normal" for r in records[:halt] if "command" in r)
    assert cell.stop_requests == 1 and cell.failed is None


@settings(max_examples=200, deadline=None)
@given(
    mode=st.sampled_from(list(Mode)),
    speed=st.floats(min_value=0.01, max_value=1.0),
    faults=st.lists(st.text(max_size=20), max_size=3),
)
@example(mode=Mode.STOP, speed=1.0, faults=[])
@example(mode=Mode.NORMAL, speed=1.0, faults=[])
def test_speed_override_is_zero_exactly_in_stop_and_never_above_the_decision(
    registry, tmp_path_factory, mode, speed, faults
):
    from fencekit.observers import RunContext
    from fencekit.results import FrameResult
    from fencekit.types import Frame, RobotState

    config = parse_config(cell_config(Path("/nonexistent"), {}), registry)
    cell = OpcUaCell(OpcUaConfig())
    cell.run = RunContext(config, None, None, lambda reason: None)  # type: ignore[arg-type]
    result = FrameResult(
        Frame(None, 3, 0.1),  # type: ignore[arg-type]
        0.1,
        [],
        [],
        Decision(mode, "test", speed),
        None,
        RobotState(t=0.1),
        faults,
    )
    values = cell._values(result)
    assert values["Mode"] == int(mode) and values["Faults"] == faults
    override = values["SpeedOverride"]
    assert (override == 0.0) == (mode == Mode.STOP)
    assert 0.0 <= override <= speed + 1e-9


@pytest.mark.parametrize(
    ("opcua", "line"),
    [
        ({"host": "0.0.0.0"}, "telemetry.opcua.host: '0.0.0.0' is not a loopback address"),
        (
            {"allow_remote": True, "host": "0.0.0.0"},
            "telemetry.opcua: serving other machines needs a security_policy that signs and "
            "encrypts",
        ),
        (
            {"security_policy": "Basic256Sha256_SignAndEncrypt"},
            "telemetry.opcua: security_policy Basic256Sha256_SignAndEncrypt needs certificate",
        ),
        ({"username": "plc"}, "telemetry.opcua: username and password go together"),
        ({"password": "short", "username": "plc"}, "telemetry.opcua.password: must be at least"),
        ({"security_policy": "Basic128Rsa15_Sign"}, "telemetry.opcua.security_policy: "),
        ({"certificate": "/nonexistent/cert.der"}, "telemetry.opcua.certificate: no such file"),
        ({"port": 0}, "telemetry.opcua.port: must be >= 1, got 0"),
    ],
)
def test_a_bad_opcua_setting_is_one_line_naming_its_yaml_path(registry, opcua, line):
    with pytest.raises(ConfigError) as caught:
        parse_config(cell_config(Path("/nonexistent"), opcua), registry)
    (error,) = caught.value.errors
    assert error.startswith(line) and "\n" not in error, error


def self_signed(folder: Path) -> tuple[Path, Path]:
    """The server's certificate and key, made by asyncua's own generator."""
    from asyncua.crypto.cert_gen import setup_self_signed_certificate
    from cryptography.x509.oid import ExtendedKeyUsageOID

    cert, key = folder / "server.der", folder / "server.pem"
    asyncio.run(
        setup_self_signed_certificate(
            key,
            cert,
            "urn:fencekit:test",
            "localhost",
            [ExtendedKeyUsageOID.SERVER_AUTH],
            {"countryName": "DE", "organizationName": "fencekit tests"},
        )
    )
    return cert, key


def test_a_remote_endpoint_validates_with_encryption_and_a_user_and_masks_the_password(
    registry, tmp_path
):
    cert, key = self_signed(tmp_path)
    opcua = {
        "allow_remote": True,
        "host": "0.0.0.0",
        "security_policy": "Basic256Sha256_SignAndEncrypt",
        "certificate": str(cert),
        "private_key": str(key),
        "username": "plc",
        "password": "correct horse battery",
    }
    config = parse_config(cell_config(tmp_path, opcua), registry)
    printed = yaml.safe_dump(config.as_dict())
    assert "horse" not in printed and "'**********'" in printed


def test_a_secured_endpoint_takes_only_its_user_over_an_encrypted_channel(registry, tmp_path):
    """Security policy and user as a remote endpoint needs them, served on loopback here."""
    from asyncua import Client

    from fencekit.observers import RunContext

    cert, key = self_signed(tmp_path)
    client_cert, client_key = tmp_path / "client.der", tmp_path / "client.pem"
    from asyncua.crypto.cert_gen import setup_self_signed_certificate
    from cryptography.x509.oid import ExtendedKeyUsageOID

    asyncio.run(
        setup_self_signed_certificate(
            client_key,
            client_cert,
            "urn:fencekit:test-client",
            "localhost",
            [ExtendedKeyUsageOID.CLIENT_AUTH],
            {"countryName": "DE", "organizationName": "fencekit tests"},
        )
    )
    port = free_port()
    settings = OpcUaConfig(
        port=port,
        security_policy="Basic256Sha256_SignAndEncrypt",
        certificate=str(cert),
        private_key=str(key),
        username="plc",
        password="correct horse battery",  # type: ignore[arg-type]
    )
    config = parse_config(cell_config(tmp_path, {}), registry)
    holds: list[str] = []
    cell = OpcUaCell(settings)
    cell.start(RunContext(config, None, None, holds.append))  # type: ignore[arg-type]
    url = f"opc.tcp://127.0.0.1:{port}/"
    secure = f"Basic256Sha256,SignAndEncrypt,{client_cert},{client_key}"

    async def attempt(user: str | None, password: str | None, security: bool) -> str:
        client = Client(url, timeout=10)
        if user is not None:
            client.set_user(user)
            client.set_password(password or "")
        if security:
            await client.set_security_string(secure)
        try:
            async with client:
                idx = await client.get_namespace_index("urn:fencekit:cell")
                await client.get_node(f"ns={idx};s=Cell").call_method(f"{idx}:RequestStop")
                return "called"
        except Exception as exc:
            return type(exc).__name__

    try:
        assert asyncio.run(attempt(None, None, security=False)) != "called"  # no security
        assert asyncio.run(attempt(None, None, security=True)) != "called"  # anonymous
        assert asyncio.run(attempt("plc", "wrong password", security=True)) != "called"
        assert asyncio.run(attempt("admin", "correct horse battery", security=True)) != "called"
        assert holds == []
        assert asyncio.run(attempt("plc", "correct horse battery", security=True)) == "called"
        assert holds == ["opcua: RequestStop called"]
    finally:
        cell.close()


def test_a_server_that_cannot_listen_is_switched_off_and_the_run_goes_on(
    tmp_path, registry, caplog
):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        config = parse_config(cell_config(tmp_path, {"port": port}), registry)
        (cell,) = observers_for(config)
        pipeline = Pipeline(config, max_frames=20, observers=[cell])
        summary = pipeline.run()
    assert summary["frames"] == 20
    assert "opcua" in pipeline.observers.off, pipeline.observers.off
    assert "start raised" in pipeline.observers.off["opcua"]
