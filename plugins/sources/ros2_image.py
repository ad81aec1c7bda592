"""A live ROS 2 camera topic (`sensor_msgs/msg/Image`) as a source, over DDS without rclpy.

It joins the graph as fencekit's publisher does (fencekit/integrations/ros2.py: the
`cyclonedds` binding, rmw's names, loopback unless `interface` names one) and reads the
newest image of one topic. A frame's capture time is the message's `header.stamp` (the
camera driver's wall clock) mapped onto `time.monotonic()` by the offset between the two
clocks read at receipt; with `time: receipt` it is the receipt time instead (docs/ROS.md).
"""

from __future__ import annotations

import struct
import time
from typing import Any, Literal

from pydantic import Field, field_validator

from fencekit.integrations.ros2 import (
    MAX_DOMAIN_ID,
    Ros2Config,
    dds_config,
    dds_topic,
    interface_name,
    ros_name,
)
from fencekit.plugin import (
    FencekitError,
    Frame,
    PluginSettings,
    Register,
    Source,
    StageFault,
    hookimpl,
)

NS = 1_000_000_000
ENCODINGS: dict[str, int] = {"bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4, "mono8": 1}
"""The 8-bit encodings read, with their channels; others are refused, naming the encoding."""
MAX_SIDE = 16384


class Ros2ImageSettings(PluginSettings):
    topic: str = Field(description="absolute ROS 2 topic of sensor_msgs/msg/Image")
    domain_id: int = Field(0, ge=0, le=MAX_DOMAIN_ID, description="the graph's ROS_DOMAIN_ID")
    interface: str | None = Field(
        None, description="null = loopback only; a network interface name or IPv4 address"
    )
    fps: float = Field(30.0, gt=0, le=1000, allow_inf_nan=False, description="nominal rate")
    timeout_s: float = Field(
        1.0,
        gt=0,
        le=60,
        allow_inf_nan=False,
        description="a read that gets no image for this long fails (the source is reopened)",
    )
    time: Literal["stamp", "receipt"] = Field(
        "stamp",
        description="capture time from header.stamp (mapped to the monotonic clock) "
        "or the time fencekit received the image",
    )

    @field_validator("topic")
    @classmethod
    def _ros_topic(cls, topic: str) -> str:
        return ros_name(topic)

    @field_validator("interface")
    @classmethod
    def _interface(cls, interface: str | None) -> str | None:
        return None if interface is None else interface_name(interface)


def parse_image(payload: bytes) -> tuple[int, int, int, str, int, memoryview]:
    """(stamp ns, height, width, encoding, step, data) from a serialized Image_ sample.

    Read here rather than by the binding, which builds a Python list of every byte of
    `data` (tens of ms for a 720p frame); this takes the pixels as a view. Plain CDR
    (XCDR1, what rmw writes) and XCDR2 lay this final struct out alike: it has no member
    aligned to 8.
    """
    view = memoryview(payload)
    if len(view) < 4 or view[1] not in (0, 1, 6, 7):
        raise ValueError("not a plain CDR sample")
    order = "<" if view[1] & 1 else ">"
    body = view[4:]
    pos = 0

    def align(n: int) -> None:
        nonlocal pos
        pos += -pos % n

    def u32() -> int:
        nonlocal pos
        align(4)
        (value,) = struct.unpack_from(order + "I", body, pos)
        pos += 4
        return int(value)

    def text() -> str:
        nonlocal pos
        n = u32()
        raw = bytes(body[pos : pos + n])
        pos += n
        return raw.rstrip(b"\0").decode("utf-8", "replace")

    sec = struct.unpack_from(order + "i", body, 0)[0]
    pos = 4
    nanosec = u32()
    text()  # frame_id
    height, width = u32(), u32()
    encoding = text()
    pos += 1  # is_bigendian: irrelevant for 8-bit encodings
    step = u32()
    size = u32()
    if pos + size > len(body):
        raise ValueError(f"data holds {len(body) - pos} bytes, its length says {size}")
    return sec * NS + nanosec, height, width, encoding, step, body[pos : pos + size]


def to_bgr(height: int, width: int, encoding: str, step: int, data: memoryview, where: str) -> Any:
    """An HxWx3 uint8 BGR array of its own from an Image's fields; ValueError naming `where`."""
    import cv2
    import numpy as np

    channels = ENCODINGS.get(encoding)
    if channels is None:
        raise ValueError(f"{where}: image encoding {encoding!r}; known: {', '.join(ENCODINGS)}")
    row = width * channels
    if not (1 <= height <= MAX_SIDE and 1 <= width <= MAX_SIDE) or step < row:
        raise ValueError(f"{where}: a {width}x{height} {encoding} image with step {step}")
    if len(data) < step * height:
        raise ValueError(f"{where}: {len(data)} bytes, a {width}x{height} image needs more")
    rows = np.frombuffer(data, np.uint8, step * height).reshape(height, step)[:, :row]
    pixels = rows.reshape(height, width, channels)
    if encoding == "bgr8":
        return np.array(pixels, order="C")
    code = {
        "rgb8": cv2.COLOR_RGB2BGR,
        "bgra8": cv2.COLOR_BGRA2BGR,
        "rgba8": cv2.COLOR_RGBA2BGR,
        "mono8": cv2.COLOR_GRAY2BGR,
    }[encoding]
    return cv2.cvtColor(np.ascontiguousarray(pixels), code)


class Ros2ImageSource:
    """The newest image of a ROS 2 topic, read live over DDS."""

    live = True

    def __init__(self, settings: Ros2ImageSettings):
        self.settings = settings
        self.fps = settings.fps
        self.index = 0
        self.description = f"ROS 2 topic {settings.topic} (domain {settings.domain_id})"
        self._dds: tuple[Any, ...] | None = None
        self._last_stamp = -1

    def open(self) -> None:
        try:
            from cyclonedds.core import Policy, Qos, ReadCondition, SampleState, WaitSet
            from cyclonedds.domain import Domain, DomainParticipant
            from cyclonedds.sub import DataReader
            from cyclonedds.topic import Topic
        except ImportError:
            raise FencekitError(
                "source: the ros2-image source needs the cyclonedds package "
                "(pip install 'fencekit[ros2]')"
            ) from None
        from fencekit_plugins.sources._ros2_image_type import Image

        self.close()
        s = self.settings
        wire = Ros2Config(domain_id=s.domain_id, interface=s.interface)
        domain = Domain(s.domain_id, dds_config(wire))  # kept: a dropped Domain is deleted
        participant = DomainParticipant(s.domain_id, qos=Qos(Policy.Userdata(b"enclave=/;")))
        qos = Qos(  # best effort matches a reliable camera and a SensorDataQoS one alike
            Policy.Reliability.BestEffort, Policy.History.KeepLast(1), Policy.Durability.Volatile
        )
        reader = DataReader(participant, Topic(participant, dds_topic(s.topic), Image), qos)
        waitset = WaitSet(participant)
        waitset.attach(ReadCondition(reader, SampleState.Any))
        self._dds = (domain, participant, reader, waitset)
        self.index = 0
        self._last_stamp = -1

    def read(self) -> Frame | None:
        if self._dds is None:
            raise StageFault(f"source {self.description} is not open")
        from cyclonedds.util import duration
        from fencekit_plugins.sources._ros2_image_type import RawImage

        _, _, reader, waitset = self._dds
        end = time.monotonic() + self.settings.timeout_s
        while True:
            # only images: a writer that went away shows as a sample without data
            images = [s for s in reader.take(N=16) if isinstance(s, RawImage)]
            if images:
                break
            left = end - time.monotonic()
            if left <= 0:
                raise StageFault(
                    f"source {self.description}: no image for {self.settings.timeout_s:g} s"
                )
            waitset.wait(duration(seconds=left))
        received_mono, received_wall = time.monotonic(), time.time_ns()
        message = images[-1]  # the newest; older ones are already late
        where = f"source {self.description}"
        try:
            stamp, height, width, encoding, step, data = parse_image(message.payload)
            pixels = to_bgr(height, width, encoding, step, data, where)
        except (ValueError, struct.error) as exc:
            raise StageFault(str(exc) if where in str(exc) else f"{where}: {exc}") from None
        frame = Frame(pixels, self.index, self._capture_time(stamp, received_mono, received_wall))
        self.index += 1
        return frame

    def _capture_time(self, stamp_ns: int, received_mono: float, received_wall_ns: int) -> float:
        """header.stamp on the monotonic clock: stamp - (wall - monotonic) at receipt, never
        later than the receipt (a camera clock ahead of this one cannot make a frame look
        fresher than it is); a zero or repeated stamp is a fault."""
        if self.settings.time == "receipt":
            return received_mono
        if stamp_ns <= 0:
            raise StageFault(
                f"source {self.description}: header.stamp is 0 (the driver does not set it); "
                "set time: receipt"
            )
        if stamp_ns <= self._last_stamp:
            raise StageFault(f"source {self.description}: header.stamp went back or repeated")
        self._last_stamp = stamp_ns
        age_s = (received_wall_ns - stamp_ns) / NS
        return received_mono - max(0.0, age_s)

    def close(self) -> None:
        self._dds = None


@hookimpl
def register_sources(register: Register[Source]) -> None:
    register("ros2-image", Ros2ImageSource, Ros2ImageSettings)
