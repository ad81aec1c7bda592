"""An IP camera on RTSP through GStreamer, each frame stamped with the camera's own clock.

The camera stamps every RTP packet with its media clock and, in its RTCP sender reports,
says which wall time (NTP) an RTP time is. GStreamer's `rtspsrc` (with
`add-reference-timestamp-meta`) maps each frame's RTP time through the latest report and
attaches the result as a `timestamp/x-ntp` reference; this source reads it at the `appsink`
and puts it on `time.monotonic()`: `Frame.t_capture` is then when the camera took the
picture, less `latency_s`, so every age counts what the camera's encoder, the network, the
jitter buffer and the decoder held. OpenCV's FFmpeg backend (the `stream` source) hides RTP
time; why GStreamer and not PyAV, with numbers, is in docs/CAMERAS.md.

A frame that arrives before the camera's first sender report has no wall time: it is
dropped (counted in `status()`) unless `require_sensor_time` is false, so the first move
after an open waits for a frame whose age is known. A sensor time in the future or older
than `max_sensor_age_s` is a clock fault naming the camera (its clock is not synchronised
with this machine's).

Losses: a transport error or end of stream is raised at the next `read()`, before any frame
still held is handed out (so nothing from before the loss is decided after it); no frame for
`read_timeout_s` is a loss too. The pipeline then stops the arm and reopens the source; each
failed open or loss doubles the wait before the next attempt (`reconnect_backoff_s` up to
`reconnect_backoff_max_s`), and an `open()` inside that wait is refused at once without
touching the camera. `online` and `status()` say whether the camera is delivering.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import re
import sys
import time
from typing import Any, Literal

import numpy as np
from pydantic import Field

from fencekit.plugin import (
    FencekitError,
    Frame,
    PluginSettings,
    Register,
    Source,
    StageFault,
    hookimpl,
)

from ._clock import (
    Backoff,
    latency_field,
    max_sensor_age_field,
    ntp_ns_to_monotonic,
    sensor_stamp,
)

log = logging.getLogger("fencekit")
POLL_S = 0.02
"""How often a waiting read looks at the bus: a lost camera is heard within this."""
NTP_CAPS = "timestamp/x-ntp"


class RtspSettings(PluginSettings):
    url: str = Field(pattern=r"^rtsps?://\S+$", description="the camera's RTSP URL")
    transport: Literal["tcp", "udp"] = Field(
        "tcp",
        description="RTP over the RTSP connection (tcp: through firewalls and NAT, no loss) "
        "or over UDP (udp: lower latency on a clean LAN, a lost packet is a damaged frame)",
    )
    open_timeout_s: float = Field(
        10.0,
        gt=0,
        le=120,
        allow_inf_nan=False,
        description="how long an open may take, to the first frame with a sensor time, s",
    )
    read_timeout_s: float = Field(
        1.0,
        gt=0,
        le=60,
        allow_inf_nan=False,
        description="no frame for this long is a loss (the camera is offline), s; the "
        "watchdog has stopped the arm long before",
    )
    reconnect_backoff_s: float = Field(
        0.5, gt=0, le=60, allow_inf_nan=False, description="wait after the first failure, s"
    )
    reconnect_backoff_max_s: float = Field(
        10.0,
        gt=0,
        le=600,
        allow_inf_nan=False,
        description="the wait doubles after each failure up to this, s",
    )
    jitter_buffer_s: float = Field(
        0.0,
        ge=0,
        le=2,
        allow_inf_nan=False,
        description="rtspsrc's jitter buffer (its `latency`), s: 0 hands each frame on as it "
        "arrives; on UDP over a jittery network a little reorders packets",
    )
    latency_s: float = latency_field()
    max_sensor_age_s: float = max_sensor_age_field()
    require_sensor_time: bool = Field(
        True,
        description="drop frames without a sensor time (before the camera's first RTCP "
        "sender report); false stamps them at the read instead, blind to the stream's delay",
    )
    decode_threads: int = Field(
        1, ge=0, le=64, strict=True, description="decoder threads (0: the decoder's choice)"
    )
    fps: float | None = Field(None, gt=0, description="nominal rate; default: the stream's")


def redact(url: str) -> str:
    """The URL without its password, for logs and fault causes."""
    return re.sub(r"^(rtsps?://)([^/@:]*):[^/@]*@", r"\1\2:***@", url)


def _gst() -> Any:
    """GStreamer, initialised; the first call loads it into the process."""
    _unwind_from_libgcc()
    try:
        import gi

        gi.require_version("Gst", "1.0")
        from gi.repository import Gst
    except (ImportError, ValueError) as exc:
        raise FencekitError(
            "source rtsp needs GStreamer and PyGObject: pip install 'fencekit[rtsp]' and the "
            "system's GStreamer (Debian: .ci/apt-packages-camera.txt); "
            f"{type(exc).__name__}: {exc}"
        ) from None
    if not Gst.is_initialized():
        Gst.init(None)
    return Gst


def _unwind_from_libgcc() -> None:
    """Make libgcc_s, not libunwind, the process's C++ unwinder before GStreamer loads.

    Debian's libgstreamer links libunwind, whose `_Unwind_Resume` then comes first in the
    global symbol order; a C++ exception thrown and caught inside a wheel built against
    libgcc_s (OpenVINO's, measured: building the yolov8-onnx detector on OpenVINO after an
    RTSP pipeline had run) is then unwound by the wrong library and the process aborts.
    Loading libgcc_s globally first keeps the usual order. Harmless where either is absent.
    """
    if "gi.repository.Gst" in sys.modules:
        return
    with contextlib.suppress(OSError):
        ctypes.CDLL("libgcc_s.so.1", mode=ctypes.RTLD_GLOBAL)


class RtspSource:
    """A live IP camera on RTSP (H.264, H.265, MJPEG, whatever decodebin decodes)."""

    live = True

    def __init__(self, settings: RtspSettings):
        self.settings = settings
        self.description = f"rtsp camera {redact(settings.url)}"
        self.fps = settings.fps or 0.0
        self.index = 0
        self.online = False
        """True from an open that delivered a frame until the next loss."""
        self.offline_cause: str | None = "not opened yet"
        self.changed_at = time.monotonic()
        self.losses = 0
        self.opens = 0
        self.unstamped = 0
        """Frames dropped because they had no sensor time (before the first sender report)."""
        self.last_sensor_age_s: float | None = None
        self.backoff = Backoff(settings.reconnect_backoff_s, settings.reconnect_backoff_max_s)
        self._pipeline: Any = None
        self._sink: Any = None
        self._bus: Any = None
        self._pending: Frame | None = None

    # -- the Source protocol -------------------------------------------------------------

    def open(self) -> None:
        if (left := self.backoff.wait_left()) > 0:
            raise FencekitError(
                f"source: {self.description} is offline ({self.offline_cause}); next attempt "
                f"in {left:.2f} s (reconnect back-off)"
            )
        self.close()
        try:
            self._start()
            deadline = time.monotonic() + self.settings.open_timeout_s
            frame = self._next(deadline, "open_timeout_s", self.settings.open_timeout_s)
        except BaseException as exc:
            self.close()
            self._went_offline(str(exc))
            if isinstance(exc, FencekitError):
                raise FencekitError(f"source: {exc}") from None
            raise
        self._pending = frame
        self.opens += 1
        self._came_online()
        if frame.t_received is not None:
            log.info(
                "%s open: frame age from the camera's RTCP-mapped sensor time, plus "
                "latency_s %g s (first frame %.3f s old)",
                self.description,
                self.settings.latency_s,
                frame.t_received - frame.t_capture,
            )

    def read(self) -> Frame | None:
        if self._pipeline is None:
            raise StageFault(f"{self.description} is not open")
        if self._pending is not None:
            frame, self._pending = self._pending, None
            return self._indexed(frame)
        try:
            deadline = time.monotonic() + self.settings.read_timeout_s
            frame = self._next(deadline, "read_timeout_s", self.settings.read_timeout_s)
        except BaseException as exc:
            self._went_offline(str(exc))
            raise
        return self._indexed(frame)

    def close(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        self._sink = self._bus = None
        self._pending = None
        if pipeline is not None:
            Gst = _gst()
            pipeline.set_state(Gst.State.NULL)
            if self.online:
                self.online = False
                self.offline_cause = "closed"
                self.changed_at = time.monotonic()

    def status(self) -> dict[str, object]:
        """What `/status`, events and metrics show of this camera."""
        return {
            "camera": self.description,
            "online": self.online,
            "since": round(self.changed_at, 6),
            "cause": None if self.online else self.offline_cause,
            "losses": self.losses,
            "opens": self.opens,
            "unstamped_frames": self.unstamped,
            "sensor_age_s": None
            if self.last_sensor_age_s is None
            else round(self.last_sensor_age_s, 6),
            "next_attempt_in_s": round(self.backoff.wait_left(), 3),
        }

    # -- inside -----------------------------------------------------------------------------

    def _indexed(self, frame: Frame) -> Frame:
        out = Frame(frame.pixels, self.index, frame.t_capture, t_received=frame.t_received)
        self.index += 1
        return out

    def _start(self) -> None:
        Gst = _gst()
        s = self.settings
        pipeline = Gst.Pipeline.new("fencekit-rtsp")
        src = _element(Gst, "rtspsrc")
        src.set_property("location", s.url)
        src.set_property("latency", round(s.jitter_buffer_s * 1000))
        Gst.util_set_object_arg(src, "protocols", s.transport)
        timeout_us = round(s.open_timeout_s * 1e6)
        src.set_property("tcp-timeout", timeout_us)
        src.set_property("timeout", round(max(s.read_timeout_s, 0.1) * 1e6))
        src.set_property("add-reference-timestamp-meta", True)
        src.set_property("drop-on-latency", True)
        decode = _element(Gst, "decodebin")
        convert = _element(Gst, "videoconvert")
        caps = _element(Gst, "capsfilter")
        caps.set_property("caps", Gst.Caps.from_string("video/x-raw,format=BGR"))
        sink = _element(Gst, "appsink")
        for key, value in (("max-buffers", 1), ("drop", True), ("sync", False)):
            sink.set_property(key, value)
        sink.set_property("emit-signals", False)
        for element in (src, decode, convert, caps, sink):
            pipeline.add(element)
        if not (convert.link(caps) and caps.link(sink)):
            raise FencekitError(f"{self.description}: cannot link videoconvert to appsink")

        def on_src_pad(_src: Any, pad: Any) -> None:
            caps_now = pad.get_current_caps() or pad.query_caps(None)
            media = caps_now.get_structure(0).get_string("media") if caps_now.get_size() else None
            sinkpad = decode.get_static_pad("sink")
            if media == "video" and not sinkpad.is_linked():
                pad.link(sinkpad)

        def on_decoded_pad(_decode: Any, pad: Any) -> None:
            sinkpad = convert.get_static_pad("sink")
            caps_now = pad.get_current_caps() or pad.query_caps(None)
            name = caps_now.get_structure(0).get_name() if caps_now.get_size() else ""
            if name.startswith("video/") and not sinkpad.is_linked():
                pad.link(sinkpad)

        def on_element(_bin: Any, element: Any) -> None:
            # the decoder's threads (avdec_*: max-threads; others have none to set)
            if element.find_property("max-threads") is not None:
                element.set_property("max-threads", s.decode_threads)

        src.connect("pad-added", on_src_pad)
        decode.connect("pad-added", on_decoded_pad)
        decode.connect("element-added", on_element)
        self._pipeline, self._sink, self._bus = pipeline, sink, pipeline.get_bus()
        if pipeline.set_state(Gst.State.PLAYING) == Gst.StateChangeReturn.FAILURE:
            raise FencekitError(f"{self.description}: GStreamer would not start the pipeline")

    def _next(self, deadline: float, setting: str, limit: float) -> Frame:
        """The next frame with a usable stamp; raises on a loss or when `deadline` passes."""
        Gst = _gst()
        sink = self._sink
        while True:
            self._raise_bus_error(Gst)
            sample = sink.emit("try-pull-sample", round(POLL_S * 1e9))
            if sample is not None:
                self._raise_bus_error(Gst)  # a loss known now: the sample is from before it
                frame = self._frame(Gst, sample)
                if frame is not None:
                    self.backoff.succeeded()
                    return frame
            elif sink.get_property("eos"):
                raise StageFault(f"{self.description}: the stream ended (the camera closed it)")
            if time.monotonic() > deadline:
                why = (
                    f"no frame with a sensor time in {limit:g} s ({setting}; {self.unstamped} "
                    "without one: does the camera send RTCP sender reports?)"
                    if self.unstamped and self.settings.require_sensor_time
                    else f"no frame in {limit:g} s ({setting})"
                )
                raise StageFault(f"{self.description}: {why}")

    def _raise_bus_error(self, Gst: Any) -> None:
        kinds = Gst.MessageType.ERROR | Gst.MessageType.EOS
        message = self._bus.pop_filtered(kinds)
        if message is None:
            return
        if message.type == Gst.MessageType.EOS:
            raise StageFault(f"{self.description}: the stream ended (the camera closed it)")
        error, _debug = message.parse_error()
        raise StageFault(f"{self.description}: {error.message}")

    def _frame(self, Gst: Any, sample: Any) -> Frame | None:
        received, now_wall = time.monotonic(), time.time()
        buffer = sample.get_buffer()
        meta = buffer.get_reference_timestamp_meta(Gst.Caps.from_string(NTP_CAPS))
        sensor = None
        if meta is not None:
            sensor = ntp_ns_to_monotonic(meta.timestamp, now_wall, received)
        elif self.settings.require_sensor_time:
            self.unstamped += 1
            return None
        structure = sample.get_caps().get_structure(0)
        width, height = structure.get_value("width"), structure.get_value("height")
        if not self.fps:
            ok, num, den = structure.get_fraction("framerate")
            self.fps = num / den if ok and den and num / den > 0 else 30.0
        ok, info = buffer.map(Gst.MapFlags.READ)
        if not ok:
            raise StageFault(f"{self.description}: cannot map a decoded frame")
        try:
            stride = (width * 3 + 3) & ~3
            data = np.frombuffer(info.data, np.uint8)
            if data.size < stride * height:
                raise StageFault(f"{self.description}: decoded frame is {data.size} bytes short")
            pixels = data[: stride * height].reshape(height, stride)[:, : width * 3]
            pixels = pixels.reshape(height, width, 3).copy()
        finally:
            buffer.unmap(info)
        t = sensor_stamp(
            sensor,
            received,
            self.settings.latency_s,
            self.description,
            self.settings.max_sensor_age_s,
        )
        self.last_sensor_age_s = received - t
        return Frame(pixels, -1, t, t_received=received)

    def _came_online(self) -> None:
        if not self.online:
            log.info("%s online", self.description)
        self.online, self.offline_cause = True, None
        self.changed_at = time.monotonic()

    def _went_offline(self, cause: str) -> None:
        cause = cause.removeprefix("source: ").removeprefix(f"{self.description}: ")
        self.backoff.failed()
        if self.online:
            self.losses += 1
            log.warning("%s offline: %s", self.description, cause)
        self.online, self.offline_cause = False, cause
        self.changed_at = time.monotonic()


def _element(Gst: Any, factory: str) -> Any:
    element = Gst.ElementFactory.make(factory, None)
    if element is None:
        raise FencekitError(
            f"GStreamer element {factory!r} is missing (Debian: .ci/apt-packages-camera.txt)"
        )
    return element


@hookimpl
def register_sources(register: Register[Source]) -> None:
    register("rtsp", RtspSource, RtspSettings)
