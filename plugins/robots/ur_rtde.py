"""A UR e-Series arm (the paper's UR16e) driven through ur_rtde and URScript.

State comes from ur_rtde's RTDEReceiveInterface (RTDE, port 30004); the speed slider
and the watchdog heartbeat go through RTDEIOInterface; moves are short URScript
programs (movej with t=d, stopj) sent as text to the secondary interface (30002);
start-up checks use the DashboardClient (29999). RTDEControlInterface is not used:
its moveJ has no duration argument and it needs its own uploaded control script.
See docs/UR.md. This is not a safety-rated function.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import math
import os
import select
import socket
import stat
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from fencekit.plugin import (
    Command,
    FencekitError,
    Mode,
    PluginSettings,
    Register,
    RobotBackend,
    RobotState,
    StageFault,
    hookimpl,
)

RTDE_PORT = 30004
JOINT_NAMES = ("base", "shoulder", "elbow", "wrist 1", "wrist 2", "wrist 3")
JOINT_LIMITS = (2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi)
"""UR16e: every joint +-360 deg; the elbow cannot pass about +-180 deg (the arm is in the way)."""

ROBOT_RUNNING = 7
SAFETY_OK = {1: "NORMAL", 2: "REDUCED"}
RUNTIME_PLAYING = 2
BIT_PROTECTIVE, BIT_SAFEGUARD, BIT_ESTOP, BIT_VIOLATION, BIT_FAULT = 2, 4, 7, 8, 9

Joints = tuple[float, float, float, float, float, float]


class URRtdeSettings(PluginSettings):
    """Settings of the ur-rtde backend. RTDE (30004) is fixed by ur_rtde; the rest may move."""

    host: str = Field(..., min_length=1, description="controller IP address or host name")
    dashboard_port: int = Field(29999, ge=1, le=65535)
    script_port: Literal[30001, 30002] = Field(30002, description="primary or secondary")
    waypoint_a: Joints = Field(..., description="joint angles of A, rad")
    waypoint_b: Joints = Field(..., description="joint angles of B, rad")
    acceleration: float = Field(1.4, gt=0, le=40, allow_inf_nan=False, description="rad/s^2")
    stop_deceleration: float = Field(3.0, gt=0, le=40, allow_inf_nan=False, description="rad/s^2")
    control_mode: Literal["reissue", "speed-slider"] = "reissue"
    nominal_duration_s: float = Field(
        4.0, gt=0, allow_inf_nan=False, description="speed-slider: movej t; slider = this / d"
    )
    frequency: float = Field(500.0, gt=0, le=500, description="RTDE output rate, Hz")
    connect_timeout_s: float = Field(3.0, gt=0, le=60)
    lost_connection_s: float = Field(0.1, gt=0, le=10, description="max gap between packages")
    reconnect_initial_s: float = Field(0.2, gt=0, le=60)
    reconnect_max_s: float = Field(5.0, gt=0, le=300)
    target_tolerance_rad: float = Field(0.002, gt=0, le=0.1)
    program_start_timeout_s: float = Field(1.0, gt=0, le=10)
    watchdog_hz: float = Field(
        10.0, ge=0, le=250, description="controller-side RTDE watchdog; 0 disables"
    )
    watchdog_register: int = Field(18, ge=18, le=22, description="input_int_register kicked")
    program_register: int = Field(12, ge=12, le=19, description="output_int_register: program id")
    require_remote_control: bool = True

    @field_validator("waypoint_a", "waypoint_b")
    @classmethod
    def _within_limits(cls, q: Joints) -> Joints:
        for name, value, limit in zip(JOINT_NAMES, q, JOINT_LIMITS, strict=True):
            if not math.isfinite(value) or abs(value) > limit:
                raise ValueError(
                    f"{name} joint {value!r} rad is outside the UR16e limit +-{limit:.4f} rad"
                )
        return q

    @model_validator(mode="after")
    def _distinct(self) -> URRtdeSettings:
        gap = max(abs(a - b) for a, b in zip(self.waypoint_a, self.waypoint_b, strict=True))
        if gap <= self.target_tolerance_rad:
            raise ValueError("waypoint_a and waypoint_b are the same pose")
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError("reconnect_max_s must be >= reconnect_initial_s")
        return self


# ----------------------------------------------------------------- wire helpers
def _recv_exact(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("the controller closed the connection")
        data += chunk
    return data


def _package(sock: socket.socket, want: int) -> bytes:
    """The payload of the next package of type `want`, skipping text messages."""
    while True:
        size, kind = struct.unpack(">HB", _recv_exact(sock, 3))
        body = _recv_exact(sock, size - 3) if size > 3 else b""
        if kind == want:
            return body
        if kind != ord("M"):
            raise FencekitError(f"unexpected RTDE package {chr(kind)!r} (wanted {chr(want)!r})")


def probe_rtde(host: str, timeout: float) -> tuple[int, int, int, int]:
    """RTDE handshake with a plain socket: v2 accepted, URControl version, one data package.

    ur_rtde blocks without a timeout (holding the GIL) and ignores a refused protocol
    version, so fencekit asks first, and only hands over once data flows.
    """
    where = f"{host}:{RTDE_PORT}"
    try:
        sock = socket.create_connection((host, RTDE_PORT), timeout=timeout)
    except OSError as exc:
        raise FencekitError(f"cannot reach a UR controller at {where}: {exc}") from exc
    with sock:
        sock.settimeout(timeout)
        try:
            sock.sendall(struct.pack(">HBH", 5, ord("V"), 2))
            size, kind = struct.unpack(">HB", _recv_exact(sock, 3))
            body = _recv_exact(sock, size - 3) if 3 < size < 64 else b""
            if kind != ord("V") or len(body) != 1:
                raise FencekitError(f"{where} does not answer like a UR RTDE server")
            if body[0] != 1:
                raise FencekitError(
                    f"the controller at {where} refused RTDE protocol version 2 "
                    "(ur_rtde needs it; PolyScope >= 3.3 / 5.0 speaks it)"
                )
            sock.sendall(struct.pack(">HB", 3, ord("v")))
            body = _package(sock, ord("v"))
            if len(body) < 16:
                raise FencekitError(f"{where} sent no URControl version")
            major, minor, bugfix, build = struct.unpack(">IIII", body[:16])
            sock.sendall(struct.pack(">HBd", 3 + 8 + 9, ord("O"), 125.0) + b"timestamp")
            if _package(sock, ord("O"))[:1] == b"\x00":
                raise FencekitError(f"{where} refused an RTDE output recipe of 'timestamp'")
            sock.sendall(struct.pack(">HB", 3, ord("S")))
            if _package(sock, ord("S")) != b"\x01":
                raise FencekitError(f"{where} refused to start RTDE synchronisation")
            _package(sock, ord("U"))
        except TimeoutError as exc:
            raise FencekitError(f"RTDE handshake with {where} timed out after {timeout} s") from exc
        except (OSError, struct.error) as exc:
            raise FencekitError(f"RTDE handshake with {where} failed: {exc}") from exc
    return major, minor, bugfix, build


def move_program(seq: int, reg: int, q: Joints, a: float, t: float, watchdog: str) -> str:
    joints = ", ".join(f"{v:.9f}" for v in q)
    return (
        f"def fencekit_move_{seq}():\n"
        f"  write_output_integer_register({reg}, {seq})\n"
        f"{watchdog}"
        f"  movej([{joints}], a={a:.6f}, t={t:.6f})\n"
        "end\n"
    )


def stop_program(seq: int, reg: int, decel: float) -> str:
    return (
        f"def fencekit_stop_{seq}():\n"
        f"  write_output_integer_register({reg}, {seq})\n"
        f"  stopj({decel:.6f})\n"
        "end\n"
    )


def _runtime_exceptions(buffer: bytes) -> tuple[list[str], bytes]:
    """Runtime-exception texts in primary/secondary interface messages, and the rest."""
    errors = []
    while len(buffer) >= 5:
        length, kind = struct.unpack(">iB", buffer[:5])
        if length < 5:
            raise ConnectionError(f"bad message length {length} on the script port")
        if len(buffer) < length:
            break
        body, buffer = buffer[5:length], buffer[length:]
        if kind == 20 and len(body) >= 18 and body[9] == 10:
            line = struct.unpack(">i", body[10:14])[0]
            errors.append(f"line {line}: {body[18:].decode(errors='replace')}")
    return errors, buffer


_KEEP: list[object] = []


def _never_destroy(obj: object) -> None:
    """Leak a reference so ur_rtde's destructor never runs.

    RTDEIOInterface's destructor throws on a dead socket (std::terminate: the process
    aborts); RTDEReceiveInterface's sleeps 500 ms holding the GIL, freezing every
    thread, the heartbeat included. One small object per reconnect is the price.
    """
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))
    _KEEP.append(obj)


def _import_ur_rtde() -> tuple[Any, Any, Any]:
    try:
        import dashboard_client
        import rtde_io
        import rtde_receive
    except ImportError as exc:
        raise FencekitError(
            f"the ur-rtde robot needs the ur_rtde package ({exc}); pip install 'fencekit[ur]'"
        ) from exc
    return rtde_receive, rtde_io, dashboard_client


# ----------------------------------------------------------------------- link
@dataclass
class Sample:
    """One reading of the RTDE outputs, with the wall time it was taken."""

    wall: float
    timestamp: float
    q: Joints
    qd: Joints
    speed_scaling: float
    speed_fraction: float
    robot_mode: int
    safety_mode: int
    safety_bits: int
    runtime_state: int
    program_id: int


@dataclass
class Link:
    """The connections to one controller, opened and closed as a unit."""

    settings: URRtdeSettings
    version: tuple[int, int, int, int]
    script: socket.socket
    receive: Any = None
    io: Any = None
    dashboard: Any = None
    info: dict[str, str] = field(default_factory=dict)
    pending: bytes = b""

    @classmethod
    def open(cls, s: URRtdeSettings, first_script: str, io: Any = None) -> Link:
        """Probe, connect the script port and send `first_script` (STOP) before anything else."""
        rtde_receive, rtde_io, dashboard_client = _import_ur_rtde()
        t_end = time.monotonic() + s.connect_timeout_s
        version = probe_rtde(s.host, s.connect_timeout_s)
        if version[0] < 5 and s.frequency > 125:
            raise FencekitError(
                f"controller {'.'.join(map(str, version))} is a CB3: RTDE runs at most 125 Hz, "
                f"robot.frequency is {s.frequency}"
            )
        script = _connect(s.host, s.script_port, t_end)
        link = cls(s, version, script)
        try:
            link.send_script(first_script)
            link.dashboard = link._check_dashboard(dashboard_client, t_end)
            link.receive = rtde_receive.RTDEReceiveInterface(s.host, s.frequency, link.variables())
            if io is not None:
                link.io = io
                io.reconnect()
            elif s.watchdog_hz > 0 or s.control_mode == "speed-slider":
                link.io = rtde_io.RTDEIOInterface(s.host)
            link.info["rtde_nodelay_fixed"] = str(restore_nodelay(script.getpeername()[0]))
        except Exception as exc:
            link.io = None
            link.close(healthy=False)
            if isinstance(exc, FencekitError):
                raise
            raise FencekitError(f"ur_rtde could not connect to {s.host}: {exc}") from exc
        return link

    def variables(self) -> list[str]:
        return [
            "timestamp",
            "actual_q",
            "actual_qd",
            "speed_scaling",
            "target_speed_fraction",
            "robot_mode",
            "safety_mode",
            "safety_status_bits",
            "runtime_state",
            f"output_int_register_{self.settings.program_register}",
        ]

    def _check_dashboard(self, dashboard_client: Any, t_end: float) -> Any:
        s = self.settings
        _connect(s.host, s.dashboard_port, t_end).close()
        dash = dashboard_client.DashboardClient(s.host, s.dashboard_port)
        dash.connect(max(int((t_end - time.monotonic()) * 1000), 100))
        if not dash.isConnected():
            raise FencekitError(f"no dashboard server at {s.host}:{s.dashboard_port}")
        self.info = {
            "polyscope": dash.polyscopeVersion(),
            "robot_mode": dash.robotmode(),
            "safety_status": dash.safetystatus(),
            "model": dash.getRobotModel(),
        }
        if "RUNNING" not in self.info["robot_mode"]:
            raise FencekitError(
                f"{s.host}: {self.info['robot_mode']}; power the arm on and release the brakes"
            )
        status = self.info["safety_status"].split(":")[-1].strip()
        if status not in SAFETY_OK.values():
            raise FencekitError(f"{s.host}: safety status {status}; clear it on the pendant")
        if s.require_remote_control and self.version[:2] >= (5, 6):
            self.info["remote_control"] = str(dash.isInRemoteControl())
            if self.info["remote_control"] != "True":
                raise FencekitError(f"{s.host} is in local control; enable remote control")
        return dash

    def send_script(self, text: str) -> None:
        self.script.sendall(text.encode())

    def read(self) -> Sample:
        r = self.receive
        if not r.isConnected():
            raise ConnectionError("ur_rtde's RTDE receive interface lost the connection")
        return Sample(
            time.monotonic(),
            r.getTimestamp(),
            _joints(r.getActualQ()),
            _joints(r.getActualQd()),
            r.getSpeedScaling(),
            r.getTargetSpeedFraction(),
            r.getRobotMode(),
            r.getSafetyMode(),
            r.getSafetyStatusBits(),
            r.getRuntimeState(),
            r.getOutputIntRegister(self.settings.program_register),
        )

    def drain(self) -> list[str]:
        """Read what the script port sent; runtime exceptions come back as text."""
        chunks = []
        while select.select([self.script], [], [], 0)[0]:
            chunk = self.script.recv(65536)
            if not chunk:
                raise ConnectionError("the controller closed the script port")
            chunks.append(chunk)
        errors, self.pending = _runtime_exceptions(self.pending + b"".join(chunks))
        return errors

    def close(self, healthy: bool) -> None:
        """Close everything; the IO interface only when the link is healthy (see _never_destroy)."""
        with contextlib.suppress(OSError):
            self.script.close()
        if self.dashboard is not None:
            with contextlib.suppress(RuntimeError):
                self.dashboard.disconnect()
        io, self.io = self.io, None
        if io is not None:
            try:
                if not healthy:
                    raise RuntimeError("link is down")
                io.disconnect()
            except RuntimeError:
                _never_destroy(io)
        receive, self.receive = self.receive, None
        if receive is not None:
            reaper = threading.Thread(target=_disconnect_quietly, args=(receive,), daemon=True)
            reaper.start()
            _REAPERS.append(reaper)


def restore_nodelay(peer_ip: str, port: int = RTDE_PORT) -> int:
    """Set TCP_NODELAY on this process's sockets to peer_ip:port; returns how many changed.

    ur_rtde sets the option and then calls boost::asio::connect(socket, endpoints),
    which closes and reopens the socket, so it is lost: each small RTDE input (speed
    slider, watchdog heartbeat) then waits for the controller's delayed ACK, tens of
    ms. Linux only (/proc/self/fd); elsewhere nothing changes.
    """
    changed = 0
    with contextlib.suppress(OSError):
        for name in os.listdir("/proc/self/fd"):
            with contextlib.suppress(OSError, ValueError):
                fd = int(name)
                if not stat.S_ISSOCK(os.fstat(fd).st_mode):
                    continue
                sock = socket.socket(fileno=os.dup(fd))
                with sock:
                    if sock.type != socket.SOCK_STREAM or sock.family != socket.AF_INET:
                        continue
                    if sock.getpeername() != (peer_ip, port):
                        continue
                    if not sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY):
                        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                        changed += 1
    return changed


def _joints(values: Any) -> Joints:
    q = tuple(float(v) for v in values)
    if len(q) != 6:
        raise ConnectionError(f"RTDE sent {len(q)} joint values, not 6")
    return (q[0], q[1], q[2], q[3], q[4], q[5])


_REAPERS: list[threading.Thread] = []


@atexit.register
def _join_reapers() -> None:
    """Exiting while a disconnect runs in C++ aborts the process (std::terminate)."""
    for reaper in _REAPERS:
        reaper.join(timeout=5.0)


def _disconnect_quietly(receive: Any) -> None:
    """In its own thread: a stalled link makes this block for ur_rtde's 2.5 s read timeout."""
    _never_destroy(receive)
    with contextlib.suppress(RuntimeError):
        receive.disconnect()


def _connect(host: str, port: int, t_end: float) -> socket.socket:
    timeout = max(t_end - time.monotonic(), 0.05)
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except OSError as exc:
        raise FencekitError(f"cannot connect to {host}:{port}: {exc}") from exc
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.settimeout(0.5)
    return sock


# -------------------------------------------------------------------- backend
class URRtdeRobot:
    """UR16e over ur_rtde: movej with t=d via URScript, RTDE state, speed slider, watchdog."""

    def __init__(self, settings: URRtdeSettings):
        self.s = settings
        self.waypoints = (settings.waypoint_a, settings.waypoint_b)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._link: Link | None = None
        self._io: Any = None
        self._sample: Sample | None = None
        self._last_change = 0.0
        self._seq = int(time.time() * 10) % (1 << 30)
        self._target = 0
        self._legs = 0
        self._phase = "awaiting"
        self._active_d: float | None = None
        self._program: tuple[int, str, float] | None = None
        self._latched: str | None = None
        self._link_fault: str | None = None
        self._backoff = settings.reconnect_initial_s
        self._next_attempt = 0.0
        self._reconnects = 0
        self._last_error = ""
        self._next_kick = 0.0
        self._kick_count = 0
        self._slider = 1.0
        self._info: dict[str, str] = {}

    # ------------------------------------------------------------------ protocol
    def connect(self) -> None:
        if self._thread is not None:
            return
        link = Link.open(self.s, self._stop_text())
        self._io = link.io
        sample = self._first_sample(link)
        with self._lock:
            self._link = link
            self._info = dict(link.info)
            self._accept(sample)
            at_a = self._at(sample.q, 0)
            self._target = 1 if at_a else 0
            self._phase = "awaiting"
        self._stop.clear()
        self._thread = threading.Thread(target=self._monitor, name="ur-rtde-link", daemon=True)
        self._thread.start()

    def _first_sample(self, link: Link) -> Sample:
        try:
            return link.read()
        except (RuntimeError, OSError) as exc:
            link.io = None  # self._io keeps it for the next attempt
            link.close(healthy=False)
            raise FencekitError(f"no RTDE state from {self.s.host}: {exc}") from exc

    def execute(self, command: Command) -> None:
        with self._lock:
            if command.mode == Mode.STOP:
                self._halt_locked(command.reason)
                return
            d = command.duration
            if d is None or not math.isfinite(d) or d <= 0:
                raise StageFault(f"ur-rtde: {command.mode} needs a positive duration, got {d!r}")
            blocker = self._blocker()
            if blocker:
                raise StageFault(f"ur-rtde cannot move: {blocker}")
            if self.s.control_mode == "speed-slider":
                self._move_slider(d)
            elif (
                self._phase != "moving" or self._active_d is None or abs(d - self._active_d) > 1e-9
            ):
                self._send(self._move_text(d), "move")
                self._active_d = d
                self._phase = "moving"

    def halt(self, reason: str) -> None:
        """Send stopj now, from any thread; never raises (a failure shows as poll().fault)."""
        with self._lock:
            try:
                self._halt_locked(reason)
            except StageFault as exc:
                self._last_error = str(exc)

    def poll(self, now: float) -> RobotState:
        with self._lock:
            sample = self._sample
            if sample is None:
                return RobotState(t=now, fault=f"ur-rtde: {self._link_fault or 'no RTDE data yet'}")
            self._advance(sample)
            fault = self._fault(sample)
            return RobotState(
                t=now,
                q=sample.q,
                qd=sample.qd,
                moving=max(abs(v) for v in sample.qd) > 1e-3,
                awaiting_move=self._phase == "awaiting",
                legs_completed=self._legs,
                target="AB"[self._target],
                fault=fault,
                extra=self._extra(sample),
            )

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:
            link, self._link = self._link, None
            io, self._io = self._io, None
            if link is not None:
                with contextlib.suppress(OSError):
                    link.send_script(self._stop_text())
                link.close(healthy=True)
            elif io is not None:
                _never_destroy(io)

    # ------------------------------------------------------------------ commands
    def _halt_locked(self, reason: str) -> None:
        """stopj on every STOP, even when the arm should be at rest: it costs one packet."""
        self._latched = None
        if self._phase == "moving":
            self._phase = "stopped"
        self._active_d = None
        if self._link is None:
            raise StageFault(
                f"ur-rtde cannot deliver STOP ({reason}): {self._link_fault}; the controller's "
                "RTDE watchdog stops a running move when the heartbeat stops"
            )
        self._send(self._stop_text(), "stop")

    def _move_slider(self, d: float) -> None:
        fraction = min(self.s.nominal_duration_s / d, 1.0)
        if abs(fraction - self._slider) > 1e-9 or self._phase != "moving":
            self._set_slider(fraction)
        if self._phase != "moving":
            self._send(self._move_text(self.s.nominal_duration_s), "move")
            self._phase = "moving"
        self._active_d = d

    def _set_slider(self, fraction: float) -> None:
        link = self._link
        if link is None or link.io is None:
            raise StageFault("ur-rtde: no RTDE IO interface for the speed slider")
        try:
            link.io.setSpeedSlider(fraction)
        except RuntimeError as exc:
            self._lose(f"speed slider write failed: {exc}")
            raise StageFault(f"ur-rtde: {self._link_fault}") from exc
        self._slider = fraction

    def _send(self, text: str, kind: str) -> None:
        link = self._link
        if link is None:
            raise StageFault(f"ur-rtde: not connected ({self._link_fault})")
        try:
            link.send_script(text)
        except OSError as exc:
            self._lose(f"script port write failed: {exc}")
            raise StageFault(f"ur-rtde: {self._link_fault}") from exc
        self._program = (self._seq, kind, time.monotonic())

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) % (1 << 31)
        return self._seq

    def _move_text(self, t: float) -> str:
        s = self.s
        watchdog = ""
        if s.watchdog_hz > 0:
            name = f"input_int_register_{s.watchdog_register}"
            watchdog = f'  rtde_set_watchdog("{name}", {s.watchdog_hz:.3f}, "stop")\n'
        q = self.waypoints[self._target]
        return move_program(self._next_seq(), s.program_register, q, s.acceleration, t, watchdog)

    def _stop_text(self) -> str:
        return stop_program(self._next_seq(), self.s.program_register, self.s.stop_deceleration)

    # -------------------------------------------------------------------- state
    def _at(self, q: tuple[float, ...], index: int) -> bool:
        target = self.waypoints[index]
        return (
            max(abs(a - b) for a, b in zip(q, target, strict=True)) <= self.s.target_tolerance_rad
        )

    def _advance(self, sample: Sample) -> None:
        """Leg bookkeeping: arrival flips the target; a vanished program is a fault."""
        if self._phase != "moving" or self._program is None:
            return
        seq, _, sent = self._program
        confirmed = sample.program_id == seq
        still = max(abs(v) for v in sample.qd) <= 1e-3
        if confirmed and sample.runtime_state != RUNTIME_PLAYING:
            if self._at(sample.q, self._target) and still:
                self._legs += 1
                self._target = 1 - self._target
                self._phase = "awaiting"
            else:
                self._latched = "the move program stopped before the target (watchdog, pendant?)"
                self._phase = "stopped"
            self._active_d = None
        elif not confirmed and time.monotonic() - sent > self.s.program_start_timeout_s:
            self._latched = (
                f"the controller did not start the move program within "
                f"{self.s.program_start_timeout_s} s"
            )
            self._phase = "stopped"
            self._active_d = None

    def _blocker(self) -> str | None:
        if self._link is None:
            return self._link_fault or "not connected"
        sample = self._sample
        return self._safety_fault(sample) if sample else "no RTDE data yet"

    def _safety_fault(self, s: Sample) -> str | None:
        bits = s.safety_bits
        if bits & (1 << BIT_ESTOP) or s.safety_mode in (6, 7):
            return "emergency stop reported by the controller"
        if bits & (1 << BIT_PROTECTIVE) or s.safety_mode == 3:
            return "protective stop reported by the controller (clear it on the pendant)"
        if bits & (1 << BIT_SAFEGUARD) or s.safety_mode in (5, 12, 13):
            return "safeguard stop reported by the controller"
        if bits & ((1 << BIT_VIOLATION) | (1 << BIT_FAULT)) or s.safety_mode not in SAFETY_OK:
            return f"safety mode {s.safety_mode} (bits {bits:#x})"
        if s.robot_mode != ROBOT_RUNNING:
            return f"robot mode {s.robot_mode}, not RUNNING (power on, release brakes)"
        return None

    def _fault(self, sample: Sample) -> str | None:
        if self._link_fault:
            return f"ur-rtde: {self._link_fault}"
        causes = [c for c in (self._safety_fault(sample), self._latched) if c]
        return "ur-rtde: " + "; ".join(causes) if causes else None

    def _extra(self, s: Sample) -> dict[str, object]:
        bits = s.safety_bits
        return {
            "controller_time": round(s.timestamp, 4),
            "rtde_age_ms": round((time.monotonic() - self._last_change) * 1000, 1),
            "speed_scaling": s.speed_scaling,
            "target_speed_fraction": s.speed_fraction,
            "robot_mode": s.robot_mode,
            "safety_mode": s.safety_mode,
            "safety_status_bits": bits,
            "runtime_state": s.runtime_state,
            "protective_stop": bool(bits & (1 << BIT_PROTECTIVE)),
            "emergency_stop": bool(bits & (1 << BIT_ESTOP)),
            "connected": self._link is not None,
            "reconnects": self._reconnects,
            "control_mode": self.s.control_mode,
            "phase": self._phase,
            "program_id": s.program_id,
            "last_error": self._last_error,
            "controller": self._info.get("polyscope", ""),
            "model": self._info.get("model", ""),
        }

    def _accept(self, sample: Sample) -> None:
        prev = self._sample
        if prev is None or sample.timestamp != prev.timestamp:
            self._last_change = sample.wall
        self._sample = sample

    # ------------------------------------------------------------------ monitor
    def _monitor(self) -> None:
        period = min(0.005, self.s.lost_connection_s / 4)
        while not self._stop.wait(period):
            link = self._link
            if link is None:
                self._reconnect()
                continue
            with self._lock:
                if link is not self._link:
                    continue
                try:
                    sample = link.read()
                    errors = link.drain()
                    self._kick(link)
                except (RuntimeError, OSError) as exc:
                    self._lose(str(exc))
                    continue
                self._accept(sample)
                if errors:
                    self._latched = "controller refused the program: " + errors[-1]
                    self._last_error = errors[-1]
                silent = sample.wall - self._last_change
                if silent > self.s.lost_connection_s:
                    self._lose(f"no RTDE data for {silent * 1000:.0f} ms")

    def _kick(self, link: Link) -> None:
        if self.s.watchdog_hz <= 0 or link.io is None:
            return
        now = time.monotonic()
        if now >= self._next_kick:
            self._kick_count = (self._kick_count + 1) % 1000
            link.io.setInputIntRegister(self.s.watchdog_register, self._kick_count)
            self._next_kick = now + 1.0 / (4 * self.s.watchdog_hz)

    def _lose(self, reason: str) -> None:
        """Called with the lock held: STOP if the script port still works, then tear down."""
        link, self._link = self._link, None
        if link is None:
            return
        self._link_fault = f"connection to {self.s.host} lost: {reason}"
        self._last_error = reason
        with contextlib.suppress(OSError):
            link.send_script(self._stop_text())
        if self._phase == "moving":
            self._phase = "stopped"
        self._active_d = None
        link.io = None  # kept in self._io, reconnected later: destroying it now would abort
        link.close(healthy=False)
        self._next_attempt = time.monotonic() + self._backoff

    def _reconnect(self) -> None:
        if time.monotonic() < self._next_attempt:
            return
        try:
            link = Link.open(self.s, self._stop_text(), io=self._io)
            self._io = link.io or self._io
            sample = self._first_sample(link)
        except FencekitError as exc:
            self._last_error = f"reconnect failed: {exc}"
            self._backoff = min(self._backoff * 2, self.s.reconnect_max_s)
            self._next_attempt = time.monotonic() + self._backoff
            return
        with self._lock:
            self._link = link
            self._info = dict(link.info)
            self._link_fault = None
            self._reconnects += 1
            self._backoff = self.s.reconnect_initial_s
            self._sample = None
            self._accept(sample)
            if self._phase == "moving":
                self._phase = "stopped"


@hookimpl
def register_robots(register: Register[RobotBackend]) -> None:
    register("ur-rtde", URRtdeRobot, URRtdeSettings)
