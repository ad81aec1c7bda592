"""The whole pipeline driving the emulated UR arm through the real ur_rtde client.

A scripted person walks through the zones; the arm's joint speeds, as the controller
reports them over RTDE, show normal -> slow -> stop -> slow -> normal.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fencekit_tools.ursim.emulator import EmulatorProcess, emulator

from fencekit.config import parse_config
from fencekit.pipeline import FrameResult, Pipeline
from fencekit.types import Mode

pytest.importorskip("rtde_receive", reason="ur_rtde is not installed")

A = (0.0, -1.57, 1.57, -1.57, -1.57, 0.0)
B = (0.6, -1.2, 1.2, -1.4, -1.57, 0.3)
W = 1280
PERSON = {
    "name": "visitor",
    "size": [160, 400],
    "path": [  # t, x, y: absent until 3 s; left attention 3-5 s; critical 5-7 s; left 7-8 s
        [3.0, 100, 400],
        [4.9, 100, 400],
        [5.0, 640, 400],
        [6.9, 640, 400],
        [7.0, 100, 400],
        [8.0, 100, 400],
    ],
}


@pytest.fixture
def emu() -> Iterator[EmulatorProcess]:
    with emulator(q0=A) as e:
        yield e


def test_pipeline_slows_stops_and_resumes_the_emulated_arm(emu: EmulatorProcess, registry):
    config = parse_config(
        {
            "source": {"plugin": "scenario", "people": [PERSON], "fps": 20, "duration": 12.5},
            "detector": "simulated",
            "optimizer": "closed-form",
            "policy": {"plugin": "paper", "t_buffer_s": 1.0, "stop_release_s": 0.5},
            "motion": {
                "d_normal": 1.5,
                "d_slow": 3.0,
                "d_min": 1.0,
                "d_max": 4.0,
                "d_initial": 1.5,
            },
            "robot": {
                "plugin": "ur-rtde",
                "host": emu.host,
                "waypoint_a": list(A),
                "waypoint_b": list(B),
                "acceleration": 6.0,
                "stop_deceleration": 3.0,
                "watchdog_hz": 4.0,
                "lost_connection_s": 0.25,
            },
            "runtime": {"capture_thread": False},
        },
        registry,
    )
    results: list[FrameResult] = []
    summary = Pipeline(config, realtime=True, on_frame=results.append).run()
    assert summary["end"] == "source ended" and not summary["faults"], summary

    def speed(t0: float, t1: float) -> float:
        return max(max(abs(v) for v in r.robot.qd) for r in results if t0 <= r.now < t1)

    def modes(t0: float, t1: float) -> set[Mode]:
        return {r.decision.mode for r in results if t0 <= r.now < t1}

    assert modes(0.0, 3.0) == {Mode.NORMAL}
    assert modes(3.0, 4.9) == {Mode.SLOW}
    assert modes(5.0, 7.45) == {Mode.STOP}, "critical, then held for stop_release_s"
    assert modes(7.55, 9.0) == {Mode.SLOW}, "back in attention, then held for t_buffer"
    assert modes(9.05, 12.5) == {Mode.NORMAL}
    normal, slow = speed(0.5, 3.0), speed(3.6, 5.0)
    assert normal > 0.2 and slow < 0.75 * normal, (normal, slow)
    assert speed(5.4, 7.4) < 1e-3, "the arm is at standstill while the person is in critical"
    moves = [e for e in emu.history()["events"] if e[1] in ("movej", "stopj")]
    stops = [i for i, e in enumerate(moves) if e[1] == "stopj" and 0 < i < len(moves) - 1]
    assert stops, moves
    before, after = moves[stops[0] - 1], moves[stops[0] + 1]  # around the critical STOP
    assert after[1] == "movej" and after[2]["q"] == before[2]["q"], (
        "it resumes toward the same target (on order and state: on a loaded machine the "
        "emulator's clock lags, and the leg may have ended before the STOP)"
    )
    assert speed(9.5, 12.5) > slow, "and returns to normal speed"
    programs = emu.history()["programs"]
    texts = " ".join(str(p) for p in programs)
    assert "stopj(3.000000)" in texts, "STOP is a real halt with the configured deceleration"
    first_slow = (3.0 + 0.85 * 1.5) / 1.85  # the QP's first step from d_normal toward d_slow
    assert "t=1.500000" in texts and f"t={first_slow:.6f}" in texts
