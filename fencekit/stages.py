"""The built plugins of a run, and how they are built from the config.

Every plugin is constructed (which loads the models) before any device is opened, so a
config whose model or settings cannot work fails before a camera or the robot is touched.
A plugin that fails to start names its section (`cameras.NAME.detector: ...` for one of
several cameras). The fault drills the config plans (`faults.inject`) are wrapped in here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from fencekit import faults
from fencekit.config import CAMERA_SECTIONS, Config
from fencekit.controller import MotionController
from fencekit.perception import Camera
from fencekit.types import Detector, FencekitError, Policy, RobotBackend, Source, Tracker, Zoner


@dataclass
class Stages:
    """The built plugins. source, detector, zoner and tracker are the first camera's;
    `more_cameras` the others, when the config has `cameras:`."""

    source: Source
    detector: Detector
    zoner: Zoner
    policy: Policy
    controller: MotionController
    robot: RobotBackend
    frame_counter: faults.FrameCounter = field(default_factory=faults.FrameCounter)
    tracker: Tracker | None = None
    camera_name: str = "main"
    more_cameras: list[Camera] = field(default_factory=list)

    def cameras(self) -> list[Camera]:
        first = Camera(self.camera_name, self.source, self.detector, self.zoner, self.tracker)
        return [first, *self.more_cameras]


def build_stages(config: Config) -> Stages:
    """Construct every plugin (this loads the models) before any device is opened."""
    counter = faults.FrameCounter()
    shared = {k: c for k, c in config.stages.items() if k not in CAMERA_SECTIONS}
    built = _build(shared, config, counter, None)
    several = bool(config.cameras)
    first, *more = (
        _camera(name, sections, config, counter, several)
        for name, sections in config.perception().items()
    )
    return Stages(
        source=first.source,
        detector=first.detector,
        zoner=first.zoner,
        policy=built["policy"],
        controller=MotionController(built["optimizer"], config.motion),
        robot=built["robot"],
        frame_counter=counter,
        tracker=first.tracker,
        camera_name=first.name,
        more_cameras=more,
    )


def _camera(
    name: str,
    sections: dict[str, Any],
    config: Config,
    counter: faults.FrameCounter,
    several: bool,
) -> Camera:
    built = _build(sections, config, counter, name if several else None)
    return Camera(name, built["source"], built["detector"], built["zoner"], built.get("tracker"))


def _build(
    choices: dict[str, Any], config: Config, counter: faults.FrameCounter, camera: str | None
) -> dict[str, Any]:
    """Each plugin of `choices` built (faults wrapped in as planned); a failure names it,
    under `cameras.NAME.` for one of several cameras."""
    path = f"cameras.{camera}." if camera is not None else ""
    built: dict[str, Any] = {}
    for section, choice in choices.items():
        try:
            built[section] = choice.build()
        except FencekitError:
            raise
        except Exception as exc:
            raise FencekitError(
                f"{path}{section}: plugin {choice.plugin.name!r} failed to start: "
                f"{type(exc).__name__}: {exc}"
            ) from exc
    return faults.wrap(built, config.faults, counter, camera)
