"""The URScript subset the emulator runs, and the primary/secondary interface framing.

A client sends script text to port 30001 or 30002: either a `def name(): ... end`
program or single statements, one per line, each its own program. A new program
replaces the running one, as on a controller. The emulator understands exactly the
statements fencekit sends (movej, stopj, rtde_set_watchdog,
write_output_integer_register, textmsg, sleep); anything else is a compile error,
reported back as a runtime-exception robot message and not executed.

Outgoing messages (big-endian): int32 length (incl. header), uint8 type. On connect a
robot message (type 20) of kind VERSION (3); every 100 ms a robot state message
(type 16) holding one robot mode data sub-package (type 0).
"""

from __future__ import annotations

import ast
import struct
from dataclasses import dataclass, field
from typing import Any

from .motion import Vector, vec

ROBOT_STATE = 16
ROBOT_MESSAGE = 20
MSG_VERSION = 3
MSG_RUNTIME_EXCEPTION = 10
SOURCE_CONTROLLER = -2

WATCHDOG_ACTIONS = ("ignore", "pause", "stop")


class ScriptError(ValueError):
    """A program the emulator cannot compile; the message is what the controller reports."""


@dataclass(frozen=True)
class Statement:
    name: str
    args: tuple[Any, ...]
    kwargs: dict[str, Any] = field(default_factory=dict)
    line: int = 1


@dataclass(frozen=True)
class Program:
    name: str
    statements: tuple[Statement, ...]
    text: str


SIGNATURES: dict[str, tuple[str, ...]] = {
    "movej": ("q", "a", "v", "t", "r"),
    "stopj": ("a",),
    "rtde_set_watchdog": ("variable_name", "min_frequency", "action"),
    "write_output_integer_register": ("address", "value"),
    "textmsg": ("s1", "s2"),
    "sleep": ("t",),
}


def split_programs(buffer: str) -> tuple[list[str], str]:
    """Complete programs in `buffer` and the unfinished rest."""
    programs: list[str] = []
    lines = buffer.split("\n")
    rest = lines.pop()
    block: list[str] = []
    for line in lines:
        stripped = line.strip()
        if block:
            block.append(line)
            if stripped == "end":
                programs.append("\n".join(block))
                block = []
        elif stripped.startswith(("def ", "sec ")):
            block.append(line)
        elif stripped:
            programs.append(stripped)
    pending = "\n".join([*block, rest]) if block else rest
    return programs, pending


def compile_program(text: str) -> Program:
    """Parse one program; ScriptError names the first line it cannot run."""
    lines = text.split("\n")
    name = "<unnamed>"
    body = lines
    first = lines[0].strip()
    if first.startswith(("def ", "sec ")):
        header = first[4:].strip()
        if not header.endswith("():"):
            raise ScriptError(f"line 1: program header must be 'def name():', got {first!r}")
        name = header[:-3].strip()
        if lines[-1].strip() != "end":
            raise ScriptError(f"program {name} has no 'end'")
        body = lines[1:-1]
    statements = []
    for number, raw in enumerate(body, start=2 if name != "<unnamed>" else 1):
        line = raw.split("#", 1)[0].strip()
        if line:
            statements.append(_statement(line, number))
    return Program(name, tuple(statements), text)


def _statement(line: str, number: int) -> Statement:
    try:
        node = ast.parse(line, mode="eval").body
    except SyntaxError as exc:
        raise ScriptError(f"line {number}: syntax error in {line!r}") from exc
    if not isinstance(node, ast.Call) or not isinstance(node.func, ast.Name):
        raise ScriptError(f"line {number}: not a function call: {line!r}")
    fname = node.func.id
    if fname not in SIGNATURES:
        raise ScriptError(f"line {number}: {fname}() is not supported by the emulator")
    try:
        args = tuple(ast.literal_eval(a) for a in node.args)
        kwargs = {k.arg or "": ast.literal_eval(k.value) for k in node.keywords}
    except ValueError as exc:
        raise ScriptError(f"line {number}: arguments of {fname}() must be literals") from exc
    allowed = SIGNATURES[fname]
    if len(args) > len(allowed) or any(k not in allowed for k in kwargs):
        raise ScriptError(f"line {number}: bad arguments to {fname}(): {line!r}")
    stmt = Statement(fname, args, kwargs, number)
    _check(stmt)
    return stmt


def bind(stmt: Statement, defaults: dict[str, Any]) -> dict[str, Any]:
    """Positional + keyword arguments by parameter name, defaults filled in."""
    names = SIGNATURES[stmt.name]
    bound = dict(defaults)
    bound.update(dict(zip(names, stmt.args, strict=False)))
    bound.update(stmt.kwargs)
    return bound


MOVEJ_DEFAULTS: dict[str, Any] = {"a": 1.4, "v": 1.05, "t": 0.0, "r": 0.0}


def _check(stmt: Statement) -> None:
    where = f"line {stmt.line}: {stmt.name}()"
    if stmt.name == "movej":
        b = bind(stmt, MOVEJ_DEFAULTS)
        try:
            vec(b.get("q", ()))
        except (TypeError, ValueError) as exc:
            raise ScriptError(f"{where}: q must be a list of 6 joint angles") from exc
        for key in ("a", "v", "t"):
            if not isinstance(b[key], int | float) or b[key] < 0:
                raise ScriptError(f"{where}: {key} must be a number >= 0")
        if float(b["a"]) <= 0:
            raise ScriptError(f"{where}: a must be > 0")
    elif stmt.name == "stopj":
        a = bind(stmt, {}).get("a")
        if not isinstance(a, int | float) or a <= 0:
            raise ScriptError(f"{where}: a must be a number > 0")
    elif stmt.name == "rtde_set_watchdog":
        b = bind(stmt, {"action": "ignore"})
        freq = b.get("min_frequency")
        if not isinstance(b.get("variable_name"), str) or not isinstance(freq, int | float):
            raise ScriptError(f"{where}: needs a variable name and a min frequency")
        if b["action"] not in WATCHDOG_ACTIONS:
            raise ScriptError(f"{where}: action must be one of {WATCHDOG_ACTIONS}")
    elif stmt.name == "write_output_integer_register":
        b = bind(stmt, {})
        if not isinstance(b.get("address"), int) or not isinstance(b.get("value"), int):
            raise ScriptError(f"{where}: needs an integer address and value")
        if not 0 <= int(b["address"]) <= 47:
            raise ScriptError(f"{where}: address must be in 0..47")


def movej_target(stmt: Statement) -> tuple[Vector, float, float, float]:
    """(q, a, v, t) of a checked movej."""
    b = bind(stmt, MOVEJ_DEFAULTS)
    return vec(b["q"]), float(b["a"]), float(b["v"]), float(b["t"])


def _message(kind: int, body: bytes) -> bytes:
    return struct.pack(">iB", 5 + len(body), kind) + body


def version_message(t_us: int, version: tuple[int, int, int, int]) -> bytes:
    """Robot message VERSION, sent once when a client connects."""
    project = b"URControl"
    body = struct.pack(">QbB", t_us, SOURCE_CONTROLLER, MSG_VERSION)
    body += struct.pack(">B", len(project)) + project
    body += struct.pack(">BBii", version[0], version[1], version[2], version[3])
    body += b"01-01-2024, 12:00:00"
    return _message(ROBOT_MESSAGE, body)


def runtime_exception(t_us: int, line: int, text: str) -> bytes:
    """Robot message RUNTIME_EXCEPTION: how a controller reports a script it cannot run."""
    body = struct.pack(">QbBii", t_us, SOURCE_CONTROLLER, MSG_RUNTIME_EXCEPTION, line, 0)
    return _message(ROBOT_MESSAGE, body + text.encode()[:1000])


@dataclass(frozen=True)
class ModeData:
    t_us: int
    power_on: bool
    emergency_stopped: bool
    protective_stopped: bool
    program_running: bool
    robot_mode: int
    speed_fraction: float
    speed_scaling: float


def robot_state_message(m: ModeData) -> bytes:
    """Robot state with one robot mode data sub-package (type 0)."""
    sub = struct.pack(
        ">Q???????BBdddB",
        m.t_us,
        True,
        True,
        m.power_on,
        m.emergency_stopped,
        m.protective_stopped,
        m.program_running,
        False,
        m.robot_mode,
        0,
        m.speed_fraction,
        m.speed_scaling,
        1.0,
        0,
    )
    return _message(ROBOT_STATE, struct.pack(">iB", 5 + len(sub), 0) + sub)


def parse_messages(buffer: bytes) -> tuple[list[tuple[int, bytes]], bytes]:
    """Complete (type, body) messages in `buffer` and the unfinished rest."""
    out = []
    while len(buffer) >= 5:
        length, kind = struct.unpack(">iB", buffer[:5])
        if length < 5 or length > 1 << 20:
            raise ValueError(f"bad primary-interface message length {length}")
        if len(buffer) < length:
            break
        out.append((kind, buffer[5:length]))
        buffer = buffer[length:]
    return out, buffer
