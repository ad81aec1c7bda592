"""The rosbag source against bags from independent writers: mcap-ros2-support (MCAP), Debian's
ROS 1 python3-rosbag (.bag) and rosbags' rosbag2 writer (sqlite3), read through rosbags."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from bag_writers import Shot, write_mcap, write_ros1, write_rosbag2
from conftest import modules_loaded_by, shared_path
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fencekit.config import ConfigError, parse_config
from fencekit.types import FencekitError

pytest.importorskip("rosbags", reason="the rosbag source needs pip install 'fencekit[ros]'")
pytest.importorskip("mcap_ros2", reason="the MCAP test bags need pip install 'fencekit[ros]'")

from fencekit_plugins.sources.rosbag import (
    ENCODINGS,
    NS,
    RosbagSettings,
    RosbagSource,
)

T0 = 1_700_000_000 * NS
"""A ROS time in 2023: stamps of the size a real recording has."""
PERIOD = 100_000_000

Writer = Callable[[Path, dict[str, list[Shot]]], Path]
WRITERS: dict[str, tuple[str, Writer]] = {
    "mcap-ros2-support bare .mcap": ("a.mcap", write_mcap),
    "rosbags ROS 2 sqlite3 folder": ("bag_sqlite3", write_rosbag2),
    "python3-rosbag ROS 1 .bag": ("a.bag", write_ros1),
}


def noise(seed: int, shape: tuple[int, ...] = (48, 64, 3), dtype: type = np.uint8) -> np.ndarray:
    info = np.iinfo(dtype)
    return np.random.default_rng(seed).integers(0, info.max, shape, dtype, endpoint=True)


def replay(path: Path, **options: object) -> list:
    """Every frame the source gives, opened and closed as the pipeline does."""
    source = RosbagSource(RosbagSettings(path=path, **options))
    source.open()
    try:
        frames = []
        while (frame := source.read()) is not None:
            frames.append(frame)
        return frames
    finally:
        source.close()


def source_errors(registry, source: dict) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config({"source": source, "detector": "simulated"}, registry)
    return info.value.errors


# --- every writer's bag replays with its pixels and its stamps ----------------------------


@pytest.mark.parametrize("writer", WRITERS)
def test_a_bag_from_each_writer_gives_its_pixels_stamped_with_header_stamp(tmp_path, writer):
    name, write = WRITERS[writer]
    pixels = [noise(i) for i in range(6)]
    shots = [
        Shot(T0 + i * PERIOD, T0 + i * PERIOD + 7_000_000 + i, p, enc)
        for i, (p, enc) in enumerate(zip(pixels, ["bgr8", "rgb8"] * 3, strict=True))
    ]
    png = cv2.imencode(".png", pixels[0])[1].tobytes()
    compressed = [Shot(T0 + 5 * PERIOD, T0 + 5 * PERIOD, compressed=png, compressed_format="png")]
    bag = write(tmp_path / name, {"/camera/image_raw": shots, "/camera/compressed": compressed})

    frames = replay(bag, topic="/camera/image_raw")
    assert [f.index for f in frames] == list(range(6))
    assert [f.t_capture for f in frames] == [(T0 + i * PERIOD) / NS for i in range(6)]
    for frame, expected in zip(frames, pixels, strict=True):
        assert frame.pixels.dtype == np.uint8 and frame.pixels.flags.writeable
        assert np.array_equal(frame.pixels, expected)
    assert frames[0].item == f"{bag.name}:/camera/image_raw"
    (only,) = replay(bag, topic="/camera/compressed")
    assert np.array_equal(only.pixels, pixels[0]) and only.t_capture == (T0 + 5 * PERIOD) / NS


COMPRESSED_BAGS: dict[str, Writer] = {
    "ROS 1 .bag, bz2 chunks": lambda path, topics: write_ros1(path / "a.bag", topics, "bz2"),
    "ROS 1 .bag, lz4 chunks": lambda path, topics: write_ros1(path / "a.bag", topics, "lz4"),
    "ROS 2 sqlite3, zstd per file": lambda path, topics: write_rosbag2(
        path / "bag", topics, compression="file"
    ),
    "ROS 2 mcap, zstd per message": lambda path, topics: write_rosbag2(
        path / "bag", topics, "mcap", compression="message"
    ),
}


@pytest.mark.parametrize("kind", COMPRESSED_BAGS)
def test_compressed_bags_replay_the_same_frames(tmp_path, kind):
    pixels = [noise(i) for i in range(4)]
    shots = [Shot(T0 + i * PERIOD, T0 + i * PERIOD, p) for i, p in enumerate(pixels)]
    frames = replay(COMPRESSED_BAGS[kind](tmp_path, {"/cam": shots}))
    assert [f.t_capture for f in frames] == [(T0 + i * PERIOD) / NS for i in range(4)]
    assert all(np.array_equal(f.pixels, p) for f, p in zip(frames, pixels, strict=True))


@pytest.mark.parametrize("writer", WRITERS)
def test_time_log_stamps_frames_with_the_recorders_clock(tmp_path, writer):
    name, write = WRITERS[writer]
    shots = [Shot(0, T0 + i * PERIOD + 3, noise(i)) for i in range(3)]
    bag = write(tmp_path / name, {"/cam": shots})
    assert [f.t_capture for f in replay(bag, time="log")] == [
        (T0 + i * PERIOD + 3) / NS for i in range(3)
    ]


def test_a_bag_with_one_image_topic_defaults_to_it_and_says_so(tmp_path, caplog):
    bag = write_mcap(tmp_path / "one.mcap", {"/front/image": [Shot(T0, T0, noise(1))]})
    with caplog.at_level("INFO", logger="fencekit_plugins.sources.rosbag"):
        (frame,) = replay(bag)
    assert np.array_equal(frame.pixels, noise(1))
    assert (
        "topic /front/image (sensor_msgs/msg/Image, bgr8, 64x48; the bag's only image topic)"
        in (caplog.text)
    )


def test_the_frame_rate_is_estimated_from_the_stamps_unless_set(tmp_path):
    shots = [
        Shot(T0 + i * 40_000_000, T0 + i * 40_000_000, noise(i, (16, 16, 3))) for i in range(5)
    ]
    bag = write_mcap(tmp_path / "rate.mcap", {"/cam": shots})
    assert RosbagSource(RosbagSettings(path=bag)).fps == pytest.approx(25.0)
    assert RosbagSource(RosbagSettings(path=bag, fps=12)).fps == 12


# --- encodings -----------------------------------------------------------------------------


def bgr_of(pixels: np.ndarray, encoding: str) -> np.ndarray:
    """What the frame must be: BGR as is; grey to three equal channels; 16 bits scaled."""
    if encoding in ("mono8",):
        return cv2.cvtColor(pixels, cv2.COLOR_GRAY2BGR)
    if encoding in ("mono16", "mono16_be"):
        return np.repeat((pixels * (255.0 / 65535.0)).astype(np.uint8)[..., None], 3, axis=2)
    return pixels


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    encoding=st.sampled_from(["bgr8", "rgb8", "bgra8", "rgba8", "mono8", "mono16", "mono16_be"]),
    height=st.integers(16, 40),
    width=st.integers(16, 40),
    padding=st.integers(0, 5),
    seed=st.integers(0, 2**16),
)
@example(encoding="mono16", height=16, width=16, padding=0, seed=0)
def test_image_encodings_round_trip_to_the_same_bgr_frame(encoding, height, width, padding, seed):
    grey = encoding.startswith("mono")
    shape = (height, width) if grey else (height, width, 3)
    dtype = np.uint16 if "16" in encoding else np.uint8
    pixels = noise(seed, shape, dtype)
    with tempfile.TemporaryDirectory() as tmp:
        shot = Shot(T0, T0, pixels, encoding, padding=padding)
        bag = write_mcap(Path(tmp) / "enc.mcap", {"/cam": [shot]})
        (frame,) = replay(bag)
    assert frame.pixels.shape == (height, width, 3) and frame.pixels.dtype == np.uint8
    assert np.array_equal(frame.pixels, bgr_of(pixels, encoding))


@pytest.mark.parametrize(
    ("encoding", "bgr_code"),
    [
        ("bayer_rggb8", cv2.COLOR_BayerBG2BGR),
        ("bayer_bggr8", cv2.COLOR_BayerRG2BGR),
        ("bayer_gbrg8", cv2.COLOR_BayerGR2BGR),
        ("bayer_grbg8", cv2.COLOR_BayerGB2BGR),
    ],
)
def test_a_bayer_mosaic_of_one_colour_demosaics_to_that_colour(tmp_path, encoding, bgr_code):
    """The tile names the colour at each 2x2 position (ROS's rggb is OpenCV's BayerBG)."""
    blue, green, red = 40, 120, 220
    tile = encoding.removeprefix("bayer_")[:4]
    value = {"r": red, "g": green, "b": blue}
    mosaic = np.zeros((32, 32), np.uint8)
    for k, (dy, dx) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
        mosaic[dy::2, dx::2] = value[tile[k]]
    shot = Shot(T0, T0, mosaic, "mono8", label=encoding)
    (frame,) = replay(write_mcap(tmp_path / "bayer.mcap", {"/cam": [shot]}))
    inner = frame.pixels[4:-4, 4:-4].reshape(-1, 3)
    assert (np.abs(inner.astype(int) - [blue, green, red]) <= 1).all()
    assert np.array_equal(frame.pixels, cv2.cvtColor(mosaic, bgr_code))


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_compressed_images_decode_as_opencv_decodes_them(tmp_path, suffix):
    pixels = noise(3)
    data = cv2.imencode(suffix, pixels)[1].tobytes()
    form = suffix.removeprefix(".").replace("jpg", "jpeg")
    bag = write_mcap(
        tmp_path / "c.mcap", {"/cam": [Shot(T0, T0, compressed=data, compressed_format=form)]}
    )
    (frame,) = replay(bag)
    assert np.array_equal(frame.pixels, cv2.imdecode(np.frombuffer(data, np.uint8), 1))
    if suffix == ".png":
        assert np.array_equal(frame.pixels, pixels)


def test_every_listed_encoding_converts_to_bgr(tmp_path):
    """ENCODINGS is what the docs promise: each one, as a real message, gives a BGR frame."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = store.types

    path = tmp_path / "all"
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        for k, (encoding, (channels, depth)) in enumerate(ENCODINGS.items()):
            conn = writer.add_connection(f"/cam{k}", "sensor_msgs/msg/Image", typestore=store)
            row = 32 * channels * depth
            header = types["std_msgs/msg/Header"](
                stamp=types["builtin_interfaces/msg/Time"](sec=T0 // NS, nanosec=k + 1),
                frame_id="camera",
            )
            message = types["sensor_msgs/msg/Image"](
                header=header,
                height=16,
                width=32,
                encoding=encoding,
                is_bigendian=0,
                step=row,
                data=noise(k, (16 * row,)),
            )
            writer.write(conn, T0, store.serialize_cdr(message, "sensor_msgs/msg/Image"))
    for k, encoding in enumerate(ENCODINGS):
        (frame,) = replay(path, topic=f"/cam{k}")
        assert frame.pixels.shape == (16, 32, 3) and frame.pixels.dtype == np.uint8, encoding


# --- the time window ------------------------------------------------------------------------

stamp_lists = st.lists(st.integers(0, 50), min_size=1, max_size=12).map(
    lambda steps: [int(s) * 25_000_000 for s in steps]
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    offsets=stamp_lists,
    lo=st.none() | st.integers(0, 50).map(lambda k: k * 25_000_000),
    hi=st.none() | st.integers(1, 51).map(lambda k: k * 25_000_000),
    absolute=st.booleans(),
)
@example(offsets=[0, 25_000_000, 50_000_000], lo=25_000_000, hi=50_000_000, absolute=True)
@example(offsets=[50_000_000, 0, 25_000_000], lo=0, hi=25_000_000, absolute=False)
def test_a_window_selects_exactly_the_frames_stamped_inside_it(offsets, lo, hi, absolute):
    """[start, end) on the frames' stamps, in recording order, whether given as offsets from
    the topic's first frame or as ROS times (at a real recording's magnitude, where the edges
    are still exact doubles)."""
    if lo is not None and hi is not None and hi <= lo:
        hi = lo + 25_000_000
    first = T0 + offsets[0]
    stamps = [T0 + o for o in offsets]
    shots = [Shot(s, T0 + i, noise(i, (16, 16, 3))) for i, s in enumerate(stamps)]
    options: dict[str, float] = {}
    if absolute:
        lo_ns = None if lo is None else T0 + lo
        hi_ns = None if hi is None else T0 + hi
        if lo_ns is not None:
            options["start_stamp"] = lo_ns / NS
        if hi_ns is not None:
            options["end_stamp"] = hi_ns / NS
    else:
        lo_ns = None if lo is None else first + lo
        hi_ns = None if hi is None else first + hi
        if lo is not None:
            options["start_s"] = lo / NS
        if hi is not None:
            options["end_s"] = hi / NS
    expected = [
        (i, s)
        for i, s in enumerate(stamps)
        if (lo_ns is None or s >= lo_ns) and (hi_ns is None or s < hi_ns)
    ]
    with tempfile.TemporaryDirectory() as tmp:
        bag = write_mcap(Path(tmp) / "w.mcap", {"/cam": shots})
        if not expected:
            with pytest.raises(FencekitError, match="has no frame in the window"):
                replay(bag, **options)
            return
        frames = replay(bag, **options)
    assert [f.t_capture for f in frames] == [s / NS for _, s in expected]
    assert [f.index for f in frames] == list(range(len(expected)))
    for frame, (i, _) in zip(frames, expected, strict=True):
        assert np.array_equal(frame.pixels, noise(i, (16, 16, 3)))


# --- streaming: a bag is never read into memory -------------------------------------------


@pytest.mark.parametrize("writer", WRITERS)
def test_replaying_a_bag_many_times_its_frame_size_holds_a_bounded_memory(tmp_path, writer):
    """tracemalloc sees numpy's buffers too: the peak while reading every frame of a bag of
    ~24 MB stays a small multiple of one frame plus one storage chunk, far below the bag."""
    name, write = WRITERS[writer]
    frame_bytes = 120 * 160 * 3
    count = 250 if "ROS 1" in writer else 400
    shots = [Shot(T0 + i * PERIOD, T0 + i * PERIOD, noise(i, (120, 160, 3))) for i in range(count)]
    bag = write(tmp_path / name, {"/cam": shots})
    size = sum(p.stat().st_size for p in bag.rglob("*")) if bag.is_dir() else bag.stat().st_size
    assert size > count * frame_bytes
    source = RosbagSource(RosbagSettings(path=bag))
    tracemalloc.start()
    try:
        source.open()
        seen = 0
        while (frame := source.read()) is not None:
            seen += 1
            del frame
        source.close()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert seen == count
    bound = 4 * 1024 * 1024 + 8 * frame_bytes
    assert peak < bound < size / 2, (peak, size)


# --- bad bags are one line at validate time ------------------------------------------------


def test_a_bag_without_the_topic_names_the_yaml_path_and_what_is_there(tmp_path, registry):
    bag = write_mcap(tmp_path / "a.mcap", {"/left": [Shot(T0, T0, noise(0))]})
    assert source_errors(registry, {"plugin": "rosbag", "path": str(bag), "topic": "/right"}) == [
        f"source.topic: no topic /right in {bag}; image topics: /left (sensor_msgs/msg/Image)"
    ]


def test_two_image_topics_and_no_topic_set_is_one_line(tmp_path, registry):
    shot = [Shot(T0, T0, noise(0))]
    bag = write_mcap(tmp_path / "two.mcap", {"/left": shot, "/right": shot})
    assert source_errors(registry, {"plugin": "rosbag", "path": str(bag)}) == [
        f"source.topic: {bag} has 2 image topics (/left (sensor_msgs/msg/Image), "
        "/right (sensor_msgs/msg/Image)): set topic"
    ]


def test_an_unknown_encoding_is_found_in_the_first_frame_at_validate(tmp_path, registry):
    shot = Shot(T0, T0, noise(0, (16, 64)), "mono8", label="32FC1")
    depth = write_mcap(tmp_path / "depth.mcap", {"/depth": [shot]})
    (error,) = source_errors(registry, {"plugin": "rosbag", "path": str(depth)})
    assert error.startswith(
        f"source.topic: {depth} topic /depth: first message: unknown image encoding '32FC1'; "
        "known: bgr8,"
    )


def test_a_compressed_depth_image_is_refused(tmp_path, registry):
    png = cv2.imencode(".png", noise(0, (16, 16), np.uint16))[1].tobytes()
    shot = Shot(T0, T0, compressed=png, compressed_format="16UC1; compressedDepth png")
    bag = write_mcap(tmp_path / "d.mcap", {"/depth": [shot]})
    (error,) = source_errors(registry, {"plugin": "rosbag", "path": str(bag)})
    assert "is a depth image, not a camera image" in error and error.startswith("source.topic:")


@pytest.mark.parametrize("writer", WRITERS)
def test_a_torn_bag_is_one_line_naming_the_file(tmp_path, registry, writer):
    name, write = WRITERS[writer]
    bag = write(tmp_path / name, {"/cam": [Shot(T0 + i, T0 + i, noise(i)) for i in range(20)]})
    files = sorted(p for p in bag.rglob("*.db3")) if bag.is_dir() else [bag]
    for file in files:
        data = file.read_bytes()
        file.write_bytes(data[: len(data) // 2])
    (error,) = source_errors(registry, {"plugin": "rosbag", "path": str(bag)})
    assert error.startswith(f"source.path: {bag} cannot be read as a bag (torn, or not a bag?):")


def test_a_bag_folder_whose_recording_did_not_finish_names_its_storage_file(tmp_path, registry):
    """`ros2 bag record` writes metadata.yaml last: without it the folder is not a bag, but
    its storage file may still be one."""
    bag = write_rosbag2(tmp_path / "unfinished", {"/cam": [Shot(T0, T0, noise(0))]})
    (bag / "metadata.yaml").unlink()
    assert source_errors(registry, {"plugin": "rosbag", "path": str(bag)}) == [
        f"source.path: {bag} is a folder without metadata.yaml, not a ROS 2 bag (a recording "
        "that did not finish?): name one of its files (unfinished.db3) or run `ros2 bag "
        "reindex` on it"
    ]
    (frame,) = replay(bag / "unfinished.db3")
    assert np.array_equal(frame.pixels, noise(0))


def test_a_bag_torn_past_its_index_ends_the_run_in_stop_naming_the_bag(tmp_path, models):
    """MCAP chunks carry a CRC: a chunk damaged after the index was written is found when the
    replay reaches it, and the run ends there with a final STOP whose reason names the bag."""
    shots = [Shot(T0 + i * PERIOD, T0 + i * PERIOD, noise(i, (120, 160, 3))) for i in range(40)]
    bag = write_mcap(tmp_path / "damaged.mcap", {"/cam": shots}, chunk_size=200_000)
    data = bytearray(bag.read_bytes())
    middle = len(data) * 2 // 3
    data[middle : middle + 64] = b"\xff" * 64
    bag.write_bytes(bytes(data))
    config = tmp_path / "config.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "source": {"plugin": "rosbag", "path": str(bag)},
                "detector": {"plugin": "yolov8-onnx", "model": str(models())},
                "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
                "telemetry": {"audit": str(tmp_path / "audit.jsonl")},
            }
        )
    )
    proc = subprocess.run(
        [sys.executable, "-m", "fencekit", "run", str(config)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    audit = [json.loads(line) for line in (tmp_path / "audit.jsonl").read_text().splitlines()]
    last = [r for r in audit if r["kind"] == "command"][-1]["command"]
    cause = f"source failed: StageFault: source: bag {bag} topic /cam: the bag cannot be read past"
    assert last["mode"] == "stop" and last["reason"].startswith(f"run ended: {cause}"), last
    assert 0 < json.loads(proc.stdout)["summary"]["frames"] < 40


def test_files_that_are_not_bags_are_one_line_each(tmp_path, registry):
    text = tmp_path / "notes.mcap"
    text.write_text("not a bag")
    empty = tmp_path / "empty.bag"
    empty.touch()
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"\x00\x00\x00\x18ftypmp42")
    cases = {
        text: f"source.path: {text} cannot be read as a bag (torn, or not a bag?): "
        "AnyReaderError: File magic is invalid.",
        empty: f"source.path: {empty} is empty, not a bag",
        video: f"source.path: {video} is not a bag: expected a folder, .mcap, .db3 or .bag",
        tmp_path / "absent.mcap": f"source.path: bag not found: {tmp_path / 'absent.mcap'}",
    }
    for path, line in cases.items():
        assert source_errors(registry, {"plugin": "rosbag", "path": str(path)}) == [line]


def test_a_topic_that_is_not_images_is_refused(tmp_path, registry):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    path = tmp_path / "odd"
    with Writer(path, version=9) as writer:
        conn = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        message = store.types["std_msgs/msg/String"](data="hello")
        writer.write(conn, T0, store.serialize_cdr(message, "std_msgs/msg/String"))
    assert source_errors(
        registry, {"plugin": "rosbag", "path": str(path), "topic": "/chatter"}
    ) == [
        f"source.topic: topic /chatter in {path} carries std_msgs/msg/String, not images; "
        "image topics: none"
    ]


def test_an_unset_header_stamp_asks_for_the_log_clock(tmp_path, registry):
    bag = write_mcap(tmp_path / "z.mcap", {"/cam": [Shot(0, T0, noise(0))]})
    assert source_errors(registry, {"plugin": "rosbag", "path": str(bag)}) == [
        f"source.time: {bag} topic /cam: the first message's header.stamp is 0 (the driver "
        "does not set it); set time: log to use the recorder's clock"
    ]


@pytest.mark.parametrize(
    ("window", "line"),
    [
        ({"start_s": 2, "end_s": 1}, "source: end_s 1 is not after start_s 2"),
        ({"start_s": 1, "start_stamp": 5}, "source: set start_s or start_stamp, not both"),
        ({"end_s": 0}, "source.end_s: must be > 0"),
    ],
)
def test_a_window_that_cannot_hold_a_frame_is_one_line(tmp_path, registry, window, line):
    bag = write_mcap(tmp_path / "w.mcap", {"/cam": [Shot(T0, T0, noise(0))]})
    (error,) = source_errors(registry, {"plugin": "rosbag", "path": str(bag), **window})
    assert error.startswith(line), error


def test_the_source_module_imports_neither_rosbags_nor_opencv_until_used():
    loaded = modules_loaded_by("import fencekit_plugins.sources.rosbag")
    assert not {m for m in loaded if m.split(".")[0] in ("rosbags", "cv2", "mcap")}


def test_without_the_ros_extra_the_config_says_how_to_install_it(tmp_path):
    bag = write_mcap(tmp_path / "a.mcap", {"/cam": [Shot(T0, T0, noise(0))]})
    code = (
        "import sys; sys.modules['rosbags'] = None\n"
        "from fencekit.config import ConfigError, parse_config\n"
        "from fencekit.registry import load_registry\n"
        "try:\n"
        f"    parse_config({{'source': {{'plugin': 'rosbag', 'path': {str(bag)!r}}},"
        " 'detector': 'simulated'}, load_registry())\n"
        "except ConfigError as exc:\n"
        "    print(exc.errors)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "source.path: the rosbag source needs rosbags" in out.stdout, out.stderr[-2000:]
    assert "pip install 'fencekit[ros]'" in out.stdout


# --- --realtime paces by the stamps -------------------------------------------------------


def test_realtime_follows_the_stamps_and_a_gap_in_them_is_a_fault_that_stops_the_arm(
    tmp_path, models
):
    """The stamps jump 1.5 s after frame 5 while the log times run on evenly: --realtime
    follows the stamps (t_capture), and a step longer than a live camera's watchdog would
    allow (3 frame periods, 0.3 s at 10 fps) is a fault of the replay clock (fencekit/
    timeline.py): the frame after the gap is decided STOP, the pacing does not sleep
    through the gap, and the run goes on."""
    stamps = [T0 + i * PERIOD for i in range(6)] + [T0 + 20 * PERIOD + i * PERIOD for i in range(3)]
    shots = [Shot(t, T0 + i * PERIOD, noise(i)) for i, t in enumerate(stamps)]
    bag = write_mcap(tmp_path / "gap.mcap", {"/cam": shots})
    config = tmp_path / "config.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "source": {"plugin": "rosbag", "path": str(bag)},
                "detector": {"plugin": "yolov8-onnx", "model": str(models())},
                "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
                "telemetry": {"audit": str(tmp_path / "audit.jsonl")},
            }
        )
    )
    proc = subprocess.run(
        [sys.executable, "-m", "fencekit", "-q", "run", str(config), "--realtime"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    audit = [json.loads(line) for line in (tmp_path / "audit.jsonl").read_text().splitlines()]
    faults = [r["cause"] for r in audit if r["kind"] == "fault"]
    assert any("stamped 1.500 s after the frame before it" in c for c in faults), faults
    robot = [json.loads(line) for line in (tmp_path / "robot.jsonl").read_text().splitlines()]
    after_gap = [r["command"] for r in robot if "command" in r and r["command"]["frame"] == 6]
    assert all(c["mode"] == "stop" for c in after_gap), after_gap
    assert json.loads(proc.stdout)["summary"]["frames"] == len(stamps)


# --- several cameras from one bag ----------------------------------------------------------


def test_two_sources_on_one_bag_read_their_own_topics_side_by_side(tmp_path, registry):
    left = [Shot(T0 + i * PERIOD, T0 + i * PERIOD + 1, noise(i)) for i in range(5)]
    right = [Shot(T0 + i * PERIOD + 5, T0 + i * PERIOD + 2, noise(100 + i)) for i in range(5)]
    bag = write_mcap(tmp_path / "stereo.mcap", {"/left/image": left, "/right/image": right})
    config = parse_config(
        {
            "cameras": {
                "left": {"source": {"plugin": "rosbag", "path": str(bag), "topic": "/left/image"}},
                "right": {
                    "source": {"plugin": "rosbag", "path": str(bag), "topic": "/right/image"}
                },
            },
            "detector": "simulated",
        },
        registry,
    )
    sources = [camera["source"].build() for camera in config.cameras.values()]
    for source in sources:
        source.open()
    try:
        pairs = [(sources[0].read(), sources[1].read()) for _ in range(6)]
    finally:
        for source in sources:
            source.close()
    assert pairs[-1] == (None, None)
    for i, (a, b) in enumerate(pairs[:5]):
        assert np.array_equal(a.pixels, noise(i)) and np.array_equal(b.pixels, noise(100 + i))
        assert (a.t_capture, b.t_capture) == ((T0 + i * PERIOD) / NS, (T0 + i * PERIOD + 5) / NS)


def test_a_camera_whose_topic_is_missing_names_its_yaml_path(tmp_path, registry):
    bag = write_mcap(tmp_path / "one.mcap", {"/left/image": [Shot(T0, T0, noise(0))]})
    with pytest.raises(ConfigError) as info:
        parse_config(
            {
                "cameras": {
                    "right": {"source": {"plugin": "rosbag", "path": str(bag), "topic": "/right"}}
                },
                "detector": "simulated",
            },
            registry,
        )
    assert info.value.errors == [
        f"cameras.right.source.topic: no topic /right in {bag}; image topics: "
        "/left/image (sensor_msgs/msg/Image)"
    ]


# --- fencekit run on a bag of the shared footage decides as on the video ------------------

FOOTAGE_FPS = 8
"""The video source is given 8 fps (its file says 10): its timeline i/8 and the bag's stamps
T0 + i/8 are then exact doubles, so every time difference the policy takes is the same number
on both runs and the comparison can ask for identical decisions."""
FOOTAGE_FIRST, FOOTAGE_FRAMES = 190, 60  # --max-frames 60 below
"""Frames 190-249 of the shared footage (10 fps file): the first visitor at the table (STOP)
leaves, the holds run out (SLOW, NORMAL), the next one walks in (STOP)."""


def fencekit_run(tmp: Path, source: dict, model: Path) -> list[dict]:
    config = tmp / "config.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "source": source,
                "detector": {"plugin": "yolov8-onnx", "model": str(model)},
                "robot": {"plugin": "log", "output": str(tmp / "robot.jsonl")},
                "telemetry": {
                    "events": str(tmp / "events.jsonl"),
                    "audit": str(tmp / "audit.jsonl"),
                },
            }
        )
    )
    proc = subprocess.run(
        [sys.executable, "-m", "fencekit", "run", str(config), "--max-frames", "60"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return [json.loads(line) for line in (tmp / "events.jsonl").read_text().splitlines()]


def test_fencekit_run_on_an_mcap_bag_of_the_footage_decides_as_on_the_video(tmp_path):
    video = shared_path("video", "one-by-one-person-detection.mp4")
    model = shared_path("models", "yolov8n_int8.onnx")
    capture = cv2.VideoCapture(str(video))
    frames = []
    try:
        for i in range(FOOTAGE_FIRST + FOOTAGE_FRAMES):
            ok, pixels = capture.read()
            assert ok, f"the footage ends at frame {i}"
            if i >= FOOTAGE_FIRST:
                frames.append(pixels)
    finally:
        capture.release()
    period = NS // FOOTAGE_FPS
    stamps = [T0 + i * period for i in range(FOOTAGE_FRAMES)]
    shots = [
        Shot(stamp, stamp + 12_000_000, pixels, "bgr8")
        for stamp, pixels in zip(stamps, frames, strict=True)
    ]
    bag = write_mcap(tmp_path / "footage.mcap", {"/camera/image_raw": shots})
    (tmp_path / "bag").mkdir()
    (tmp_path / "video").mkdir()
    from_bag = fencekit_run(tmp_path / "bag", {"plugin": "rosbag", "path": str(bag)}, model)
    from_video = fencekit_run(
        tmp_path / "video",
        {
            "plugin": "video",
            "path": str(video),
            "fps": FOOTAGE_FPS,
            "start_s": FOOTAGE_FIRST / FOOTAGE_FPS,
        },
        model,
    )

    def decisions(events: list[dict]) -> list[dict]:
        return [
            {
                "frame": e["frame"],
                "mode": e["mode"],
                "reason": e["reason"],
                "detections": e["detections"],
                "zones": e["zones"],
                "command": e["command"] and {k: v for k, v in e["command"].items() if k != "t"},
                "faults": e["faults"],
            }
            for e in events
        ]

    assert len(from_bag) == len(from_video) == FOOTAGE_FRAMES
    assert decisions(from_bag) == decisions(from_video)
    assert [e["t"] for e in from_bag] == [round(s / NS, 6) for s in stamps]
    assert {e["item"] for e in from_bag} == {"footage.mcap:/camera/image_raw"}
    modes = {e["mode"] for e in from_bag}
    assert any(e["detections"] for e in from_bag) and {"stop", "normal"} <= modes, modes
