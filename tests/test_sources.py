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
from fencekit_plugins.sources.images import ImagesSettings, ImagesSource
from fencekit_plugins.sources.stream import StreamSettings, StreamSource

from fencekit.types import FencekitError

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
