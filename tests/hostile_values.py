"""What the hostile-input tests share: the values a YAML file can put where a number belongs,
the installed plugins, the check that a bad config is one clear line naming its YAML path, and
the stock settings they attack (a separation zoner calibrated as in examples/separation.yaml, a
polygons zoner, the kalman tracker).

The tests state each guarantee as an invariant and feed it generated adversity (hostile config
values, boxes and times at and past their edges, crowds, long runs), with the edges as explicit
examples; an example marked `broke` is an input that once failed. The real parts are used:
settings through `parse_config` with the real registry, runs through the real Pipeline.
"""

from __future__ import annotations

import functools
import math
from typing import Any

from fencekit_plugins.trackers.kalman import KalmanSettings, KalmanTracker
from hypothesis import HealthCheck, settings

from fencekit.config import ConfigError, parse_config

W, H = 1280, 720
SOURCE = {"plugin": "scenario", "people": [], "duration": 1.0}
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
"""The settings of the quick properties: 60 examples, no deadline (the machine is shared)."""


HOSTILE_NUMBERS: list[Any] = [
    True,
    False,
    None,
    "1",
    "",
    [],
    {},
    10**400,
    -(10**400),
    math.nan,
    math.inf,
    -math.inf,
    1e308,
    -1e308,
    5e-324,
    0,
    -0.0,
]
"""Values a YAML file can put where a number belongs (bool, null, a string, a list, a
mapping, a 400-digit integer, non-finite and extreme floats, the zeros)."""


@functools.cache
def real_registry() -> Any:
    """The installed plugins, as the `registry` fixture loads them (a function, so that
    hypothesis does not print the whole registry with every failing example)."""
    from fencekit.registry import load_registry

    return load_registry()


def config_lines(data: dict[str, Any]) -> list[str] | None:
    """The error lines parse_config gives for `data`, or None when it is accepted. Anything
    else it raises (a traceback instead of a line) fails the test."""
    try:
        parse_config(data, real_registry())
    except ConfigError as exc:
        return exc.errors
    return None


def assert_one_clear_line(lines: list[str] | None, path: str) -> None:
    """What a user must see for one bad value: exactly one line, starting with its YAML path,
    short enough to read."""
    assert lines is not None, f"{path}: accepted"
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"{path}:"), lines
    assert "\n" not in lines[0] and len(lines[0]) <= 400, lines


def tracker(**options: Any) -> KalmanTracker:
    """The kalman tracker with `options` over its defaults, validated as a config is."""
    return KalmanTracker(KalmanSettings.model_validate(options))


FLOOR = [[-1.5, -1.0], [1.5, -1.0], [1.5, 2.0], [-1.5, 2.0]]
PIXELS_OF_FLOOR = [[368.0, 468.4], [912.0, 468.4], [818.5, 252.7], [461.5, 252.7]]
"""examples/separation.yaml's pairs: a camera 5 m behind, 3 m up, looking 30 degrees down."""


def separation(**over: Any) -> dict[str, Any]:
    """A separation zoner's YAML section calibrated with those pairs, `over` replacing keys."""
    out: dict[str, Any] = {
        "plugin": "separation",
        "calibration": {"pixels": PIXELS_OF_FLOOR, "floor_m": FLOOR},
        "robot": {"base_m": [0.0, 0.5], "reach_m": 0.9},
        "v_max_m_s": 1.0,
    }
    out.update(over)
    return out


def scaled(points: list[list[float]], k: float) -> list[list[Any]]:
    """Every coordinate times `k`: the same shape at another scale (1e-300 to 1.7e308)."""
    return [[x * k, y * k] for x, y in points]


SQUARE = [[0.25, 0.25], [0.75, 0.25], [0.75, 0.75], [0.25, 0.75]]
"""A zone in the middle of the frame, in relative units."""


def polygons(zones: Any, **over: Any) -> dict[str, Any]:
    """A polygons zoner's YAML section with these zones, `over` adding keys."""
    return {"plugin": "polygons", "zones": zones, **over}
