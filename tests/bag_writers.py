"""Bags written by writers other than the one fencekit reads with.

The rosbag source reads through `rosbags`; these bags come from mcap-ros2-support (MCAP, the
storage `ros2 bag record` uses by default since Iron), Debian's ROS 1 `python3-rosbag` (the
ROS 1 tools' own writer; it lives in the system Python, so it runs in a subprocess of
/usr/bin/python3) and, for sqlite3 bags, rosbags' own rosbag2 writer (no other writer of that
format installs here).

A bag is described by `Shot`s: a message's header stamp and log time in nanoseconds, and its
pixels (BGR, converted here to the message's encoding) or the bytes of a CompressedImage.
"""

from __future__ import annotations

import base64
import json
import subprocess
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

SYSTEM_PYTHON = "/usr/bin/python3"

IMAGE_MSGDEF = """std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
"""
COMPRESSED_MSGDEF = """std_msgs/Header header
string format
uint8[] data
"""
DEPENDENCIES = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
"""ROS 2 message definitions as `ros2 bag record` stores them (the type, then its dependencies)."""


@dataclass(frozen=True)
class Shot:
    """One message: its header stamp and log time (ns), and what it carries."""

    stamp_ns: int
    log_ns: int
    pixels: np.ndarray | None = None
    encoding: str = "bgr8"
    compressed: bytes | None = None
    compressed_format: str = "jpeg"
    padding: int = 0
    """Bytes added to each row (a `step` larger than the row, as some drivers send)."""
    label: str | None = None
    """The encoding the message names, when it is not `encoding` (whose bytes it carries):
    a Bayer mosaic or an encoding the source must refuse."""


def encoded(pixels: np.ndarray, encoding: str) -> tuple[np.ndarray, bool]:
    """BGR (or single-channel) pixels as the encoding stores them; (array, is_bigendian)."""
    if encoding == "bgr8" or encoding in ("mono8", "mono16"):
        return pixels, False
    if encoding == "rgb8":
        return pixels[..., ::-1], False
    if encoding == "bgra8":
        return cv2.cvtColor(pixels, cv2.COLOR_BGR2BGRA), False
    if encoding == "rgba8":
        return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGBA), False
    if encoding == "mono16_be":
        return pixels.astype(">u2"), True
    raise ValueError(f"no test conversion to {encoding}")


def image_fields(shot: Shot) -> dict[str, object]:
    """The Image or CompressedImage fields, without the header."""
    if shot.compressed is not None:
        return {"format": shot.compressed_format, "data": shot.compressed}
    assert shot.pixels is not None
    array, big = encoded(shot.pixels, shot.encoding)
    array = np.ascontiguousarray(array)
    height, width = array.shape[:2]
    row = array.nbytes // height
    rows = array.view(np.uint8).reshape(height, row)
    if shot.padding:
        rows = np.hstack([rows, np.full((height, shot.padding), 0xAB, np.uint8)])
    return {
        "height": height,
        "width": width,
        "encoding": shot.label or shot.encoding.removesuffix("_be"),
        "is_bigendian": int(big),
        "step": row + shot.padding,
        "data": rows.tobytes(),
    }


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def write_mcap(path: Path, topics: dict[str, list[Shot]], chunk_size: int = 1024 * 1024) -> Path:
    """A bare ROS 2 .mcap written by mcap-ros2-support, the topics' messages in log order."""
    from mcap_ros2.writer import Writer

    with path.open("wb") as out:
        writer = Writer(out, chunk_size=chunk_size)
        schemas = {
            "sensor_msgs/msg/Image": writer.register_msgdef(
                "sensor_msgs/msg/Image", IMAGE_MSGDEF + DEPENDENCIES
            ),
            "sensor_msgs/msg/CompressedImage": writer.register_msgdef(
                "sensor_msgs/msg/CompressedImage", COMPRESSED_MSGDEF + DEPENDENCIES
            ),
        }
        for topic, shot in _in_log_order(topics):
            kind = "CompressedImage" if shot.compressed is not None else "Image"
            message = {
                "header": {"stamp": _stamp(shot.stamp_ns), "frame_id": "camera"},
                **image_fields(shot),
            }
            writer.write_message(
                topic, schemas[f"sensor_msgs/msg/{kind}"], message, log_time=shot.log_ns
            )
        writer.finish()
    return path


def write_rosbag2(
    path: Path,
    topics: dict[str, list[Shot]],
    storage: str = "sqlite3",
    compression: str | None = None,
) -> Path:
    """A ROS 2 bag folder (metadata.yaml and a .db3 or .mcap) written by rosbags' writer;
    `compression` "file" or "message" compresses with zstd as `ros2 bag record
    --compression-mode` does."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = store.types
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    writer = Writer(path, version=9, storage_plugin=plugin)
    if compression is not None:
        writer.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
    with writer:
        connections = {}
        for topic, shots in topics.items():
            kind = "CompressedImage" if shots[0].compressed is not None else "Image"
            msgtype = f"sensor_msgs/msg/{kind}"
            connections[topic] = (writer.add_connection(topic, msgtype, typestore=store), msgtype)
        for topic, shot in _in_log_order(topics):
            connection, msgtype = connections[topic]
            fields = image_fields(shot)
            if isinstance(fields["data"], bytes):
                fields["data"] = np.frombuffer(fields["data"], np.uint8)
            header = types["std_msgs/msg/Header"](
                stamp=types["builtin_interfaces/msg/Time"](**_stamp(shot.stamp_ns)),
                frame_id="camera",
            )
            message = types[msgtype](header=header, **fields)
            writer.write(connection, shot.log_ns, store.serialize_cdr(message, msgtype))
    return path


ROS1_WRITER = r"""
import base64, json, sys
import genpy, rosbag
from sensor_msgs.msg import CompressedImage, Image

spec = json.load(sys.stdin)
with rosbag.Bag(spec["path"], "w", compression=spec["compression"]) as bag:
    for m in spec["messages"]:
        msg = CompressedImage() if "format" in m else Image()
        msg.header.stamp = genpy.Time(m["sec"], m["nanosec"])
        msg.header.frame_id = "camera"
        for key, value in m.items():
            if key in ("height", "width", "encoding", "is_bigendian", "step", "format"):
                setattr(msg, key, value)
        msg.data = base64.b64decode(m["data"])
        log_ns = m["log_ns"]
        bag.write(m["topic"], msg, t=genpy.Time(log_ns // 10**9, log_ns % 10**9))
"""


def ros1_writer_or_skip() -> str:
    """The system Python with Debian's python3-rosbag, or skip the test saying so."""
    probe = "import rosbag, genpy, sensor_msgs.msg"
    try:
        ok = subprocess.run([SYSTEM_PYTHON, "-c", probe], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        pytest.skip(f"needs {SYSTEM_PYTHON} with Debian's python3-rosbag (ROS 1's bag writer)")
    if ok.returncode != 0:
        pytest.skip(
            "needs Debian's python3-rosbag and python3-sensor-msgs for a ROS 1 .bag "
            "(apt-get install python3-rosbag python3-sensor-msgs)"
        )
    return SYSTEM_PYTHON


def write_ros1(path: Path, topics: dict[str, list[Shot]], compression: str = "none") -> Path:
    """A ROS 1 .bag written by ROS 1's own rosbag package, in a system-Python subprocess;
    `compression` "bz2" or "lz4" compresses its chunks."""
    python = ros1_writer_or_skip()
    messages = []
    for topic, shot in _in_log_order(topics):
        fields = image_fields(shot)
        data = fields.pop("data")
        assert isinstance(data, bytes)
        messages.append(
            {
                "topic": topic,
                **_stamp(shot.stamp_ns),
                "log_ns": shot.log_ns,
                **fields,
                "data": base64.b64encode(data).decode(),
            }
        )
    spec = json.dumps({"path": str(path), "compression": compression, "messages": messages})
    subprocess.run([python, "-c", ROS1_WRITER], input=spec, text=True, check=True, timeout=120)
    return path


def _in_log_order(topics: dict[str, list[Shot]]) -> list[tuple[str, Shot]]:
    pairs = [(topic, shot) for topic, shots in topics.items() for shot in shots]
    return sorted(pairs, key=lambda pair: pair[1].log_ns)
