"""The simulated arm: move timing, re-issue continuity, halt physics, the 500 Hz trace."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from fencekit_plugins.robots.sim import SimArm, SimArmSettings
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fencekit.types import Command, Mode, RobotBackend, StageFault

A = np.array(SimArmSettings().a)
B = np.array(SimArmSettings().b)
L = float(np.max(np.abs(B - A)))  # the fastest joint's travel (rad)
TICK = 1 / 500


class Driver:
    """Sends commands and polls the arm like the pipeline does (poll, then execute)."""

    def __init__(self, **options: object):
        self.arm = SimArm(SimArmSettings.model_validate(options))
        self.arm.connect()
        self.seq = 0

    def send(self, t: float, mode: Mode, d: float | None = None) -> None:
        self.arm.poll(t)
        self.seq += 1
        self.arm.execute(Command(mode, d, "test", 0, t, self.seq))

    def run_to(self, t_end: float, fps: float = 30.0, t0: float = 0.0) -> None:
        for k in range(int(t0 * fps) + 1, int(t_end * fps) + 1):
            self.arm.poll(k / fps)
        self.arm.poll(t_end)


def test_implements_the_robot_backend_protocol(registry):
    info = registry.get("robots", "sim")
    arm = info.build(info.settings_model.model_validate({}))
    assert isinstance(arm, RobotBackend) and isinstance(arm, SimArm)
    state = arm.poll(0.0)
    assert state.awaiting_move and state.target == "B" and state.q == pytest.approx(tuple(A))


@pytest.mark.parametrize(("d", "delay"), [(5.0, 0.0), (5.0, 0.002), (7.7027, 0.002)])
def test_a_move_takes_d_from_its_first_control_tick(d, delay):
    drv = Driver(reaction_delay_s=delay)
    drv.send(0.0, Mode.NORMAL, d)
    assert not drv.arm.poll(0.0).awaiting_move
    drv.run_to(d + 0.1)
    (t_leg,) = drv.arm.leg_times
    assert t_leg == pytest.approx(delay + d, abs=TICK + 1e-9)
    state = drv.arm.poll(d + 0.1)
    assert state.awaiting_move and state.legs_completed == 1 and state.target == "A"
    assert state.q == pytest.approx(tuple(B), abs=1e-12) and not state.moving
    trace = drv.arm.trace()
    cruise = L / (d * (1 - 0.2))  # smoothed trapezoid, 20 % blends
    assert trace.speed.max() == pytest.approx(cruise, rel=1e-9)
    assert trace.effects[0].t_effect == pytest.approx(np.ceil(delay * 500 - 1e-6) / 500)


def test_the_trace_is_500_hz_and_consistent():
    drv = Driver()
    drv.send(0.0, Mode.NORMAL, 5.0)
    drv.run_to(12.0)
    trace = drv.arm.trace()
    assert trace.rate_hz == 500 and trace.t.size == 12 * 500 + 1
    assert np.allclose(np.diff(trace.t), TICK)
    assert trace.q.shape == trace.qd.shape == (trace.t.size, 6)
    assert np.allclose(trace.q[0], A) and np.allclose(trace.q[-1], B)
    integrated = np.trapezoid(trace.qd, trace.t, axis=0)
    assert integrated == pytest.approx(B - A, abs=1e-5)
    assert np.allclose(trace.speed, np.abs(trace.qd).max(axis=1))


@pytest.mark.parametrize(
    ("t_reissue", "takes_d"),
    [(0.5, True), (2.5, True), (4.7, False)],  # in a blend, cruising, in the final blend
)
def test_reissue_keeps_position_and_velocity_continuous(t_reissue, takes_d):
    drv = Driver()
    drv.send(0.0, Mode.NORMAL, 5.0)
    drv.run_to(t_reissue)
    drv.send(t_reissue, Mode.SLOW, 10.0)
    drv.run_to(t_reissue + 10.1, t0=t_reissue)
    trace = drv.arm.trace()
    (effect,) = [e for e in trace.effects if e.seq == 2]
    (t_leg,) = drv.arm.leg_times
    if takes_d:
        assert t_leg == pytest.approx(effect.t_effect + 10.0, abs=TICK + 1e-9)
    else:  # too fast to spread the last millimetres over 10 s: blends to rest, early
        assert t_leg < effect.t_effect + 1.0
    v = trace.qd[:, 0]
    k = round(effect.t_effect * 500)
    assert abs(v[k + 1] - v[k]) < 2e-3 and abs(v[k] - v[k - 1]) < 2e-3
    assert np.abs(np.diff(v)).max() < 2e-3  # no jump anywhere (blends peak at ~1.2e-3)
    assert np.abs(np.diff(trace.q[:, 0])).max() <= trace.speed.max() * TICK * 1.001


@pytest.mark.parametrize("decel", [2.0, 0.5])
def test_halt_decelerates_at_the_configured_rate(decel):
    drv = Driver(stop_decel=decel)
    drv.send(0.0, Mode.NORMAL, 5.0)
    drv.send(2.5, Mode.STOP)
    drv.run_to(4.0, t0=2.5)
    trace = drv.arm.trace()
    (stop,) = [e for e in trace.effects if e.mode == "stop"]
    k = round(stop.t_effect * 500)
    v0 = trace.speed[k]
    assert v0 == pytest.approx(L / 4.0, rel=1e-9)  # cruising
    still = k + int(np.nonzero(trace.speed[k:] < 1e-12)[0][0])
    assert (still - k) * TICK == pytest.approx(v0 / decel, abs=TICK)
    moved = abs(trace.q[still, 0] - trace.q[k, 0])
    assert moved == pytest.approx(v0**2 / (2 * decel), rel=0.02)
    assert np.abs(np.diff(trace.speed[k:still])).max() == pytest.approx(decel * TICK, rel=1e-6)
    state = drv.arm.poll(4.0)
    assert not state.moving and state.legs_completed == 0 and state.target == "B"


def test_resume_after_halt_goes_to_the_same_target_taking_d():
    drv = Driver()
    drv.send(0.0, Mode.NORMAL, 5.0)
    drv.send(2.5, Mode.STOP)
    drv.run_to(6.0, t0=2.5)
    assert drv.arm.legs == 0
    drv.send(6.0, Mode.SLOW, 8.0)
    drv.run_to(14.5, t0=6.0)
    assert drv.arm.leg_times == pytest.approx([6.002 + 8.0], abs=TICK + 1e-9)
    assert drv.arm.trace().q[-1] == pytest.approx(B, abs=1e-12)
    assert drv.arm.poll(14.5).target == "A"


def test_a_weak_halt_never_overshoots_the_target():
    drv = Driver(stop_decel=0.01)
    drv.send(0.0, Mode.NORMAL, 5.0)
    drv.send(4.0, Mode.STOP)
    drv.run_to(8.0, t0=4.0)
    trace = drv.arm.trace()
    assert trace.q[:, 0].max() <= B[0] + 1e-12
    assert drv.arm.legs == 1  # stopped exactly at B: that leg is done


def test_next_leg_goes_back_to_a_and_cycles_count():
    drv = Driver()
    t = 0.0
    for _ in range(4):
        drv.send(t, Mode.NORMAL, 5.0)
        t += 5.1
        drv.run_to(t, t0=t - 5.1)
    assert drv.arm.legs == 4 and drv.arm.trace().q[-1] == pytest.approx(A, abs=1e-12)


def test_scaled_reissue_takes_the_fraction_of_d_left():
    drv = Driver(reissue="scaled")
    drv.send(0.0, Mode.NORMAL, 5.0)
    drv.send(2.5, Mode.SLOW, 10.0)  # half-way: takes about 5 s more, not 10
    drv.run_to(9.0, t0=2.5)
    (t_leg,) = drv.arm.leg_times
    assert 6.5 < t_leg < 8.0


def test_move_without_duration_is_a_stage_fault():
    drv = Driver()
    with pytest.raises(StageFault, match="without a valid duration"):
        drv.arm.execute(Command(Mode.SLOW, None, "x", 0, 0.0, 1))


def test_halt_from_another_thread_while_polling():
    drv = Driver()
    drv.send(0.0, Mode.NORMAL, 5.0)
    done = threading.Event()

    def watchdog() -> None:
        while not done.is_set():
            drv.arm.halt("watchdog")
            time.sleep(0)

    thread = threading.Thread(target=watchdog)
    thread.start()
    try:
        for k in range(1, 90):
            drv.arm.poll(k / 30)
    finally:
        done.set()
        thread.join()
    drv.arm.poll(5.0)
    assert not drv.arm.poll(5.0).moving
    assert any(e.mode == "halt" for e in drv.arm.trace().effects)


def test_time_going_backwards_is_a_fault():
    drv = Driver()
    drv.arm.poll(1.0)
    with pytest.raises(StageFault, match="backwards"):
        drv.arm.poll(0.5)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0.01, 3.0),
            st.sampled_from([Mode.NORMAL, Mode.SLOW, Mode.STOP]),
            st.floats(4.0, 11.0),
        ),
        min_size=1,
        max_size=12,
    )
)
def test_any_command_sequence_is_continuous_and_stays_on_the_segment(steps):
    drv = Driver()
    t = 0.0
    for gap, mode, d in steps:
        drv.send(t, mode, None if mode == Mode.STOP else d)
        drv.run_to(t + gap, t0=t)
        t += gap
    drv.run_to(t + 12.0, t0=t)
    trace = drv.arm.trace()
    lo, hi = np.minimum(A, B), np.maximum(A, B)
    assert np.all(trace.q >= lo - 1e-9) and np.all(trace.q <= hi + 1e-9)
    assert np.abs(np.diff(trace.qd, axis=0)).max() <= 1.5 * 2.0 * TICK + 1e-9
    assert trace.speed.max() <= L / (4.0 * 0.8) * (1 + 1e-9)  # the fastest legal move's cruise


def _drive(drv: Driver, origin: float, steps: list[tuple[int, Mode, float]]) -> list[tuple]:
    """The command sequence on a clock that starts at `origin`, times on a 1/32 s grid; the
    state of every poll but its time."""
    states = []

    def poll(t: float) -> None:
        s = drv.arm.poll(origin + t)
        states.append((s.q, s.qd, s.moving, s.awaiting_move, s.legs_completed, s.target))

    t = 0.0
    poll(t)
    for gap, mode, d in steps:
        drv.send(origin + t, mode, None if mode == Mode.STOP else d)
        for k in range(1, gap + 1):
            poll(t + k / 32)
        t += gap / 32
    for k in range(1, 12 * 32 + 1):
        poll(t + k / 32)
    return states


COMMANDS = st.lists(
    st.tuples(
        st.integers(1, 96),
        st.sampled_from([Mode.NORMAL, Mode.SLOW, Mode.STOP]),
        st.floats(4.0, 11.0),
    ),
    min_size=1,
    max_size=8,
)


@settings(max_examples=25, deadline=None)
@given(origin=st.integers(-(10**12), 10**12), steps=COMMANDS)
@example(origin=0, steps=[(16, Mode.NORMAL, 5.0)])
@example(origin=1_700_000_000, steps=[(16, Mode.NORMAL, 5.0), (40, Mode.STOP, 5.0)])
@example(origin=10**12, steps=[(16, Mode.NORMAL, 5.0), (40, Mode.SLOW, 9.0)])
@example(origin=1, steps=[(1, Mode.STOP, 5.0)])
def test_the_arm_keeps_time_from_its_first_poll_whatever_the_clock(origin, steps):
    """A replay's clock is its recording's (a bag's: Unix time). The arm starts its trace at
    its first poll, so on a clock that starts at `origin` it moves exactly as on one that
    starts at 0: the same samples, legs and effects, shifted by `origin`; never a trace of
    every tick since the clock's zero. (Whole seconds and times on a 1/32 s grid are exact
    in floating point up to 1e12 s, so the two runs see the same times since the origin.)"""
    reference, shifted = Driver(), Driver()
    states = _drive(reference, 0.0, steps)
    assert _drive(shifted, float(origin), steps) == states
    ref, got = reference.arm.trace(), shifted.arm.trace()
    assert got.t.size == ref.t.size  # from the first poll, not from the clock's zero
    assert np.array_equal(got.q, ref.q) and np.array_equal(got.qd, ref.qd)
    assert np.allclose(got.t - origin, ref.t, atol=abs(origin) * 2e-16 + 1e-12)
    assert got.legs == [origin + t for t in ref.legs]
    assert [(e.seq, e.mode, e.t_effect) for e in got.effects] == [
        (e.seq, e.mode, origin + e.t_effect) for e in ref.effects
    ]


@settings(max_examples=25, deadline=None)
@given(
    origin=st.floats(-1e12, 1e12, allow_nan=False),
    fps=st.sampled_from([10.0, 15.0, 29.97, 30.0]),
)
@example(origin=0.0, fps=30.0)
@example(origin=1.7e9 + 0.0333, fps=29.97)
@example(origin=1e12, fps=15.0)
@example(origin=-1e12, fps=15.0)
def test_any_clock_origin_gives_a_trace_of_the_polled_span_only(origin, fps):
    """Any origin, stamps off the grid: a trace as long as the time polled (a tick either
    way from rounding), the move done, no MemoryError."""
    drv = Driver()
    drv.arm.poll(origin)
    drv.send(origin, Mode.NORMAL, 5.0)
    for k in range(1, int(6 * fps) + 1):
        drv.arm.poll(origin + k / fps)
    trace = drv.arm.trace()
    span = (origin + int(6 * fps) / fps) - origin
    assert abs(trace.t.size - (math.floor(span * 500 + 1e-6) + 1)) <= 1
    assert drv.arm.legs == 1 and trace.q[-1] == pytest.approx(B, abs=1e-12)
    assert trace.t[0] == origin


def test_a_poll_far_after_the_one_before_is_a_named_fault_not_a_memory_error():
    drv = Driver()
    drv.arm.poll(1.7e9)
    with pytest.raises(StageFault, match="after the poll before"):
        drv.arm.poll(1.7e9 + 10 * 24 * 3600)
    assert drv.arm.poll(1.7e9 + 1.0).legs_completed == 0  # the arm goes on from where it was


def test_a_poll_at_no_time_is_a_fault():
    drv = Driver()
    with pytest.raises(StageFault, match="not a time"):
        drv.arm.poll(math.nan)
