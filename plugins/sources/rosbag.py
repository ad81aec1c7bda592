"""One image topic of a recorded ROS bag, replayed on the camera's own timeline.

A bag is a replay, so its timeline is its stamps: each frame's `t_capture` is the message's
`header.stamp`, the time the camera driver gave the image (the sensor time), in seconds of ROS
time. `--realtime` paces frames by the gaps between those stamps (the pipeline paces any replay
by `t_capture`); the recorder's log time (when the message reached `ros2 bag record`) differs
from it by the transport's latency and is used instead only with `time: log`, for drivers that
leave the stamp at zero.

Reads ROS 1 `.bag` files, ROS 2 bag folders (sqlite3 or MCAP storage), single `.db3` files and
bare `.mcap` files through `rosbags` (pip install 'fencekit[ros]'), which it imports only when a
config names this source. Messages are read one at a time in the order they were recorded, so a
bag of any size replays in bounded memory. Everything that can be known before the run is
checked at validate time: the bag opens (a torn file is refused here), the topic exists and
carries images, and its first message converts to a BGR frame (`rosbags` fails on an unknown
encoding only when a message is converted).
"""

from __future__ import annotations

import logging
import statistics
from collections.abc import Iterator
from dataclasses import dataclass
from decimal import ROUND_HALF_EVEN, Decimal
from functools import lru_cache
from itertools import islice, pairwise
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator

from fencekit.plugin import (
    FencekitError,
    Frame,
    PluginSettings,
    Register,
    Source,
    StageFault,
    hookimpl,
)

from ._probe import MAX_FPS, MAX_SIDE, MIN_SIDE

if TYPE_CHECKING:
    import numpy as np

log = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE, COMPRESSED)
"""Message types this source replays (ROS 1 names are read as these, e.g. sensor_msgs/Image)."""

ENCODINGS: dict[str, tuple[int, int]] = {
    **{
        f"{order}{bits}": (len(order), bits // 8)
        for order in ("bgr", "rgb", "bgra", "rgba")
        for bits in (8, 16)
    },
    "mono8": (1, 1),
    "mono16": (1, 2),
    **{
        f"bayer_{tile}{bits}": (1, bits // 8)
        for tile in ("rggb", "bggr", "gbrg", "grbg")
        for bits in (8, 16)
    },
    **{name: (2, 1) for name in ("uyvy", "yuv422", "yuyv", "yuv422_yuy2")},
}
"""`sensor_msgs/msg/Image` encodings converted to BGR (by rosbags-image and OpenCV), each with
its channels and bytes per channel. 16-bit ones are scaled to 8 bits linearly (65535 -> 255).
Generic ones such as 8UC3 or 32FC1 are refused: their colour order or range is not in the
message."""

FALLBACK_FPS = 30.0
RATE_SAMPLE = 15
"""Messages after the first whose times estimate the frame rate when `fps` is not set."""
NS = 1_000_000_000
EXTRA_HINT = "pip install 'fencekit[ros]'"


class RosbagSettings(PluginSettings):
    """Field order matters: `topic` is checked against the bag `path` names, and the window's
    ends against each other."""

    path: Path = Field(
        description="a ROS 2 bag folder (metadata.yaml; sqlite3 or MCAP storage), or one file: "
        ".mcap, .db3 or a ROS 1 .bag"
    )
    topic: str | None = Field(
        None,
        min_length=1,
        validate_default=True,
        description="the image topic (sensor_msgs/msg/Image or CompressedImage); may be left "
        "out only when the bag has exactly one image topic",
    )
    time: Literal["header", "log"] = Field(
        "header",
        validate_default=True,
        description="each frame's capture time: header (header.stamp, the camera's time) or log "
        "(when the recorder logged it, for drivers that leave the stamp at zero)",
    )
    fps: float | None = Field(
        None,
        gt=0,
        le=MAX_FPS,
        allow_inf_nan=False,
        description="the nominal frame rate (watchdog default, pairing cameras); default: one "
        "over the median gap between the first frames' times",
    )
    start_s: float | None = Field(
        None,
        ge=0,
        allow_inf_nan=False,
        description="replay from this many seconds after the topic's first frame",
    )
    end_s: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        description="replay only frames earlier than this many seconds after the first frame",
    )
    start_stamp: float | None = Field(
        None,
        ge=0,
        allow_inf_nan=False,
        description="replay from this ROS time (seconds, to the microsecond; instead of start_s)",
    )
    end_stamp: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        description="replay only frames stamped before this ROS time (seconds, to the microsecond; "
        "instead of end_s)",
    )

    @field_validator("path")
    @classmethod
    def _opens(cls, path: Path) -> Path:
        probe_bag(path)
        return path

    @field_validator("topic")
    @classmethod
    def _in_bag(cls, topic: str | None, info: ValidationInfo) -> str | None:
        """The topic exists, carries images, and its first message converts to BGR."""
        path = info.data.get("path")
        if path is not None:
            probe_first(path, probe_bag(path).choose(topic))
        return topic

    @field_validator("time")
    @classmethod
    def _stamped(cls, time: str, info: ValidationInfo) -> str:
        path, topic = info.data.get("path"), info.data.get("topic", "")
        if path is None or topic == "":  # the path or the topic failed (and said why)
            return time
        chosen = probe_bag(path).choose(topic)
        if time == "header" and probe_first(path, chosen).stamp_ns == 0:
            raise ValueError(
                f"{path} topic {chosen}: the first message's header.stamp is 0 (the driver "
                "does not set it); set time: log to use the recorder's clock"
            )
        return time

    @model_validator(mode="after")
    def _window(self) -> RosbagSettings:
        for name in ("start", "end"):
            offset, stamp = getattr(self, f"{name}_s"), getattr(self, f"{name}_stamp")
            if offset is not None and stamp is not None:
                raise ValueError(f"set {name}_s or {name}_stamp, not both")
        if self.start_s is not None and self.end_s is not None and self.end_s <= self.start_s:
            raise ValueError(f"end_s {self.end_s:g} is not after start_s {self.start_s:g}")
        if (
            self.start_stamp is not None
            and self.end_stamp is not None
            and self.end_stamp <= self.start_stamp
        ):
            raise ValueError(
                f"end_stamp {self.end_stamp:.9f} is not after start_stamp {self.start_stamp:.9f}"
            )
        return self

    def window(self, first_ns: int) -> tuple[int | None, int | None]:
        """The replayed range [lo, hi) in nanoseconds of the chosen clock (None: unbounded);
        offsets count from `first_ns`, the topic's first frame."""

        def bound(offset: float | None, stamp: float | None) -> int | None:
            if offset is not None:
                return first_ns + to_ns(offset)
            return None if stamp is None else to_ns(stamp)

        return bound(self.start_s, self.start_stamp), bound(self.end_s, self.end_stamp)


def to_ns(seconds: float) -> int:
    """Seconds as written in the YAML, in nanoseconds: through the shortest decimal that reads
    back as the same double, so 1700000000.025 is 1700000000025000000 ns exactly (a double at
    today's epoch is only good to 0.24 us, and multiplying it would miss the edge)."""
    return int((Decimal(repr(float(seconds))) * NS).to_integral_value(ROUND_HALF_EVEN))


@dataclass(frozen=True)
class BagSummary:
    """What a bag holds, read from its index at validate time."""

    path: Path
    image_topics: dict[str, str]
    other_topics: dict[str, str | None]
    counts: dict[str, int]
    duration_ns: int

    def choose(self, topic: str | None) -> str:
        """The topic to replay, or a ValueError naming what the bag has instead."""
        shown = ", ".join(f"{t} ({k})" for t, k in sorted(self.image_topics.items())) or "none"
        if topic is None:
            if len(self.image_topics) == 1:
                return next(iter(self.image_topics))
            raise ValueError(
                f"{self.path} has {len(self.image_topics)} image topics ({shown}): set topic"
            )
        if topic in self.image_topics:
            return topic
        if topic in self.other_topics:
            raise ValueError(
                f"topic {topic} in {self.path} carries {self.other_topics[topic]}, not images; "
                f"image topics: {shown}"
            )
        raise ValueError(f"no topic {topic} in {self.path}; image topics: {shown}")


@dataclass(frozen=True)
class FirstFrame:
    """The topic's first message, as converted at validate time, and the gaps between the
    first few messages' times (header and log clocks), for the nominal frame rate."""

    stamp_ns: int
    log_ns: int
    shape: tuple[int, ...]
    encoding: str
    header_gaps_ns: tuple[int, ...]
    log_gaps_ns: tuple[int, ...]


def _rosbags() -> Any:
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise ValueError(f"the rosbag source needs rosbags ({exc}); {EXTRA_HINT}") from None
    return AnyReader, get_typestore(Stores.LATEST)


def open_reader(path: Path) -> Any:
    """An open AnyReader on the bag, or a ValueError saying why it cannot be read."""
    if not path.exists():
        raise ValueError(f"bag not found: {path}")
    if not (path.is_dir() or path.is_file()):
        raise ValueError(f"{path} is not a bag folder or a regular file")
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        stored = sorted(p.name for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
        raise ValueError(
            f"{path} is a folder without metadata.yaml, not a ROS 2 bag"
            + (
                f" (a recording that did not finish?): name one of its files ({', '.join(stored)})"
                " or run `ros2 bag reindex` on it"
                if stored
                else ""
            )
        )
    if path.is_file() and path.suffix not in (".bag", ".mcap", ".db3"):
        raise ValueError(f"{path} is not a bag: expected a folder, .mcap, .db3 or .bag")
    if path.is_file() and path.stat().st_size == 0:
        raise ValueError(f"{path} is empty, not a bag")
    reader_class, typestore = _rosbags()
    try:
        reader = reader_class([path], default_typestore=typestore)
        reader.open()
    except Exception as exc:  # rosbags raises its own errors, sqlite's, OSError, KeyError...
        raise ValueError(
            f"{path} cannot be read as a bag (torn, or not a bag?): {_what(exc)}"
        ) from None
    return reader


@lru_cache(maxsize=16)
def _summary(path: Path, size: int, mtime_ns: int) -> BagSummary:
    reader = open_reader(path)
    try:
        topics = reader.topics
        images = {t: i.msgtype for t, i in topics.items() if i.msgtype in IMAGE_TYPES}
        return BagSummary(
            path,
            images,
            {t: i.msgtype for t, i in topics.items() if t not in images},
            {t: int(i.msgcount) for t, i in topics.items()},
            int(reader.duration) if reader.message_count else 0,
        )
    finally:
        reader.close()


def _key(path: Path) -> tuple[Path, int, int]:
    """A cache key that changes when the bag does (a folder: its newest file)."""
    files = [p for p in path.iterdir() if p.is_file()] if path.is_dir() else [path]
    stats = [p.stat() for p in files]
    return (
        path.resolve(),
        sum(s.st_size for s in stats),
        max((s.st_mtime_ns for s in stats), default=0),
    )


def probe_bag(path: Path) -> BagSummary:
    """The bag's topics, once it proved readable; a ValueError saying why not."""
    if not path.exists():
        raise ValueError(f"bag not found: {path}")
    return _summary(*_key(path))


def probe_first(path: Path, topic: str) -> FirstFrame:
    """The topic's first message converted, or a ValueError saying why it cannot be."""
    return _first(*_key(path), topic)


@lru_cache(maxsize=16)
def _first(path: Path, size: int, mtime_ns: int, topic: str) -> FirstFrame:
    reader = open_reader(path)
    try:
        messages = _topic_messages(reader, topic, f"{path} topic {topic}")
        item = next(messages, None)
        if item is None:
            raise ValueError(f"topic {topic} in {path} has no messages")
        message, log_ns = item
        pixels = to_bgr(message, f"{path} topic {topic}: first message")
        times = [(_stamp_ns(message), log_ns)]
        times += [(_stamp_ns(m), t) for m, t in islice(messages, RATE_SAMPLE)]
        return FirstFrame(
            times[0][0],
            log_ns,
            pixels.shape,
            _encoding(message),
            tuple(b[0] - a[0] for a, b in pairwise(times)),
            tuple(b[1] - a[1] for a, b in pairwise(times)),
        )
    finally:
        reader.close()


def _topic_messages(reader: Any, topic: str, name: str) -> Iterator[tuple[Any, int]]:
    """The topic's messages in log order, deserialized one at a time, with their log times;
    a ValueError starting with `name` when the bag cannot give the next one (torn after its
    index was read, a bad chunk) or a message does not deserialize."""
    connections = [c for c in reader.connections if c.topic == topic]
    raw_messages = reader.messages(connections=connections)
    count = 0
    while True:
        try:
            item = next(raw_messages, None)
        except Exception as exc:  # rosbags' ReaderError, zstd's, lz4's, sqlite's, OSError
            raise ValueError(
                f"{name}: the bag cannot be read past message {count} (torn?): {_what(exc)}"
            ) from None
        if item is None:
            return
        connection, log_ns, raw = item
        try:
            message = reader.deserialize(raw, connection.msgtype)
        except Exception as exc:
            raise ValueError(
                f"{name}: the message logged at {log_ns} ns does not deserialize: {_what(exc)}"
            ) from None
        count += 1
        yield message, int(log_ns)


def _stamp_ns(message: Any) -> int:
    stamp = message.header.stamp
    return int(stamp.sec) * NS + int(stamp.nanosec)


def _encoding(message: Any) -> str:
    return str(message.format) if hasattr(message, "format") else str(message.encoding)


def to_bgr(message: Any, where: str) -> np.ndarray:
    """A BGR uint8 frame of its own (writable, contiguous) from an Image or CompressedImage;
    a ValueError naming `where` and the encoding when it cannot be converted."""
    import numpy as np

    if hasattr(message, "format"):
        pixels = _decompressed(message, where)
    else:
        pixels = _converted(message, where)
    if not (pixels.flags.c_contiguous and pixels.flags.writeable):
        pixels = np.array(pixels, order="C")
    height, width = pixels.shape[:2]
    if not all(MIN_SIDE <= side <= MAX_SIDE for side in (height, width)):
        raise ValueError(
            f"{where}: a {width}x{height} image, expected height and width in "
            f"[{MIN_SIDE}, {MAX_SIDE}]"
        )
    return pixels


def _decompressed(message: Any, where: str) -> np.ndarray:
    import cv2
    import numpy as np

    form = str(message.format)
    if "compresseddepth" in form.lower():
        raise ValueError(f"{where}: format {form!r} is a depth image, not a camera image")
    data = np.frombuffer(bytes(message.data), np.uint8)
    pixels = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if pixels is None:
        raise ValueError(f"{where}: CompressedImage of format {form!r} does not decode")
    return pixels


def _converted(message: Any, where: str) -> np.ndarray:
    """rosbags-image's conversion, given rows without the padding `step` may add (which
    it does not read)."""
    import numpy as np
    from rosbags.image import ImageError, image_to_cvimage
    from rosbags.typesys.stores.latest import sensor_msgs__msg__Image as Image

    encoding = str(message.encoding)
    if encoding not in ENCODINGS:
        raise ValueError(
            f"{where}: unknown image encoding {encoding!r}; known: {', '.join(ENCODINGS)}"
        )
    channels, depth = ENCODINGS[encoding]
    height, width, step = int(message.height), int(message.width), int(message.step)
    row = width * channels * depth
    data = np.frombuffer(memoryview(message.data).cast("B"), np.uint8)
    if height < 1 or width < 1 or step < row or data.size < step * height:
        raise ValueError(
            f"{where}: {encoding} {width}x{height} with step {step} needs {row * height} bytes "
            f"or more, the message holds {data.size}"
        )
    rows = data[: step * height].reshape(height, step)[:, :row]
    packed = Image(
        header=message.header,
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=int(bool(message.is_bigendian)),
        step=row,
        data=np.ascontiguousarray(rows).reshape(-1),
    )
    try:
        out = image_to_cvimage(packed, "bgr8")
    except (ImageError, ValueError, TypeError) as exc:
        raise ValueError(f"{where}: encoding {encoding!r} does not convert: {_what(exc)}") from None
    if out.dtype != np.uint8 or out.ndim != 3 or out.shape[2] != 3:
        raise ValueError(f"{where}: encoding {encoding!r} did not convert to BGR")
    return out


def _what(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


class RosbagSource:
    """The frames of one image topic, in recording order, stamped with their capture time."""

    live = False

    def __init__(self, settings: RosbagSettings):
        self.settings = settings
        self.summary = probe_bag(settings.path)
        self.topic = self.summary.choose(settings.topic)
        self.description = f"bag {settings.path} topic {self.topic}"
        self.item = f"{settings.path.name}:{self.topic}"
        self.fps = settings.fps or self._estimated_fps()
        self.index = 0
        self._reader: Any = None
        self._messages: Iterator[tuple[Any, int]] | None = None
        self._pending: Frame | None = None
        self._window: tuple[int | None, int | None] = (None, None)

    def _estimated_fps(self) -> float:
        """One over the median gap between the first messages' times on the chosen clock;
        without two messages, the topic's count over the bag's duration."""
        first = probe_first(self.settings.path, self.topic)
        gaps = first.header_gaps_ns if self.settings.time == "header" else first.log_gaps_ns
        if positive := [g for g in gaps if g > 0]:
            fps = NS / statistics.median(positive)
        else:
            count = self.summary.counts.get(self.topic, 0)
            duration = self.summary.duration_ns
            fps = (count - 1) * NS / duration if count > 1 and duration > 0 else FALLBACK_FPS
        return fps if 0 < fps <= MAX_FPS else FALLBACK_FPS

    def open(self) -> None:
        """Open the bag, skip to the window and convert its first frame (a bad bag fails here,
        before the run starts, not as a fault mid-run)."""
        try:
            self._reader = open_reader(self.settings.path)
        except ValueError as exc:
            raise FencekitError(f"source: {exc}") from None
        self._messages = _topic_messages(self._reader, self.topic, self.description)
        self.index = 0
        self._pending = None
        first = probe_first(self.settings.path, self.topic)
        self._window = self.settings.window(self._clock_ns(first.stamp_ns, first.log_ns))
        try:
            frame = self._next()
        except ValueError as exc:
            self.close()
            raise FencekitError(f"source: {exc}") from None
        if frame is None:
            self.close()
            raise FencekitError(f"source: {self.description} has no frame in the window")
        self._pending = frame
        origin = "the bag's only image topic" if self.settings.topic is None else "as configured"
        log.info(
            "source: %s (%s, %s, %dx%d; %s), %d messages, %g fps%s; capture time from %s",
            self.description,
            self.summary.image_topics[self.topic],
            first.encoding,
            frame.width,
            frame.height,
            origin,
            self.summary.counts.get(self.topic, 0),
            self.fps,
            "" if self.settings.fps else " (estimated)",
            "header.stamp" if self.settings.time == "header" else "the log time",
        )

    def _clock_ns(self, stamp_ns: int, log_ns: int) -> int:
        return stamp_ns if self.settings.time == "header" else log_ns

    def _next(self) -> Frame | None:
        """The next message in the window as a frame; messages outside it are skipped
        without converting their pixels."""
        assert self._messages is not None
        lo, hi = self._window
        for message, log_ns in self._messages:
            t_ns = self._clock_ns(_stamp_ns(message), log_ns)
            if (lo is not None and t_ns < lo) or (hi is not None and t_ns >= hi):
                continue
            where = f"{self.description} frame {self.index} (t {t_ns / NS:.9f} s)"
            pixels = to_bgr(message, where)
            return Frame(pixels, self.index, t_ns / NS, item=self.item)
        return None

    def read(self) -> Frame | None:
        if self._messages is None:
            raise StageFault(f"source {self.description} is not open")
        frame: Frame | None
        if self._pending is not None:
            frame, self._pending = self._pending, None
        else:
            try:
                frame = self._next()
            except ValueError as exc:
                raise StageFault(f"source: {exc}") from None
        if frame is not None:
            self.index += 1
        return frame

    def close(self) -> None:
        messages, self._messages = self._messages, None
        reader, self._reader = self._reader, None
        self._pending = None
        if messages is not None and hasattr(messages, "close"):
            messages.close()
        if reader is not None:
            reader.close()


@hookimpl
def register_sources(register: Register[Source]) -> None:
    register("rosbag", RosbagSource, RosbagSettings)
