"""A real RTSP server on loopback for the camera tests: GStreamer's gst-rtsp-server.

Run as a process of its own (so a test can kill it as a camera dies):

    python tests/rtsp_server.py --port N clock     # frames that carry their capture time
    python tests/rtsp_server.py --port N video --path FILE.mp4   # an H.264 file, not re-encoded

`clock` pushes frames into an `appsrc` at --fps, each drawn with the `time.monotonic()` at
which it was taken (`stamp_pixels`), in blocks that survive H.264; `read_stamp` reads it
back. CLOCK_MONOTONIC is one clock for every process on the machine, so a client that reads
a frame knows its true age. The server's RTCP sender reports map RTP time to this machine's
wall clock (rtpbin's default NTP time source): the server's clock is this machine's, as a
camera's is after NTP/PTP sync. It prints `READY <port>` once it listens.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import numpy as np

BITS = 48
"""Microseconds of time.monotonic(), modulo 2**48 (8.9 years)."""
BLOCK = 16
"""Pixels per side of one bit's block: one H.264 macroblock."""
WIDTH, HEIGHT = 320, 240


def stamp_pixels(pixels: np.ndarray, t: float) -> None:
    """Draw `t` (seconds of time.monotonic()) into the top rows: each bit a black or white
    block, then every bit again inverted (a checksum a damaged frame fails)."""
    value = round(t * 1e6) % (1 << BITS)
    bits = [(value >> k) & 1 for k in range(BITS)]
    per_row = pixels.shape[1] // BLOCK
    for i, bit in enumerate(bits + [1 - b for b in bits]):
        row, col = divmod(i, per_row)
        pixels[row * BLOCK : (row + 1) * BLOCK, col * BLOCK : (col + 1) * BLOCK] = 255 * bit


def read_stamp(pixels: np.ndarray) -> float | None:
    """The time `stamp_pixels` drew, in seconds, or None if the frame does not carry one."""
    per_row = pixels.shape[1] // BLOCK
    if pixels.shape[1] < BLOCK * 8 or per_row * (pixels.shape[0] // BLOCK) < (2 * BITS):
        return None
    bits = []
    for i in range(2 * BITS):
        row, col = divmod(i, per_row)
        y, x = row * BLOCK + 4, col * BLOCK + 4  # the block's middle, clear of its edges
        block = pixels[y : y + BLOCK - 8, x : x + BLOCK - 8]
        bits.append(1 if float(block.mean()) > 127 else 0)
    if any(a == b for a, b in zip(bits[:BITS], bits[BITS:], strict=True)):
        return None
    value = sum(bit << k for k, bit in enumerate(bits[:BITS]))
    return value / 1e6


def _serve(args: argparse.Namespace) -> None:
    import gi

    gi.require_version("Gst", "1.0")
    gi.require_version("GstRtspServer", "1.0")
    from gi.repository import GLib, Gst, GstRtspServer

    Gst.init(None)
    server = GstRtspServer.RTSPServer()
    server.set_address("127.0.0.1")
    server.set_service(str(args.port))
    factory = GstRtspServer.RTSPMediaFactory()
    if args.mode == "clock":
        launch = (
            f"( appsrc name=src is-live=true do-timestamp=true format=time "
            f"caps=video/x-raw,format=BGR,width={WIDTH},height={HEIGHT},"
            f"framerate={args.fps}/1 ! videoconvert ! video/x-raw,format=I420 ! "
            "x264enc tune=zerolatency speed-preset=ultrafast bitrate=800 "
            f"key-int-max={args.fps} ! rtph264pay name=pay0 pt=96 config-interval=-1 )"
        )
    else:
        launch = (
            f'( filesrc location="{args.path}" ! qtdemux ! h264parse ! '
            "rtph264pay name=pay0 pt=96 config-interval=-1 )"
        )
    factory.set_launch(launch)
    factory.set_shared(False)

    def configure(_factory: object, media: object) -> None:
        if args.mode != "clock":
            return
        element = media.get_element()  # type: ignore[attr-defined]
        appsrc = element.get_by_name_recurse_up("src")
        stop = threading.Event()
        media.connect("unprepared", lambda *_: stop.set())  # type: ignore[attr-defined]
        threading.Thread(target=_push, args=(Gst, appsrc, args.fps, stop), daemon=True).start()

    factory.connect("media-configure", configure)
    server.get_mount_points().add_factory("/cam", factory)
    if server.attach(None) == 0:
        sys.exit(f"cannot listen on 127.0.0.1:{args.port}")
    print(f"READY {server.get_bound_port()}", flush=True)
    GLib.MainLoop().run()


def _push(Gst: object, appsrc: object, fps: int, stop: threading.Event) -> None:
    """Frames at `fps`, each stamped with the monotonic time at which it is handed over."""
    period = 1.0 / fps
    pixels = np.full((HEIGHT, WIDTH, 3), 90, np.uint8)
    next_t = time.monotonic()
    while not stop.is_set():
        next_t += period
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        t = time.monotonic()
        stamp_pixels(pixels, t)
        buffer = Gst.Buffer.new_wrapped(pixels.tobytes())  # type: ignore[attr-defined]
        if appsrc.emit("push-buffer", buffer) != Gst.FlowReturn.OK:  # type: ignore[attr-defined]
            return


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--fps", type=int, default=10)
    parser.add_argument("--path", default="")
    parser.add_argument("mode", choices=["clock", "video"])
    _serve(parser.parse_args())


if __name__ == "__main__":
    main()
