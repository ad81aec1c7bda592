"""The overlay: zones from any zoner's layout(), boxes by their strictest zone, the banner."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from fencekit_plugins.zoners.vertical_three import VerticalThreeSettings, VerticalThreeZoner
from fencekit_plugins.zoners.whole_frame import WholeFrameSettings, WholeFrameZoner

from fencekit.types import Mode
from fencekit.views import overlay
from fencekit.views.overlay import COLOURS, Person, Scene, ZoneLayer, parse_layout

ROOT = Path(__file__).resolve().parents[2]
W, H = 640, 360


class CornerZoner:
    """A third-party zoner: one STOP square in the top-left corner, nothing elsewhere."""

    def layout(self, width, height):
        a = width / 4
        return {"corner": {"level": "stop", "polygon": [[0, 0], [a, 0], [a, a], [0, a]]}}


def scene(zones=None, people=(), mode=Mode.NORMAL, reason="no person in any zone", **extra):
    pixels = np.zeros((H, W, 3), np.uint8)
    pixels.flags.writeable = False  # the scenario's frames are read-only: never drawn on
    return Scene(pixels, zones, list(people), mode, reason, **extra)


def near(pixel, colour, tolerance=40):
    return all(abs(int(a) - int(b)) <= tolerance for a, b in zip(pixel, colour, strict=True))


def test_both_built_in_zoners_give_the_documented_format():
    for zoner in (
        VerticalThreeZoner(VerticalThreeSettings()),
        WholeFrameZoner(WholeFrameSettings()),
    ):
        layout = zoner.layout(W, H)
        assert json.loads(json.dumps(layout)) == layout
        zones = parse_layout(layout)
        assert zones and all(len(z.polygon) >= 3 for z in zones)
    bands = parse_layout(VerticalThreeZoner(VerticalThreeSettings()).layout(W, H))
    assert [(z.name, z.level) for z in bands] == [
        ("attention-left", Mode.SLOW),
        ("attention-right", Mode.SLOW),
        ("critical", Mode.STOP),  # the strictest drawn last, on top
    ]


@pytest.mark.parametrize(
    ("layout", "problem"),
    [
        ([1, 2], "not a mapping"),
        ({"cell": [0, 640]}, "expected {level, polygon}"),
        ({"cell": {"level": "danger", "polygon": [[0, 0], [1, 0], [1, 1]]}}, "level must be"),
        ({"cell": {"level": "stop", "polygon": [[0, 0], [1, 0]]}}, "3 or more"),
        ({"cell": {"level": "stop", "polygon": [[0, 0], [1, float("nan")], [1, 1]]}}, "finite"),
    ],
)
def test_a_layout_outside_the_format_is_refused_with_the_zone_named(layout, problem):
    with pytest.raises(ValueError, match=problem):
        parse_layout(layout)


def test_zones_are_shaded_by_severity_and_the_frame_is_never_drawn_on():
    zones = parse_layout(VerticalThreeZoner(VerticalThreeSettings()).layout(W, H))
    s = scene(ZoneLayer(zones, W, H))
    image = overlay.render(s)
    assert not s.pixels.any(), "the source's frame is untouched"
    middle, side = image[H // 2, W // 2], image[H // 2, 40]
    assert middle[2] > middle[1] and near(middle, np.array(COLOURS[Mode.STOP]) * 0.28)
    assert near(side, np.array(COLOURS[Mode.SLOW]) * 0.28)


def test_a_third_party_zoners_zones_appear_and_free_space_stays_untouched():
    layer = ZoneLayer(parse_layout(CornerZoner().layout(W, H)), W, H)
    image = overlay.render(scene(layer))
    assert image[100, 100].any(), "inside the corner zone: shaded"
    assert not image[250, 500].any(), "outside every zone: the frame as it is"


def test_each_box_has_the_colour_of_its_strictest_zone_and_its_score():
    people = [
        Person((100, 100, 200, 300), 0.91, Mode.STOP),
        Person((300, 100, 400, 300), 0.55, Mode.SLOW),
        Person((450, 100, 550, 300), 0.42, Mode.NORMAL),
    ]
    image = overlay.render(scene(people=people, mode=Mode.STOP, reason="person in critical"))
    for person in people:
        x1, _, _, y2 = person.box
        assert near(image[int(y2) - 40, int(x1)], COLOURS[person.level], 10), person


@pytest.mark.parametrize("mode", list(Mode))
def test_the_banner_has_the_modes_colour(mode):
    image = overlay.render(scene(mode=mode, reason="why"))
    assert near(image[2, W - 3], COLOURS[mode], 2)


def test_a_frame_without_pixels_still_shows_the_banner_and_the_fault():
    s = Scene(np.zeros((0, 0, 3), np.uint8), None, [], Mode.STOP, "fault: source: empty frame")
    image = overlay.render(Scene(**{**s.__dict__, "faults": ["source: empty frame 3"]}))
    assert image.shape == (*overlay.BLANK_SIZE, 3)
    assert near(image[2, 2], COLOURS[Mode.STOP], 2)


def test_text_a_font_cannot_draw_is_replaced_not_fatal():
    image = overlay.render(scene(mode=Mode.SLOW, reason="holding SLOW — ünïcode\nline two" * 20))
    assert image.shape == (H, W, 3)


def test_the_polygon_example_plugins_zones_are_drawn(monkeypatch):
    """The example third-party package (examples/), loaded from its source as a user has it."""
    path = ROOT / "examples" / "fencekit-polygon-zoner" / "fencekit_polygon_zoner.py"
    spec = importlib.util.spec_from_file_location("polygon_example", path)
    assert spec is not None and spec.loader is not None
    example = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, example)  # pydantic resolves its names there
    spec.loader.exec_module(example)
    cell = {"name": "cell", "level": "stop", "points": [[0.5, 0], [1, 0], [1, 1], [0.5, 1]]}
    zoner = example.PolygonZoner(example.PolygonSettings.model_validate({"zones": [cell]}))
    image = overlay.render(scene(ZoneLayer(parse_layout(zoner.layout(W, H)), W, H)))
    assert near(image[H // 2, W - 20], np.array(COLOURS[Mode.STOP]) * 0.28)
    assert not image[H // 2, 20].any(), "outside the cell: untouched"
