"""sensor_msgs/msg/Image as a Cyclone DDS IDL type with rmw's name, read as raw CDR.

The declaration (from sensor_msgs/msg/Image.msg) is what the binding announces, so writers
of the ROS 2 type match; `deserialize` is replaced so that a sample stays the CDR bytes the
reader got (`RawImage.payload`), which `ros2_image.parse_image` reads without building a
Python list of every pixel byte. No `from __future__ import annotations`: the binding reads
the field types at run time.
"""

from dataclasses import dataclass
from typing import Any

from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import sequence, uint8, uint32

from fencekit.integrations._ros2_messages import Header  # the one std_msgs/Header


@dataclass
class RawImage:
    """One received sample, undecoded."""

    payload: bytes


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]  # type: ignore[type-arg]  # the binding types `sequence` bare

    @classmethod
    def deserialize(cls, data: bytes, has_header: bool = True, **_: Any) -> Any:  # type: ignore[override]
        return RawImage(bytes(data))
