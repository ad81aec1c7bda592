"""A UR controller emulator: real TCP servers on one loopback address, speaking UR's protocols.

    RTDE          30004  protocol v1/v2 handshake, recipes, 500 Hz data packages, inputs
    primary       30001  URScript programs in, version + robot state messages out
    secondary     30002  the same
    dashboard     29999  the text commands ur_rtde's DashboardClient sends

ur_rtde's ports are fixed, so each emulator binds its own address in 127.0.0.0/8
(Linux routes the whole block to loopback without setup). A 500 Hz thread integrates
the joints (see ursim_motion) and runs the current program (see ursim_script).

ur_rtde holds the GIL while it waits on the network, so a client in the same Python
process as the emulator deadlocks it: tests run the emulator in a child process with
`EmulatorProcess`, which proxies the fault-injection API below.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import json
import math
import os
import queue
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from fencekit import hookimpl

from . import rtde
from .dashboard import GREETING, DashboardView, reply
from .motion import JointModel, MoveSegment, vec
from .script import (
    ModeData,
    Program,
    ScriptError,
    Statement,
    bind,
    compile_program,
    movej_target,
    robot_state_message,
    runtime_exception,
    split_programs,
    version_message,
)

RTDE_PORT = 30004
PRIMARY_PORT = 30001
SECONDARY_PORT = 30002
DASHBOARD_PORT = 29999

ROBOT_RUNNING = 7
ROBOT_POWER_OFF = 3
SAFETY_NORMAL = 1
SAFETY_PROTECTIVE_STOP = 3
SAFETY_ROBOT_EMERGENCY_STOP = 7
RUNTIME_STOPPED = 1
RUNTIME_PLAYING = 2
RUNTIME_PAUSED = 4

BIT_NORMAL = 1 << 0
BIT_PROTECTIVE = 1 << 2
BIT_ROBOT_ESTOP = 1 << 6
BIT_ESTOP = 1 << 7
BIT_STOPPED_BY_SAFETY = 1 << 10

_counter = itertools.count(2)


def loopback_host() -> str:
    """A fresh 127.x.y.z for this process: x.y from the pid, z from a counter."""
    pid = os.getpid()
    n = next(_counter)
    return f"127.{(pid >> 8) & 0xFF or 1}.{pid & 0xFF}.{2 + (n - 2) % 250}"


@dataclass
class Event:
    """`t` is controller time; `wall` is time.monotonic(), comparable across processes."""

    t: float
    kind: str
    detail: dict[str, Any] = field(default_factory=dict)
    wall: float = 0.0


@dataclass
class _Running:
    program: Program
    pc: int = 0
    waiting: str = ""
    sleep_until: float = 0.0
    owns_motion: bool = False


class _Conn:
    """A client socket with a write lock (the tick thread and the reader both write)."""

    def __init__(self, sock: socket.socket, kind: str):
        self.sock = sock
        self.kind = kind
        self.lock = threading.Lock()
        self.alive = True

    def send(self, data: bytes) -> bool:
        if not data or not self.alive:
            return self.alive
        with self.lock:
            try:
                self.sock.sendall(data)
                return True
            except OSError:
                self.close()
                return False

    def close(self) -> None:
        self.alive = False
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            self.sock.close()


class URControllerEmulator:
    """An emulated UR16e controller on `host`; start() binds, stop() joins every thread."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        q0: tuple[float, ...] = (0.0, -1.57, 1.57, -1.57, -1.57, 0.0),
        *,
        controller_version: tuple[int, int, int, int] = (5, 15, 0, 123456),
        rtde_protocols: tuple[int, ...] = (1, 2),
        remote_control: bool = True,
        model: str = "UR16",
        tick_hz: float = 500.0,
        program_stop_decel: float = 4.0,
        protective_stop_decel: float = 10.0,
        dashboard_port: int = DASHBOARD_PORT,
    ):
        self.host = host
        self.version = controller_version
        self.protocols = rtde_protocols
        self.model_name = model
        self.dt = 1.0 / tick_hz
        self.program_stop_decel = program_stop_decel
        self.protective_stop_decel = protective_stop_decel
        self.ports = {
            "rtde": RTDE_PORT,
            "primary": PRIMARY_PORT,
            "secondary": SECONDARY_PORT,
            "dashboard": dashboard_port,
        }
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._listeners: list[socket.socket] = []
        self._conns: list[_Conn] = []
        self._sessions: dict[_Conn, rtde.RtdeSession] = {}
        self._input_owner: dict[str, object] = {}
        self.arm = JointModel(vec(q0))
        self.t = 0.0
        self.ticks = 0
        self.robot_mode = ROBOT_RUNNING
        self.safety_mode = SAFETY_NORMAL
        self.safety_bits = BIT_NORMAL
        self.runtime_state = RUNTIME_STOPPED
        self.remote_control = remote_control
        self.slider = 1.0
        self.speed_scaling = 1.0
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.input_times: dict[str, float] = {}
        self.watchdogs: dict[str, tuple[float, str, float]] = {}
        self.running: _Running | None = None
        self.program_name = "<unnamed>"
        self.t_safety = -math.inf
        self.stalled_until = -math.inf
        self.refuse_until = -math.inf
        self.events: list[Event] = []
        self.programs: list[dict[str, Any]] = []
        self.dashboard_log: list[str] = []
        self.rtde_log: list[list[str]] = []

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> URControllerEmulator:
        try:
            for kind, port in self.ports.items():
                self._listeners.append(self._listen(kind, port))
        except OSError as exc:
            self.stop()
            raise OSError(f"UR emulator cannot bind {self.host}: {exc}") from exc
        self._spawn(self._tick_loop, "tick")
        return self

    def stop(self) -> None:
        self._stop.set()
        for sock in self._listeners:
            with contextlib.suppress(OSError):
                sock.close()
        for conn in list(self._conns):
            conn.close()
        for th in self._threads:
            if th is not threading.current_thread():
                th.join(timeout=2.0)
        self._threads.clear()

    def __enter__(self) -> URControllerEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def serve_forever(self) -> None:
        """Block until stop() or KeyboardInterrupt.

        It sleeps rather than waits on the stop event, so a KeyboardInterrupt cannot land
        while the event's lock is held, where stop()'s own set() would then block for good.
        """
        try:
            while not self._stop.is_set():
                time.sleep(0.2)
        finally:
            self.stop()

    # ----------------------------------------------------------- fault injection
    def drop_connections(self, refuse_for_s: float = 0.0) -> int:
        """Close every client socket; for `refuse_for_s` new clients are cut off at once."""
        with self._lock:
            self.refuse_until = time.monotonic() + refuse_for_s
            conns = list(self._conns)
            self._event("drop_connections", refuse_for_s=refuse_for_s, count=len(conns))
        for conn in conns:
            conn.close()
        return len(conns)

    def stall_outputs(self, seconds: float | None = None) -> None:
        """Send no RTDE data packages for `seconds` (None: until resumed); the arm keeps going."""
        with self._lock:
            self.stalled_until = math.inf if seconds is None else self.t + seconds
            self._event("stall", seconds=seconds)

    def resume_outputs(self) -> None:
        with self._lock:
            self.stalled_until = -math.inf
            self._event("resume")

    def protective_stop(self, reason: str = "injected") -> None:
        """Report a protective stop: the arm brakes, the program aborts, until unlocked."""
        with self._lock:
            self._safety_stop(SAFETY_PROTECTIVE_STOP, BIT_PROTECTIVE, reason)

    def emergency_stop(self, reason: str = "injected") -> None:
        with self._lock:
            self._safety_stop(SAFETY_ROBOT_EMERGENCY_STOP, BIT_ROBOT_ESTOP | BIT_ESTOP, reason)
            self.robot_mode = ROBOT_POWER_OFF

    def set_remote_control(self, enabled: bool) -> None:
        with self._lock:
            self.remote_control = enabled

    # ------------------------------------------------------------- introspection
    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            seg = self.arm.segment
            return {
                "t": self.t,
                "q": self.arm.q,
                "qd": self.arm.qd,
                "moving": seg is not None,
                "segment": type(seg).__name__ if seg else None,
                "target": seg.target if isinstance(seg, MoveSegment) else None,
                "robot_mode": self.robot_mode,
                "safety_mode": self.safety_mode,
                "safety_status_bits": self.safety_bits,
                "runtime_state": self.runtime_state,
                "slider": self.slider,
                "program": self.running.program.name if self.running else None,
                "watchdogs": dict(self.watchdogs),
                "out_int": list(self.out_int),
                "in_int": list(self.in_int),
                "clients": sorted(c.kind for c in self._conns if c.alive),
            }

    def history(self, since: int = 0) -> dict[str, Any]:
        """Events, programs and dashboard commands (as plain data, for the process proxy)."""
        with self._lock:
            return {
                "events": [(e.t, e.kind, dict(e.detail), e.wall) for e in self.events[since:]],
                "programs": [dict(p) for p in self.programs],
                "dashboard": list(self.dashboard_log),
                "rtde": [list(x) for x in self.rtde_log],
            }

    # ------------------------------------------------------------------ network
    def _listen(self, kind: str, port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((self.host, port))
        sock.listen(8)
        sock.settimeout(0.1)
        self._spawn(lambda: self._accept_loop(sock, kind), f"accept-{kind}")
        return sock

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        th = threading.Thread(target=target, name=f"ursim-{name}", daemon=True)
        self._threads.append(th)
        th.start()

    def _accept_loop(self, sock: socket.socket, kind: str) -> None:
        handlers = {
            "rtde": self._serve_rtde,
            "primary": self._serve_script,
            "secondary": self._serve_script,
            "dashboard": self._serve_dashboard,
        }
        while not self._stop.is_set():
            try:
                client, _ = sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client.settimeout(0.2)
            conn = _Conn(client, kind)
            if time.monotonic() < self.refuse_until:
                conn.close()
                continue
            with self._lock:
                self._conns.append(conn)
            self._spawn(functools.partial(self._serve, conn, handlers[kind]), f"{kind}-client")

    def _serve(self, conn: _Conn, handler: Callable[[_Conn], None]) -> None:
        try:
            handler(conn)
        except (OSError, ValueError, struct.error):
            pass
        finally:
            conn.close()
            with self._lock:
                if conn in self._conns:
                    self._conns.remove(conn)
                session = self._sessions.pop(conn, None)
                if session is not None:
                    for name in [n for n, s in self._input_owner.items() if s is session]:
                        del self._input_owner[name]

    def _recv(self, conn: _Conn, n: int) -> bytes:
        data = b""
        while len(data) < n:
            if self._stop.is_set() or not conn.alive:
                raise OSError("emulator stopping")
            try:
                chunk = conn.sock.recv(n - len(data))
            except TimeoutError:
                continue
            if not chunk:
                raise OSError("client closed")
            data += chunk
        return data

    def _serve_rtde(self, conn: _Conn) -> None:
        session = rtde.RtdeSession(self.protocols, self.version, self._claim_input, self._inputs)
        with self._lock:
            self._sessions[conn] = session
            self.rtde_log.append(session.log)
        while True:
            size, kind = struct.unpack(">HB", self._recv(conn, 3))
            payload = self._recv(conn, size - 3) if size > 3 else b""
            with self._lock:
                answer = session.handle(kind, payload)
            conn.send(answer)

    def _claim_input(self, name: str, session: object) -> bool:
        owner = self._input_owner.get(name)
        if owner is not None and owner is not session:
            return False
        self._input_owner[name] = session
        return True

    def _inputs(self, values: dict[str, Any]) -> None:
        for name, value in values.items():
            self.input_times[name] = self.t
            if name.startswith("input_int_register_"):
                self.in_int[int(name.rsplit("_", 1)[1])] = int(value)
            elif name.startswith("input_double_register_"):
                self.in_double[int(name.rsplit("_", 1)[1])] = float(value)
        if values.get("speed_slider_mask") == 1 and "speed_slider_fraction" in values:
            fraction = float(values["speed_slider_fraction"])
            if math.isfinite(fraction):
                self.slider = min(max(fraction, 0.0), 1.0)
                self._event("slider", fraction=self.slider)

    def _chunks(self, conn: _Conn, size: int) -> Iterator[bytes]:
        """What a client sends, until it closes or the emulator stops."""
        while True:
            try:
                chunk = conn.sock.recv(size)
            except TimeoutError:
                if self._stop.is_set() or not conn.alive:
                    return
                continue
            if not chunk:
                return
            yield chunk

    def _serve_script(self, conn: _Conn) -> None:
        conn.send(version_message(self._t_us(), self.version))
        pending = ""
        for chunk in self._chunks(conn, 65536):
            programs, pending = split_programs(pending + chunk.decode(errors="replace"))
            for text in programs:
                error = self._load(text, conn.kind)
                if error:
                    conn.send(runtime_exception(self._t_us(), 1, error))

    def _serve_dashboard(self, conn: _Conn) -> None:
        conn.send((GREETING + "\n").encode())
        buffer = b""
        for chunk in self._chunks(conn, 4096):
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                command = line.decode(errors="replace").strip()
                with self._lock:
                    self.dashboard_log.append(command)
                    answer = reply(command, self._dashboard_view(), self._unlock, self._act)
                conn.send((answer + "\n").encode())
                if command.lower() == "quit":
                    return

    def _dashboard_view(self) -> DashboardView:
        return DashboardView(
            self.robot_mode,
            self.safety_mode,
            self.runtime_state,
            self.program_name,
            self.remote_control,
            self.version,
            self.model_name,
            "20235500001",
        )

    def _unlock(self) -> bool:
        if self.safety_mode != SAFETY_PROTECTIVE_STOP or self.t - self.t_safety < 5.0:
            return False
        self.safety_mode, self.safety_bits = SAFETY_NORMAL, BIT_NORMAL
        self._event("protective_stop_unlocked")
        return True

    def _act(self, command: str) -> None:
        if command in ("stop", "pause") and self.running:
            self._abort(f"dashboard {command}")
        elif command == "power off":
            self._abort("power off")
            self.robot_mode = ROBOT_POWER_OFF
        elif command == "brake release" and self.safety_mode == SAFETY_NORMAL:
            self.robot_mode = ROBOT_RUNNING

    # --------------------------------------------------------------- programs
    def _load(self, text: str, port: str) -> str | None:
        """Compile and start a program; the error text when the controller refuses it."""
        with self._lock:
            record: dict[str, Any] = {
                "t": self.t,
                "wall": time.monotonic(),
                "port": port,
                "text": text,
                "q": self.arm.q,
                "qd": self.arm.qd,
                "accepted": False,
                "error": None,
            }
            self.programs.append(record)
            refusal = self._refusal()
            if refusal is None:
                try:
                    program = compile_program(text)
                except ScriptError as exc:
                    refusal = f"compile error: {exc}"
            if refusal is not None:
                record["error"] = refusal
                self._event("program_refused", error=refusal)
                return refusal
            record["accepted"] = True
            record["name"] = program.name
            if self.running:
                self._event("program_replaced", old=self.running.program.name)
            self.watchdogs.clear()
            self.running = _Running(program)
            self.program_name = program.name
            self.runtime_state = RUNTIME_PLAYING
            self._event("program_start", name=program.name)
            self._run_program()
            return None

    def _refusal(self) -> str | None:
        if not self.remote_control:
            return "the robot is in local control: enable remote control on the pendant"
        if self.safety_mode != SAFETY_NORMAL:
            return f"cannot start a program in safety mode {self.safety_mode}"
        if self.robot_mode != ROBOT_RUNNING:
            return f"cannot start a program in robot mode {self.robot_mode}"
        return None

    def _run_program(self) -> None:
        run = self.running
        while run is not None and run is self.running:
            if run.waiting == "motion":
                if self.arm.moving:
                    return
                run.waiting = ""
                run.pc += 1
            elif run.waiting == "sleep":
                if self.t < run.sleep_until:
                    self._release_inherited(run)
                    return
                run.waiting = ""
                run.pc += 1
            if run.pc >= len(run.program.statements):
                self._release_inherited(run)
                self._finish(run)
                return
            self._execute(run, run.program.statements[run.pc])
            if not run.waiting:
                run.pc += 1

    def _release_inherited(self, run: _Running) -> None:
        """A program that has not moved yet stops the motion the replaced program left."""
        if not run.owns_motion and isinstance(self.arm.segment, MoveSegment):
            self.arm.stopj(self.program_stop_decel)
            run.owns_motion = True

    def _execute(self, run: _Running, stmt: Statement) -> None:
        if stmt.name == "movej":
            q, a, v, t = movej_target(stmt)
            self.arm.movej(q, a, t, v)
            run.owns_motion = True
            run.waiting = "motion"
            seg = self.arm.segment
            duration = seg.profile.duration if isinstance(seg, MoveSegment) else 0.0
            self._event("movej", q=q, a=a, t=t, planned=duration, q0=self.arm.q, qd0=self.arm.qd)
        elif stmt.name == "stopj":
            a = float(bind(stmt, {})["a"])
            self._event("stopj", a=a, q0=self.arm.q, qd0=self.arm.qd)
            self.arm.stopj(a)
            run.owns_motion = True
            run.waiting = "motion"
        elif stmt.name == "rtde_set_watchdog":
            b = bind(stmt, {"action": "ignore"})
            name, freq = str(b["variable_name"]), float(b["min_frequency"])
            self.watchdogs[name] = (freq, str(b["action"]), self.t)
        elif stmt.name == "write_output_integer_register":
            b = bind(stmt, {})
            self.out_int[int(b["address"])] = int(b["value"])
        elif stmt.name == "sleep":
            run.sleep_until = self.t + float(bind(stmt, {})["t"])
            run.waiting = "sleep"
        elif stmt.name == "textmsg":
            self._event("textmsg", text=" ".join(str(a) for a in stmt.args))

    def _finish(self, run: _Running) -> None:
        self.running = None
        self.watchdogs.clear()
        self.runtime_state = RUNTIME_STOPPED
        self._event("program_end", name=run.program.name, q=self.arm.q)

    def _abort(self, reason: str, decel: float | None = None) -> None:
        """Stop the running program; the arm brakes at `decel`."""
        self.arm.stopj(decel or self.program_stop_decel)
        if self.running:
            self._event("program_aborted", name=self.running.program.name, reason=reason)
        self.running = None
        self.watchdogs.clear()
        self.runtime_state = RUNTIME_STOPPED

    def _safety_stop(self, mode: int, bits: int, reason: str) -> None:
        self._event("safety_stop", mode=mode, reason=reason, q=self.arm.q, qd=self.arm.qd)
        self._abort(f"safety mode {mode}", self.protective_stop_decel)
        self.safety_mode = mode
        self.safety_bits = bits | BIT_STOPPED_BY_SAFETY
        self.t_safety = self.t

    def _check_watchdogs(self) -> None:
        for name, (freq, action, armed) in list(self.watchdogs.items()):
            last = max(self.input_times.get(name, -math.inf), armed)
            if freq > 0 and self.t - last > 1.0 / freq and action != "ignore":
                self._event("watchdog", variable=name, action=action, silent_s=self.t - last)
                self._abort(f"RTDE watchdog on {name}")
                if action == "pause":
                    self.runtime_state = RUNTIME_PAUSED

    # ------------------------------------------------------------------ ticking
    def _tick_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.dt
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                next_t = time.monotonic()
            with self._lock:
                self._tick()
                packages = self._outputs()
            for conn, data in packages:
                conn.send(data)

    def _tick(self) -> None:
        self.ticks += 1
        self.t = self.ticks * self.dt
        fraction = self.slider * self.speed_scaling
        finished = self.arm.step(self.dt, fraction)
        if finished:
            self._event("motion_done", q=self.arm.q)
        self._check_watchdogs()
        if self.running is not None:
            self._run_program()

    def _outputs(self) -> list[tuple[_Conn, bytes]]:
        out: list[tuple[_Conn, bytes]] = []
        if self.ticks % 50 == 0:
            msg = robot_state_message(self._mode_data())
            out.extend((c, msg) for c in self._conns if c.kind in ("primary", "secondary"))
        if self.t < self.stalled_until:
            return out
        cache: dict[str, object] = {}
        for conn, session in self._sessions.items():
            recipe = session.output
            if not session.started or recipe is None:
                continue
            every = max(1, round((1.0 / self.dt) / recipe.frequency))
            if self.ticks % every:
                continue
            for name in recipe.names:
                if name not in cache:
                    cache[name] = self._field(name)
            values = {n: cache[n] for n in recipe.names}
            out.append((conn, rtde.pack(rtde.U, recipe.encode(values))))
        return out

    def _mode_data(self) -> ModeData:
        return ModeData(
            self._t_us(),
            self.robot_mode == ROBOT_RUNNING,
            bool(self.safety_bits & BIT_ESTOP),
            bool(self.safety_bits & BIT_PROTECTIVE),
            self.runtime_state == RUNTIME_PLAYING,
            self.robot_mode,
            self.slider,
            self.speed_scaling,
        )

    def _field(self, name: str) -> object:
        arm = self.arm
        values: dict[str, Callable[[], object]] = {
            "timestamp": lambda: self.t,
            "actual_q": lambda: arm.q,
            "actual_qd": lambda: arm.qd,
            "target_q": lambda: arm.q,
            "target_qd": lambda: arm.qd,
            "speed_scaling": lambda: self.speed_scaling,
            "target_speed_fraction": lambda: self.slider,
            "robot_mode": lambda: self.robot_mode,
            "joint_mode": lambda: (253,) * 6,
            "safety_mode": lambda: self.safety_mode,
            "safety_status": lambda: self.safety_mode,
            "safety_status_bits": lambda: self.safety_bits,
            "runtime_state": lambda: self.runtime_state,
            "robot_status_bits": lambda: (
                (1 if self.robot_mode == ROBOT_RUNNING else 0)
                | (2 if self.runtime_state == RUNTIME_PLAYING else 0)
            ),
            "actual_momentum": lambda: 0.0,
            "actual_main_voltage": lambda: 48.0,
            "actual_robot_voltage": lambda: 48.0,
            "payload": lambda: 0.0,
            "joint_temperatures": lambda: (30.0,) * 6,
            "actual_execution_time": lambda: 0.1,
            "script_control_line": lambda: self.running.pc + 1 if self.running else 0,
        }
        if name in values:
            return values[name]()
        if name.startswith("output_int_register_"):
            return self.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return self.out_double[int(name.rsplit("_", 1)[1])]
        if name.startswith("input_int_register_"):
            return self.in_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("input_double_register_"):
            return self.in_double[int(name.rsplit("_", 1)[1])]
        kind = rtde.OUTPUT_FIELDS[name]
        width = len(rtde.FORMATS[kind])
        zero: object = 0.0 if "D" in kind else 0
        return (zero,) * width if width > 1 else zero

    def _t_us(self) -> int:
        return int(self.t * 1e6)

    def _event(self, kind: str, **detail: Any) -> None:
        self.events.append(Event(self.t, kind, detail, time.monotonic()))
        if len(self.events) > 20000:
            del self.events[:10000]


# ------------------------------------------------------------------ child process
class EmulatorProcess:
    """The emulator in a child Python process, with the same fault-injection methods.

    The child is `python -m fencekit_tools.ursim.emulator HOST OPTIONS_JSON`; calls travel as
    JSON lines over its stdin/stdout, so tuples come back as lists.
    """

    def __init__(self, host: str | None = None, **options: Any):
        self.host = host or loopback_host()
        self.options = options
        self._proc: subprocess.Popen[str] | None = None
        self._replies: queue.Queue[str | None] = queue.Queue()
        self._lock = threading.Lock()

    def start(self, timeout: float = 20.0) -> EmulatorProcess:
        self._proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "fencekit_tools.ursim.emulator",
                self.host,
                json.dumps(self.options),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        threading.Thread(target=self._read, args=(self._proc,), daemon=True).start()
        try:
            status, detail = self._reply(timeout)
        except (TimeoutError, EOFError) as exc:
            self.stop()
            raise OSError(f"UR emulator on {self.host} did not start: {exc}") from exc
        if status != "ready":
            self.stop()
            raise OSError(str(detail))
        return self

    def _read(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self._replies.put(line)
        self._replies.put(None)

    def _reply(self, timeout: float) -> tuple[str, Any]:
        try:
            line = self._replies.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError(f"no answer from the UR emulator within {timeout} s") from None
        if line is None:
            raise EOFError("the UR emulator process exited")
        status, value = json.loads(line)
        return str(status), value

    def call(self, method: str, *args: Any, timeout: float = 10.0) -> Any:
        proc = self._proc
        if proc is None or proc.stdin is None:
            raise RuntimeError("emulator process is not running")
        with self._lock:
            proc.stdin.write(json.dumps([method, list(args)]) + "\n")
            proc.stdin.flush()
            status, value = self._reply(timeout)
        if status != "ok":
            raise RuntimeError(f"emulator {method} failed: {value}")
        return value

    def stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        with contextlib.suppress(OSError, ValueError):
            assert proc.stdin is not None
            proc.stdin.write(json.dumps(["stop", []]) + "\n")
            proc.stdin.close()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=2.0)

    def __enter__(self) -> EmulatorProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def snapshot(self) -> dict[str, Any]:
        return self.call("snapshot")

    def history(self, since: int = 0) -> dict[str, Any]:
        return self.call("history", since)

    def drop_connections(self, refuse_for_s: float = 0.0) -> int:
        return self.call("drop_connections", refuse_for_s)

    def stall_outputs(self, seconds: float | None = None) -> None:
        self.call("stall_outputs", seconds)

    def resume_outputs(self) -> None:
        self.call("resume_outputs")

    def protective_stop(self, reason: str = "injected") -> None:
        self.call("protective_stop", reason)

    def emergency_stop(self, reason: str = "injected") -> None:
        self.call("emergency_stop", reason)

    def set_remote_control(self, enabled: bool) -> None:
        self.call("set_remote_control", enabled)

    def wait_for(
        self, predicate: Callable[[dict[str, Any]], bool], timeout: float, poll: float = 0.02
    ) -> dict[str, Any]:
        """Poll snapshots until `predicate` holds; TimeoutError with the last one otherwise."""
        deadline = time.monotonic() + timeout
        while True:
            snap = self.snapshot()
            if predicate(snap):
                return snap
            if time.monotonic() > deadline:
                raise TimeoutError(f"condition not met within {timeout} s; last state {snap}")
            time.sleep(poll)


def _child_main(host: str, options: dict[str, Any]) -> None:
    """Serve the emulator; read JSON calls from stdin until 'stop' or EOF."""
    out = sys.stdout
    sys.stdout = sys.stderr
    try:
        emu = URControllerEmulator(host, **options).start()
    except Exception as exc:
        out.write(json.dumps(["error", f"{type(exc).__name__}: {exc}"]) + "\n")
        out.flush()
        return
    out.write(json.dumps(["ready", None]) + "\n")
    out.flush()
    try:
        for line in sys.stdin:
            method, args = json.loads(line)
            if method == "stop":
                break
            try:
                answer = ["ok", getattr(emu, method)(*args)]
            except Exception as exc:
                answer = ["error", f"{type(exc).__name__}: {exc}"]
            out.write(json.dumps(answer) + "\n")
            out.flush()
    finally:
        emu.stop()


@contextlib.contextmanager
def emulator(host: str | None = None, **options: Any) -> Iterator[EmulatorProcess]:
    """An EmulatorProcess that is stopped on exit, whatever happens."""
    proc = EmulatorProcess(host, **options)
    proc.start()
    try:
        yield proc
    finally:
        proc.stop()


def emulate_ur_command() -> Any:
    """The `emulate-ur` click command: serve an emulated UR16e until interrupted."""
    import click

    @click.command("emulate-ur")
    @click.option("--host", default="127.0.0.2", show_default=True, help="Loopback address.")
    @click.option("--local-control", is_flag=True, help="Refuse network programs (remote off).")
    def command(host: str, local_control: bool) -> None:
        """Run a UR controller emulator (RTDE, dashboard, script ports) on HOST."""
        if not host.startswith("127."):
            raise click.BadParameter("the emulator binds loopback addresses (127.x.y.z) only")
        try:
            emu = URControllerEmulator(host, remote_control=not local_control).start()
        except OSError as exc:
            raise click.ClickException(str(exc)) from exc
        ports = ", ".join(f"{k} {v}" for k, v in emu.ports.items())
        with contextlib.suppress(KeyboardInterrupt):  # a Ctrl-C as soon as the banner is out
            try:
                click.echo(f"UR emulator on {host}: {ports}. Ctrl-C to stop.")
                emu.serve_forever()
            finally:
                emu.stop()
        click.echo("UR emulator stopped.")

    return command


@hookimpl
def register_commands(cli: Any) -> None:
    cli.add_command(emulate_ur_command())


if __name__ == "__main__":
    _child_main(sys.argv[1], json.loads(sys.argv[2]) if len(sys.argv) > 2 else {})
