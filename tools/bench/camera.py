"""An IP camera on loopback (GStreamer's RTSP server) and the sensor-to-command benchmark.

    python -m fencekit_tools.bench.camera            # the benchmark: writes
                                                     # docs/measurements/camera-DATE.md
    python -m fencekit_tools.bench.camera serve --port N clock   # frames that carry their time
    python -m fencekit_tools.bench.camera serve --port N video --path FILE.mp4  # not re-encoded

The server runs as a process of its own, so a test or the benchmark can kill it as a camera
dies and start it again on the same port (`CameraProcess`); `Relay` holds every byte from it
for a while, as a slow network does.

`clock` pushes frames into an `appsrc` at --fps, each drawn with the `time.monotonic()` at
which it was taken (`stamp_pixels`), in blocks that survive H.264; `read_stamp` reads it
back. CLOCK_MONOTONIC is one clock for every process on the machine, so a client that reads
a frame knows its true age. The server's RTCP sender reports map RTP time to this machine's
wall clock (rtpbin's default NTP time source): the server's clock is this machine's, as a
camera's is after NTP/PTP sync. It prints `READY <port>` once it listens.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import platform
import queue
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fencekit.types import Command, Detection, Frame, Mode, RobotState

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

    def unsynchronised(media: Any) -> None:
        """The server's RTCP sender reports on its pipeline's running time, not wall time: a
        camera whose clock was never set (its NTP time is seconds after 1900)."""
        elements = media.get_element().get_parent().iterate_recurse()
        while True:
            result, element = elements.next()
            if result != Gst.IteratorResult.OK:
                return
            factory = element.get_factory()
            if factory is not None and factory.get_name() == "rtpbin":
                Gst.util_set_object_arg(element, "ntp-time-source", "running-time")

    def configure(_factory: object, media: Any) -> None:
        if args.unsynchronised:
            media.connect("prepared", unsynchronised)
        if args.mode != "clock":
            return
        element = media.get_element()
        appsrc = element.get_by_name_recurse_up("src")
        stop = threading.Event()
        media.connect("unprepared", lambda *_: stop.set())
        threading.Thread(target=_push, args=(Gst, appsrc, args.fps, stop), daemon=True).start()

    factory.connect("media-configure", configure)
    server.get_mount_points().add_factory("/cam", factory)
    if server.attach(None) == 0:
        sys.exit(f"cannot listen on 127.0.0.1:{args.port}")
    print(f"READY {server.get_bound_port()}", flush=True)
    loop = GLib.MainLoop()
    if args.exit_with_stdin:  # started by CameraProcess: end with the process that did

        def orphaned() -> None:
            sys.stdin.read()
            os._exit(0)

        threading.Thread(target=orphaned, daemon=True).start()
    loop.run()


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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class CameraProcess:
    """The RTSP server as a process that can die and come back on the same port."""

    def __init__(
        self, mode: str = "clock", path: str = "", fps: int = 10, unsynchronised: bool = False
    ) -> None:
        self.mode, self.path, self.fps = mode, path, fps
        self.unsynchronised = unsynchronised
        self.port = free_port()
        self.process: subprocess.Popen[str] | None = None

    @property
    def url(self) -> str:
        return f"rtsp://127.0.0.1:{self.port}/cam"

    def start(self, timeout_s: float = 20.0) -> None:
        args = [sys.executable, "-m", "fencekit_tools.bench.camera", "serve"]
        args += ["--port", str(self.port), "--fps", str(self.fps), "--exit-with-stdin"]
        args += [self.mode]
        if self.path:
            args += ["--path", self.path]
        if self.unsynchronised:
            args.insert(-1, "--unsynchronised")
        # its stdin is ours: it ends when we do, even if we die before kill()
        self.process = subprocess.Popen(
            args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        assert self.process.stdout is not None
        ready, _, _ = select.select([self.process.stdout], [], [], timeout_s)
        line = self.process.stdout.readline() if ready else ""
        if not line.startswith("READY"):
            self.kill()
            raise RuntimeError(f"the RTSP server did not start: {line!r}")

    def kill(self) -> None:
        if self.process is not None:
            self.process.kill()
            self.process.wait(timeout=10)
            for pipe in (self.process.stdin, self.process.stdout):
                if pipe is not None:
                    pipe.close()
            self.process = None


class Relay:
    """A TCP relay on loopback that holds every byte from the camera `delay_s` before passing
    it on: RTSP over TCP carries the RTP and RTCP too, so the whole stream is late."""

    def __init__(self, target_port: int, delay_s: float) -> None:
        self.target, self.delay = target_port, delay_s
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.listener.getsockname()[1])
        self.closed = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def url(self) -> str:
        return f"rtsp://127.0.0.1:{self.port}/cam"

    def _accept(self) -> None:
        self.listener.settimeout(0.2)
        while not self.closed.is_set():
            try:
                client, _ = self.listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", self.target))
            threading.Thread(target=self._pump, args=(client, upstream, 0.0), daemon=True).start()
            threading.Thread(
                target=self._pump, args=(upstream, client, self.delay), daemon=True
            ).start()

    def _pump(self, src: socket.socket, dst: socket.socket, delay: float) -> None:
        held: queue.Queue[tuple[float, bytes]] = queue.Queue()

        def send() -> None:
            while True:
                due, data = held.get()
                if not data:
                    break
                time.sleep(max(due - time.monotonic(), 0.0))
                try:
                    dst.sendall(data)
                except OSError:
                    break
            dst.close()

        threading.Thread(target=send, daemon=True).start()
        while not self.closed.is_set():
            try:
                data = src.recv(65536)
            except OSError:
                data = b""
            held.put((time.monotonic() + delay, data))
            if not data:
                break
        src.close()

    def close(self) -> None:
        self.closed.set()
        self.listener.close()


class TrueAges:
    """A detector that sees nobody and notes each frame's drawn capture time and stamps."""

    def __init__(self) -> None:
        self.born: dict[int, float] = {}
        self.frames: dict[int, Frame] = {}

    def detect(self, frame: Frame) -> list[Detection]:
        born = read_stamp(frame.pixels)
        if born is not None:
            self.born[frame.index] = born
        self.frames[frame.index] = Frame(
            frame.pixels[:1, :1], frame.index, frame.t_capture, t_received=frame.t_received
        )
        return []


@dataclass
class LoopRun:
    """One run of the real loop on the rtsp source, with what reached the robot and when."""

    detector: TrueAges
    sent: list[tuple[float, Command]]
    halts: list[float]
    bound: float
    source: Any
    marks: dict[str, float] = field(default_factory=dict)


def run_loop(
    url: str,
    log_path: Path,
    script: Callable[[LoopRun, Callable[[Callable[[], bool], float], None]], None],
    safety: dict[str, Any] | None = None,
    **source_settings: Any,
) -> LoopRun:
    """The real pipeline (vertical-three zoner, paper policy, closed-form optimizer) on the
    rtsp source at `url` with the log robot; `script(run, wait_for)` drives the camera."""
    from fencekit_plugins.optimizers.closed_form import ClosedFormSolver, QPWeights
    from fencekit_plugins.policies.paper import PaperPolicy, PaperPolicySettings
    from fencekit_plugins.robots.log import LogRobot, LogRobotSettings
    from fencekit_plugins.sources.rtsp import RtspSettings, RtspSource
    from fencekit_plugins.zoners.vertical_three import VerticalThreeSettings, VerticalThreeZoner

    from fencekit.config import parse_config
    from fencekit.controller import MotionController
    from fencekit.pipeline import Pipeline, Stages
    from fencekit.registry import load_registry

    config = parse_config(
        {
            "source": {"plugin": "rtsp", "url": url, **source_settings},
            "detector": {"plugin": "simulated"},
            "robot": {"plugin": "log", "output": str(log_path)},
            "safety": safety or {},
        },
        load_registry(),
    )
    source = RtspSource(RtspSettings(url=url, **source_settings))
    detector = TrueAges()
    sent: list[tuple[float, Command]] = []
    halts: list[float] = []

    class TimedLogRobot(LogRobot):
        def execute(self, command: Command) -> None:
            sent.append((time.monotonic(), command))
            super().execute(command)

        def halt(self, reason: str) -> None:
            halts.append(time.monotonic())
            super().halt(reason)

        def poll(self, now: float) -> RobotState:
            # an arm always waiting for its next leg: a command on every frame, to measure
            state = super().poll(now)
            state.awaiting_move = True
            return state

    robot = TimedLogRobot(LogRobotSettings(output=str(log_path)))
    stages = Stages(
        source,
        detector,
        VerticalThreeZoner(VerticalThreeSettings()),
        PaperPolicy(PaperPolicySettings(t_buffer_s=0.0, stop_release_s=0.5)),
        MotionController(ClosedFormSolver(QPWeights()), config.motion),
        robot,
    )
    pipeline = Pipeline(config, stages=stages)
    bound = pipeline.decision_bound()
    assert bound is not None
    run = LoopRun(detector, sent, halts, bound, source)
    done = threading.Event()

    def loop() -> None:
        try:
            pipeline.run()
        finally:
            done.set()

    threading.Thread(target=loop, daemon=True).start()

    def wait_for(what: Callable[[], bool], timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while not what() and time.monotonic() < end and not done.is_set():
            time.sleep(0.01)
        if not what():
            pipeline.request_stop("the run did not get there")
            raise RuntimeError("the run did not get there")

    try:
        script(run, wait_for)
    finally:
        pipeline.request_stop("done")
        done.wait(30)
    return run


def _pcts(values: list[float]) -> dict[str, float]:
    arr = np.asarray(values, dtype=float) * 1e3
    return {
        "n": int(arr.size),
        "p50_ms": round(float(np.percentile(arr, 50)), 1),
        "p99_ms": round(float(np.percentile(arr, 99)), 1),
    }


def _steady(
    url: str, log_path: Path, seconds: float, transport: str = "tcp", **safety: Any
) -> LoopRun:
    def script(run: LoopRun, wait_for: Callable[[Callable[[], bool], float], None]) -> None:
        wait_for(lambda: len(run.detector.frames) > 0, 30)
        time.sleep(seconds)

    return run_loop(url, log_path, script, safety, transport=transport)


def latencies(run: LoopRun) -> dict[str, dict[str, float]]:
    """Per command sent on a seen frame: sensor-to-command, read-to-command, true age."""
    sensor, read, true = [], [], []
    for t, command in run.sent:
        frame = run.detector.frames.get(command.frame_index)
        if frame is None or frame.t_received is None:
            continue
        sensor.append(t - frame.t_capture)
        read.append(t - frame.t_received)
        if (born := run.detector.born.get(command.frame_index)) is not None:
            true.append(t - born)
    errors = [
        f.t_capture - run.detector.born[i]
        for i, f in run.detector.frames.items()
        if i in run.detector.born
    ]
    return {
        "sensor_to_command": _pcts(sensor),
        "read_to_command": _pcts(read),
        "true_age_at_command": _pcts(true),
        "stamp_error": _pcts(errors),
    }


def _loss(url: str, camera: CameraProcess, log_path: Path) -> dict[str, float]:
    """Kill the camera, start it again after 1 s: how long to the halt or STOP, how long to
    the first move after the restart."""

    def script(run: LoopRun, wait_for: Callable[[Callable[[], bool], float], None]) -> None:
        wait_for(lambda: any(c.mode != Mode.STOP for _, c in run.sent), 30)
        time.sleep(1.0)
        run.marks["kill"] = time.monotonic()
        camera.kill()
        time.sleep(1.0)
        run.marks["restart"] = time.monotonic()
        camera.start()
        wait_for(lambda: run.source.online, 30)
        run.marks["online"] = time.monotonic()
        wait_for(
            lambda: any(t > run.marks["restart"] and c.mode != Mode.STOP for t, c in run.sent), 30
        )

    run = run_loop(url, log_path, script, reconnect_backoff_s=0.1, reconnect_backoff_max_s=0.5)
    kill, restart = run.marks["kill"], run.marks["restart"]
    stops = [t for t, c in run.sent if c.mode == Mode.STOP and t > kill]
    first_stop = min([*stops, *(t for t in run.halts if t > kill)])
    first_move = min(t for t, c in run.sent if c.mode != Mode.STOP and t > restart)
    online = run.marks.get("online", math.nan)
    before = [
        run.detector.born[c.frame_index]
        for t, c in run.sent
        if c.mode != Mode.STOP and t > kill and c.frame_index in run.detector.born
    ]
    return {
        "kill_to_stop_ms": round((first_stop - kill) * 1e3, 1),
        "restart_to_online_s": round(online - restart, 3),
        "restart_to_move_s": round(first_move - restart, 3),
        "moves_on_pre_loss_frames": sum(b < kill for b in before),
        "bound_ms": round(run.bound * 1e3, 1),
    }


def opencv_stream(url: str, frames: int = 100, skip: int = 40) -> dict[str, Any]:
    """The `stream` source (OpenCV's FFmpeg backend) on the same camera: how far its
    read-time stamp is from the true capture time, on the first frame and after `skip`."""
    from fencekit_plugins.sources.stream import StreamSettings, StreamSource

    source = StreamSource(StreamSettings(url=url))
    t0 = time.monotonic()
    source.open()
    opened = time.monotonic() - t0
    errors: list[float] = []
    intact = 0
    try:
        for i in range(frames):
            frame = source.read()
            assert frame is not None
            born = read_stamp(frame.pixels)
            if born is None:
                continue
            intact += 1
            if i == 0:
                first = frame.t_capture - born
            if i >= skip:
                errors.append(frame.t_capture - born)
    finally:
        source.close()
    return {
        "drained_at_open": source.drained,
        "open_s": round(opened, 3),
        "first_frame_error_s": round(first, 3) if "first" in locals() else None,
        "error_after_skip": _pcts(errors) if errors else None,
        "intact": f"{intact} of {frames}",
    }


def bench(seconds: float = 20.0) -> dict[str, Any]:
    """Direct, and through a 200 ms relay: latency of every command; then a loss."""
    out: dict[str, Any] = {}
    camera = CameraProcess()
    camera.start()
    try:
        with tempfile.TemporaryDirectory() as folder:
            log_path = Path(folder) / "commands.jsonl"
            out["direct"] = latencies(_steady(camera.url, log_path, seconds))
            out["udp"] = latencies(_steady(camera.url, log_path, seconds, "udp"))
            relay = Relay(camera.port, 0.2)
            try:
                late = _steady(relay.url(), log_path, seconds, max_frame_age_s=0.5)
                out["relay_200ms"] = latencies(late)
            finally:
                relay.close()
            out["loss"] = _loss(camera.url, camera, log_path)
        out["opencv_stream"] = opencv_stream(camera.url)
    finally:
        camera.kill()
    return out


def report(results: dict[str, Any], seconds: float) -> str:
    from .common import cpu_name

    lines = [
        f"# Camera: sensor-to-command latency on the RTSP path, {dt.date.today().isoformat()}",
        "",
        f"CPU: {cpu_name()} ({os.cpu_count()} cores), {platform.system()} "
        f"{platform.release()}, Python {platform.python_version()}.",
        f"Command: `python -m fencekit_tools.bench.camera --seconds {seconds:g}`.",
        "",
        "GStreamer's RTSP server on loopback serves H.264 (x264, zerolatency, 320x240, 10 "
        "fps) of frames that carry the monotonic time they were taken at; the `rtsp` source "
        "(TCP; the udp rows RTP over UDP) reads it into the real loop (vertical-three "
        "zoner, paper policy, closed-form optimizer) with a detector that sees nobody and "
        "the log robot. Each figure is per command sent on a seen frame, from the robot "
        "backend's `execute`:",
        "",
        "- sensor-to-command: send time minus the frame's `t_capture` (its RTCP-mapped sensor "
        "time): what every age check now uses;",
        "- read-to-command: send time minus `t_received` (what the ages meant before);",
        "- true age at command: send time minus the time drawn in the pixels;",
        "- stamp error: `t_capture` minus the drawn time, per frame.",
        "",
        "Through the relay every frame is over 200 ms old, more than the default bound "
        "(`min(3 frame periods, 0.2 s)`), so with default settings every one is refused as "
        "stale and the arm never moves; that run sets `safety.max_frame_age_s: 0.5`.",
        "",
        "| path | measure | n | p50 ms | p99 ms |",
        "|---|---|---|---|---|",
    ]
    for path in ("direct", "udp", "relay_200ms"):
        for name, row in results[path].items():
            lines.append(
                f"| {path} | {name.replace('_', ' ')} | {row['n']} | {row['p50_ms']} | "
                f"{row['p99_ms']} |"
            )
    loss = results["loss"]
    lines += [
        "",
        "A loss: the server is killed after a move, started again 1 s later "
        "(reconnect back-off 0.1 s doubling to 0.5 s):",
        "",
        f"- kill to the first halt or STOP: {loss['kill_to_stop_ms']} ms (the bound, "
        f"`decision_bound`, is {loss['bound_ms']} ms);",
        f"- restart to the camera online again: {loss['restart_to_online_s']} s (the "
        "reopen's back-off, then the wait for the camera's first RTCP sender report: frames "
        "before it have no sensor time and are dropped);",
        f"- restart to the first move: {loss['restart_to_move_s']} s (then fresh frames "
        "for `stop_release_s` 0.5 s);",
        f"- moves on frames taken before the kill, sent after it: "
        f"{loss['moves_on_pre_loss_frames']}.",
        "",
    ]
    cv = results["opencv_stream"]
    lines += [
        "The `stream` source (OpenCV's FFmpeg backend, stamped at the read) on the same "
        f"camera: open {cv['open_s']} s, {cv['drained_at_open']} frames read at open to "
        "reach the live edge (all but the last dropped); the first frame's stamp is "
        f"{cv['first_frame_error_s']} s after its true capture time (None: it did not decode "
        f"intact); after 40 frames the stamp is late by {cv['error_after_skip']} (ms); "
        f"frames whose drawn time decoded intact: {cv['intact']}.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m fencekit_tools.bench.camera")
    sub = parser.add_subparsers(dest="command")
    serve = sub.add_parser("serve", help="run the loopback RTSP camera")
    serve.add_argument("--port", type=int, default=0)
    serve.add_argument("--fps", type=int, default=10)
    serve.add_argument("--path", default="")
    serve.add_argument("--unsynchronised", action="store_true", help="a clock never set")
    serve.add_argument("--exit-with-stdin", action="store_true", help="end at stdin's EOF")
    serve.add_argument("mode", choices=["clock", "video"])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--output", default="")
    args = parser.parse_args(argv)
    if args.command == "serve":
        _serve(args)
        return
    results = bench(args.seconds)
    text = report(results, args.seconds)
    output = args.output or f"docs/measurements/camera-{dt.date.today().isoformat()}.md"
    Path(output).parent.mkdir(parents=True, exist_ok=True)
    Path(output).write_text(text, encoding="utf-8")
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
