"""The progress line: frames, fps, mode and ETA on a terminal; nothing anywhere else."""

from __future__ import annotations

import io
import itertools

from fencekit_plugins.sources.scenario import ScenarioSettings, ScenarioSource
from view_doubles import scenario

from fencekit.types import Mode
from fencekit.views import progress


def test_the_line_has_frames_fps_mode_and_eta():
    line = progress.render_line(120, 400, 10.0, Mode.STOP)
    assert line.startswith("[#######.................] 120/400 frames  30%")
    assert "12.0 fps" in line and "STOP" in line and "ETA 0:23" in line
    assert progress.render_line(120, None, 10.0, None) == "120 frames  12.0 fps  -"


def test_drawn_from_its_own_thread_and_ended_with_a_newline():
    out = io.StringIO()
    counts = itertools.count(0, 7)
    with progress.Progress(lambda: (next(counts), Mode.SLOW), lambda: 100, out, 0.01):
        while out.getvalue().count("\r") < 3:
            pass
    text = out.getvalue()
    assert "/100 frames" in text and "SLOW" in text and text.endswith("\n")


def test_only_on_a_terminal_for_a_replay_and_never_with_quiet(tmp_path, monkeypatch):
    source = scenario(tmp_path).stages["source"].build()
    assert not progress.wanted(False, source), "pytest captures stdout: not a terminal"
    monkeypatch.setattr("sys.stdout.isatty", lambda: True, raising=False)
    monkeypatch.setattr("sys.stderr.isatty", lambda: True, raising=False)
    assert progress.wanted(False, source)
    assert not progress.wanted(True, source), "-q"
    source.live = True
    assert not progress.wanted(False, source), "a camera has no end"


def test_the_length_of_a_file_or_folder_source(tmp_path):
    import cv2
    import numpy as np
    from fencekit_plugins.sources.images import ImagesSettings, ImagesSource

    for k in range(3):
        cv2.imwrite(str(tmp_path / f"{k}.png"), np.zeros((8, 8, 3), np.uint8))
    images = ImagesSource(ImagesSettings(path=str(tmp_path)))
    images.open()
    walk = [{"size": [10, 10], "path": [[0, 5, 5], [1, 6, 6]]}]
    scene = ScenarioSource(ScenarioSettings.model_validate({"people": walk, "fps": 10}))
    assert progress.source_length(images) == 3
    assert progress.source_length(scene) == 10


def test_the_progress_line_counts_what_the_loop_hands_it_and_draws_the_last_frame(tmp_path):
    """As a frame observer the progress line keeps its own counters (the loop no longer
    polls its stats for it) and draws the final count when the run closes it."""
    import io
    from types import SimpleNamespace

    out = io.StringIO()
    observer = progress.ProgressObserver(quiet=False, max_frames=None, out=out)
    run = SimpleNamespace(
        source=SimpleNamespace(live=False, files=[1, 2, 3]),
        config=SimpleNamespace(telemetry=SimpleNamespace(events=None)),
    )
    observer.start(run)
    if observer.line is None:  # pytest captures stdout: not a terminal
        observer.line = progress.Progress(
            lambda: (observer.frames, observer.mode), lambda: 3, out, 0.01
        ).__enter__()
    for _ in range(3):
        observer.observe(SimpleNamespace(decision=SimpleNamespace(mode=Mode.SLOW)))
    observer.close()
    assert observer.frames == 3 and observer.mode == Mode.SLOW
    last = out.getvalue().rstrip().split("\r")[-1]
    assert ("3/3 frames" in last or "3 frames" in last) and "SLOW" in last, last
