"""check_zoner: a zoner's hits on boxes inside, on the edges of and across frames of any size.

A zoner decides what mode a person demands, so its answer must not depend on who else is in
view, must be the same for the same boxes, and must name zones its layout draws; the
output check is the pipeline's own `check_zone_hits`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from hypothesis import strategies as st

from fencekit import contracts
from fencekit.contracts import show
from fencekit.testing._checks import _broke, _budget, _call, _contract, _instance, _run, _Text, _who
from fencekit.testing._strategies import EXTREME_SIZES, detection_lists, detections, frame_sizes
from fencekit.types import Detection, Mode, ZoneHit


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
