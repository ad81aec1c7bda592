"""Everything a plugin author imports, from one place.

    from fencekit.plugin import Detection, PluginSettings, Register, Zoner, ZoneHit, hookimpl

The stage Protocols say what each kind must do (their docstrings are the contract, also in
docs/HOOKS.md); the data types are what crosses stage boundaries.
"""

from fencekit import hookimpl
from fencekit.contracts import show
from fencekit.controller import SPEED_STEP
from fencekit.errors import ConfigError, FencekitError, StageFault
from fencekit.registry import PluginSettings
from fencekit.types import (
    ArmTrace,
    Command,
    CommandEffect,
    Decision,
    Detection,
    Detector,
    DurationProblem,
    DurationSolver,
    Frame,
    Mode,
    Policy,
    Register,
    RobotBackend,
    RobotState,
    Solution,
    Source,
    Tracker,
    ZoneHit,
    Zoner,
)
from fencekit.yamlfile import read_yaml_file

__all__ = [
    "SPEED_STEP",
    "ArmTrace",
    "Command",
    "CommandEffect",
    "ConfigError",
    "Decision",
    "Detection",
    "Detector",
    "DurationProblem",
    "DurationSolver",
    "FencekitError",
    "Frame",
    "Mode",
    "PluginSettings",
    "Policy",
    "Register",
    "RobotBackend",
    "RobotState",
    "Solution",
    "Source",
    "StageFault",
    "Tracker",
    "ZoneHit",
    "Zoner",
    "hookimpl",
    "read_yaml_file",
    "show",
]
