"""One frame through the loop, phase by phase.

`run_frame` is the whole of it: begin (the clock, the frame checks, the faults standing
before the frame) -> poll (the robot's state) -> perceive (every camera: detect, track,
zone; with one camera its job ends with the policy's decision) -> decide (the policy) ->
control (the move's duration) -> send (through the gate, the only door to the robot) ->
finish (records, the event, the watchdog). Each phase is a function of the run and the
frame's record (`Tick`, fencekit/tick.py): it reads what the phases before it put there and
adds its own. A fault is a line in `tick.faults`; any fault means STOP, and the gate
(fencekit/gate.py) refuses a move while one stands or on a frame older than the bound.
Like pytest's runner (`runtestprotocol` -> `call_and_report`), small functions of one
item instead of one object whose methods talk through shared attributes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from fencekit.contracts import (
    ContractViolation,
    check_robot_state,
    checked_decision,
    show,
    what,
)
from fencekit.frame_checks import (
    arrival_age,
    frame_problem,
    oldest_capture,
    received_time,
    usable,
)
from fencekit.results import FrameResult
from fencekit.run_records import RunEnded
from fencekit.tick import Tick, guarded
from fencekit.types import Decision, FencekitError, Mode, RobotState
from fencekit.worker import StageBusy, StageHung

if TYPE_CHECKING:
    from fencekit.pipeline import Pipeline


def run_frame(
    run: Pipeline, frame: object, read_ms: float = 0.0, others: Sequence[object] = ()
) -> FrameResult:
    """Run one frame (and one of every other camera, `others`) through every stage after
    the sources: phases of one record (fencekit/tick.py), each adding to what the ones
    before it found. The rule about what may reach the robot is the gate's alone."""
    tick = begin(run, [frame, *others], read_ms)
    poll(run, tick)
    perceive(run, tick)
    decide(run, tick)
    control(run, tick)
    send(run, tick)
    return finish(run, tick)


def begin(run: Pipeline, read: list[object], read_ms: float) -> Tick:
    """The frame's clock and checks, and the faults that stand before it (the gate's)."""
    arrived = _lane_frames(run, read)
    started = time.perf_counter() - read_ms / 1e3
    captured = oldest_capture(arrived) if run.live else run.clock()
    clock_problems: list[str] = []
    now = _clock(run, arrived, clock_problems)
    problems = [*_frame_problems(run, arrived, now), *clock_problems]
    frames = [usable(f, now) for f in arrived]
    if run.replay_clock is not None and run.replay_clock.rebased:
        frames = [run.replay_clock.on_pipeline_clock(f) for f in frames]
    tick = Tick(frames, now, captured, run.bounds.send_age_s, started, frame_problems=problems)
    tick.timings_ms["source"] = read_ms
    run.stages.frame_counter.frame = tick.index
    tick.trips, tick.tripped = run.gate.trips, run.gate.tripped
    tick.faults.extend(run.gate.standing())
    return tick


def poll(run: Pipeline, tick: Tick) -> None:
    """The robot's state; one it cannot give, or gives wrong, is a fault."""
    label = f"{run.labels['robot']} poll"
    with tick.timed("robot_poll"):
        state = guarded(
            tick,
            label,
            lambda: check_robot_state(run.stages.robot.poll(tick.now)),
            run.raised,
        )
    if state is None:
        state = RobotState(t=tick.now, fault="robot state unavailable")
    elif state.fault:
        tick.fault(f"robot: {state.fault}")
    tick.state = run.robot_state = state


def perceive(run: Pipeline, tick: Tick) -> None:
    """Every camera's chain, started together and collected in camera order, when the
    frame can be used at all (any fault but a standing trip means STOP anyway); with
    one camera its chain ends with the policy's decision."""
    tick.faults.extend(tick.frame_problems)
    if not tick.only_the_trip():
        return
    latency = latency_quantile(run.latencies, run.config.safety.latency_quantile)
    decide = None
    if len(run.lanes) == 1:
        policy, now, cause = run.stages.policy, tick.now, "; ".join(tick.faults) or None
        decide = lambda hits: checked_decision(policy, hits, now, cause)  # noqa: E731
    t0 = time.perf_counter()
    tickets = [
        lane.start(f, latency, decide) for lane, f in zip(run.lanes, tick.frames, strict=True)
    ]
    tick.seen = [
        lane.finish(t, tick.deadline, run.keep_waiting)
        for lane, t in zip(run.lanes, tickets, strict=True)
    ]
    for one in tick.seen:
        tick.timings_ms.update(one.timings)
        if one.fault is not None:
            tick.fault(one.fault)
    if len(run.lanes) > 1:
        tick.timings_ms["perceive"] = (time.perf_counter() - t0) * 1e3


def decide(run: Pipeline, tick: Tick) -> None:
    """The policy's decision: the one the camera's job made, else asked now (with the
    faults as the cause); STOP when it gives none, and it hears the faults later."""
    seen = tick.seen
    decision = seen[0].decision if len(seen) == 1 else None
    if decision is None and len(seen) == 1 and seen[0].policy_fault is not None:
        tick.fault(seen[0].policy_fault)
    elif decision is None:
        cause = "; ".join(tick.faults) if tick.faults else None
        deadline = tick.deadline
        if cause is not None and tick.bound is not None:
            deadline = run.clock() + tick.bound  # the policy must hear of the fault
        policy, hits, now = run.stages.policy, tick.hits, tick.now
        decision = call_policy(
            run, tick, lambda: checked_decision(policy, hits, now, cause), deadline
        )
    if decision is None:
        run.gate.tell_policy_later(tick.faults)
        decision = Decision(Mode.STOP, f"fault: {'; '.join(tick.faults)}")
    else:
        run.gate.policy_told()
    tick.decision = decision


def call_policy(
    run: Pipeline, tick: Tick, fn: Callable[[], Decision], deadline: float | None
) -> Decision | None:
    """fn() on the policy's worker, guarded: any failure is a fault naming the plugin
    (or, when the policy shares a busy camera worker, the stage that worker is stuck in,
    unless the camera has said so this frame)."""
    label = run.labels["policy"]
    lane = run.lanes[0]
    shared = run.policy_worker is lane.worker
    job = lane.policy_job(fn) if shared else fn
    with tick.timed("policy"):
        try:
            return run.policy_worker.call(job, deadline, run.keep_waiting)
        except RunEnded:
            raise
        except StageBusy as exc:
            stuck = lane.labels[lane.stage] if shared else label
            if not any(f.startswith(f"{stuck} still busy") for f in tick.faults):
                tick.fault(f"{stuck} {exc}")
        except StageHung as exc:
            tick.fault(f"{label} {exc}")
        except ContractViolation as exc:
            tick.fault(f"{label} returned {exc}")
        except Exception as exc:
            tick.fault(f"{label} raised {what(exc)}")
    return None


def control(run: Pipeline, tick: Tick) -> None:
    """The controller's command for the decision; a controller failure is a STOP."""
    assert tick.decision is not None
    controller = run.stages.controller
    with tick.timed("control"):
        try:
            tick.command = controller.step(tick.decision, run.robot_state, tick.index, tick.now)
        except BaseException as exc:
            ours = isinstance(exc, FencekitError)
            failure = str(exc) if ours else f"controller raised {run.raised(exc, 'controller')}"
            tick.fault(show(failure, 300))
            run.gate.tell_policy_later(tick.faults[-1:])
            tick.decision = Decision(Mode.STOP, f"fault: {tick.faults[-1]}")
            tick.command = controller.force_stop(tick.decision.reason, tick.index, tick.now)


def send(run: Pipeline, tick: Tick) -> None:
    """Through the gate; the frame's decision then says what the robot was told."""
    assert tick.decision is not None
    run.records.faults.note(tick.faults, tick.now, tick.index)  # audited before the send
    if tick.command is None:
        return
    decided = len(tick.faults)
    tick.command = run.gate.send(tick.command, tick.faults, tick.captured, tick.timings_ms)
    run.records.stats.commands += 1
    if tick.decision.mode != Mode.STOP and len(tick.faults) > decided:
        tick.decision = Decision(Mode.STOP, f"fault: {'; '.join(tick.faults[decided:])}")
    elif tick.decision.mode != Mode.STOP and tick.command.mode == Mode.STOP:
        tick.decision = Decision(Mode.STOP, tick.command.reason)


def finish(run: Pipeline, tick: Tick) -> FrameResult:
    """Records, the trip a clean frame clears, the result, the event, the watchdog."""
    assert tick.decision is not None and tick.state is not None
    run.records.faults.note(tick.faults, tick.now, tick.index)  # and those the gate added
    run.records.faults.end_frame(tick.now, tick.index)
    if tick.tripped and tick.only_the_trip() and run.gate.too_old(tick.captured) is None:
        run.gate.clear_trip(tick.trips)
    result = FrameResult(
        tick.frames[0],
        tick.now,
        [d for one in tick.seen for d in one.detections],
        tick.hits,
        tick.decision,
        tick.command,
        tick.state,
        tick.faults,
        tick.timings_ms,
    )
    if len(run.lanes) > 1:
        result.cameras = {
            lane.camera.name: f for lane, f in zip(run.lanes, tick.frames, strict=True)
        }
        result.camera_of = [
            lane.camera.name
            for lane, one in zip(run.lanes, tick.seen, strict=False)
            for _ in one.detections
        ]
    run.records.frame(result, run.keep_waiting)
    if run.tracking:
        run.latencies.append(_latency(run, tick.frames, tick.started))
    if run.watchdog is not None:
        run.watchdog.beat()
    return result


def _lane_frames(run: Pipeline, frames: list[object]) -> list[object]:
    """One frame per camera: a missing one is None (a fault), extra ones are refused."""
    if len(frames) > len(run.lanes):
        raise FencekitError(f"step got {len(frames)} frames for {len(run.lanes)} cameras")
    return frames + [None] * (len(run.lanes) - len(frames))


def _frame_problems(run: Pipeline, frames: list[object], now: float) -> list[str]:
    """Why each camera's frame cannot be used (fencekit/frame_checks.py), camera-named."""
    reference = now if run.replay_clock is None else run.replay_clock.age_reference
    max_age = run.bounds.frame_age_s
    problems = []
    for lane, frame in zip(run.lanes, frames, strict=True):
        order = lane.capture_order if run.live else None
        if (problem := frame_problem(frame, now, max_age, reference, order)) is not None:
            problems.append(lane.named(problem))
    return problems


def _clock(run: Pipeline, frames: list[object], problems: list[str]) -> float:
    """Wall-monotonic for live sources; for replays the file's timeline (the latest of
    the cameras' stamps), where a stamp out of order or too far ahead is a fault."""
    if run.replay_clock is None:
        return run.clock()
    stamps = [t for f in frames if (t := received_time(f)) is not None]
    problem = run.replay_clock.advance(max(stamps) if stamps else None)
    if problem is not None:
        index = getattr(frames[0], "index", None)
        problems.append(f"source: replay frame {show(index)} {problem}")
    return run.replay_clock.now


def latency_quantile(latencies: Sequence[float], q: float) -> float:
    """The q-quantile of the recent latencies (0 before the first), interpolated between the
    two nearest (numpy's `linear`): at 0.5 exactly `statistics.median`, at 1 the largest."""
    if not latencies:
        return 0.0
    ordered = sorted(latencies)
    at = q * (len(ordered) - 1)
    lo, hi = math.floor(at), math.ceil(at)
    if lo == hi:
        return ordered[lo]
    between = ordered[lo] * (hi - at) + ordered[hi] * (at - lo)
    return min(max(between, ordered[lo]), ordered[hi])  # rounding stays between the two


def _latency(run: Pipeline, frames: Sequence[object], t_step: float) -> float:
    """Sensor to command: from the oldest capture stamp (the sensor's time) for a live
    source; for a replay, whose stamps are the file's timeline, the frame's processing
    time (read and step) plus how old the frame already was when it arrived (a
    simulation's `t_received - t_capture`: the scenario's latency_s)."""
    if run.live and (t := oldest_capture(frames)) is not None:
        return max(run.clock() - t, 0.0)
    return time.perf_counter() - t_step + arrival_age(frames)
