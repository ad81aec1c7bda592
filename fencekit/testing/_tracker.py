"""check_tracker: a tracker fed scripts of people moving, missed, jumping, new and gone.

A tracker may add boxes, never remove or move one (so it can only make the answer stricter):
each answer passes the pipeline's own `check_tracks`, and held boxes are tracks missed this
frame, never held past the declared max age; odd times (backwards, not finite) come last.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from hypothesis import strategies as st

from fencekit import contracts
from fencekit.contracts import show
from fencekit.testing._checks import _broke, _budget, _call, _contract, _factory, _run, _Text, _who
from fencekit.testing._strategies import TrackStep, finite_or_not, frame_sizes, track_scripts
from fencekit.types import Detection, Frame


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
