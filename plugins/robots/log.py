"""A robot that only writes its commands down: for replays, tuning and tests."""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path
from typing import IO

from pydantic import Field

from fencekit.plugin import (
    Command,
    Mode,
    PluginSettings,
    Register,
    RobotBackend,
    RobotState,
    StageFault,
    hookimpl,
)


class LogRobotSettings(PluginSettings):
    output: str = Field("-", description="JSON-lines file for commands; '-' for stdout")


class LogRobot:
    """Writes every command as a JSON line; keeps time like an arm whose moves take d.

    It has no kinematics: a move issued at t with duration d ends at t + d, STOP
    pauses it, and the next leg is requested when the current one ends.
    """

    def __init__(self, settings: LogRobotSettings):
        self.settings = settings
        self._out: IO[str] | None = None
        self._lock = threading.Lock()
        self.targets = ("B", "A")
        self.legs = 0
        self.leg_end: float | None = None
        self.now = 0.0
        self.closed = False

    def connect(self) -> None:
        self.closed = False
        if self.settings.output == "-":
            self._out = sys.stdout
        else:
            path = Path(self.settings.output)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._out = path.open("w", encoding="utf-8")

    def execute(self, command: Command) -> None:
        if self.closed:
            raise StageFault(f"log robot: {command.mode} command after close()")
        self._write({"command": command.as_dict(), "target": self.target})
        if command.mode == Mode.STOP:
            self.leg_end = None
        else:
            assert command.duration is not None
            self.leg_end = command.t_decided + command.duration

    def halt(self, reason: str) -> None:
        self._write({"halt": reason, "target": self.target})
        self.leg_end = None

    @property
    def target(self) -> str:
        return self.targets[self.legs % 2]

    def poll(self, now: float) -> RobotState:
        self.now = now
        awaiting = False
        if self.leg_end is not None and now >= self.leg_end:
            self.legs += 1
            self.leg_end = None
            awaiting = True
        return RobotState(
            t=now,
            moving=self.leg_end is not None,
            awaiting_move=awaiting,
            legs_completed=self.legs,
            target=self.target,
        )

    def close(self) -> None:
        self.closed = True
        if self._out is not None and self._out is not sys.stdout:
            self._out.close()
        self._out = None

    def _write(self, record: dict[str, object]) -> None:
        with self._lock:
            if self._out is not None:
                self._out.write(json.dumps(record, separators=(",", ":")) + "\n")
                self._out.flush()


@hookimpl
def register_robots(register: Register[RobotBackend]) -> None:
    register("log", LogRobot, LogRobotSettings)
