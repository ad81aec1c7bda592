"""Sources against real inputs: a local MJPEG-over-HTTP stream, files, folders."""

from __future__ import annotations

import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import modules_loaded_by, shared_path
from fencekit_plugins.sources import _probe
from fencekit_plugins.sources._clock import (
    FUTURE_TOLERANCE_S,
    Backoff,
    ntp_ns_to_monotonic,
    sensor_stamp,
)
from fencekit_plugins.sources.camera import v4l2_buffer_time
from fencekit_plugins.sources.images import ImagesSettings, ImagesSource
from fencekit_plugins.sources.stream import StreamSettings, StreamSource
from fencekit_plugins.sources.video import VideoSettings, VideoSource
from hypothesis import example, given
from hypothesis import strategies as st

from fencekit.config import ConfigError, parse_config
from fencekit.types import FencekitError, StageFault

FRAMES = 15


def jpeg(i: int) -> bytes:
    pixels = np.full((120, 160, 3), 10 * i, np.uint8)
    ok, data = cv2.imencode(".jpg", pixels)
    assert ok
    return data.tobytes()


class MJPEG(BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        self.end_headers()
        try:
            for i in range(FRAMES):
                body = jpeg(i)
                self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\n")
                self.wfile.write(f"Content-Length: {len(body)}\r\n\r\n".encode() + body + b"\r\n")
                time.sleep(0.02)
        except (BrokenPipeError, ConnectionResetError):
            pass

    def log_message(self, *args: object) -> None: ...


@pytest.fixture
def mjpeg_url():
    server = ThreadingHTTPServer(("127.0.0.1", 0), MJPEG)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/stream.mjpg"
    server.shutdown()
    server.server_close()


def test_http_mjpeg_stream_gives_live_frames(mjpeg_url):
    source = StreamSource(StreamSettings(url=mjpeg_url))
    source.open()
    frames = []
    try:
        for _ in range(5):
            frame = source.read()
            assert frame is not None
            frames.append(frame)
    finally:
        source.close()
    assert source.live
    assert all(f.pixels.shape == (120, 160, 3) for f in frames)
    assert [f.index for f in frames] == list(range(5))
    assert all(abs(f.t_capture - time.monotonic()) < 30 for f in frames), "monotonic clock"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_unreachable_stream_is_a_clear_error():
    url = f"http://127.0.0.1:{free_port()}/stream.mjpg"
    with pytest.raises(FencekitError, match=f"source: cannot open stream {url}"):
        StreamSource(StreamSettings(url=url)).open()


def test_stream_url_must_name_a_protocol():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="url"):
        StreamSettings(url="/dev/video0")


def test_images_replay_in_name_order(tmp_path: Path):
    for name, value in (("b.png", 2), ("a.png", 1), ("c.jpg", 3), ("notes.txt", 0)):
        if name.endswith(".txt"):
            (tmp_path / name).write_text("not an image")
        else:
            cv2.imwrite(str(tmp_path / name), np.full((8, 8, 3), value * 40, np.uint8))
    source = ImagesSource(ImagesSettings(path=str(tmp_path), fps=4))
    source.open()
    frames = [source.read() for _ in range(4)]
    assert frames[-1] is None
    assert [int(f.pixels.mean() // 40) for f in frames[:3]] == [1, 2, 3]
    assert [f.t_capture for f in frames[:3]] == [0.0, 0.25, 0.5]


# --- at validate time, a video source must be a real video ----------------------------


def source_errors(registry, source: dict) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config({"source": source, "detector": "simulated"}, registry)
    return info.value.errors


def write_video(path: Path, fourcc: str, size: tuple[int, int], frames: int = 5) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10, size)
    assert writer.isOpened()
    for i in range(frames):
        writer.write(np.full((size[1], size[0], 3), 40 * i, np.uint8))
    writer.release()
    return path


def test_text_that_ffmpeg_renders_as_video_is_refused_at_validate(tmp_path, registry):
    notes = tmp_path / "notes.txt"
    notes.write_text("All guards checked and refitted after service.\n" * 20)
    cap = cv2.VideoCapture(str(notes))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape == (400, 640, 3), "FFmpeg's tty demuxer makes text a video"
    errors = source_errors(registry, {"plugin": "video", "path": str(notes)})
    assert len(errors) == 1 and errors[0].startswith(f"source.path: {notes} is not a video file:")


def test_text_renamed_mp4_and_empty_file_are_refused(tmp_path, registry):
    fake = tmp_path / "fake.mp4"
    fake.write_text("not a video\n" * 100)
    empty = tmp_path / "empty.mp4"
    empty.touch()
    assert source_errors(registry, {"plugin": "video", "path": str(fake)})[0].startswith(
        f"source.path: {fake} is not a video file: its first bytes match no known container"
    )
    assert source_errors(registry, {"plugin": "video", "path": str(empty)}) == [
        f"source.path: {empty} is empty, not a video"
    ]


def test_truncated_shared_mp4_is_refused(tmp_path, registry):
    video = shared_path("video", "one-by-one-person-detection.mp4")
    truncated = tmp_path / "truncated.mp4"
    truncated.write_bytes(video.read_bytes()[:4000])
    assert _probe.container_of(truncated.read_bytes()) == "MP4/MOV"
    (error,) = source_errors(registry, {"plugin": "video", "path": str(truncated)})
    assert error.startswith(f"source.path: {truncated} ") and (
        "no decodable first frame" in error or "cannot be opened" in error
    ), error


@pytest.mark.parametrize(("name", "fourcc"), [("small.avi", "MJPG"), ("small.mp4", "mp4v")])
def test_a_real_small_video_validates_and_replays(tmp_path, registry, name, fourcc):
    path = write_video(tmp_path / name, fourcc, (64, 48))
    config = parse_config(
        {"source": {"plugin": "video", "path": str(path)}, "detector": "simulated"}, registry
    )
    source = config.stages["source"].build()
    source.open()
    try:
        frames = [source.read() for _ in range(6)]
    finally:
        source.close()
    assert source.fps == pytest.approx(10)
    assert [f.pixels.shape for f in frames[:5]] == [(48, 64, 3)] * 5 and frames[5] is None


def test_a_first_frame_of_absurd_shape_is_refused(tmp_path, registry):
    path = write_video(tmp_path / "tiny.avi", "MJPG", (8, 8))
    (error,) = source_errors(registry, {"plugin": "video", "path": str(path)})
    assert error == (
        f"source.path: {path} has a first frame of shape (8, 8, 3), expected height and width "
        "in [16, 16384] and 3 colour channels"
    )


def test_no_usable_frame_rate_needs_fps(tmp_path, monkeypatch):
    path = write_video(tmp_path / "v.avi", "MJPG", (64, 48))
    monkeypatch.setattr(_probe, "_probe", lambda *key: float("nan"))
    with pytest.raises(ValueError, match="reports no usable frame rate \\(got nan\\); set fps"):
        VideoSettings(path=path)
    assert VideoSettings(path=path, fps=12).fps == 12


@pytest.mark.parametrize(
    "name", ["one-by-one-person-detection.mp4", "people-detection.gif", "worker-zone-detection.gif"]
)
def test_the_shared_footage_validates(registry, name):
    video = shared_path("video", name)
    config = parse_config(
        {"source": {"plugin": "video", "path": str(video)}, "detector": "simulated"}, registry
    )
    assert isinstance(config.stages["source"].build(), VideoSource)


def test_every_known_container_is_recognised_and_text_is_not():
    heads = {
        "MP4/MOV": b"\x00\x00\x00\x18ftypmp42",
        "AVI": b"RIFF\x00\x00\x00\x00AVI LIST",
        "Matroska/WebM": b"\x1a\x45\xdf\xa3\x01",
        "MPEG-TS": bytes([0x47] + [0] * 187) * 3,
        "MPEG-PS": b"\x00\x00\x01\xba\x44",
        "GIF": b"GIF89a\x10\x00",
        "FLV": b"FLV\x01\x05",
        "Ogg": b"OggS\x00\x02",
        "ASF/WMV": b"\x30\x26\xb2\x75\x8e\x66\xcf\x11\xa6\xd9",
    }
    assert {name: _probe.container_of(head) for name, head in heads.items()} == {
        name: name for name in heads
    }
    for text in (b"", b"source: video\n" * 60, b"G" + b"x" * 400, b"RIFF\x00\x00\x00\x00WAVEfmt "):
        assert _probe.container_of(text) is None, text


def test_images_that_match_nothing_fail_at_validate_naming_source_path(tmp_path, registry):
    (tmp_path / "notes.txt").write_text("not an image")
    for path in (str(tmp_path / "*.png"), str(tmp_path), str(tmp_path / "absent")):
        assert source_errors(registry, {"plugin": "images", "path": path}) == [
            f"source.path: no images match {path!r}"
        ]
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((8, 8, 3), np.uint8))
    config = parse_config(
        {"source": {"plugin": "images", "path": str(tmp_path)}, "detector": "simulated"}, registry
    )
    assert config.stages["source"].settings.path == str(tmp_path)


def test_source_plugins_import_no_cv2_until_used():
    code = (
        "import fencekit_plugins.sources.video, fencekit_plugins.sources.images, "
        "fencekit_plugins.sources.camera, fencekit_plugins.sources.stream, "
        "fencekit_plugins.sources.scenario, fencekit_plugins.sources.rtsp"
    )
    loaded = modules_loaded_by(code)
    assert "cv2" not in loaded and "gi" not in loaded


@pytest.mark.parametrize("value", [True, "2", 1.0, -1, 65, None])
def test_decode_threads_that_is_not_a_count_in_range_is_one_line(tmp_path, registry, value):
    path = write_video(tmp_path / "v.avi", "MJPG", (64, 48))
    errors = source_errors(
        registry, {"plugin": "video", "path": str(path), "decode_threads": value}
    )
    assert len(errors) == 1 and errors[0].startswith("source.decode_threads: "), errors


def test_the_capture_decodes_on_the_threads_it_is_given(tmp_path):
    """One decoding thread by default: the detector owns the cores (PERFORMANCE.md)."""
    path = write_video(tmp_path / "v.mp4", "mp4v", (64, 48))
    assert VideoSettings(path=path).decode_threads == 1
    for threads in (1, 3):
        source = VideoSource(VideoSettings(path=path, decode_threads=threads))
        source.open()
        try:
            assert source.cap is not None
            assert source.cap.get(cv2.CAP_PROP_N_THREADS) == threads
        finally:
            source.close()


def test_one_decoding_thread_gives_the_same_frames_as_ffmpegs_choice():
    video = shared_path("video", "one-by-one-person-detection.mp4")
    frames = {}
    for threads in (1, 0):
        source = VideoSource(VideoSettings(path=video, decode_threads=threads))
        source.open()
        try:
            frames[threads] = [source.read() for _ in range(40)]
        finally:
            source.close()
    for one, auto in zip(frames[1], frames[0], strict=True):
        assert one is not None and auto is not None and one.t_capture == auto.t_capture
        assert np.array_equal(one.pixels, auto.pixels)


# -- sensor time: every live source stamps when the picture was taken ------------------------


@given(
    received=st.floats(0, 1e6, allow_nan=False),
    age=st.floats(-10, 100, allow_nan=False),
    latency=st.floats(0, 5, allow_nan=False),
    max_age=st.floats(0.01, 60, allow_nan=False),
)
@example(received=100.0, age=-FUTURE_TOLERANCE_S * 2, latency=0.0, max_age=5.0)
@example(received=100.0, age=5.0 + 1e-9, latency=0.0, max_age=5.0)
@example(received=100.0, age=0.0, latency=0.0, max_age=5.0)
def test_a_sensor_time_is_the_capture_time_or_a_fault_naming_the_camera(
    received, age, latency, max_age
):
    """A plausible sensor time, less latency_s, is the capture time (never after the read);
    one in the future or older than max_sensor_age_s raises, naming the camera."""
    sensor = received - age
    age = received - sensor  # as the source sees it, after rounding
    if age < -FUTURE_TOLERANCE_S or age > max_age:
        with pytest.raises(StageFault, match=r"^rtsp camera X: sensor time"):
            sensor_stamp(sensor, received, latency, "rtsp camera X", max_age)
        return
    t = sensor_stamp(sensor, received, latency, "rtsp camera X", max_age)
    assert t <= received - latency + 1e-9
    assert t == pytest.approx(min(sensor, received) - latency)


@given(received=st.floats(0, 1e6, allow_nan=False), latency=st.floats(0, 5, allow_nan=False))
def test_a_camera_without_a_clock_is_as_old_as_its_latency_at_the_read(received, latency):
    assert sensor_stamp(None, received, latency, "stream X", 5.0) == received - latency


def test_ntp_time_lands_on_the_monotonic_clock():
    now_wall, now_mono = time.time(), time.monotonic()
    ntp_ns = round((now_wall - 0.25 + 2_208_988_800) * 1e9)
    assert ntp_ns_to_monotonic(ntp_ns, now_wall, now_mono) == pytest.approx(now_mono - 0.25)


@pytest.mark.parametrize(
    ("backend", "msec", "expected"),
    [
        ("V4L2", 12_345.5, 12.3455),
        ("V4L2", 0.0, None),
        ("V4L2", float("nan"), None),
        ("FFMPEG", 12_345.5, None),
        ("GSTREAMER", 1.0, None),
    ],
)
def test_only_the_v4l2_backend_gives_a_buffer_time(backend, msec, expected):
    got = v4l2_buffer_time(backend, msec)
    assert got == (pytest.approx(expected) if expected is not None else None)


@given(st.lists(st.sampled_from(["fail", "ok"]), max_size=30))
def test_the_reconnect_back_off_doubles_to_its_cap_and_resets(events):
    now = [0.0]
    backoff = Backoff(0.5, 4.0, clock=lambda: now[0])
    run = 0
    for event in events:
        if event == "fail":
            backoff.failed()
            run += 1
            assert backoff.delay_s == min(0.5 * 2 ** (run - 1), 4.0)
            assert backoff.wait_left() == pytest.approx(backoff.delay_s)
        else:
            backoff.succeeded()
            run = 0
            assert backoff.wait_left() == 0.0
        now[0] += 0.1
    assert backoff.delay_s <= 4.0


def test_the_rtsp_source_refuses_to_open_inside_its_back_off():
    """After a failed open the next one is refused at once, without touching the camera."""
    from fencekit_plugins.sources.rtsp import RtspSettings, RtspSource

    source = RtspSource(RtspSettings(url="rtsp://127.0.0.1:9/cam", reconnect_backoff_s=30))
    source.backoff.failed()
    refused = r"offline .* next attempt in .* \(reconnect back-off\)"
    with pytest.raises(FencekitError, match=refused):
        source.open()
    assert source.status()["online"] is False and source._pipeline is None


@pytest.mark.parametrize(
    ("settings", "path"),
    [
        ({"transport": "sctp"}, "source.transport"),
        ({"url": "http://cam/x"}, "source.url"),
        ({"read_timeout_s": 0}, "source.read_timeout_s"),
        ({"latency_s": -0.1}, "source.latency_s"),
        ({"reconnect_backoff_max_s": float("inf")}, "source.reconnect_backoff_max_s"),
    ],
)
def test_rtsp_settings_errors_are_one_line_naming_the_path(registry, settings, path):
    errors = source_errors(registry, {"plugin": "rtsp", "url": "rtsp://cam/x", **settings})
    assert len(errors) == 1 and errors[0].startswith(f"{path}: "), errors


def test_the_rtsp_url_password_stays_out_of_logs():
    from fencekit_plugins.sources.rtsp import RtspSettings, RtspSource, redact

    assert redact("rtsp://admin:s3cret@cam:554/a") == "rtsp://admin:***@cam:554/a"
    source = RtspSource(RtspSettings(url="rtsp://admin:s3cret@cam:554/a"))
    assert "s3cret" not in source.description


def test_a_stream_without_a_clock_says_so_at_start(mjpeg_url, caplog):
    source = StreamSource(StreamSettings(url=mjpeg_url, latency_s=0.05))
    with caplog.at_level("WARNING", logger="fencekit"):
        source.open()
    try:
        frame = source.read()
    finally:
        source.close()
    assert "has no sensor clock here" in caplog.text and "latency_s (0.05 s)" in caplog.text
    assert frame.t_received is not None
    assert frame.t_capture == pytest.approx(frame.t_received - 0.05)


@given(latency=st.floats(0.01, 2.0, allow_nan=False), index=st.integers(0, 80))
def test_a_scenario_frame_shows_the_scene_latency_s_before_it_arrives(latency, index):
    """The simulated camera delay is in the frame: its capture time is latency_s before its
    arrival, and its ground truth is the scene at the capture time."""
    from fencekit_plugins.sources.scenario import ScenarioSettings, ScenarioSource

    people = [{"size": [80, 200], "path": [[0.0, 100, 300], [3.0, 1100, 300]]}]
    settings = ScenarioSettings(people=people, fps=30.0, latency_s=latency)
    source = ScenarioSource(settings)
    source.open()
    for _ in range(index):
        source.read()
    frame = source.read()
    assert frame is not None and frame.t_received == pytest.approx(index / 30.0)
    assert frame.t_capture == pytest.approx(frame.t_received - latency)
    assert frame.truth == source.truth_at(frame.t_capture)
    assert frame.received - frame.t_capture == pytest.approx(latency)
