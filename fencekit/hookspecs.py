"""The hooks a plugin implements: one `register_*` hook per plugin kind.

Each hook receives a `register` callable:

    register(name, factory, settings_model, description=None)

`factory(settings)` builds the stage from a validated instance of `settings_model`
(a pydantic model; extra keys are forbidden). `description` defaults to the first
line of the factory's docstring.
"""

from __future__ import annotations

from typing import Any

import pluggy

hookspec = pluggy.HookspecMarker("fencekit")


@hookspec
def register_sources(register: Any) -> None:
    """Register frame sources (video file, camera, stream, images, scenario)."""


@hookspec
def register_detectors(register: Any) -> None:
    """Register detectors that turn a frame into person boxes."""


@hookspec
def register_zoners(register: Any) -> None:
    """Register zoners that place boxes in zones, each zone demanding a mode."""


@hookspec
def register_policies(register: Any) -> None:
    """Register policies that turn zone hits over time into a mode."""


@hookspec
def register_optimizers(register: Any) -> None:
    """Register duration solvers that pick the next move's duration."""


@hookspec
def register_robots(register: Any) -> None:
    """Register robot backends that execute commands."""


@hookspec
def register_commands(cli: Any) -> None:
    """Add subcommands to the `fencekit` click group (the experiment, bench and UR tools do)."""
