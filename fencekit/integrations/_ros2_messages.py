"""The ROS 2 messages fencekit publishes, as Cyclone DDS IDL types with rmw's names.

Each is written out from its ROS 2 `.msg` definition (std_msgs, builtin_interfaces) with a
`class` statement: the `cyclonedds` binding announces a class made with plain `type()`
under its Python name instead of `typename`, and then no ROS 2 node matches it. A field's
IDL type is the one rosidl maps the `.msg` type to (string -> string, int16 -> int16,
float64 -> double, int32 -> long, uint32 -> unsigned long); all are final structs in plain
CDR, as rmw writes them. Imported only when a run publishes on a graph. No
`from __future__ import annotations` here: the binding reads the field types at run time.
"""

from dataclasses import dataclass

from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import float64, int16, int32, uint32


@dataclass
class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    """std_msgs/msg/String: `string data`."""

    data: str


@dataclass
class Int16(IdlStruct, typename="std_msgs::msg::dds_::Int16_"):
    """std_msgs/msg/Int16: `int16 data`."""

    data: int16


@dataclass
class Float64(IdlStruct, typename="std_msgs::msg::dds_::Float64_"):
    """std_msgs/msg/Float64: `float64 data`."""

    data: float64


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    """builtin_interfaces/msg/Time: `int32 sec`, `uint32 nanosec`."""

    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    """std_msgs/msg/Header: `builtin_interfaces/Time stamp`, `string frame_id`."""

    stamp: Time
    frame_id: str
