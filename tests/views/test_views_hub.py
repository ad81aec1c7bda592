"""The view thread: newest frame only, every frame counted, and a failing view never matters."""

from __future__ import annotations

import logging
import time

import cv2
import pytest
from view_doubles import decisions, recorded, request, scenario, watched

from fencekit.pipeline import Pipeline
from fencekit.views import overlay
from fencekit.views.metrics import default_cell


def settle(views, results, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while views.status().get("frame") != results[-1].frame.index:
        assert time.monotonic() < deadline, "the view thread never caught up"
        time.sleep(0.02)


def plain_decisions(tmp_path, **options):
    pipeline = Pipeline(scenario(tmp_path / "plain", **options))
    results = recorded(pipeline)
    pipeline.run()
    return decisions(results)


def test_the_view_draws_the_newest_frame_and_accounts_every_one(tmp_path):
    pipeline, views = watched(scenario(tmp_path, duration=20.0, web={"port": 0}))
    results = recorded(pipeline)
    try:
        pipeline.run()
        settle(views, results)
        status = views.status()
        metrics = request(views.url + "metrics")[2].decode()
    finally:
        views.close()
    assert status["published"] == len(results) == 400
    assert 1 <= status["rendered"] < len(results), "a fast replay outruns drawing: frames skipped"
    assert status["lost"] == 0 and status["mode"] == str(results[-1].decision.mode)
    frames = f'fencekit_frames_total{{cell="{default_cell()}"}} {len(results)}.0'
    assert frames in metrics, "every frame in the metrics"


def test_the_video_keeps_the_sources_rate_and_length(tmp_path):
    video = tmp_path / "out" / "view.mp4"
    pipeline, views = watched(scenario(tmp_path, duration=3.0, video=str(video)))
    results = recorded(pipeline)
    pipeline.run()
    views.close()
    cap = cv2.VideoCapture(str(video))
    try:
        assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(20)
        assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (640, 360)
        frames = 0
        while cap.read()[0]:
            frames += 1
    finally:
        cap.release()
    assert frames == len(results) == 60, "skipped frames repeat the last drawn one"
    assert views.disabled == {}


def test_a_video_that_cannot_be_written_is_switched_off_and_the_run_goes_on(tmp_path, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    config = scenario(tmp_path, video=str(blocker / "view.mp4"), web={"port": 0})
    pipeline, views = watched(config)
    results = recorded(pipeline)
    with caplog.at_level(logging.ERROR, "fencekit.views"):
        summary = pipeline.run()
        settle(views, results)
        views.close()
    assert decisions(results) == plain_decisions(tmp_path)
    assert summary["end"] == "source ended" and summary["faults"] == {}
    assert set(views.disabled) == {"video"} and "video" in caplog.text


def test_a_renderer_that_raises_or_hangs_never_reaches_the_loop(tmp_path, monkeypatch):
    calls = []

    def broken(scene):
        calls.append(scene)
        if len(calls) == 1:
            time.sleep(1.5)  # longer than the watchdog (1 s): the loop must not notice
            return overlay.np.zeros((2, 2, 3), overlay.np.uint8)
        raise RuntimeError("drawing failed")

    monkeypatch.setattr(overlay, "render", broken)
    pipeline, views = watched(scenario(tmp_path, duration=2.5, web={"port": 0}), realtime=True)
    results = recorded(pipeline)
    summary = pipeline.run()
    settle(views, results)
    status = request(views.url + "status")[0]
    views.close()
    assert decisions(results) == plain_decisions(tmp_path, duration=2.5)
    assert summary["faults"] == {} and pipeline.watchdog_trips == 0
    assert "render" in views.disabled and status == 200, "the rest of the web view still serves"


def test_a_zoner_layout_outside_the_format_only_loses_the_zones(tmp_path, caplog):
    pipeline, views = watched(scenario(tmp_path, web={"port": 0}))
    pipeline.stages.zoner.layout = lambda w, h: {"critical": [0, w]}  # the old format
    results = recorded(pipeline)
    with caplog.at_level(logging.WARNING, "fencekit.views"):
        pipeline.run()
        settle(views, results)
        views.close()
    assert "zones not drawn for 640x360" in caplog.text
    assert views.rendered >= 1 and views.disabled == {}


def test_publish_never_raises_whatever_it_is_given(tmp_path):
    _, views = watched(scenario(tmp_path))
    try:
        views.publish(None)  # type: ignore[arg-type]
        views.publish("not a result")  # type: ignore[arg-type]
    finally:
        views.close()


def test_the_loops_own_counts_reach_the_metrics(tmp_path):
    pipeline, views = watched(scenario(tmp_path, duration=1.0, web={"port": 0}))
    views.counts = lambda: (7, 3)  # frames the capture dropped, watchdog trips
    results = recorded(pipeline)
    pipeline.run()
    settle(views, results)
    metrics = request(views.url + "metrics")[2].decode()
    views.close()
    cell = default_cell()
    dropped = f'fencekit_dropped_frames_total{{camera="main",cell="{cell}",where="capture"}} 7.0'
    assert dropped in metrics
    assert f'fencekit_watchdog_trips_total{{cell="{cell}"}} 3.0' in metrics


def test_the_pipeline_feeds_its_own_views_and_closes_them_at_the_end(tmp_path):
    import urllib.error

    video = tmp_path / "view.avi"
    pipeline = Pipeline(scenario(tmp_path, duration=1.0, video=str(video), web={"port": 0}))
    assert pipeline.views is not None
    url = pipeline.views.url
    assert request(url + "status")[0] == 200, "up before the first frame"
    summary = pipeline.run()
    assert pipeline.views.published == summary["frames"] == 20
    assert video.stat().st_size > 0 and pipeline.views.disabled == {}
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(url + "status", timeout=2)
