"""The RTDE wire protocol (port 30004) as a UR controller speaks it, protocol versions 1 and 2.

Every package: uint16 size (header included), uint8 type, payload, big-endian.
Types: 'V' request protocol version, 'v' get URControl version, 'M' text message,
'O' setup outputs, 'I' setup inputs, 'S' start, 'P' pause, 'U' data package.
Field names and types follow UR's RTDE guide; a name the controller does not know is
answered NOT_FOUND, an input another client owns IN_USE, and either makes recipe id 0.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

V, v_, M, O_, I_, S, P, U = (ord(c) for c in "VvMOISPU")
TYPE_NAMES = {V: "V", v_: "v", M: "M", O_: "O", I_: "I", S: "S", P: "P", U: "U"}

FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "ddd",
    "VECTOR6D": "dddddd",
    "VECTOR6INT32": "iiiiii",
    "VECTOR6UINT32": "IIIIII",
}

_V6 = "VECTOR6D"
OUTPUT_FIELDS: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": _V6,
    "target_qd": _V6,
    "target_qdd": _V6,
    "target_current": _V6,
    "target_moment": _V6,
    "actual_q": _V6,
    "actual_qd": _V6,
    "actual_current": _V6,
    "actual_current_window": _V6,
    "joint_control_output": _V6,
    "actual_TCP_pose": _V6,
    "actual_TCP_speed": _V6,
    "actual_TCP_force": _V6,
    "target_TCP_pose": _V6,
    "target_TCP_speed": _V6,
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": _V6,
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": _V6,
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE",
    "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": _V6,
    "script_control_line": "UINT32",
    "ft_raw_wrench": _V6,
    "joint_position_deviation_ratio": "DOUBLE",
    "collision_detection_ratio": "DOUBLE",
    "time_scale_source": "UINT32",
}
for _i in range(48):
    OUTPUT_FIELDS[f"output_int_register_{_i}"] = "INT32"
    OUTPUT_FIELDS[f"output_double_register_{_i}"] = "DOUBLE"
    OUTPUT_FIELDS[f"input_int_register_{_i}"] = "INT32"
    OUTPUT_FIELDS[f"input_double_register_{_i}"] = "DOUBLE"

INPUT_FIELDS: dict[str, str] = {
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": _V6,
}
for _i in range(48):
    INPUT_FIELDS[f"input_int_register_{_i}"] = "INT32"
    INPUT_FIELDS[f"input_double_register_{_i}"] = "DOUBLE"
for _i in range(64, 128):
    INPUT_FIELDS[f"input_bit_register_{_i}"] = "BOOL"


def pack(kind: int, payload: bytes = b"") -> bytes:
    """One package: header + payload."""
    return struct.pack(">HB", 3 + len(payload), kind) + payload


def text_message(message: str, source: str = "RTDE", level: int = 3, version: int = 2) -> bytes:
    """An 'M' package; levels 0 exception, 1 error, 2 warning, 3 info."""
    body = message.encode()[:250]
    if version < 2:
        return pack(M, struct.pack(">B", level) + body)
    src = source.encode()[:250]
    return pack(
        M, struct.pack(">B", len(body)) + body + struct.pack(">B", len(src)) + src + bytes([level])
    )


@dataclass
class Recipe:
    recipe_id: int
    names: list[str]
    types: list[str]
    frequency: float = 0.0

    @property
    def fmt(self) -> str:
        return ">" + "".join(FORMATS[t] for t in self.types)

    def encode(self, values: dict[str, Any]) -> bytes:
        flat: list[object] = []
        for name, kind in zip(self.names, self.types, strict=True):
            value = values[name]
            if kind.startswith("VECTOR"):
                flat.extend(value)
            else:
                flat.append(value)
        return struct.pack(">B", self.recipe_id) + struct.pack(self.fmt, *flat)

    def decode(self, payload: bytes) -> dict[str, Any]:
        raw = struct.unpack(self.fmt, payload)
        out: dict[str, Any] = {}
        pos = 0
        for name, kind in zip(self.names, self.types, strict=True):
            width = len(FORMATS[kind])
            out[name] = raw[pos] if width == 1 else tuple(raw[pos : pos + width])
            pos += width
        return out


InputSink = Callable[[dict[str, Any]], None]
OwnerCheck = Callable[[str, object], bool]


@dataclass
class RtdeSession:
    """One client's protocol state; the server thread feeds it packages, it returns replies."""

    supported_versions: tuple[int, ...]
    controller_version: tuple[int, int, int, int]
    claim_input: OwnerCheck
    on_inputs: InputSink
    protocol: int = 1
    output: Recipe | None = None
    inputs: dict[int, Recipe] = field(default_factory=dict)
    started: bool = False
    log: list[str] = field(default_factory=list)

    def handle(self, kind: int, payload: bytes) -> bytes:
        self.log.append(TYPE_NAMES.get(kind, f"?{kind}"))
        handler = {
            V: self._version,
            v_: self._urcontrol,
            O_: self._setup_outputs,
            I_: self._setup_inputs,
            S: self._start,
            P: self._pause,
            U: self._data,
            M: self._message,
        }.get(kind)
        if handler is None:
            return self._text(f"unknown package type {kind}", level=1)
        return handler(payload)

    def _text(self, message: str, level: int = 3) -> bytes:
        return text_message(message, "RTDE", level, self.protocol)

    def _version(self, payload: bytes) -> bytes:
        if len(payload) != 2:
            return pack(V, b"\x00")
        (wanted,) = struct.unpack(">H", payload)
        ok = wanted in self.supported_versions
        if ok:
            self.protocol = wanted
        return pack(V, bytes([int(ok)]))

    def _urcontrol(self, payload: bytes) -> bytes:
        return pack(v_, struct.pack(">IIII", *self.controller_version))

    def _setup_outputs(self, payload: bytes) -> bytes:
        if self.started:
            return self._text("cannot set up outputs while synchronising", level=1)
        frequency = 125.0
        if self.protocol >= 2:
            if len(payload) < 8:
                return pack(O_, b"\x00")
            (frequency,) = struct.unpack(">d", payload[:8])
            payload = payload[8:]
        names = _names(payload)
        types = [OUTPUT_FIELDS.get(n, "NOT_FOUND") for n in names]
        valid = bool(names) and "NOT_FOUND" not in types and 0 < frequency <= 500
        recipe_id = 1 if valid else 0
        self.output = Recipe(recipe_id, names, types, frequency) if valid else None
        body = ",".join(types).encode()
        return pack(O_, (bytes([recipe_id]) if self.protocol >= 2 else b"") + body)

    def _setup_inputs(self, payload: bytes) -> bytes:
        if self.started:
            return self._text("cannot set up inputs while synchronising", level=1)
        names = _names(payload)
        types = [INPUT_FIELDS.get(n, "NOT_FOUND") for n in names]
        for i, name in enumerate(names):
            if types[i] != "NOT_FOUND" and not self.claim_input(name, self):
                types[i] = "IN_USE"
        valid = bool(names) and all(t in FORMATS for t in types)
        recipe_id = 0
        if valid:
            recipe_id = len(self.inputs) + 1
            if recipe_id > 255:
                return pack(I_, b"\x00" + b"TOO_MANY_RECIPES")
            self.inputs[recipe_id] = Recipe(recipe_id, names, types)
        return pack(I_, bytes([recipe_id]) + ",".join(types).encode())

    def _start(self, payload: bytes) -> bytes:
        self.started = True
        return pack(S, b"\x01")

    def _pause(self, payload: bytes) -> bytes:
        self.started = False
        return pack(P, b"\x01")

    def _data(self, payload: bytes) -> bytes:
        if not payload:
            return self._text("empty data package", level=1)
        recipe = self.inputs.get(payload[0])
        if recipe is None:
            return self._text(f"input recipe {payload[0]} is not set up", level=1)
        try:
            values = recipe.decode(payload[1:])
        except struct.error:
            return self._text(f"data package for recipe {payload[0]} has the wrong size", 1)
        self.on_inputs(values)
        return b""

    def _message(self, payload: bytes) -> bytes:
        return b""


def _names(payload: bytes) -> list[str]:
    text = payload.decode(errors="replace")
    return [n.strip() for n in text.split(",") if n.strip()]
