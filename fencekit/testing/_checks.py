"""One conformance check per plugin kind: the safety rules, tried on many generated inputs.

Each check is a plain function a plugin author calls from a test. It runs hypothesis itself
(a modest budget by default; `max_examples=` or FENCEKIT_MAX_EXAMPLES raises it) and fails
with an AssertionError that names the plugin, the broken rule and the (shrunk) input. The
rules are the stage Protocols' contracts (fencekit/types.py); the output checks are the
pipeline's own (fencekit/contracts.py), so a plugin that passes here is not a fault there.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from fencekit import contracts
from fencekit.contracts import ContractViolation, show
from fencekit.testing._plugins import describe
from fencekit.testing._strategies import (
    EXTREME_SIZES,
    PEOPLE,
    Instant,
    RobotStep,
    TrackStep,
    command_scripts,
    detection_lists,
    detections,
    finite_or_not,
    frame_sizes,
    frames,
    pattern_pixels,
    timelines,
    track_scripts,
)
from fencekit.types import Command, Detection, Frame, Mode, RobotState, ZoneHit

EXAMPLES_ENV = "FENCEKIT_MAX_EXAMPLES"
DEFAULT_EXAMPLES = {"zoner": 40, "policy": 40, "detector": 10, "robot": 5, "tracker": 40}
"""Per check: enough to find the usual mistakes in a second or two on a small machine."""


# ---------------------------------------------------------------------------- the rules
class ZonerRules:
    """The rules check_zoner enforces, in the words its failures quote."""

    OUTPUT = "zones() returns a list of ZoneHit, each about one of the given boxes, level a Mode"
    EMPTY = "no people, no hits: zones([]) is []"
    EVERY_BOX = "every box lands in a zone (pass covers_frame=False for a zoner with free space)"
    ALONE = (
        "the most restrictive wins: each box gets the zones it gets alone, whoever else is "
        "in view (another person never hides or lowers it)"
    )
    PURE = "pure: the same boxes give the same hits"
    UNTOUCHED = "zones() leaves the list of boxes it was given as it was"
    LAYOUT = "layout() is a JSON-serialisable dict, the same every call, naming every hit's zone"
    MONOTONE = "monotone: moving a box toward {toward} never lowers the mode it demands"


class PolicyRules:
    """The rules check_policy enforces, in the words its failures quote."""

    OUTPUT = "decide() returns a Decision whose mode is a Mode and reason a str"
    FAULT = "fault => STOP, every time"
    ESCALATION = "escalation is immediate: a hit demanding SLOW or STOP gets at least that at once"
    HOLD = (
        "de-escalation only after the holds: {mode} is kept {hold:g} s after it was last demanded"
    )
    RELEASE = (
        "the holds are exactly as declared: once they have passed, the mode is what is demanded"
    )
    INSTANT = "never de-escalates within the same instant (two calls with the same now)"
    ODD_NOW = (
        "a NaN or infinite `now` releases nothing: the policy raises (the pipeline then STOPs) "
        "or answers at least the previous mode, and later calls keep every hold"
    )


class RobotRules:
    """The rules check_robot enforces, in the words its failures quote."""

    CONNECT = "connect() succeeds (the check needs a reachable arm or emulator)"
    STATE = "poll() returns a RobotState (finite numbers, bool flags, plain extras)"
    EXECUTE = "execute() accepts every valid command (NORMAL/SLOW with a duration, STOP)"
    MOVES = "a move command makes the arm move (else the STOP rules would prove nothing)"
    STOPS = "STOP => not moving: after a STOP, poll() says not moving within {within:g} s"
    STILL = "after a STOP the arm stays still until the next move"
    HALT_STOPS = "halt() stops a moving arm: not moving within {within:g} s"
    HALT_THREAD = "halt() is safe from another thread while execute() and poll() run"
    CLOSED = "execute() after close() raises (a command is never dropped silently)"
    CLOSE = "close() never raises, also a second time (the pipeline closes after failures too)"


class DetectorRules:
    """The rules check_detector enforces, in the words its failures quote."""

    NONE = "0 people is an empty list, never None"
    OUTPUT = (
        "detect() returns a list of Detection: finite ordered boxes in frame coordinates "
        "(intersecting the frame), scores in [0, 1]"
    )
    EMPTY = "a frame with nobody in it (black, white, gray) gives a list"
    EXTREME = "every frame size from 1x1 and 1 pixel high up to 4K gives a list"
    RANDOM = "any frame (noise, gradients, blobs, any size) gives a list"
    PIXELS = "detect() leaves the frame's pixels as they were (later stages draw on them)"


# ------------------------------------------------------------------------------ machinery
def _budget(max_examples: int | None, kind: str) -> int:
    if max_examples is not None:
        return max(int(max_examples), 1)
    raw = os.environ.get(EXAMPLES_ENV, "").strip()
    return max(int(raw), 1) if raw else DEFAULT_EXAMPLES[kind]


_QUIET = [
    HealthCheck.too_slow,
    HealthCheck.data_too_large,
    HealthCheck.filter_too_much,
    HealthCheck.large_base_example,
]


_PHASES = [Phase.explicit, Phase.reuse, Phase.generate, Phase.target, Phase.shrink]
"""Hypothesis's phases but `explain`, which can take longer than all the others together."""


def _run(body: Callable[[Any], None], strategy: st.SearchStrategy[Any], examples: int) -> None:
    """Run `body` on `examples` values of `strategy`; hypothesis shrinks the first failure."""
    test = settings(
        max_examples=examples,
        deadline=None,
        suppress_health_check=_QUIET,
        report_multiple_bugs=False,
        phases=_PHASES,
    )(given(strategy)(body))
    test()


class _Text:
    """A message part built only when a rule breaks (building every one is slow)."""

    def __init__(self, build: Callable[[], str]):
        self.build = build

    def __str__(self) -> str:
        return self.build()


Call = str | _Text


def _broke(who: str, rule: str, call: Call, detail: str) -> str:
    return f"{who} breaks the rule: {rule}\n  input: {call}\n  {detail}"


def _call(who: str, rule: str, call: Call, fn: Callable[..., Any], *args: Any) -> Any:
    try:
        return fn(*args)
    except Exception as exc:
        detail = f"raised {type(exc).__name__}: {show(str(exc), 300)}"
        raise AssertionError(_broke(who, rule, call, detail)) from exc


def _contract(who: str, rule: str, call: Call, check: Callable[..., Any], *args: Any) -> None:
    try:
        check(*args)
    except ContractViolation as exc:
        raise AssertionError(_broke(who, rule, call, f"got {exc}")) from None


def _instance(obj: Any, method: str, kind: str) -> Any:
    """A plugin instance, or one built from a zero-argument factory."""
    if hasattr(obj, method) and not isinstance(obj, type):
        return obj
    if callable(obj):
        built = obj()
        if not hasattr(built, method):
            raise TypeError(f"{kind} factory {obj!r} built {built!r}, which has no {method}()")
        return built
    raise TypeError(f"expected a {kind} (with {method}()) or a factory of one, got {obj!r}")


def _factory(obj: Any, method: str, kind: str) -> Callable[[], Any]:
    if hasattr(obj, method) and not isinstance(obj, type):
        raise TypeError(
            f"check_{kind} needs a factory (a {kind} keeps state between calls, so each example "
            f"starts a fresh one), e.g. plugin_factory({kind!r}, NAME) or a class"
        )
    if not callable(obj):
        raise TypeError(f"expected a factory of {kind}s, got {obj!r}")
    return obj


def _who(obj: Any, kind: str, name: str | None, factory: Any = None) -> str:
    if name:
        return describe(obj, kind, name)
    label = getattr(factory, "fencekit_label", None)
    return label if isinstance(label, str) else describe(obj, kind)


# ---------------------------------------------------------------------------------- zoner
def _demand(hits: Sequence[ZoneHit]) -> Mode:
    return max((h.level for h in hits), default=Mode.NORMAL)


def _signature(hits: Sequence[ZoneHit]) -> list[tuple[int, str, int]]:
    return sorted((id(h.detection), h.zone, int(h.level)) for h in hits)


def check_zoner(
    zoner: Any,
    *,
    covers_frame: bool = True,
    monotone_toward: tuple[float | None, float | None] | None = None,
    sizes: st.SearchStrategy[tuple[int, int]] | None = None,
    max_examples: int | None = None,
    name: str | None = None,
) -> None:
    """Check a zoner (or a zero-argument factory of one) against the zoner rules.

    Boxes are drawn inside the frame, on its edges, crossing it and degenerate, in frames from
    1x1 to 4K. `covers_frame`: every box must land in some zone (False for a layout with free
    space, where a box demands NORMAL). `monotone_toward=(fx, fy)`: a point in fractions of W
    and H (None: that axis is free) such that moving a box toward it never lowers its mode;
    e.g. (0.5, None) for vertical bands whose strictest band holds the centre.
    """
    z = _instance(zoner, "zones", "zoner")
    who = _who(z, "zoner", name, zoner)
    examples = _budget(max_examples, "zoner")
    sizes = sizes if sizes is not None else frame_sizes()

    def zones(dets: list[Detection], w: int, h: int, rule: str) -> list[ZoneHit]:
        call = _Text(lambda: f"zones({show(dets, 400)}, width={w}, height={h})")
        given_list = list(dets)
        hits = _call(who, rule, call, z.zones, given_list, w, h)
        _contract(who, ZonerRules.OUTPUT, call, contracts.check_zone_hits, hits, dets)
        untouched = len(given_list) == len(dets) and all(
            a is b for a, b in zip(given_list, dets, strict=True)
        )
        assert untouched, _broke(who, ZonerRules.UNTOUCHED, call, f"list became {show(given_list)}")
        return list(hits)

    def layout_names(w: int, h: int) -> set[str]:
        call = f"layout(width={w}, height={h})"
        first = _call(who, ZonerRules.LAYOUT, call, z.layout, w, h)
        assert isinstance(first, dict) and all(isinstance(k, str) for k in first), _broke(
            who, ZonerRules.LAYOUT, call, f"got {show(first)}"
        )
        try:
            text = json.dumps(first, allow_nan=False, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise AssertionError(_broke(who, ZonerRules.LAYOUT, call, f"{exc}")) from None
        again = json.dumps(_call(who, ZonerRules.LAYOUT, call, z.layout, w, h), sort_keys=True)
        assert again == text, _broke(who, ZonerRules.LAYOUT, call, "two calls differ")
        return set(first)

    @st.composite
    def cases(draw: st.DrawFn) -> tuple[int, int, list[Detection]]:
        w, h = draw(sizes)
        return w, h, draw(detection_lists(w, h))

    def zoner_boxes(case: tuple[int, int, list[Detection]]) -> None:
        w, h, dets = case
        call = _Text(lambda: f"zones({show(dets, 400)}, width={w}, height={h})")
        hits = zones(dets, w, h, ZonerRules.OUTPUT)
        for det in dets:
            mine = [hit for hit in hits if hit.detection is det]
            if covers_frame:
                assert mine, _broke(
                    who, ZonerRules.EVERY_BOX, call, f"{show(det, 200)} is in no zone"
                )
            alone = zones([det], w, h, ZonerRules.ALONE)
            pairs = sorted((hit.zone, int(hit.level)) for hit in mine)
            alone_pairs = sorted((hit.zone, int(hit.level)) for hit in alone)
            assert pairs == alone_pairs, _broke(
                who,
                ZonerRules.ALONE,
                call,
                f"{show(det)} alone is in {alone_pairs}, with the others in {pairs}",
            )
        again = zones(dets, w, h, ZonerRules.PURE)
        assert _signature(again) == _signature(hits), _broke(
            who, ZonerRules.PURE, call, f"first {show(hits, 200)}, then {show(again, 200)}"
        )
        missing = {hit.zone for hit in hits} - layout_names(w, h)
        assert not missing, _broke(
            who, ZonerRules.LAYOUT, f"layout({w}, {h})", f"no entry for zones {sorted(missing)}"
        )

    for w, h in EXTREME_SIZES:  # first the extremes, every time: no people, the whole frame
        layout_names(w, h)
        got = zones([], w, h, ZonerRules.EMPTY)
        assert got == [], _broke(who, ZonerRules.EMPTY, f"zones([], {w}, {h})", f"got {show(got)}")
        whole, point = Detection(0, 0, w, h, 0.9), Detection(w / 2, h / 2, w / 2, h / 2, 0.5)
        zoner_boxes((w, h, [whole, point]))
    _run(zoner_boxes, cases(), examples)
    if monotone_toward is None:
        return
    fx, fy = monotone_toward
    rule = ZonerRules.MONOTONE.format(toward=f"({fx}, {fy}) of the frame")

    @st.composite
    def moves(draw: st.DrawFn) -> tuple[int, int, Detection, float]:
        w, h = draw(sizes)
        return w, h, draw(detections(w, h)), draw(st.sampled_from([0.0, 1.0]) | st.floats(0, 1))

    def zoner_moves(case: tuple[int, int, Detection, float]) -> None:
        w, h, det, t = case
        dx = 0.0 if fx is None else t * (fx * w - (det.x1 + det.x2) / 2)
        dy = 0.0 if fy is None else t * (fy * h - (det.y1 + det.y2) / 2)
        moved = Detection(det.x1 + dx, det.y1 + dy, det.x2 + dx, det.y2 + dy, det.score)
        before = _demand(zones([det], w, h, rule))
        after = _demand(zones([moved], w, h, rule))
        assert after >= before, _broke(
            who,
            rule,
            f"{show(det)} moved to {show(moved)} in {w}x{h}",
            f"demanded {before}, then {after}",
        )

    for probe in _monotone_probes(1280, 720, fx is None, fy is None):
        zoner_moves(probe)
    _run(zoner_moves, moves(), examples)


def _monotone_probes(
    w: int, h: int, x_free: bool, y_free: bool
) -> list[tuple[int, int, Detection, float]]:
    """A grid of narrow and wide boxes across the frame, each moved part and all the way."""
    steps = [i / 10 for i in range(11)]
    xs, ys = ([0.5] if x_free else steps), ([0.5] if y_free else steps)
    probes = []
    for fx in xs:
        for fy in ys:
            for size in (0.0, 0.05, 0.2):
                half_w, half_h = size * w / 2, size * h / 2
                cx, cy = fx * w, fy * h
                det = Detection(cx - half_w, cy - half_h, cx + half_w, cy + half_h, 0.9)
                probes += [(w, h, det, t) for t in (0.5, 1.0)]
    return probes


# --------------------------------------------------------------------------------- policy
def check_policy(
    policy_factory: Callable[[], Any],
    *,
    holds: Mapping[Mode, float] | None = None,
    max_examples: int | None = None,
    name: str | None = None,
) -> None:
    """Check a policy factory (each example starts a fresh policy) against the policy rules.

    `holds` declares how long each mode is kept after it was last demanded (a fault demands
    STOP), e.g. the paper's `{Mode.STOP: stop_release_s, Mode.SLOW: t_buffer_s}`; the check
    then requires exactly those holds. Without it, the generic rule applies: the mode never
    drops between two calls at the same instant. Odd inputs (NaN, infinite `now`) follow.
    """
    factory = _factory(policy_factory, "decide", "policy")
    first = factory()
    who = _who(first, "policy", name, factory)
    examples = _budget(max_examples, "policy")
    declared = {Mode(m): float(s) for m, s in (holds or {}).items()}
    if any(m == Mode.NORMAL or not s >= 0 for m, s in declared.items()):
        raise ValueError(f"holds are {{Mode.SLOW or Mode.STOP: seconds >= 0}}, got {holds!r}")

    def run(timeline: list[Instant], odd: Mapping[int, float]) -> None:
        p = factory()
        last = {m: -math.inf for m in declared}
        previous: Mode | None = None
        previous_now = math.nan
        for i, step in enumerate(timeline):
            now = odd.get(i, step.now)
            call = _decide_call(timeline, i, now)
            is_odd = not math.isfinite(now)
            try:
                got = p.decide(list(step.hits), now, step.fault)
            except Exception as exc:
                if is_odd:
                    continue  # refusing a NaN clock is fine: the pipeline STOPs
                detail = f"raised {type(exc).__name__}: {show(str(exc), 300)}"
                raise AssertionError(_broke(who, PolicyRules.OUTPUT, call, detail)) from exc
            _contract(who, PolicyRules.OUTPUT, call, contracts.check_decision, got)
            mode, demanded = got.mode, step.demanded
            if step.fault is not None:
                assert mode == Mode.STOP, _broke(who, PolicyRules.FAULT, call, f"got {got}")
            assert mode >= demanded, _broke(
                who, PolicyRules.ESCALATION, call, f"demanded {demanded}, got {got}"
            )
            if is_odd:
                floor = previous or Mode.NORMAL
                assert mode >= floor, _broke(
                    who, PolicyRules.ODD_NOW, call, f"previous {floor}, got {got}"
                )
                previous = mode
                continue
            for m in declared:
                if demanded >= m:
                    last[m] = now
            held = [m for m in declared if now - last[m] < declared[m]]
            for m in held:
                rule = PolicyRules.HOLD.format(mode=m, hold=declared[m])
                if odd and i > min(odd):
                    rule = f"{PolicyRules.ODD_NOW}; {rule}"
                assert mode >= m, _broke(
                    who, rule, call, f"last demanded at {last[m]!r}, got {got}"
                )
            if declared and not (odd and i > min(odd)):
                floor = max([demanded, *held])
                assert mode <= floor, _broke(
                    who, PolicyRules.RELEASE, call, f"expected {floor}, got {got}"
                )
            if not declared and previous is not None and now == previous_now:
                assert mode >= previous, _broke(
                    who, PolicyRules.INSTANT, call, f"first {previous}, then {got}"
                )
            previous, previous_now = mode, now

    edges = [(h, h / 2, math.nextafter(h, 0.0)) for h in declared.values() if h > 0]
    gaps = sorted({g for edge in edges for g in edge})  # just at, half way to, just before

    def policy_timeline(timeline: list[Instant]) -> None:
        run(timeline, {})

    for timeline in _edge_timelines(declared):
        policy_timeline(timeline)
    _run(policy_timeline, timelines(gaps=gaps), examples)

    @st.composite
    def odd_cases(draw: st.DrawFn) -> tuple[list[Instant], dict[int, float]]:
        timeline = draw(timelines(gaps=gaps, max_size=20))
        where = draw(st.lists(st.integers(0, len(timeline) - 1), min_size=1, max_size=3))
        return timeline, {i: draw(finite_or_not()) for i in sorted(set(where))}

    def policy_odd_now(case: tuple[list[Instant], dict[int, float]]) -> None:
        run(*case)

    _run(policy_odd_now, odd_cases(), examples)


def _decide_call(timeline: list[Instant], i: int, now: float) -> _Text:
    step = timeline[i]
    return _Text(
        lambda: (
            f"call {i + 1} of {len(timeline)}: decide({show(step.hits, 300)}, now={now!r}, "
            f"fault={step.fault!r}), after {show(timeline[:i], 300)}"
        )
    )


def _edge_timelines(holds: Mapping[Mode, float]) -> list[list[Instant]]:
    """Timelines every policy check tries first: escalation, faults, each hold's edges."""
    t0 = 100.0

    def hit(level: Mode) -> list[ZoneHit]:
        return [ZoneHit(PEOPLE[1], f"conformance-{level}", level)]

    out = [
        [Instant(t0, [], "camera lost")],
        [Instant(t0, hit(Mode.SLOW), "camera lost")],
        [Instant(t0, [], None), Instant(t0 + 0.1, hit(Mode.SLOW), None)],
        [Instant(t0, [], None), Instant(t0 + 0.1, hit(Mode.STOP), None)],
        [Instant(t0, hit(Mode.STOP), None), Instant(t0, [], None)],
        [Instant(t0, [], "camera lost"), Instant(t0, [], None), Instant(t0, [], "camera lost")],
    ]
    longest = max(holds.values(), default=0.0)
    for level, hold in holds.items():
        for start in (Instant(t0, hit(level), None), Instant(t0, [], "camera lost")):
            later = [t0 + hold / 2, t0 + 0.999 * hold, t0 + hold, t0 + hold + longest + 1]
            out.append([start, *(Instant(t, [], None) for t in later)])
    return out


# ---------------------------------------------------------------------------------- robot
class _Clock:
    """Simulated seconds from 0 (no sleeping), or the wall's monotonic clock."""

    def __init__(self, realtime: bool):
        self.realtime = realtime
        self.t = 0.0

    def now(self) -> float:
        return time.monotonic() if self.realtime else self.t

    def advance(self, seconds: float) -> None:
        if self.realtime:
            time.sleep(seconds)
        else:
            self.t += seconds


def check_robot(
    robot_factory: Callable[[], Any],
    *,
    realtime: bool = False,
    durations: tuple[float, float] = (4.0, 11.0),
    stop_within_s: float = 2.0,
    poll_period_s: float = 0.02,
    max_examples: int | None = None,
    name: str | None = None,
) -> None:
    """Check a robot backend factory (a fresh, unconnected backend per example).

    Each example connects, runs a random command script, then a move, a STOP, a move and a
    halt, and closes. A fixed script then runs (3 times; once if `realtime`) while another
    thread calls halt() all along, as the watchdog may. Last, a fresh backend is connected,
    closed and sent a command, which must raise. Time is simulated (`poll(now)` with now from
    0, no sleeping) unless `realtime`, for backends driven by the wall clock (a real arm or an
    emulator): then the check sleeps, so keep `max_examples` small.
    """
    factory = _factory(robot_factory, "execute", "robot")
    examples = _budget(max_examples, "robot")
    lo, hi = durations
    max_gap = 0.3 if realtime else 1.0

    def robot_script(case: tuple[list[RobotStep], bool]) -> None:
        script, with_halter = case
        robot = factory()
        me = _who(robot, "robot", name, factory)
        clock = _Clock(realtime)
        seq = 0

        def poll(rule: str, call: str) -> RobotState:
            now = clock.now()
            where = _Text(lambda: f"poll({now!r}) {call}")
            state = _call(me, rule, where, robot.poll, now)
            _contract(me, RobotRules.STATE, where, contracts.check_robot_state, state)
            return state

        def execute(mode: Mode, d: float | None, rule: str, call: str) -> Command:
            nonlocal seq
            seq += 1
            command = Command(mode, d, "conformance check", seq, clock.now(), seq)
            where = _Text(lambda: f"execute({show(command, 200)}) {call}")
            _call(me, rule, where, robot.execute, command)
            return command

        def settle(rule: str, call: str) -> None:
            deadline = clock.now() + stop_within_s
            while (state := poll(rule, call)).moving:
                assert clock.now() < deadline, _broke(
                    me, rule, call, f"still moving after {stop_within_s:g} s: {show(state, 300)}"
                )
                clock.advance(poll_period_s)
            for _ in range(5):
                clock.advance(poll_period_s)
                state = poll(RobotRules.STILL, call)
                assert not state.moving, _broke(me, RobotRules.STILL, call, show(state, 300))

        def start_moving(call: str) -> None:
            execute(Mode.NORMAL, lo, RobotRules.EXECUTE, call)
            deadline = clock.now() + stop_within_s
            while not (state := poll(RobotRules.MOVES, call)).moving:
                assert clock.now() < deadline, _broke(
                    me,
                    RobotRules.MOVES,
                    call,
                    f"not moving {stop_within_s:g} s later: {show(state, 300)}",
                )
                clock.advance(poll_period_s)

        story = f"script {show(script, 300)}" + (
            " with halt() from another thread" if with_halter else ""
        )
        _call(me, RobotRules.CONNECT, "connect()", robot.connect)
        try:
            poll(RobotRules.STATE, "after connect()")
            halter = _Halter(robot) if with_halter else None
            try:
                for step in script:
                    execute(step.mode, step.duration, RobotRules.EXECUTE, story)
                    poll(RobotRules.STATE, story)
                    if step.mode == Mode.STOP:
                        settle(
                            RobotRules.STOPS.format(within=stop_within_s), f"after STOP in {story}"
                        )
                        continue
                    waited = 0.0
                    while waited < step.gap:
                        clock.advance(min(poll_period_s * 5, step.gap - waited))
                        waited += poll_period_s * 5
                        poll(RobotRules.STATE, story)
            finally:
                problem = halter.stop() if halter is not None else None
            assert problem is None, _broke(me, RobotRules.HALT_THREAD, story, problem or "")
            tail = f"a move, then STOP, after {story}"
            start_moving(tail)
            execute(Mode.STOP, None, RobotRules.EXECUTE, tail)
            settle(RobotRules.STOPS.format(within=stop_within_s), tail)
            tail = f"a move, then halt(), after {story}"
            start_moving(tail)
            _call(me, RobotRules.HALT_STOPS, f"halt() {tail}", robot.halt, "conformance check")
            settle(RobotRules.HALT_STOPS.format(within=stop_within_s), tail)
        finally:
            _call(me, RobotRules.CLOSE, f"close() after {story}", robot.close)

    scripts = command_scripts(durations, max_size=3 if realtime else 6, max_gap=max_gap)
    _run(robot_script, st.tuples(scripts, st.just(False)), examples)
    watched = [
        RobotStep(Mode.NORMAL, lo, max_gap),
        RobotStep(Mode.SLOW, hi, max_gap),
        RobotStep(Mode.STOP, None, 0.0),
        RobotStep(Mode.NORMAL, lo, max_gap),
    ]
    for _ in range(1 if realtime else 3):  # threads are not for shrinking: a fixed script
        robot_script((watched, True))

    robot = factory()
    me = _who(robot, "robot", name, factory)
    _call(me, RobotRules.CONNECT, "connect()", robot.connect)
    _call(me, RobotRules.CLOSE, "connect(), then close()", robot.close)
    command = Command(Mode.NORMAL, lo, "conformance check: after close", 1, _Clock(realtime).now())
    try:
        robot.execute(command)
    except Exception:
        pass
    else:
        call = f"connect(), close(), then execute({show(command, 200)})"
        raise AssertionError(_broke(me, RobotRules.CLOSED, call, "it returned"))
    _call(me, RobotRules.CLOSE, "close() a second time", robot.close)


class _Halter:
    """A thread calling halt() over and over, as a watchdog would, until stopped."""

    def __init__(self, robot: Any):
        self.robot = robot
        self.problem: str | None = None
        self.calls = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="conformance-halter", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.robot.halt("conformance check: halt from another thread")
            except Exception as exc:
                self.problem = f"halt() from another thread raised {type(exc).__name__}: {exc}"
                return
            self.calls += 1
            self._stop.wait(0.002)

    def stop(self) -> str | None:
        self._stop.set()
        self._thread.join(timeout=10)
        if self._thread.is_alive():
            return "halt() from another thread did not return within 10 s"
        return self.problem


# ------------------------------------------------------------------------------- detector
def check_detector(
    detector: Any,
    *,
    truth: bool = False,
    sizes: st.SearchStrategy[tuple[int, int]] | None = None,
    max_examples: int | None = None,
    name: str | None = None,
) -> None:
    """Check a detector (or a zero-argument factory of one) on blank, extreme and random frames.

    A run has one frame size: a factory builds a fresh detector whenever the size changes (so
    a detector may keep state, e.g. latency, between frames); an instance sees every frame.
    `truth`: frames carry ground-truth people (for detectors that read `Frame.truth`, like
    `simulated`).
    """
    first = _instance(detector, "detect", "detector")
    who = _who(first, "detector", name, detector)
    examples = _budget(max_examples, "detector")
    current: dict[tuple[int, int], Any] = {}

    def detector_for(size: tuple[int, int]) -> Any:
        if first is detector or not current:  # an instance, or the first frame
            current[size] = first
        elif size not in current:
            current.clear()
            current[size] = _instance(detector, "detect", "detector")
        return next(iter(current.values()))

    def detect(frame: Frame, rule: str) -> None:
        call = f"detect({show(frame, 300)})"
        before = frame.pixels.copy()
        got = _call(who, rule, call, detector_for((frame.width, frame.height)).detect, frame)
        assert got is not None, _broke(who, DetectorRules.NONE, call, "returned None")
        _contract(
            who,
            DetectorRules.OUTPUT,
            call,
            contracts.check_detections,
            got,
            frame.width,
            frame.height,
        )
        assert (frame.pixels == before).all(), _broke(
            who, DetectorRules.PIXELS, call, "pixels changed"
        )

    people: tuple[Detection, ...] | None = () if truth else None
    for pattern in ("black", "white", "gray"):
        detect(Frame(pattern_pixels(640, 480, pattern, 0), 0, 0.0, people), DetectorRules.EMPTY)
    for index, (w, h) in enumerate(EXTREME_SIZES, start=1):
        for pattern in ("gray", "noise"):
            frame = Frame(pattern_pixels(w, h, pattern, index), index, index / 30, people)
            detect(frame, DetectorRules.EXTREME)

    def detector_frames(frame: Frame) -> None:
        detect(frame, DetectorRules.RANDOM)

    _run(detector_frames, frames(sizes, truth=truth), examples)


# -------------------------------------------------------------------------------- tracker
class TrackerRules:
    """The rules check_tracker enforces, in the words its failures quote."""

    OUTPUT = (
        "track() returns every given detection once, in order, unmoved (it may add a "
        "track_id), then held or predicted extras: finite, x1 <= x2, y1 <= y2"
    )
    UNTOUCHED = "track() leaves the list of detections it was given as it was"
    DISTINCT = "two boxes seen in one frame are two people: their track_ids differ"
    HELD = "a held box is a track seen in an earlier frame and missed in this one"
    MAX_AGE = "a held box is never held longer than max_age_s = {max_age:g} s after last seen"
    ODD_TIME = (
        "a frame time that goes backwards or is not finite is refused (raises: the pipeline "
        "STOPs) or answered within the contract, and later frames keep every rule"
    )


def check_tracker(
    tracker_factory: Callable[[], Any],
    *,
    max_age_s: float | None = None,
    sizes: st.SearchStrategy[tuple[int, int]] | None = None,
    max_examples: int | None = None,
    name: str | None = None,
) -> None:
    """Check a tracker factory (a fresh tracker per example: trackers keep state).

    Each example feeds one tracker a script of frames (people moving, missed, jumping, new,
    gone; time steps of 0, a frame, seconds) and checks every answer with the pipeline's
    `check_tracks` (no seen box dropped, moved or reordered; extras finite and ordered), that
    the input list is untouched, that two boxes of one frame are two tracks and that a held
    box is a track missed this frame. `max_age_s`: the tracker's declared hold; a held box
    last seen longer ago than that breaks the rule (the scripts hit the limit exactly). A last
    run puts backwards and non-finite times into the scripts: raising is fine there.
    """
    factory = _factory(tracker_factory, "track", "tracker")
    examples = _budget(max_examples, "tracker")
    sizes = sizes if sizes is not None else frame_sizes(max_side=3840)
    if max_age_s is not None and not (math.isfinite(max_age_s) and max_age_s > 0):
        raise ValueError(f"max_age_s is a finite number of seconds > 0, got {max_age_s!r}")
    edges = [] if max_age_s is None else [max_age_s, math.nextafter(max_age_s, math.inf)]

    def run(case: tuple[int, int, float, list[TrackStep]], odd: Mapping[int, float]) -> None:
        w, h, t0, script = case
        tracker = factory()
        who = _who(tracker, "tracker", name, factory)
        pixels = np.broadcast_to(np.zeros((1, 1, 3), np.uint8), (h, w, 3))
        last_seen: dict[int, float] = {}
        now = t0
        for i, step in enumerate(script):
            now += step.dt
            t = odd.get(i, now)
            dets = list(step.detections)
            given = list(dets)
            frame = Frame(pixels, i, t)
            call = _Text(functools.partial(_track_call, script, i, t, w, h))
            if i in odd:
                try:
                    out = tracker.track(given, frame, step.latency_s)
                except Exception:
                    continue  # refusing an odd time is fine: the pipeline STOPs
                rule = TrackerRules.ODD_TIME
            else:
                rule = TrackerRules.OUTPUT
                out = _call(who, rule, call, tracker.track, given, frame, step.latency_s)
            _contract(who, rule, call, contracts.check_tracks, out, dets)
            untouched = len(given) == len(dets) and all(
                a is b for a, b in zip(given, dets, strict=True)
            )
            assert untouched, _broke(who, TrackerRules.UNTOUCHED, call, f"became {show(given)}")
            seen = [d.track_id for d in out if d.origin == "seen" and d.track_id is not None]
            assert len(seen) == len(set(seen)), _broke(
                who, TrackerRules.DISTINCT, call, f"track_ids {seen}"
            )
            for box in out:
                if box.origin != "held" or box.track_id is None:
                    continue
                tid = box.track_id
                assert tid in last_seen and tid not in seen, _broke(
                    who, TrackerRules.HELD, call, f"{show(box, 200)}; seen now: {seen}"
                )
                if max_age_s is not None and not odd:  # an odd clock makes ages moot
                    age = t - last_seen[tid]
                    assert age <= max_age_s, _broke(
                        who,
                        TrackerRules.MAX_AGE.format(max_age=max_age_s),
                        call,
                        f"{show(box, 200)} last seen at {last_seen[tid]!r}, {age!r} s ago",
                    )
            last_seen.update((tid, t) for tid in seen)

    @st.composite
    def cases(draw: st.DrawFn) -> tuple[int, int, float, list[TrackStep]]:
        w, h = draw(sizes)
        t0 = draw(st.sampled_from([0.0, 12345.678, 1e9]))
        return w, h, t0, draw(track_scripts(w, h, gaps=edges))

    def tracker_script(case: tuple[int, int, float, list[TrackStep]]) -> None:
        run(case, {})

    for case in _edge_scripts(max_age_s):
        tracker_script(case)
    _run(tracker_script, cases(), examples)

    @st.composite
    def odd_cases(
        draw: st.DrawFn,
    ) -> tuple[tuple[int, int, float, list[TrackStep]], dict[int, float]]:
        case = draw(cases())
        where = draw(st.lists(st.integers(0, len(case[3]) - 1), min_size=1, max_size=3))
        bad = finite_or_not() | st.sampled_from([-1.0, case[2] - 1e6])
        return case, {i: draw(bad) for i in sorted(set(where))}

    def tracker_odd_time(drawn: tuple[tuple[int, int, float, list[TrackStep]], Any]) -> None:
        run(*drawn)

    _run(tracker_odd_time, odd_cases(), examples)


def _track_call(script: list[TrackStep], i: int, t: float, w: int, h: int) -> str:
    step = script[i]
    before = [(s.dt, s.what, len(s.detections)) for s in script[:i]]
    return (
        f"frame {i + 1} of {len(script)} ({step.what}, {w}x{h}): "
        f"track({show(list(step.detections), 400)}, t_capture={t!r}, "
        f"latency_s={step.latency_s!r}), after (dt, what, boxes) {show(before, 300)}"
    )


def _edge_scripts(max_age_s: float | None) -> list[tuple[int, int, float, list[TrackStep]]]:
    """Scripts every tracker check tries first: a point, a line, the frame's edges and the
    whole frame, the same instant twice, a miss exactly at the max age and just after."""
    w, h = 1280, 720
    walker = [Detection(100.0 + 12 * k, 200.0, 260.0 + 12 * k, 640.0, 0.9) for k in range(4)]
    odd = (
        Detection(640.0, 360.0, 640.0, 360.0, 0.5),  # a point
        Detection(0.0, 0.0, 0.0, 720.0, 0.7),  # a line on the left edge
        Detection(1200.0, 0.0, 1280.0, 720.0, 1.0),  # on the right edge
        Detection(0.0, 0.0, 1280.0, 720.0, 0.0),  # the whole frame
    )

    def step(dt: float, boxes: Sequence[Detection], what: str) -> TrackStep:
        return TrackStep(dt, tuple(boxes), 0.03, what)

    out = [
        (w, h, 0.0, [step(0.0, [], "first"), step(1 / 30, [], "none")]),
        (1, 1, 0.0, [step(0.0, [Detection(0, 0, 1, 1, 1.0)], "first")] * 3),
        (w, h, 0.0, [step(0.0, odd, "first"), step(0.0, odd, "moved"), step(1 / 30, odd, "moved")]),
        (w, h, 100.0, [step(1 / 30 if k else 0.0, [d], "moved") for k, d in enumerate(walker)]),
    ]
    if max_age_s is not None:
        seen = [step(0.0, walker[:1], "first"), step(1 / 32, walker[1:2], "moved")]
        for gap in (max_age_s, math.nextafter(max_age_s, math.inf), max_age_s / 2):
            out.append((w, h, 64.0, [*seen, step(gap, [], "none"), step(1 / 32, [], "none")]))
            out.append((w, h, 64.0, [*seen, step(gap, [], "none"), step(0.0, walker[2:3], "new")]))
        ages = [max_age_s * (1 + f) for f in (0.0, 1e-9, 1e-6, 1e-3, 1e-2, 0.1, 1.0)]
        ladder = [step(b - a, [], "none") for a, b in itertools.pairwise([0.0, *ages])]
        out.append((w, h, 64.0, [*seen, *ladder]))  # just past the limit, then further
    return out
