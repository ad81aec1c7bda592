"""Everything a plugin author imports, from one place.

    from fencekit.plugin import Detection, PluginSettings, Register, Zoner, ZoneHit, hookimpl

The stage Protocols say what each kind must do (their docstrings are the contract, also in
docs/HOOKS.md); the data types are what crosses stage boundaries.
"""

from fencekit import hookimpl
from fencekit.errors import FencekitError, StageFault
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

__all__ = [
    "ArmTrace",
    "Command",
    "CommandEffect",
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
]
