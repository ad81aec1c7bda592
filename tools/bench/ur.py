"""ur-rtde backend against the UR emulator: command latency and STOP-to-standstill.

    python -m fencekit_tools.bench.ur   (also run by `fencekit bench`)

Latency is from the call to `execute()` to the emulated controller holding the
program (re-issue) or the slider value (speed-slider), both stamped with the
system-wide monotonic clock in the emulator's process. STOP-to-standstill runs from
`execute(STOP)` at cruise speed to the emulator's last moving tick, next to the
kinematic floor |v|/a. Loopback only: a real network and controller add their own.
"""

from __future__ import annotations

import json
import statistics
import time
from typing import Any

from fencekit.types import Command, Mode

from ..ursim.emulator import EmulatorProcess, emulator
from .common import build_plugin

A = (0.0, -1.57, 1.57, -1.57, -1.57, 0.0)
B = (1.2, -1.0, 1.0, -1.2, -1.57, 0.6)


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def _summary(ms: list[float]) -> dict[str, float]:
    return {
        "n": len(ms),
        "p50_ms": round(_pct(ms, 0.5), 3),
        "p99_ms": round(_pct(ms, 0.99), 3),
        "max_ms": round(max(ms), 3),
        "mean_ms": round(statistics.fmean(ms), 3),
    }


def _robot(emu: EmulatorProcess, **kw: Any) -> Any:
    robot = build_plugin(
        "robots", "ur-rtde", host=emu.host, waypoint_a=A, waypoint_b=B, acceleration=6.0, **kw
    )
    robot.connect()
    return robot


def _wait(robot: Any, moving: bool, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while robot.poll(0.0).moving != moving:
        if time.monotonic() > deadline:
            raise TimeoutError(f"arm did not become moving={moving}")
        time.sleep(0.002)


def _alternate_durations(robot: Any, n: int, first: Mode) -> list[float]:
    """Start a move, then send n commands alternating d = 10 / 10.5 s; their send times."""
    sent: list[float] = []
    robot.execute(Command(first, 11.0, "bench", 0, 0.0))
    _wait(robot, True)
    for i in range(n):
        t0 = time.monotonic()
        robot.execute(Command(Mode.SLOW, 10.0 + (i % 2) * 0.5, "bench", i, t0))
        sent.append(t0)
        time.sleep(0.01)
    time.sleep(0.1)
    return sent


def reissue_latency(n: int = 200) -> dict[str, float]:
    with emulator(q0=A) as emu:
        robot = _robot(emu)
        try:
            sent = _alternate_durations(robot, n, Mode.NORMAL)
            moves = [p for p in emu.history()["programs"] if "movej" in p["text"]][1:]
        finally:
            robot.close()
    return _summary([(p["wall"] - t0) * 1000 for p, t0 in zip(moves, sent, strict=True)])


def slider_latency(n: int = 200) -> dict[str, float]:
    with emulator(q0=A) as emu:
        robot = _robot(emu, control_mode="speed-slider", nominal_duration_s=4.0)
        try:
            sent = _alternate_durations(robot, n, Mode.SLOW)
            changes = [e for e in emu.history()["events"] if e[1] == "slider"][1:]
        finally:
            robot.close()
    return _summary([(e[3] - t0) * 1000 for e, t0 in zip(changes, sent, strict=True)])


def stop_to_standstill(repeats: int = 6, decel: float = 3.0) -> dict[str, Any]:
    """Each repeat: a full A<->B leg of 2 s, STOP at 0.7 s (cruise), then finish the leg."""
    measured, overhead, floor, distance = [], [], [], []
    with emulator(q0=A) as emu:
        robot = _robot(emu, stop_deceleration=decel)
        try:
            for i in range(repeats):
                robot.execute(Command(Mode.NORMAL, 2.0, "bench", 3 * i, 0.0))
                _wait(robot, True)
                time.sleep(0.7)
                t0 = time.monotonic()
                robot.execute(Command(Mode.STOP, None, "bench", 3 * i + 1, t0))
                _wait(robot, False)
                events = emu.history()["events"]
                stop = [e for e in events if e[1] == "stopj"][-1]
                done = next(e for e in events if e[1] == "motion_done" and e[0] >= stop[0])
                lead = max(abs(v) for v in stop[2]["qd0"])
                measured.append((done[3] - t0) * 1000)
                floor.append(lead / decel * 1000)
                overhead.append(measured[-1] - floor[-1])
                distance.append(lead * lead / (2 * decel))
                robot.execute(Command(Mode.NORMAL, 1.0, "bench", 3 * i + 2, 0.0))
                deadline = time.monotonic() + 10
                while not robot.poll(0.0).awaiting_move and time.monotonic() < deadline:
                    time.sleep(0.005)
        finally:
            robot.close()
    return {
        "stop_deceleration_rad_s2": decel,
        "standstill": _summary(measured),
        "kinematic_floor_ms": round(statistics.fmean(floor), 1),
        "overhead_over_floor": _summary(overhead),
        "braking_distance_lead_joint_rad": round(statistics.fmean(distance), 4),
    }


def run() -> dict[str, Any]:
    """Every measurement, as a dict (the numbers docs/UR.md quotes)."""
    return {
        "reissue_execute_to_controller": reissue_latency(),
        "speed_slider_execute_to_controller": slider_latency(),
        "stop_to_standstill": stop_to_standstill(),
    }


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
