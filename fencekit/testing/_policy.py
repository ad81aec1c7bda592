"""check_policy: a policy's decisions over generated timelines of hits, faults and instants.

The policy is where a fault becomes STOP and where the holds live, so the check drives a
fresh policy through each timeline and requires STOP on a fault, immediate escalation and,
when the holds are declared, exactly those holds; odd clocks (NaN, infinite) come last.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from hypothesis import strategies as st

from fencekit import contracts
from fencekit.contracts import show
from fencekit.testing._checks import _broke, _budget, _contract, _factory, _run, _Text, _who
from fencekit.testing._strategies import PEOPLE, Instant, finite_or_not, timelines
from fencekit.types import Mode, ZoneHit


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
