"""An MCAP recording of a run, for Foxglove (`telemetry.mcap: run.mcap`, pip extra `foxglove`).

Why: the people who run cells look at recordings in Foxglove; a `.mcap` of a fencekit run shows
there what the live page shows (the camera image, the zones, the boxes with their track ids, the
mode banner) beside every frame's event, d*, the commands, the faults and the stage timings, on
one timeline.

Written by `McapRecorder`, a `QueuedObserver`: the control thread only puts each frame's result
on a bounded queue (a frame the recorder has no room for is dropped and counted, never waited
for); JPEG encoding, annotation building and writing happen on the recorder's own thread, at a
lower CPU priority. A recorder that fails (a full disk, an unwritable path) is logged once and
switched off, and the run decides exactly as it would without it.

With `live`, the same channels are served as they happen through foxglove-sdk's WebSocket
server (Foxglove: Open connection, Foxglove WebSocket, ws://127.0.0.1:8765), on loopback only:
that server cannot ask a client for a token, so serving other machines is refused. The file
may then be left out (`path: null`); without a file or a client, no image is encoded.

The library, foxglove-sdk, is imported only when a run opens a recording.

Time: every message of a frame has the same log time, the frame's capture time
(`Frame.t_capture`, on the pipeline's clock) in nanoseconds plus one offset fixed for the
whole run, so that intervals between frames are exactly the pipeline's:

- a live source's stamps are `time.monotonic()`: the offset is wall time minus monotonic time
  when the recording opened, so log times are the wall-clock times of capture;
- a replay whose stamps are already on the Unix epoch (at least `EPOCH_STAMP_S`, e.g. a bag's
  `header.stamp`): offset 0, log times are the stamps;
- a replay whose timeline starts near 0 (a video file, a scenario): the offset is the wall time
  the recording opened, so the run shows at the date it was replayed and no stamp is 0 (Foxglove
  treats a zero header timestamp as unset).

The offset and the rule chosen are in the file's metadata record `fencekit.time`; the counts of
frames written and dropped in `fencekit.recording`. The images' and the annotations' header
timestamps equal the log time (Foxglove's Image panel pairs them by it).

The settings are `McapConfig` (fencekit/integrations/_mcap_config.py); what goes on the
channels (their schemas, the zones, boxes and banner drawn over each image) is built in
fencekit/integrations/_mcap_messages.py.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from typing import IO, TYPE_CHECKING, Any

from fencekit.integrations._mcap_config import LiveConfig, McapConfig
from fencekit.integrations._mcap_messages import PREFIX, SCHEMAS, _banner, _people, _zone
from fencekit.observers import QueuedObserver

if TYPE_CHECKING:
    import numpy as np

    from fencekit.observers import RunContext
    from fencekit.results import FrameResult

__all__ = ["EPOCH_STAMP_S", "LiveConfig", "McapConfig", "McapRecorder", "log_time_ns"]

log = logging.getLogger("fencekit.mcap")

EPOCH_STAMP_S = 1e9
"""A replay stamp at least this large (2001-09-09) is taken to be on the Unix epoch already."""


class _FailingFile:
    """The file the writer writes to: remembers the first OSError (the SDK itself only logs
    write errors, per message), so the recorder can raise it and be switched off."""

    def __init__(self, path: str):
        self.file: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed in close()
        self.failure: OSError | None = None

    def write(self, data: bytes | bytearray) -> int:
        return self._guarded(self.file.write, data)

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        return self._guarded(self.file.seek, offset, whence)  # a seek flushes: it can fail

    def tell(self) -> int:
        return self._guarded(self.file.tell)

    def flush(self) -> None:
        self._guarded(self.file.flush)

    def close(self) -> None:
        try:
            self.file.close()
        except OSError as exc:
            self.failure = self.failure or exc

    def _guarded(self, call: Any, *args: Any) -> Any:
        try:
            return call(*args)
        except OSError as exc:
            self.failure = self.failure or exc
            raise


class _QuietAfterFailure(logging.Filter):
    """Drops the SDK's per-message 'error logging message' warnings once the file has failed:
    the recorder says it once, itself."""

    def __init__(self, sink: _FailingFile):
        super().__init__()
        self.sink = sink

    def filter(self, record: logging.LogRecord) -> bool:
        return self.sink.failure is None


class McapRecorder(QueuedObserver):
    """Writes every frame's result to an MCAP file, on its own thread (see the module doc)."""

    name = "mcap"

    def __init__(self, config: McapConfig):
        super().__init__(capacity=config.queue)
        self.config = config
        self.offset_ns: int | None = None
        self.time_rule = ""
        self._wall_at_open_ns = 0
        self._mono_at_open_ns = 0
        self._sink: _FailingFile | None = None
        self._writer: Any = None
        self._context: Any = None
        self._channels: dict[str, Any] = {}
        self._zones: dict[tuple[int, int], list[Any]] = {}
        self._d: float | None = None
        self._next_flush: float | None = None
        self._filter: _QuietAfterFailure | None = None
        self._niced = False
        self.server: Any = None
        """foxglove-sdk's WebSocket server, when `live` asks for it (`server.port`)."""

    # --- the control thread, once ----------------------------------------------------
    def begin(self, run: RunContext) -> None:
        # foxglove, and what the recorder's thread uses, imported here (before the first
        # frame) so that the thread's first frame does not spend the queue's room on imports
        import cv2  # noqa: F401
        import foxglove
        import foxglove.channels
        import foxglove.messages
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        import fencekit.results
        import fencekit.views.hub
        import fencekit.views.overlay  # noqa: F401

        self._wall_at_open_ns = time.time_ns()
        self._mono_at_open_ns = time.monotonic_ns()
        compression = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}
        options = MCAPWriteOptions(
            compression=compression[self.config.compression], profile="", compression_threads=0
        )
        self._context = foxglove.Context()
        if self.config.live is not None:  # first: a port already taken leaves no file behind
            live = self.config.live
            self.server = foxglove.start_server(
                name="fencekit", host=live.host, port=live.port, context=self._context
            )
            log.info("live for Foxglove on ws://%s:%d", live.host, self.server.port)
        if self.config.path is not None:
            try:
                sink = _FailingFile(self.config.path)
            except BaseException:
                if self.server is not None:
                    self.server.stop()
                raise
            try:
                self._writer = foxglove.open_mcap(
                    sink, context=self._context, writer_options=options
                )
            except BaseException:
                sink.close()
                if self.server is not None:
                    self.server.stop()
                raise
            self._sink = sink
            self._filter = _QuietAfterFailure(sink)
            logging.getLogger("foxglove.log_sink_set").addFilter(self._filter)
            log.info("recording the run to %s", self.config.path)

    # --- the recorder's thread -------------------------------------------------------
    def handle(self, result: FrameResult) -> None:
        if not self._niced:
            from fencekit.views.hub import lower_priority

            lower_priority()
            self._niced = True
        frame = result.frame
        ns = self._log_time(frame.t_capture)
        cameras = result.cameras or {"main": frame}
        for k, (name, camera_frame) in enumerate(cameras.items()):
            self._camera(result, name, camera_frame, k == 0, ns)
        self._json(result, ns)
        self._check()
        t = frame.t_capture
        if self._writer is None:
            return
        if self._next_flush is None or t >= self._next_flush or not math.isfinite(t):
            if self._next_flush is not None:
                self._written(self._writer.flush)
            self._next_flush = t + self.config.flush_s if math.isfinite(t) else None

    def finish(self) -> None:
        try:
            if self._writer is not None and self.failed is None:
                self._written(self._end_file)
        finally:
            self._close_file()
            if self.server is not None:
                self.server.stop()
        if self.failed is None and self.config.path is not None:
            log.info(
                "recorded %d frames to %s%s",
                self.handled,
                self.config.path,
                f" ({self.dropped} dropped: the recorder fell behind)" if self.dropped else "",
            )

    def _end_file(self) -> None:
        """The metadata records, then the summary; closed even when a record fails (a writer
        left open would complain again when collected)."""
        try:
            self._writer.write_metadata("fencekit.time", self._time_metadata())
            self._writer.write_metadata(
                "fencekit.recording",
                {"frames_written": str(self.handled), "frames_dropped": str(self.dropped)},
            )
        finally:
            self._writer.close()

    def _close_file(self) -> None:
        """Close the writer after a failure (already logged, once) and the file; never raises."""
        if self.failed is not None and self._writer is not None:
            try:
                self._writer.close()
            except Exception as exc:
                log.debug("closing the failed recording: %s", exc)
        if self._sink is not None:
            self._sink.close()
        if self._filter is not None:
            logging.getLogger("foxglove.log_sink_set").removeFilter(self._filter)
            self._filter = None

    def _written(self, call: Any) -> None:
        """call() on the writer; what it raises is the file's own error when there is one
        (the SDK's says only "I/O error")."""
        try:
            call()
        except Exception as exc:
            self._check_from(exc)
            raise
        self._check()

    def _check_from(self, exc: Exception) -> None:
        if self._sink is not None and self._sink.failure is not None:
            raise self._sink.failure from exc

    def _check(self) -> None:
        """Raise the file's first write error (the SDK only logs it)."""
        if self._sink is not None and self._sink.failure is not None:
            raise self._sink.failure

    def _log_time(self, t_capture: float) -> int:
        if self.offset_ns is None:
            assert self.run is not None
            if self.run.source.live:
                self.offset_ns = self._wall_at_open_ns - self._mono_at_open_ns
                self.time_rule = "live: t_capture (monotonic) + (wall - monotonic at open)"
            elif t_capture >= EPOCH_STAMP_S:
                self.offset_ns = 0
                self.time_rule = "replay on the Unix epoch: t_capture as it is"
            else:
                self.offset_ns = self._wall_at_open_ns
                self.time_rule = "replay from near 0: t_capture + wall time at open"
        return log_time_ns(t_capture, self.offset_ns)

    def _time_metadata(self) -> dict[str, str]:
        return {"offset_ns": str(self.offset_ns or 0), "rule": self.time_rule or "no frame"}

    def _channel(self, key: str, make: Any) -> Any:
        channel = self._channels.get(key)
        if channel is None:
            channel = self._channels[key] = make()
        return channel

    def _camera(self, result: FrameResult, name: str, frame: Any, first: bool, ns: int) -> None:
        import cv2
        from foxglove.channels import CompressedImageChannel, ImageAnnotationsChannel
        from foxglove.messages import CompressedImage, ImageAnnotations, Timestamp

        stamp = Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)
        pixels = frame.pixels
        data = b""
        image = self._channel(
            f"image:{name}",
            lambda: CompressedImageChannel(f"{PREFIX}/camera/{name}/image", context=self._context),
        )
        listened = image.has_sinks()  # a live server without a client: nothing to encode for
        usable = getattr(pixels, "ndim", 0) == 3 and pixels.shape[0] > 0 and pixels.shape[1] > 0
        if listened and usable:
            ok, jpeg = cv2.imencode(
                ".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality]
            )
            data = jpeg.tobytes() if ok else b""
        image.log(
            CompressedImage(timestamp=stamp, frame_id=name, data=data, format="jpeg"),
            log_time=ns,
        )
        points, texts = [], []
        if first and usable:
            zones = self._zone_annotations(pixels, stamp)
            points += [z for z, _ in zones]
            texts += [t for _, t in zones]
        boxes, labels = _people(result, name, stamp)
        points += boxes
        texts += labels
        texts += _banner(result, self._d_now(result), stamp, pixels)
        annotations = self._channel(
            f"annotations:{name}",
            lambda: ImageAnnotationsChannel(
                f"{PREFIX}/camera/{name}/annotations", context=self._context
            ),
        )
        annotations.log(ImageAnnotations(timestamp=stamp, points=points, texts=texts), log_time=ns)

    def _zone_annotations(self, pixels: np.ndarray, stamp: Any) -> list[Any]:
        """The zoner's layout for this frame size, as (outline, name) annotations; asked
        once per size (a layout that breaks its contract is logged, and no zones drawn)."""
        from fencekit.contracts import check_layout

        h, w = pixels.shape[:2]
        if (w, h) not in self._zones:
            assert self.run is not None
            try:
                layout = check_layout(self.run.zoner.layout(w, h))
            except Exception as exc:
                log.warning("zones not recorded for %dx%d: the zoner's layout(): %s", w, h, exc)
                layout = []
            self._zones[w, h] = sorted(layout, key=lambda z: z.level)
        return [_zone(z, stamp) for z in self._zones[w, h]]

    def _d_now(self, result: FrameResult) -> float | None:
        if result.command is not None:
            self._d = result.command.duration
        return self._d

    def _json(self, result: FrameResult, ns: int) -> None:
        from foxglove import Channel

        from fencekit.results import frame_event

        frame = result.frame
        t = round(result.now, 6)
        timings = {k: v for k, v in result.timings_ms.items() if k != "events"}
        messages: dict[str, dict[str, Any] | None] = {
            # what the events file has: its timings are taken before the sink's own
            "events": frame_event(result, timings),
            "d_star": {
                "frame": frame.index,
                "t": t,
                "mode": str(result.decision.mode),
                "d": self._d_now(result),
            },
            "commands": result.command.as_dict() if result.command is not None else None,
            "faults": {"frame": frame.index, "t": t, "faults": list(result.faults)},
            "timings": {
                "frame": frame.index,
                "t": t,
                "ms": {k: round(v, 4) for k, v in result.timings_ms.items()},
            },
        }
        for kind, message in messages.items():
            if message is None:
                continue
            channel = self._channel(
                kind,
                lambda kind=kind: Channel(
                    f"{PREFIX}/{kind}", schema=SCHEMAS[kind], context=self._context
                ),
            )
            channel.log(json.dumps(message, separators=(",", ":")).encode(), log_time=ns)


def log_time_ns(t_capture: float, offset_ns: int) -> int:
    """A frame's MCAP log time: its capture time in ns plus the run's offset, never below 0
    (a stamp that is not finite, which the pipeline refuses as a fault, is put at the offset)."""
    stamp = round(t_capture * 1e9) if math.isfinite(t_capture) else 0
    return max(0, min(stamp + offset_ns, 2**64 - 1))
