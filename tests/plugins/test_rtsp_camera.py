"""An IP camera, for real: GStreamer's RTSP server on loopback (tools/bench/camera.py) serving
H.264, the `rtsp` source reading it, the real loop and the log robot.

The served frames carry the monotonic time at which they were taken (drawn into the pixels),
so every test knows each frame's true age and compares it with the age fencekit reports. The
server is killed and restarted mid-run (a camera that dies and comes back) and throttled
through a relay that holds every byte 200 ms (a slow network). No assertion is on speed: the
only bound asserted is the accuracy the tracker asks of reported ages (20 ms at p50).
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import shared_path
from fencekit_tools.bench.camera import CameraProcess, LoopRun, Relay, read_stamp, run_loop

from fencekit.types import FencekitError, Mode

AGE_ACCURACY_S = 0.02
"""How far the reported frame age may be from the true age, at the median."""
RELAY_DELAY_S = 0.2


def _gstreamer_or_skip() -> None:
    from fencekit_plugins.sources.rtsp import _gst

    try:
        Gst = _gst()  # first, as the source loads it (the unwinder order, rtsp.py)
        import gi

        gi.require_version("GstRtspServer", "1.0")
        from gi.repository import GstRtspServer  # noqa: F401
    except (FencekitError, ImportError, ValueError) as exc:
        pytest.skip(
            f"needs PyGObject (pip install '.[rtsp]') and GStreamer's RTSP server "
            f"(.ci/apt-packages-camera.txt): {exc}"
        )
    for factory in ("rtspsrc", "x264enc", "avdec_h264", "rtph264pay", "appsink"):
        if Gst.ElementFactory.find(factory) is None:
            pytest.skip(f"needs the GStreamer element {factory} (.ci/apt-packages-camera.txt)")


@pytest.fixture
def camera() -> Iterator[CameraProcess]:
    _gstreamer_or_skip()
    cam = CameraProcess()
    cam.start()
    yield cam
    cam.kill()


def _source(url: str, **settings: Any) -> Any:
    from fencekit_plugins.sources.rtsp import RtspSettings, RtspSource

    return RtspSource(RtspSettings(url=url, **settings))


def _age_errors(source: Any, n: int) -> tuple[list[float], list[float]]:
    """For n frames: reported age minus true age, and the true age, both at the read."""
    errors, true_ages = [], []
    source.open()
    try:
        while len(errors) < n:
            frame = source.read()
            now = time.monotonic()
            born = read_stamp(frame.pixels)
            assert born is not None, f"frame {frame.index} lost its drawn capture time"
            errors.append((now - frame.t_capture) - (now - born))
            true_ages.append(now - born)
    finally:
        source.close()
    return errors, true_ages


def test_reported_age_is_the_true_age(camera: CameraProcess) -> None:
    """Direct, and through a relay adding 200 ms: the age fencekit reports is within 20 ms of
    the true age at the median, so the network's delay is in it (the FFmpeg-based `stream`
    source reports ~0 here whatever the delay)."""
    errors, _ = _age_errors(_source(camera.url), 20)
    assert abs(statistics.median(errors)) <= AGE_ACCURACY_S, errors
    relay = Relay(camera.port, RELAY_DELAY_S)
    try:
        slow, true_ages = _age_errors(_source(f"rtsp://127.0.0.1:{relay.port}/cam"), 20)
    finally:
        relay.close()
    assert abs(statistics.median(slow)) <= AGE_ACCURACY_S, slow
    assert statistics.median(true_ages) >= RELAY_DELAY_S  # the relay really held the stream
    reported = [e + t for e, t in zip(slow, true_ages, strict=True)]
    assert statistics.median(reported) >= RELAY_DELAY_S - AGE_ACCURACY_S


def test_over_udp_the_reported_age_is_the_true_age(camera: CameraProcess) -> None:
    """RTP over UDP (on loopback) instead of the RTSP connection: the same accuracy."""
    errors, _ = _age_errors(_source(camera.url, transport="udp"), 20)
    assert abs(statistics.median(errors)) <= AGE_ACCURACY_S, errors


def test_a_camera_whose_clock_was_never_set_is_a_fault_naming_it() -> None:
    """A server whose sender reports carry its pipeline's running time (seconds after 1900,
    a camera without NTP): the open fails with one line naming the camera and the offset,
    the camera is reported offline with that cause, and the next open waits its back-off."""
    _gstreamer_or_skip()
    cam = CameraProcess(unsynchronised=True)
    cam.start()
    source = _source(cam.url, open_timeout_s=10)
    try:
        with pytest.raises(FencekitError) as info:
            source.open()
    finally:
        source.close()
        cam.kill()
    message = str(info.value)
    assert message.startswith(f"source: rtsp camera {cam.url}: sensor time says the frame is ")
    assert "not synchronised (NTP/PTP)" in message and "\n" not in message
    status = source.status()
    assert status["online"] is False and "not synchronised" in str(status["cause"])
    assert status["next_attempt_in_s"] > 0


def test_the_stream_source_drops_what_ffmpeg_buffered_at_open(camera: CameraProcess) -> None:
    """OpenCV's FFmpeg probes for ~3 s and then hands out what it buffered meanwhile, each
    frame reported fresh; the `stream` source drops that backlog at open, so the frames it
    hands out are live (true age well under the open's ~3 s)."""
    from fencekit_plugins.sources.stream import StreamSettings, StreamSource

    source = StreamSource(StreamSettings(url=camera.url))
    source.open()
    ages = []
    try:
        for _ in range(25):
            frame = source.read()
            assert frame is not None
            if (born := read_stamp(frame.pixels)) is not None:  # FFmpeg damages many
                ages.append(time.monotonic() - born)
    finally:
        source.close()
    assert source.drained > 1, "no backlog at open: FFmpeg no longer buffers while probing?"
    assert ages and statistics.median(ages) < 0.5, ages


def test_the_shared_video_is_served_and_stamped() -> None:
    """The shared footage, not re-encoded, over RTSP: every frame decodes at the file's size
    and carries a sensor time that is in the past, not older than the source allows, and
    increasing."""
    _gstreamer_or_skip()
    video = shared_path("video", "one-by-one-person-detection.mp4")
    cam = CameraProcess("video", str(video))
    cam.start()
    source = _source(cam.url)
    try:
        source.open()
        frames = [source.read() for _ in range(8)]
    finally:
        source.close()
        cam.kill()
    assert {f.pixels.shape for f in frames} == {(432, 768, 3)}
    for f in frames:
        assert f.t_received is not None
        assert 0 <= f.t_received - f.t_capture <= source.settings.max_sensor_age_s
    stamps = [f.t_capture for f in frames]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)


def test_a_camera_that_dies_and_comes_back(camera: CameraProcess, tmp_path: Path) -> None:
    """The real loop on the rtsp source with the log robot; the server is killed mid-run and
    started again a second later. Checked on what reached the robot: a halt or STOP follows
    the loss, no move leaves on a frame whose true age (from the pixels) is over the bound
    when sent, none after the loss on a frame taken before the restart, and moves resume by
    themselves. The commands the log robot wrote are the ones sent, in order."""
    log_path = tmp_path / "commands.jsonl"

    def script(run: LoopRun, wait_for: Any) -> None:
        wait_for(lambda: any(c.mode != Mode.STOP for _, c in run.sent), 30)
        wait_for(lambda: len(run.detector.frames) >= 10, 30)
        run.marks["kill"] = time.monotonic()
        camera.kill()
        time.sleep(1.0)
        run.marks["restart"] = time.monotonic()
        camera.start()
        restart = run.marks["restart"]
        wait_for(lambda: any(t > restart and c.mode != Mode.STOP for t, c in run.sent), 30)

    settings = {"reconnect_backoff_s": 0.1, "reconnect_backoff_max_s": 0.5}
    run = run_loop(camera.url, log_path, script, **settings)
    kill, restart = run.marks["kill"], run.marks["restart"]
    logged = [json.loads(line) for line in log_path.read_text().splitlines()]
    assert [r["command"]["seq"] for r in logged if "command" in r] == [c.seq for _, c in run.sent]
    moves = [(t, c) for t, c in run.sent if c.mode != Mode.STOP]
    for t, c in moves:
        assert t - run.detector.born[c.frame_index] <= run.bound + AGE_ACCURACY_S, c
    assert any(t > kill for t in run.halts) or any(
        t > kill and c.mode == Mode.STOP for t, c in run.sent
    ), "neither a halt nor a STOP after the camera died"
    after_loss = [c for t, c in moves if t > kill]
    assert after_loss, "moves did not resume after the camera came back"
    born = run.detector.born
    assert all(born[c.frame_index] > restart for c in after_loss[1:]), after_loss
    late_old = [c for c in after_loss if born[c.frame_index] < kill]
    assert all(born[c.frame_index] > kill - run.bound for c in late_old)
    assert run.source.losses >= 1 and run.source.opens >= 2
    assert run.source.status()["losses"] == run.source.losses
    errors = [f.t_capture - born[i] for i, f in run.detector.frames.items() if i in born]
    assert abs(statistics.median(errors)) <= AGE_ACCURACY_S
