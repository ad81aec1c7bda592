"""The UR controller emulator: kinematics, the RTDE/script/dashboard wire protocols, and
the real ur_rtde client against it (in a child process: ur_rtde holds the GIL)."""

from __future__ import annotations

import itertools
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest
from fencekit_tools.ursim import rtde
from fencekit_tools.ursim.emulator import (
    URControllerEmulator,
    emulate_ur_command,
    emulator,
    loopback_host,
)
from fencekit_tools.ursim.motion import JointModel, plan
from fencekit_tools.ursim.script import ScriptError, compile_program, parse_messages
from hypothesis import given, settings
from hypothesis import strategies as st

rtde_receive = pytest.importorskip("rtde_receive", reason="ur_rtde is not installed")
rtde_io = pytest.importorskip("rtde_io", reason="ur_rtde is not installed")
dashboard_client = pytest.importorskip("dashboard_client", reason="ur_rtde is not installed")

Q0 = (0.0, -1.57, 1.57, -1.57, -1.57, 0.0)


# ------------------------------------------------------------------ kinematics
@settings(max_examples=200, deadline=None)
@given(
    distance=st.floats(0.01, 3.0),
    duration=st.floats(0.2, 12.0),
    accel=st.floats(0.5, 20.0),
    v0_frac=st.floats(0.0, 2.0),
)
def test_profile_takes_the_duration_or_the_least_time_the_acceleration_allows(
    distance: float, duration: float, accel: float, v0_frac: float
) -> None:
    v0 = v0_frac * math.sqrt(accel * distance)
    p = plan(distance, duration, accel, v0)
    s_end, ds_end = p.at(p.duration)
    assert s_end == pytest.approx(distance, abs=1e-9)
    assert ds_end == pytest.approx(0.0, abs=1e-9)
    assert min(p.t1, p.tc, p.t3) >= -1e-12
    must_brake = v0 * v0 / (2 * accel) >= distance
    if must_brake:
        assert p.duration == pytest.approx(2 * distance / v0)
    else:
        assert abs(p.a1) <= accel * (1 + 1e-9) and p.a3 <= accel * (1 + 1e-9)
        vp = math.sqrt(accel * distance + v0 * v0 / 2)
        t_min = (2 * vp - v0) / accel
        assert p.duration == pytest.approx(max(duration, t_min), rel=1e-6)
    samples = [p.at(p.duration * i / 50) for i in range(51)]
    assert all(ds >= -1e-9 for _, ds in samples)
    assert all(b[0] >= a[0] - 1e-12 for a, b in itertools.pairwise(samples))


def test_stopj_brakes_at_the_given_deceleration() -> None:
    arm = JointModel(Q0)
    arm.movej((1.0, -1.57, 1.57, -1.57, -1.57, 0.5), accel=4.0, duration=2.0, speed=1.0)
    for _ in range(400):
        arm.step(0.002, 1.0)
    v = abs(arm.qd[0])
    q_stop = arm.q[0]
    arm.stopj(2.0)
    ticks = 0
    while arm.moving:
        arm.step(0.002, 1.0)
        ticks += 1
    assert ticks * 0.002 == pytest.approx(v / 2.0, abs=0.0021)
    assert arm.q[0] - q_stop == pytest.approx(v * v / (2 * 2.0), abs=1e-6)
    assert arm.qd == (0.0,) * 6


def test_speed_fraction_stretches_the_move() -> None:
    arm = JointModel(Q0)
    arm.movej((0.5, -1.57, 1.57, -1.57, -1.57, 0.0), accel=10.0, duration=1.0, speed=1.0)
    ticks = 0
    while arm.moving and ticks < 10_000:
        arm.step(0.002, 0.25)
        ticks += 1
    assert ticks * 0.002 == pytest.approx(4.0, abs=0.003)
    assert arm.q[0] == pytest.approx(0.5)


def test_script_subset_compiles_what_fencekit_sends_and_refuses_the_rest() -> None:
    prog = compile_program(
        "def fk():\n  write_output_integer_register(12, 5)\n"
        '  rtde_set_watchdog("input_int_register_18", 10.0, "stop")\n'
        "  movej([0, 0, 0, 0, 0, 0], a=1.4, t=5.0)\nend"
    )
    assert [s.name for s in prog.statements] == [
        "write_output_integer_register",
        "rtde_set_watchdog",
        "movej",
    ]
    for bad in ("movel(p[0,0,0,0,0,0])", "movej([0, 0, 0], t=1)", "stopj(-1)", "import os"):
        with pytest.raises(ScriptError):
            compile_program(bad)


# ------------------------------------------------------------- RTDE protocol
@pytest.fixture
def local_emu() -> Iterator[URControllerEmulator]:
    """In-process emulator: fine for plain-socket clients (they release the GIL)."""
    emu = URControllerEmulator(loopback_host(), Q0).start()
    try:
        yield emu
    finally:
        emu.stop()


class RawRtde:
    def __init__(self, host: str):
        self.sock = socket.create_connection((host, 30004), timeout=2.0)

    def send(self, kind: str, payload: bytes = b"") -> None:
        self.sock.sendall(rtde.pack(ord(kind), payload))

    def recv(self) -> tuple[str, bytes]:
        size, kind = struct.unpack(">HB", self._exact(3))
        return chr(kind), self._exact(size - 3)

    def ask(self, kind: str, payload: bytes = b"") -> bytes:
        self.send(kind, payload)
        got, body = self.recv()
        assert got == kind, (got, body)
        return body

    def _exact(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            assert chunk, "emulator closed the connection"
            data += chunk
        return data


def test_rtde_handshake_recipes_and_data_at_the_requested_rate(
    local_emu: URControllerEmulator,
) -> None:
    c = RawRtde(local_emu.host)
    assert c.ask("V", struct.pack(">H", 3)) == b"\x00"
    assert c.ask("V", struct.pack(">H", 2)) == b"\x01"
    assert struct.unpack(">IIII", c.ask("v")) == (5, 15, 0, 123456)
    bad = c.ask("O", struct.pack(">d", 250.0) + b"timestamp,no_such_field")
    assert bad == b"\x00DOUBLE,NOT_FOUND"
    good = c.ask(
        "O", struct.pack(">d", 250.0) + b"timestamp,actual_q,robot_mode,safety_status_bits"
    )
    assert good == b"\x01DOUBLE,VECTOR6D,INT32,UINT32"
    assert c.ask("S") == b"\x01"
    stamps = []
    for _ in range(6):
        kind, body = c.recv()
        assert kind == "U" and body[0] == 1
        t, *q_mode_bits = struct.unpack(">dddddddiI", body[1:])
        stamps.append(t)
        assert tuple(q_mode_bits[:6]) == Q0 and q_mode_bits[6] == 7 and q_mode_bits[7] == 1
    steps = [b - a for a, b in itertools.pairwise(stamps)]
    assert all(s == pytest.approx(1 / 250, abs=1e-9) for s in steps)
    c.send("P")
    while (kind := c.recv()[0]) == "U":
        pass
    assert kind == "P"


def test_rtde_inputs_in_use_by_another_client_and_unknown_recipes(
    local_emu: URControllerEmulator,
) -> None:
    a, b = RawRtde(local_emu.host), RawRtde(local_emu.host)
    for c in (a, b):
        c.ask("V", struct.pack(">H", 2))
    assert a.ask("I", b"speed_slider_mask,speed_slider_fraction") == b"\x01UINT32,DOUBLE"
    assert b.ask("I", b"speed_slider_fraction") == b"\x00IN_USE"
    assert b.ask("I", b"no_such_input") == b"\x00NOT_FOUND"
    a.send("U", b"\x01" + struct.pack(">Id", 1, 0.25))
    b.send("U", b"\x07" + struct.pack(">Id", 1, 0.75))
    kind, body = b.recv()
    assert kind == "M" and b"recipe 7" in body
    deadline = time.monotonic() + 2
    while local_emu.snapshot()["slider"] != 0.25 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert local_emu.snapshot()["slider"] == 0.25


def test_script_port_reports_compile_errors_like_a_controller(
    local_emu: URControllerEmulator,
) -> None:
    sock = socket.create_connection((local_emu.host, 30002), timeout=2.0)
    sock.sendall(b"movel(p[0.1, 0, 0, 0, 0, 0])\n")
    buffer, errors = b"", list[bytes]()
    deadline = time.monotonic() + 3
    while not errors and time.monotonic() < deadline:
        buffer += sock.recv(4096)
        messages, buffer = parse_messages(buffer)
        errors = [b for k, b in messages if k == 20 and b[9] == 10]
    assert errors and b"movel() is not supported" in errors[0]
    kinds = {k for k, _ in parse_messages(buffer)[0]}
    assert kinds <= {16, 20}
    assert local_emu.snapshot()["moving"] is False
    sock.close()


# --------------------------------------------------- the real ur_rtde client
def test_ur_rtde_receive_io_and_dashboard_against_the_emulator() -> None:
    with emulator(q0=Q0) as emu:
        r = rtde_receive.RTDEReceiveInterface(
            emu.host, 500.0, ["timestamp", "actual_q", "target_speed_fraction", "runtime_state"]
        )
        io = rtde_io.RTDEIOInterface(emu.host)
        dash = dashboard_client.DashboardClient(emu.host)
        dash.connect(1000)
        try:
            assert tuple(r.getActualQ()) == Q0
            t1 = r.getTimestamp()
            time.sleep(0.05)
            assert r.getTimestamp() > t1
            io.setSpeedSlider(0.3)
            deadline = time.monotonic() + 2
            while r.getTargetSpeedFraction() != pytest.approx(0.3) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert r.getTargetSpeedFraction() == pytest.approx(0.3)
            assert dash.isConnected()
            assert dash.polyscopeVersion() == "5.15.0.123456"
            assert dash.isInRemoteControl() is True
            assert dash.robotmode() == "Robotmode: RUNNING"
            assert dash.running() is False
            log = emu.history()["rtde"]
            assert ["V", "v", "O", "S"] in log
            io_session = next(s for s in log if s.count("I") == 16)
            assert "S" not in io_session  # ur_rtde's IO interface never starts synchronisation
        finally:
            io.disconnect()
            r.disconnect()
            dash.disconnect()


def test_movej_program_moves_over_t_and_the_watchdog_stops_a_silent_client() -> None:
    target = (0.4, -1.57, 1.57, -1.57, -1.57, 0.0)
    with emulator(q0=Q0) as emu:
        sock = socket.create_connection((emu.host, 30002), timeout=2.0)
        sock.sendall(b"movej([0.4, -1.57, 1.57, -1.57, -1.57, 0.0], a=4.0, t=0.8)\n")
        emu.wait_for(lambda s: s["moving"], timeout=5)
        emu.wait_for(lambda s: s["program"] is None and not s["moving"], timeout=5)
        events = emu.history()["events"]
        start = next(e for e in events if e[1] == "movej")
        done = next(e for e in events if e[1] == "motion_done")
        assert done[0] - start[0] == pytest.approx(0.8, abs=0.003)
        assert tuple(emu.snapshot()["q"]) == pytest.approx(target)
        program = (
            "def guarded():\n"
            '  rtde_set_watchdog("input_int_register_18", 10, "stop")\n'
            "  movej([0.0, -1.57, 1.57, -1.57, -1.57, 0.0], a=4.0, t=5.0)\nend\n"
        )
        sock.sendall(program.encode())
        emu.wait_for(lambda s: s["moving"], timeout=5)
        snap = emu.wait_for(lambda s: s["program"] is None and not s["moving"], timeout=5)
        history = emu.history()["events"]
        dog = next(e for e in history if e[1] == "watchdog")
        assert dog[2]["variable"] == "input_int_register_18"
        assert 0.1 <= dog[2]["silent_s"] <= 0.11
        assert snap["q"][0] > 0.3  # stopped early, far from the target 0.0
        sock.close()


def test_fault_injection_drop_and_stall() -> None:
    with emulator(q0=Q0) as emu:
        r = rtde_receive.RTDEReceiveInterface(emu.host, 500.0, ["timestamp"])
        emu.stall_outputs(None)
        time.sleep(0.05)
        frozen = r.getTimestamp()
        time.sleep(0.1)
        assert r.getTimestamp() == frozen
        emu.resume_outputs()
        time.sleep(0.05)
        assert r.getTimestamp() > frozen
        assert emu.drop_connections() >= 1
        deadline = time.monotonic() + 3
        while r.isConnected() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not r.isConnected()
        r.disconnect()


def test_protective_stop_aborts_the_program_and_refuses_new_ones() -> None:
    with emulator(q0=Q0) as emu:
        sock = socket.create_connection((emu.host, 30002), timeout=2.0)
        sock.sendall(b"movej([1.0, -1.57, 1.57, -1.57, -1.57, 0.0], a=4.0, t=3.0)\n")
        emu.wait_for(lambda s: s["moving"], timeout=3)
        emu.protective_stop()
        snap = emu.wait_for(lambda s: not s["moving"], timeout=3)
        assert snap["safety_mode"] == 3 and snap["safety_status_bits"] & (1 << 2)
        sock.sendall(b"movej([1.0, -1.57, 1.57, -1.57, -1.57, 0.0], a=4.0, t=3.0)\n")
        emu.wait_for(lambda s: s["program"] is None, timeout=2)
        time.sleep(0.1)
        refused = [p for p in emu.history()["programs"] if not p["accepted"]]
        assert refused and "safety mode 3" in refused[0]["error"]
        assert not emu.snapshot()["moving"]
        sock.close()


def test_emulate_ur_command_stops_on_a_ctrl_c_right_after_its_banner(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A Ctrl-C that lands while the banner is being printed (on a loaded machine the test
    above can send it then) still stops the emulator: exit 0 and its ports closed, not
    click's "Aborted!"."""
    import click
    from click.testing import CliRunner

    host, echo = loopback_host(), click.echo

    def interrupted_banner(message: Any = None, *args: Any, **kwargs: Any) -> None:
        echo(message, *args, **kwargs)
        if str(message).startswith("UR emulator on"):
            raise KeyboardInterrupt

    monkeypatch.setattr(click, "echo", interrupted_banner)
    result = CliRunner().invoke(emulate_ur_command(), ["--host", host])
    assert result.exit_code == 0 and "UR emulator stopped." in result.output, result.output
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection((host, 29999), timeout=2.0).close()


def test_emulate_ur_command_serves_until_interrupted() -> None:
    """Ctrl-C in a terminal. The child starts with SIGINT's default action, as a terminal's
    foreground job does: a test run started as a shell's background job (`cmd &`) ignores
    SIGINT, and every process it starts would inherit that."""
    host = loopback_host()
    code = (
        "import signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "from fencekit_tools.ursim.emulator import emulate_ur_command; emulate_ur_command()()"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "--host", host],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        banner = proc.stdout.readline()
        assert f"UR emulator on {host}" in banner and "rtde 30004" in banner
        with socket.create_connection((host, 29999), timeout=2.0) as sock:
            assert sock.recv(100).startswith(b"Connected: Universal Robots Dashboard Server")
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
        assert proc.returncode == 0 and "stopped" in out
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
