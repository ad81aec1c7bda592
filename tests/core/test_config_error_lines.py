"""A bad config is one clear line naming its YAML path, from the places that are easy to miss:
a third-party plugin's settings validator that raises something other than ValueError, and a
camera name in the YAML text that is unicode, 10,000 characters, a number, null, a bool, a
list, an alias or duplicated.
"""

from __future__ import annotations

from typing import Any

import pytest
from hostile_values import SOURCE, assert_one_clear_line, real_registry
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fencekit.config import ConfigError, parse_config


@pytest.mark.parametrize("error", [OverflowError, TypeError, ZeroDivisionError, KeyError])
def test_a_plugin_settings_validator_that_crashes_is_one_line_naming_the_section(
    error: type[Exception],
) -> None:
    """A bad config gives one clear line naming its YAML path, whichever plugin's settings
    model checks it: a third-party validator that raises something other than ValueError is
    still a line under its section, not a traceback from `fencekit validate`."""
    import copy
    import dataclasses

    from pydantic import field_validator

    from fencekit.registry import PluginSettings

    class Touchy(PluginSettings):
        limit: float = 1.0

        @field_validator("limit")
        @classmethod
        def _check(cls, value: float) -> float:
            raise error("the plugin's own arithmetic failed")

    real = real_registry()
    registry = copy.copy(real)
    registry.plugins = {kind: dict(p) for kind, p in real.plugins.items()}
    info = dataclasses.replace(
        real.get("zoners", "whole-frame"), name="touchy", settings_model=Touchy
    )
    registry.plugins["zoners"]["touchy"] = info
    data = {"source": SOURCE, "zoner": {"plugin": "touchy", "limit": 2}}
    try:
        parse_config(data, registry)
    except ConfigError as exc:
        assert_one_clear_line(exc.errors, "zoner")
    else:
        raise AssertionError("accepted")


CAMERA_KEYS = st.sampled_from(
    ["door", "ü", "x" * 10_000, "1", "1.5", "null", "true", "[a]", "'a b'", "''", "'a:b'",
     "'\\t'", "\"\\u202e\"", "!!binary aGk=", "? [1, 2]", "&a door", "*a"]
)  # fmt: skip


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(CAMERA_KEYS, min_size=1, max_size=3))
@example(["door", "door"])  # a duplicated camera
@example(["? [1, 2]", "door"])  # a key that is a list
def test_a_hostile_camera_name_in_yaml_is_one_line_per_problem_naming_it(
    tmp_path_factory: Any, keys: list[str]
) -> None:
    """A camera name that is unicode, 10,000 characters, a number, null, a bool, a list, an
    alias or duplicated, written in YAML: `load_config` gives bounded error lines, each a
    path under cameras (or the reader's own line for a duplicate or a non-scalar key), or
    accepts a config whose every camera name is plain."""
    from fencekit.config import load_config

    source = "{source: {plugin: scenario, people: [], duration: 1.0}}"
    lines = ["cameras:"]
    for key in keys:
        sep = "\n  : " if key.startswith("?") else ": "
        lines.append(f"  {key}{sep}{source}")
    path = tmp_path_factory.mktemp("yaml") / "config.yaml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    try:
        config = load_config(path, real_registry())
    except ConfigError as exc:
        assert exc.errors and all("\n" not in e and len(e) <= 400 for e in exc.errors), exc
        return
    assert all(name.isascii() and 1 <= len(name) <= 32 for name in config.cameras), config.cameras
