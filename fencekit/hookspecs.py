"""The hooks a fencekit plugin implements: one `register_*` hook per plugin kind, and one for
CLI commands.

fencekit calls them, never the plugin: once per `load_registry()` (every `fencekit` command
and every pipeline build), built-in plugins first, then third-party distributions in name
order. A plugin module implements any subset of them with `@fencekit.hookimpl`; a function
marked as a hook whose name matches none of these is an error naming the plugin.

An implementation may take fewer arguments than its spec (pluggy passes each one only the
arguments it names), so hooks can grow without breaking old plugins. Return values are
ignored. docs/HOOKS.md is generated from this module and fencekit/types.py.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pluggy

if TYPE_CHECKING:
    import click

    from fencekit.types import (
        Detector,
        DurationSolver,
        Policy,
        Register,
        RobotBackend,
        Source,
        Tracker,
        Zoner,
    )

hookspec = pluggy.HookspecMarker("fencekit")


@hookspec
def register_sources(register: Register[Source]) -> None:
    """Register frame sources (a video file, a camera, a stream, a folder of images, ...).

    :param register: call `register(name, factory, settings_model)` once per source; the
        config selects it with `source: {plugin: name, ...}`. The factory gets the validated
        settings and returns a `fencekit.types.Source`.
    """


@hookspec
def register_detectors(register: Register[Detector]) -> None:
    """Register detectors, which turn a frame into person boxes.

    :param register: call `register(name, factory, settings_model)` once per detector; the
        factory returns a `fencekit.types.Detector`. Load models in the factory (it runs
        before any camera or robot is opened), and import heavy libraries there too, so
        `fencekit validate` stays fast.
    """


@hookspec
def register_trackers(register: Register[Tracker]) -> None:
    """Register trackers, which follow people across frames and predict where they go.

    :param register: call `register(name, factory, settings_model)` once per tracker; the
        factory returns a `fencekit.types.Tracker`. The `tracker` section is optional:
        without it detections go straight to the zoner.
    """


@hookspec
def register_zoners(register: Register[Zoner]) -> None:
    """Register zoners, which place boxes in zones, each zone demanding a mode.

    :param register: call `register(name, factory, settings_model)` once per zoner; the
        factory returns a `fencekit.types.Zoner`.
    """


@hookspec
def register_policies(register: Register[Policy]) -> None:
    """Register policies, which turn zone hits over time into NORMAL, SLOW or STOP.

    :param register: call `register(name, factory, settings_model)` once per policy; the
        factory returns a `fencekit.types.Policy`.
    """


@hookspec
def register_optimizers(register: Register[DurationSolver]) -> None:
    """Register duration solvers, which pick the next move's duration.

    :param register: call `register(name, factory, settings_model)` once per solver; the
        factory returns a `fencekit.types.DurationSolver`.
    """


@hookspec
def register_robots(register: Register[RobotBackend]) -> None:
    """Register robot backends, which execute commands on an arm (or a simulation, or a log).

    :param register: call `register(name, factory, settings_model)` once per backend; the
        factory returns a `fencekit.types.RobotBackend`. Don't connect in the factory:
        the pipeline calls `connect()` when the run starts.
    """


@hookspec
def register_commands(cli: click.Group) -> None:
    """Add subcommands to the `fencekit` command line (the experiment, bench and UR tools do).

    :param cli: the `fencekit` click group; call `cli.add_command(...)`. Runs at every
        `fencekit` start, so import heavy libraries inside the command, not at module level.
    """
