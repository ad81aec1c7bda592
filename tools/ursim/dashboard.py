"""Dashboard server (port 29999) replies, in the words a PolyScope 5 controller uses.

Line protocol: the server greets, then answers each newline-terminated command with
one line. These are the commands ur_rtde's DashboardClient sends.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

GREETING = "Connected: Universal Robots Dashboard Server"

ROBOT_MODES = {
    -1: "NO_CONTROLLER",
    0: "DISCONNECTED",
    1: "CONFIRM_SAFETY",
    2: "BOOTING",
    3: "POWER_OFF",
    4: "POWER_ON",
    5: "IDLE",
    6: "BACKDRIVE",
    7: "RUNNING",
    8: "UPDATING_FIRMWARE",
}
SAFETY_MODES = {
    1: "NORMAL",
    2: "REDUCED",
    3: "PROTECTIVE_STOP",
    4: "RECOVERY",
    5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP",
    7: "ROBOT_EMERGENCY_STOP",
    8: "VIOLATION",
    9: "FAULT",
    10: "VALIDATE_JOINT_ID",
    11: "UNDEFINED_SAFETY_MODE",
    12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
    13: "SYSTEM_THREE_POSITION_ENABLING_STOP",
}
RUNTIME_STATES = {
    0: "STOPPING",
    1: "STOPPED",
    2: "PLAYING",
    3: "PAUSING",
    4: "PAUSED",
    5: "RESUMING",
}


@dataclass(frozen=True)
class DashboardView:
    """What the dashboard can see of the controller."""

    robot_mode: int
    safety_mode: int
    runtime_state: int
    program_name: str
    remote_control: bool
    version: tuple[int, int, int, int]
    model: str
    serial: str


def reply(
    command: str, view: DashboardView, unlock: Callable[[], bool], act: Callable[[str], None]
) -> str:
    """The one-line answer to `command` (without the newline)."""
    cmd = command.strip()
    low = cmd.lower()
    simple = {
        "robotmode": f"Robotmode: {ROBOT_MODES.get(view.robot_mode, 'UNKNOWN')}",
        "safetymode": f"Safetymode: {SAFETY_MODES.get(view.safety_mode, 'UNKNOWN')}",
        "safetystatus": f"Safetystatus: {SAFETY_MODES.get(view.safety_mode, 'UNKNOWN')}",
        "polyscopeversion": "URSoftware {}.{}.{}.{} (Jan 01 2024)".format(*view.version),
        "is in remote control": "true" if view.remote_control else "false",
        "programstate": f"{RUNTIME_STATES.get(view.runtime_state, 'STOPPED')} {view.program_name}",
        "running": f"Program running: {'true' if view.runtime_state == 2 else 'false'}",
        "get robot model": view.model,
        "get serial number": view.serial,
        "get loaded program": "No program loaded",
        "isprogramsaved": "false <unnamed>",
        "close popup": "closing popup",
        "close safety popup": "closing safety popup",
        "play": "Failed to execute: play",
        "quit": "Disconnected",
    }
    if low in simple:
        return simple[low]
    if low == "unlock protective stop":
        if unlock():
            return "Protective stop releasing"
        return (
            "Cannot unlock protective stop until 5s after occurrence. "
            "Always inspect cause of protective stop before unlocking"
        )
    actions = {
        "stop": "Stopped",
        "pause": "Pausing program",
        "power on": "Powering on",
        "power off": "Powering off",
        "brake release": "Brake releasing",
    }
    if low in actions:
        act(low)
        return actions[low]
    if low.startswith("addtolog "):
        return "Added log message"
    if low.startswith("popup "):
        return "showing popup"
    return f"could not understand: '{cmd}'"
