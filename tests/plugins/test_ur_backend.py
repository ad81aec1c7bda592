"""The ur-rtde robot backend driving the real ur_rtde client against the UR emulator.

Tests taking the `arm` fixture also run against URSim or a real arm (marker
`hardware`) when FENCEKIT_UR_HOST is set; there A is the arm's current pose and B a
small wrist-3 rotation from it. Fault-injection tests need the emulator.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from fencekit_plugins.robots.ur_rtde import URRtdeRobot, URRtdeSettings
from fencekit_tools.ursim.emulator import EmulatorProcess, emulator, loopback_host
from pydantic import ValidationError

from fencekit.registry import load_registry
from fencekit.types import Command, FencekitError, Mode, RobotState, StageFault

pytest.importorskip("rtde_receive", reason="ur_rtde is not installed")

A = (0.0, -1.57, 1.57, -1.57, -1.57, 0.0)
B = (0.6, -1.2, 1.2, -1.4, -1.57, 0.3)
FAST = {
    "acceleration": 6.0,
    "stop_deceleration": 3.0,
    "watchdog_hz": 4.0,
    "lost_connection_s": 0.25,
}
"""Quick moves; heartbeat and staleness limits with headroom for a loaded 2-core test host."""


@dataclass
class Arm:
    host: str
    a: tuple[float, ...]
    b: tuple[float, ...]
    emu: EmulatorProcess | None


def _hardware_arm() -> Arm:
    host = os.environ.get("FENCEKIT_UR_HOST")
    if not host:
        pytest.skip("hardware test: set FENCEKIT_UR_HOST to a URSim or UR arm address")
    import rtde_receive

    r = rtde_receive.RTDEReceiveInterface(host, 125.0, ["actual_q"])
    q = tuple(r.getActualQ())
    r.disconnect()
    return Arm(host, q, (*q[:5], q[5] + 0.1), None)


@pytest.fixture(params=["emulator", pytest.param("hardware", marks=pytest.mark.hardware)])
def arm(request: pytest.FixtureRequest) -> Iterator[Arm]:
    if request.param == "hardware":
        yield _hardware_arm()
        return
    with emulator(q0=A) as emu:
        yield Arm(emu.host, A, B, emu)


@pytest.fixture
def emu() -> Iterator[EmulatorProcess]:
    with emulator(q0=A) as e:
        yield e


def make(host: str, a: tuple[float, ...] = A, b: tuple[float, ...] = B, **kw: Any) -> URRtdeRobot:
    info = load_registry().get("robots", "ur-rtde")
    assert info is not None
    options = {"host": host, "waypoint_a": a, "waypoint_b": b, **FAST, **kw}
    robot = info.build(info.settings_model.model_validate(options))
    assert isinstance(robot, URRtdeRobot)
    return robot


@pytest.fixture
def connected() -> Iterator[Callable[..., URRtdeRobot]]:
    robots: list[URRtdeRobot] = []

    def connect(host: str, *args: Any, **kw: Any) -> URRtdeRobot:
        robot = make(host, *args, **kw)
        robot.connect()
        robots.append(robot)
        return robot

    yield connect
    for robot in robots:
        robot.close()


def cmd(mode: Mode, d: float | None = None, seq: int = 0) -> Command:
    return Command(mode, d, "test", seq, time.monotonic(), seq)


def wait(
    robot: URRtdeRobot, pred: Callable[[RobotState], bool], timeout: float = 8.0
) -> RobotState:
    deadline = time.monotonic() + timeout
    while True:
        state = robot.poll(time.monotonic())
        if pred(state):
            return state
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met within {timeout} s: {state}")
        time.sleep(0.005)


def ctime(state: RobotState) -> float:
    value = state.extra["controller_time"]
    assert isinstance(value, float)
    return value


def near(q: tuple[float, ...], target: tuple[float, ...], tol: float = 0.003) -> bool:
    return max(abs(a - b) for a, b in zip(q, target, strict=True)) <= tol


def events(emu: EmulatorProcess, kind: str) -> list[tuple[float, str, dict[str, Any]]]:
    return [tuple(e) for e in emu.history()["events"] if e[1] == kind]


def programs(emu: EmulatorProcess) -> list[dict[str, Any]]:
    return emu.history()["programs"]


# ------------------------------------------------------------------ settings
@pytest.mark.parametrize(
    ("waypoint", "message"),
    [
        ((0.0, -1.57, 3.3, -1.57, -1.57, 0.0), "elbow joint"),
        ((7.0, -1.57, 1.57, -1.57, -1.57, 0.0), "base joint"),
        ((0.0, -1.57, 1.57, -1.57, -1.57, math.nan), "wrist 3 joint"),
        ((0.0, -1.57, 1.57), "waypoint_b"),
    ],
)
def test_waypoints_outside_the_ur16e_limits_are_config_errors(
    waypoint: tuple[float, ...], message: str
) -> None:
    model = load_registry().get("robots", "ur-rtde")
    assert model is not None and model.settings_model is URRtdeSettings
    with pytest.raises(ValidationError, match=message):
        URRtdeSettings.model_validate({"host": "h", "waypoint_a": A, "waypoint_b": waypoint})


def test_same_waypoints_and_unknown_options_are_config_errors() -> None:
    with pytest.raises(ValidationError, match="same pose"):
        URRtdeSettings.model_validate({"host": "h", "waypoint_a": A, "waypoint_b": A})
    with pytest.raises(ValidationError, match="rtde_port"):
        URRtdeSettings.model_validate(
            {"host": "h", "waypoint_a": A, "waypoint_b": B, "rtde_port": 30005}
        )


# ------------------------------------------------------------------- motion
def test_moves_a_to_b_taking_d_and_flips_the_target(arm: Arm, connected: Any) -> None:
    robot = connected(arm.host, arm.a, arm.b)
    state = robot.poll(0.0)
    assert state.fault is None and state.awaiting_move and state.target == "B"
    robot.execute(cmd(Mode.NORMAL, 1.0))
    start = ctime(robot.poll(0.0))
    moving = wait(robot, lambda s: s.moving)
    assert not moving.awaiting_move
    done = wait(robot, lambda s: s.awaiting_move)
    assert done.legs_completed == 1 and done.target == "A" and near(done.q, arm.b)
    assert ctime(done) - start == pytest.approx(1.0, abs=0.06)
    if arm.emu is not None:
        (move,) = events(arm.emu, "movej")
        (finish,) = events(arm.emu, "motion_done")
        assert move[2]["t"] == 1.0 and move[2]["planned"] == pytest.approx(1.0)
        assert finish[0] - move[0] == pytest.approx(1.0, abs=0.0021)


def test_a_new_duration_reissues_from_where_the_arm_is(arm: Arm, connected: Any) -> None:
    robot = connected(arm.host, arm.a, arm.b)
    robot.execute(cmd(Mode.NORMAL, 1.0))
    wait(robot, lambda s: ctime(s) > 0 and s.moving)
    time.sleep(0.35)
    robot.execute(cmd(Mode.SLOW, 2.5, 1))
    reissued = ctime(robot.poll(0.0))
    robot.execute(cmd(Mode.SLOW, 2.5, 2))  # same d again: nothing new goes out
    done = wait(robot, lambda s: s.awaiting_move)
    assert near(done.q, arm.b) and done.legs_completed == 1
    assert ctime(done) - reissued == pytest.approx(2.5, abs=0.06)
    if arm.emu is not None:
        _first, second = events(arm.emu, "movej")
        assert second[2]["t"] == 2.5 and second[2]["planned"] == pytest.approx(2.5)
        assert not near(tuple(second[2]["q0"]), arm.a, 0.05)  # from where the arm was
        assert max(abs(v) for v in second[2]["qd0"]) > 0.1  # still moving: no jerk to zero
        assert len([p for p in programs(arm.emu) if "movej" in p["text"]]) == 2


def test_stop_halts_within_the_braking_distance_and_resumes_to_the_same_target(
    arm: Arm, connected: Any
) -> None:
    robot = connected(arm.host, arm.a, arm.b)
    robot.execute(cmd(Mode.NORMAL, 1.5))
    wait(robot, lambda s: s.moving)
    time.sleep(0.5)
    robot.execute(cmd(Mode.STOP, None, 1))
    halted = wait(robot, lambda s: not s.moving and s.extra["runtime_state"] != 2)
    assert not halted.awaiting_move and halted.target == "B" and halted.fault is None
    assert not near(halted.q, arm.b, 0.01)
    if arm.emu is not None:
        move_t = events(arm.emu, "movej")[0][0]
        (stop,) = [e for e in events(arm.emu, "stopj") if e[0] > move_t]
        v = stop[2]["qd0"]
        lead = max(abs(x) for x in v)
        assert stop[2]["a"] == FAST["stop_deceleration"]
        braking = lead / stop[2]["a"]  # time to standstill
        expected = [q + x * braking / 2 for q, x in zip(stop[2]["q0"], v, strict=True)]
        assert halted.q == pytest.approx(expected, abs=1e-6)
        done = [e for e in events(arm.emu, "motion_done") if e[0] >= stop[0]]
        assert done[0][0] - stop[0] == pytest.approx(braking, abs=0.0021)
        stop_program = next(p for p in programs(arm.emu) if "stopj" in p["text"] and p["t"] > 0.1)
        assert "movej" not in stop_program["text"]
    robot.execute(cmd(Mode.NORMAL, 1.0, 2))
    done_state = wait(robot, lambda s: s.awaiting_move)
    assert near(done_state.q, arm.b) and done_state.legs_completed == 1


def test_speed_slider_mode_scales_the_running_move(emu: EmulatorProcess, connected: Any) -> None:
    robot = connected(emu.host, control_mode="speed-slider", nominal_duration_s=1.0)
    robot.execute(cmd(Mode.SLOW, 2.0))
    wait(robot, lambda s: s.moving)
    assert robot.poll(0).extra["target_speed_fraction"] == pytest.approx(0.5)
    time.sleep(0.5)
    robot.execute(cmd(Mode.NORMAL, 1.0, 1))
    done = wait(robot, lambda s: s.awaiting_move)
    assert near(done.q, B) and done.extra["target_speed_fraction"] == pytest.approx(1.0)
    (move,) = events(emu, "movej")  # the slider changed; the move was never re-issued
    finish = events(emu, "motion_done")[-1]
    assert move[2]["t"] == 1.0 and finish[0] - move[0] > 1.2
    changes = [(e[0], e[2]["fraction"]) for e in events(emu, "slider")]
    assert changes[-1][1] == 1.0 and 0.5 in [f for _, f in changes]
    trajectory_time, t, fraction = 0.0, move[0], 1.0
    for when, value in changes:
        if when > move[0]:
            trajectory_time += fraction * (when - t)
            t = when
        fraction = value
    trajectory_time += fraction * (finish[0] - t)
    assert trajectory_time == pytest.approx(1.0, abs=0.0041)  # the slider scaled time itself
    robot.execute(cmd(Mode.SLOW, 2.0, 2))
    wait(robot, lambda s: s.moving)
    robot.execute(cmd(Mode.STOP, None, 3))
    halted = wait(robot, lambda s: not s.moving)
    assert not near(halted.q, A, 0.01) and events(emu, "stopj")


def test_halt_is_safe_from_many_threads_at_once(emu: EmulatorProcess, connected: Any) -> None:
    robot = connected(emu.host)
    robot.execute(cmd(Mode.NORMAL, 2.0))
    wait(robot, lambda s: s.moving)
    errors: list[BaseException] = []

    def halt(i: int) -> None:
        try:
            robot.halt(f"watchdog {i}")
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=halt, args=(i,)) for i in range(8)]
    for th in threads:
        th.start()
    for _ in range(20):
        robot.poll(0.0)
    for th in threads:
        th.join(timeout=5)
    assert not errors
    halted = wait(robot, lambda s: not s.moving)
    assert halted.fault is None and not near(halted.q, B, 0.01)
    after = [p for p in programs(emu) if p["t"] > events(emu, "movej")[0][0]]
    assert len(after) == 8 and all("stopj" in p["text"] for p in after)


# -------------------------------------------------------- connection health
def test_dropped_connection_faults_reconnects_and_reasserts_stop(
    emu: EmulatorProcess, connected: Any
) -> None:
    robot = connected(emu.host, reconnect_initial_s=0.1)
    robot.execute(cmd(Mode.NORMAL, 3.0))
    wait(robot, lambda s: s.moving)
    time.sleep(0.3)
    emu.drop_connections(refuse_for_s=0.5)
    lost = wait(robot, lambda s: s.fault is not None, timeout=3)
    assert lost.fault is not None and "lost" in lost.fault
    with pytest.raises(StageFault, match="lost"):
        robot.execute(cmd(Mode.NORMAL, 3.0, 1))
    back = wait(robot, lambda s: s.fault is None, timeout=10)
    assert back.extra["reconnects"] == 1 and not back.awaiting_move and not back.moving
    (dog,) = events(emu, "watchdog")  # no heartbeat: the controller stopped the move itself
    drop_t = events(emu, "drop_connections")[0][0]
    first_after = next(p for p in programs(emu) if p["t"] > drop_t)
    assert "stopj" in first_after["text"] and "movej" not in first_after["text"]
    assert dog[0] < first_after["t"]
    robot.execute(cmd(Mode.NORMAL, 1.0, 2))
    done = wait(robot, lambda s: s.awaiting_move)
    assert near(done.q, B) and done.legs_completed == 1


def test_stalled_rtde_data_is_a_fault_and_stops_the_arm(
    emu: EmulatorProcess, connected: Any
) -> None:
    robot = connected(
        emu.host, connect_timeout_s=0.4, reconnect_initial_s=0.1, lost_connection_s=0.1
    )
    robot.execute(cmd(Mode.NORMAL, 3.0))
    wait(robot, lambda s: s.moving)
    emu.stall_outputs(None)
    stale = wait(robot, lambda s: s.fault is not None, timeout=3)
    assert stale.fault is not None and "no RTDE data for" in stale.fault
    silent_ms = float(stale.fault.split("no RTDE data for ")[1].split(" ms")[0])
    assert silent_ms >= 100
    stall_t = events(emu, "stall")[0][0]
    stop = next(p for p in programs(emu) if p["t"] >= stall_t)
    assert "stopj" in stop["text"]  # the script port still worked: STOP went out at once
    emu.wait_for(lambda s: not s["moving"], timeout=3)
    time.sleep(0.6)
    still = robot.poll(0.0)
    assert still.fault is not None and "reconnect failed" in str(still.extra["last_error"])
    emu.resume_outputs()
    back = wait(robot, lambda s: s.fault is None, timeout=10)
    assert back.extra["reconnects"] == 1 and not back.moving


@pytest.mark.parametrize(
    ("inject", "words"),
    [("protective_stop", "protective stop"), ("emergency_stop", "emergency stop")],
)
def test_safety_stops_are_reported_and_never_cleared(
    emu: EmulatorProcess, connected: Any, inject: str, words: str
) -> None:
    robot = connected(emu.host)
    robot.execute(cmd(Mode.NORMAL, 2.0))
    wait(robot, lambda s: s.moving)
    getattr(emu, inject)()
    faulted = wait(robot, lambda s: s.fault is not None and not s.moving)
    assert faulted.fault is not None and words in faulted.fault
    assert faulted.extra[inject] is True
    with pytest.raises(StageFault, match=words):
        robot.execute(cmd(Mode.NORMAL, 2.0, 1))
    robot.execute(cmd(Mode.STOP, None, 2))
    time.sleep(0.5)
    assert words in str(robot.poll(0.0).fault)
    commands = [c.lower() for c in emu.history()["dashboard"]]
    assert "unlock protective stop" not in commands and "power on" not in commands
    assert emu.snapshot()["safety_mode"] in (3, 7)


def test_controller_watchdog_stops_the_arm_when_fencekit_dies(emu: EmulatorProcess) -> None:
    script = textwrap.dedent(
        f"""
        import time
        from fencekit.types import Command, Mode
        from fencekit_plugins.robots.ur_rtde import URRtdeRobot, URRtdeSettings
        s = URRtdeSettings(host={emu.host!r}, waypoint_a={A!r}, waypoint_b={B!r},
                           acceleration=6.0, watchdog_hz=10.0)
        robot = URRtdeRobot(s)
        robot.connect()
        robot.execute(Command(Mode.NORMAL, 4.0, "go", 0, 0.0))
        print("moving", flush=True)
        time.sleep(30)
        """
    )
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "moving"
        emu.wait_for(lambda s: s["moving"], timeout=5)
        time.sleep(0.3)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=5)
        snap = emu.wait_for(lambda s: not s["moving"], timeout=5)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=5)
    (dog,) = events(emu, "watchdog")
    assert dog[2]["action"] == "stop" and dog[2]["silent_s"] <= 0.11
    assert not near(tuple(snap["q"]), B, 0.05)


# ----------------------------------------------------------------- bad input
def test_unreachable_controller_is_a_clear_error() -> None:
    host = loopback_host()
    robot = make(host, connect_timeout_s=0.5)
    with pytest.raises(FencekitError, match=f"cannot reach a UR controller at {host}:30004"):
        robot.connect()


def test_a_server_that_never_answers_times_out_within_connect_timeout() -> None:
    host = loopback_host()
    with socket.socket() as silent:
        silent.bind((host, 30004))
        silent.listen(4)
        robot = make(host, connect_timeout_s=0.3)
        with pytest.raises(FencekitError, match=r"timed out after 0\.3 s"):
            robot.connect()


@pytest.mark.parametrize(
    ("options", "robot_kw", "words"),
    [
        ({"rtde_protocols": [1]}, {}, "refused RTDE protocol version 2"),
        ({"remote_control": False}, {}, "local control"),
        ({"controller_version": [3, 15, 0, 1]}, {}, "CB3"),
    ],
)
def test_controllers_it_cannot_drive_are_clear_errors(
    options: dict[str, Any], robot_kw: dict[str, Any], words: str
) -> None:
    with emulator(q0=A, **options) as emu:
        robot = make(emu.host, **robot_kw)
        with pytest.raises(FencekitError, match=words):
            robot.connect()
        assert not [p for p in programs(emu) if "movej" in p["text"]]


def test_protective_stop_at_start_up_is_a_clear_error(emu: EmulatorProcess) -> None:
    emu.protective_stop()
    with pytest.raises(FencekitError, match="PROTECTIVE_STOP"):
        make(emu.host).connect()


def test_a_move_without_a_duration_is_a_stage_fault(emu: EmulatorProcess, connected: Any) -> None:
    robot = connected(emu.host)
    for bad in (None, 0.0, -1.0, math.inf):
        with pytest.raises(StageFault, match="positive duration"):
            robot.execute(cmd(Mode.NORMAL, bad))
    assert not [p for p in programs(emu) if "movej" in p["text"]]
