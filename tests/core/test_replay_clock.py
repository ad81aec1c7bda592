"""A replay's clock: the file's stamps, trusted only as far as a live camera's would be.

The policy's holds count seconds on the replay's timeline. A frame stamped far ahead used
to release a STOP hold at once (and then freeze the clock, so STOP was never released
again); with --realtime the pacing slept through the jump and ignored SIGTERM. A stamp out
of order or too far ahead is now a fault, and the clock steps one frame period over it.
"""

from __future__ import annotations

import itertools
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, rule
from loop_doubles import PIXELS, Detector, Replay, pipeline
from scene_model import build_scene_model, write_scene

from fencekit.timeline import Pacer, ReplayClock
from fencekit.types import Detection, Frame, Mode

PERIOD = 0.1
BOUND = 0.3
CRITICAL = Detection(300.0, 50.0, 340.0, 300.0, 0.9)
ATTENTION = Detection(10.0, 50.0, 60.0, 300.0, 0.9)

STEPS = st.lists(
    st.one_of(
        st.floats(0.0, BOUND),  # an ordinary step
        st.floats(-7200.0, -1e-6),  # back in time
        st.floats(BOUND + 1e-6, 7200.0),  # a jump ahead
        st.sampled_from([BOUND, BOUND + 1e-9, -0.0]),
    ),
    min_size=1,
    max_size=40,
)


@given(start=st.floats(-1e6, 1e6), steps=STEPS)
@example(start=0.0, steps=[BOUND])  # exactly on the bound: taken as it is
@example(start=0.0, steps=[math.nextafter(BOUND, 1.0)])  # just past it: a fault
@example(start=0.0, steps=[3600.0, -3600.0 + PERIOD])  # one glitch, then back
def test_the_replay_clock_never_goes_back_or_jumps_and_refuses_exactly_the_bad_steps(start, steps):
    clock = ReplayClock(PERIOD, BOUND)
    assert clock.advance(start) is None and clock.now == start
    stamp = start
    for wanted in steps:
        before, previous = clock.now, stamp
        stamp += wanted
        step = stamp - previous  # as the clock sees it, rounded
        problem = clock.advance(stamp)
        taken = clock.now - before
        if 0 <= step <= BOUND:
            assert problem is None
            assert math.isclose(taken, step, rel_tol=1e-9, abs_tol=1e-6), (taken, step)
        else:
            assert problem is not None and ("out of order" in problem or "after" in problem)
            assert math.isclose(taken, PERIOD, abs_tol=1e-6), taken
        assert clock.latest_stamp == stamp


@given(stamps=st.lists(st.one_of(st.none(), st.floats(-1e6, 1e6)), min_size=1, max_size=30))
@example(stamps=[0.0, None, 0.0])  # a frame without a stamp, then the same stamp again
@example(stamps=[None, -1.0, -0.9])
def test_frames_without_a_stamp_never_make_the_clock_go_back(stamps):
    clock = ReplayClock(PERIOD, BOUND)
    last = -math.inf
    for stamp in stamps:
        clock.advance(stamp)
        assert clock.now >= last, (stamps, clock.now, last)
        last = clock.now


class Stamped(Replay):
    """A replay at 10 fps whose stamps are given per frame (jumps where the file has them)."""

    def __init__(self, stamps: list[float]):
        super().__init__(len(stamps))
        self.stamps = stamps

    def read(self):
        frame = super().read()
        return None if frame is None else Frame(PIXELS, frame.index, self.stamps[frame.index])


def hold_run(tmp_path, registry, jump: float):
    """A person in the critical band on frames 0-9, gone from 10 on; frame 12 stamped
    `jump` seconds off the timeline (and the file goes on as before)."""
    stamps = [i * PERIOD for i in range(40)]
    stamps[12] += jump
    detector = Detector({i: [CRITICAL] for i in range(10)})
    run, robot, results = pipeline(tmp_path, registry, detector, Stamped(stamps))
    run.run()
    return robot, results


def test_a_frame_stamped_an_hour_ahead_during_a_stop_hold_does_not_release_it(tmp_path, registry):
    robot, results = hold_run(tmp_path, registry, 3600.0)
    assert any("after the frame before it" in f for f in results[12].faults), results[12].faults
    assert any("out of order" in f for f in results[13].faults), results[13].faults
    first_move = min(c.frame_index for _, c in robot.received if c.mode != Mode.STOP)
    # stop_release_s is 1 s: ten periods of footage clear of faults after frame 13
    assert first_move >= 13 + 10, first_move
    assert results[-1].decision.mode != Mode.STOP, "and the clock still runs: STOP is released"
    assert all(b.now > a.now for a, b in itertools.pairwise(results))


def test_a_frame_stamped_back_in_time_is_a_fault_and_the_hold_counts_from_it(tmp_path, registry):
    robot, results = hold_run(tmp_path, registry, -3600.0)
    assert any("out of order" in f for f in results[12].faults)
    first_move = min(c.frame_index for _, c in robot.received if c.mode != Mode.STOP)
    assert first_move >= 13 + 10, first_move


def test_pacing_never_sleeps_past_a_jump_or_a_stop_request():
    slept: list[float] = []
    pacer = Pacer(BOUND, slept.append)
    pacer.wait_for(0.0)
    pacer.wait_for(3600.0)  # a jump: not waited for
    assert slept == []
    pacer.wait_for(3600.2)  # paced on from the jump
    assert len(slept) == 1 and 0 < slept[0] <= 0.2


def test_sigterm_during_a_realtime_replay_whose_stamps_jump_an_hour_ends_the_run(tmp_path):
    """`--realtime` used to sleep through the hour and ignore SIGTERM (10 s later, still
    running, no end record)."""
    model = build_scene_model(tmp_path / "scene.onnx")
    scene = write_scene(tmp_path / "scene", [False] * 300, size=(90, 160))
    audit = tmp_path / "audit.jsonl"
    config = tmp_path / "config.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "source": {"plugin": "images", "path": str(scene), "fps": 10},
                "detector": {"plugin": "yolov8-onnx", "model": str(model)},
                "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
                "telemetry": {"audit": str(audit), "summary": False},
            }
        )
    )
    jump = tmp_path / "jump.py"
    jump.write_text(
        "import sys\n"
        "from fencekit_plugins.sources import images\n"
        "from fencekit.cli import main\n"
        "read = images.ImagesSource.read\n"
        "def read_with_a_jump(self):\n"
        "    frame = read(self)\n"
        "    if frame is not None and frame.index >= 5:\n"
        "        object.__setattr__(frame, 't_capture', frame.t_capture + 3600.0)\n"
        "    return frame\n"
        "images.ImagesSource.read = read_with_a_jump\n"
        "sys.argv = ['fencekit', '-q', 'run', sys.argv[1], '--realtime']\n"
        "main()\n"
    )
    proc = subprocess.Popen(
        [sys.executable, str(jump), str(config)], stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 60
        while "after the frame before it" not in (audit.read_text() if audit.exists() else ""):
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
    finally:
        proc.kill()
    _, stderr = proc.communicate()
    assert proc.returncode == 0 and "Traceback" not in stderr, stderr
    last = [line for line in audit.read_text().splitlines() if line][-1]
    assert '"kind":"end"' in last and "SIGTERM" in last


def test_a_replay_without_jumps_is_paced_and_decided_as_before(tmp_path, registry):
    run, _, results = pipeline(tmp_path, registry, Detector(), Replay(20))
    run.run()
    assert all(r.faults == [] for r in results)
    assert np.allclose([r.now for r in results], [i * PERIOD for i in range(20)])


class ReplayWithJumps(RuleBasedStateMachine):
    """The real pipeline's step() on a replay whose stamps run, jump ahead and jump back,
    with people coming and going. Invariant: a move leaves only after stop_release_s of
    footage (frames x period) free of critical hits and faults, however the stamps jump;
    and the pipeline's clock never goes back."""

    def __init__(self) -> None:
        super().__init__()
        tmp = Path(TMP[0]) / f"run{time.monotonic_ns()}"
        tmp.mkdir()
        self.detector = Detector()
        self.run, self.robot, self.results = pipeline(tmp, REGISTRY[0], self.detector, Replay(0))
        self.stamp = 0.0
        self.index = 0
        self.since_stop = -1
        """Frames since the last critical or faulty one (-1: none yet)."""
        self.last_now = -math.inf

    def _frame(self, step: float, people: list[Detection]) -> None:
        self.stamp += step
        self.detector.answers[self.index] = people
        before = len(self.robot.received)
        result = self.run.step(Frame(PIXELS, self.index, self.stamp))
        self.index += 1
        assert result.now >= self.last_now, "the clock never goes back"
        self.last_now = result.now
        if result.faults or any(h.level == Mode.STOP for h in result.hits):
            self.since_stop = 0
        elif self.since_stop >= 0:
            self.since_stop += 1
        moves = [c for _, c in self.robot.received[before:] if c.mode != Mode.STOP]
        if moves and self.since_stop >= 0:
            footage = self.since_stop * PERIOD
            assert footage >= STOP_RELEASE_S - 1e-9, (footage, moves, result.faults)

    @rule(people=st.sampled_from([[], [], [CRITICAL], [ATTENTION]]), n=st.integers(1, 15))
    def frames_at_the_file_rate(self, people: list[Detection], n: int) -> None:
        for _ in range(n):
            self._frame(PERIOD, people)

    @rule(jump=st.one_of(st.floats(BOUND + 0.01, 7200.0), st.floats(-7200.0, -0.001)))
    def a_stamp_jumps(self, jump: float) -> None:
        self._frame(PERIOD + jump, [])

    @rule(glitch=st.floats(BOUND + 0.01, 7200.0))
    def one_frame_stamped_far_off(self, glitch: float) -> None:
        """One frame off the timeline, the next one back on it."""
        self._frame(PERIOD + glitch, [])
        self._frame(PERIOD - glitch, [])

    def teardown(self) -> None:
        self.run.audit.close()


STOP_RELEASE_S = 1.0
"""The paper policy's default stop_release_s."""
TMP: list[str] = []
REGISTRY: list[object] = []


@pytest.fixture(scope="module", autouse=True)
def _environment(tmp_path_factory, registry) -> None:
    TMP[:] = [str(tmp_path_factory.mktemp("jumps"))]
    REGISTRY[:] = [registry]


ReplayWithJumps.TestCase.settings = settings(
    max_examples=25,
    stateful_step_count=20,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
test_a_replay_whose_stamps_jump_never_releases_a_stop_early = ReplayWithJumps.TestCase
