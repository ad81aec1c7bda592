"""Fault injection from config, to prove every fault ends in STOP.

    faults:
      inject:
        - {stage: detector, kind: nan, at_frame: 30, frames: 5}
        - {stage: source, kind: stall, at_frame: 60, seconds: 0.5}

Each stage object is wrapped; the wrapper misbehaves on the named frames and
otherwise passes every call through unchanged.
"""

from __future__ import annotations

import errno
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from fencekit.config import FaultsConfig
from fencekit.config_sections import FaultSpec
from fencekit.types import Command, Detection, DurationProblem, Frame, RobotState, Solution


class FrameCounter:
    """The frame the pipeline is processing; the source counts its own reads."""

    def __init__(self) -> None:
        self.frame = -1
        self.onsets: dict[str, float] = {}
        """`stage:kind` -> monotonic time the fault first struck (for drills)."""


class _Wrapper:
    def __init__(self, inner: Any, specs: list[FaultSpec], counter: FrameCounter):
        self._inner = inner
        self._specs = specs
        self._counter = counter

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def _active(self, number: int, kinds: tuple[str, ...] = ()) -> FaultSpec | None:
        spec = next(
            (s for s in self._specs if s.active(number) and (not kinds or s.kind in kinds)), None
        )
        if spec is not None:
            self._counter.onsets.setdefault(f"{spec.stage}:{spec.kind}", time.monotonic())
        return spec

    def _fault(self, *kinds: str) -> FaultSpec | None:
        return self._active(self._counter.frame, kinds)


class FaultySource(_Wrapper):
    reads = -1

    def read(self) -> Frame | None:
        self.reads += 1
        spec = self._active(self.reads)
        if spec is None:
            return self._inner.read()
        if spec.kind == "eof":
            return None
        if spec.kind == "disconnect":
            raise ConnectionError(f"injected: source disconnected at read {self.reads}")
        if spec.kind == "stall":
            time.sleep(spec.seconds)
        frame: Frame | None = self._inner.read()
        if frame is None or spec.kind == "stall":
            return frame
        if spec.kind == "stale":
            return replace(frame, t_capture=frame.t_capture - 10.0)
        bad = {
            "bad_shape": lambda px: px[:, :, 0],
            "bad_dtype": lambda px: px.astype(np.float32),
            "empty": lambda px: px[:0],
        }[spec.kind]
        return replace(frame, pixels=bad(frame.pixels))


class FaultyDetector(_Wrapper):
    def detect(self, frame: Frame) -> Any:
        spec = self._fault()
        if spec is None:
            return self._inner.detect(frame)
        if spec.kind == "raise":
            raise RuntimeError("injected: detector crashed")
        if spec.kind == "slow":
            time.sleep(spec.seconds)
            return self._inner.detect(frame)
        if spec.kind == "wrong_type":
            return np.zeros((3, 6))
        value = float("nan") if spec.kind == "nan" else float("inf")
        return [Detection(value, 0.0, 10.0, 10.0, 0.9)]


class FaultySolver(_Wrapper):
    def solve(self, problem: DurationProblem) -> Solution:
        spec = self._fault()
        if spec is None:
            return self._inner.solve(problem)
        if spec.kind == "raise":
            raise ArithmeticError("injected: solver crashed")
        if spec.kind == "nan":
            return Solution(float("nan"), "optimal")
        return Solution(None, "max_iter_reached (injected)")


class FaultyRobot(_Wrapper):
    def poll(self, now: float) -> RobotState:
        state: RobotState = self._inner.poll(now)
        if self._fault("disconnect") is not None:
            state.fault = "injected: connection lost"
        return state

    def execute(self, command: Command) -> None:
        spec = self._fault("raise", "timeout")
        if spec is not None and spec.kind == "raise":
            raise ConnectionResetError("injected: robot refused the command")
        if spec is not None and spec.kind == "timeout":
            time.sleep(spec.seconds)
        self._inner.execute(command)


class FaultyEvents(_Wrapper):
    def wants(self, changed: bool) -> bool:
        """Every event is built, so a drill fires whether or not the sink keeps it."""
        return True

    def emit(
        self,
        event: Callable[[], dict[str, Any]],
        changed: bool,
        frame: int,
        keep_waiting: Callable[[], None],
    ) -> None:
        if self._active(frame) is not None:
            raise OSError(errno.ENOSPC, "injected: No space left on device")
        self._inner.emit(event, changed, frame, keep_waiting)


WRAPPERS: dict[str, type[_Wrapper]] = {
    "source": FaultySource,
    "detector": FaultyDetector,
    "optimizer": FaultySolver,
    "robot": FaultyRobot,
    "events": FaultyEvents,
}


def wrap(
    stages: dict[str, Any],
    config: FaultsConfig,
    counter: FrameCounter,
    camera: str | None = None,
) -> dict[str, Any]:
    """Wrap the stages that have faults planned; the rest pass through untouched.

    A fault that names a camera goes to that camera's stage only; one that does not, to
    every camera's."""
    wrapped = dict(stages)
    for stage, cls in WRAPPERS.items():
        specs = [s for s in config.inject if s.stage == stage and s.camera in (None, camera)]
        if specs and stage in wrapped:
            wrapped[stage] = cls(wrapped[stage], specs, counter)
    return wrapped
