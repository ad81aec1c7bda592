"""A scripted scene: people as boxes moving along timed paths, with ground truth.

Frames carry no picture worth looking at (one shared read-only black image of the
configured size, so the pipeline's frame checks pass) and the true boxes in
`Frame.truth`, for the simulated detector and the experiment's metrics.
"""

from __future__ import annotations

import itertools
import math
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field, ValidationError, field_validator, model_validator

from fencekit.plugin import (
    ConfigError,
    Detection,
    FencekitError,
    Frame,
    PluginSettings,
    Register,
    Source,
    StageFault,
    hookimpl,
    read_yaml_file,
)

Waypoint = tuple[float, float, float]
"""(t seconds, box-centre x px, box-centre y px)."""


class Person(PluginSettings):
    """A box of fixed size whose centre moves linearly between timed waypoints."""

    name: str = "person"
    size: tuple[float, float] = Field(description="box width and height in pixels")
    path: list[Waypoint] = Field(
        min_length=2, description="[t, x, y] waypoints of the box centre; absent outside them"
    )

    @field_validator("size")
    @classmethod
    def _positive(cls, size: tuple[float, float]) -> tuple[float, float]:
        if not all(math.isfinite(v) and v > 0 for v in size):
            raise ValueError(f"width and height must be finite and > 0, got {list(size)}")
        return size

    @field_validator("path")
    @classmethod
    def _timed(cls, path: list[Waypoint]) -> list[Waypoint]:
        times = [p[0] for p in path]
        if not all(math.isfinite(v) for p in path for v in p):
            raise ValueError("waypoints must be finite numbers")
        if times[0] < 0 or any(b < a for a, b in itertools.pairwise(times)):
            raise ValueError(f"waypoint times must be >= 0 and non-decreasing, got {times}")
        if times[-1] <= times[0]:
            raise ValueError("a path must span a positive time")
        return path


class ScenarioSpec(PluginSettings):
    """A scenario file: frame size and rate, its length and its people."""

    width: int = Field(1280, gt=0, le=16384)
    height: int = Field(720, gt=0, le=16384)
    fps: float = Field(30.0, gt=0, le=1000, allow_inf_nan=False)
    duration: float | None = Field(
        None, gt=0, allow_inf_nan=False, description="seconds; default: until the last person"
    )
    people: list[Person] = Field(default_factory=list)

    @model_validator(mode="after")
    def _has_length(self) -> ScenarioSpec:
        if self.duration is None and not self.people:
            raise ValueError("an empty scenario needs a duration")
        return self


class Scenario:
    """The scene's ground truth at any time, as Detection boxes clipped to the frame."""

    def __init__(self, spec: ScenarioSpec):
        self.spec = spec
        self.width, self.height, self.fps = spec.width, spec.height, spec.fps
        self._paths = [
            (np.array([w[0] for w in p.path]), np.array([w[1:] for w in p.path]), p.size)
            for p in spec.people
        ]
        self.people_until = max((float(t[-1]) for t, _, _ in self._paths), default=0.0)
        """The last time anyone is in the scene."""
        self.duration = spec.duration if spec.duration is not None else self.people_until
        self.n_frames = max(1, math.ceil(self.duration * self.fps - 1e-9))

    def boxes_at(self, t: float) -> tuple[Detection, ...]:
        boxes = []
        for times, xy, (w, h) in self._paths:
            if not times[0] <= t <= times[-1]:
                continue
            cx = float(np.interp(t, times, xy[:, 0]))
            cy = float(np.interp(t, times, xy[:, 1]))
            box = self._clip(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
            if box is not None:
                boxes.append(box)
        return tuple(boxes)

    def _clip(self, x1: float, y1: float, x2: float, y2: float) -> Detection | None:
        x1, x2 = max(x1, 0.0), min(x2, float(self.width))
        y1, y2 = max(y1, 0.0), min(y2, float(self.height))
        if x2 <= x1 or y2 <= y1:
            return None
        return Detection(x1, y1, x2, y2, 1.0)


def load_spec(path: Path, overrides: dict[str, Any] | None = None) -> ScenarioSpec:
    """Read and validate a scenario file; errors name the file and the key."""
    try:
        data = read_yaml_file(path)
    except ConfigError as exc:
        problems = "; ".join(line.removeprefix(f"{path}: ") for line in exc.errors)
        raise FencekitError(f"scenario file {path}: {problems}") from None
    if not isinstance(data, dict):
        raise FencekitError(f"scenario file {path}: must be a mapping with a `people` list")
    data.update(overrides or {})
    try:
        return ScenarioSpec.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '(top level)'}: {e['msg']}"
            for e in exc.errors()
        )
        raise FencekitError(f"scenario file {path}: {problems}") from None


class ScenarioSettings(PluginSettings):
    path: Path | None = Field(None, description="scenario YAML file (width, height, fps, people)")
    people: list[Person] | None = Field(None, description="inline people instead of a file")
    width: int | None = Field(None, gt=0, le=16384, description="override; default 1280")
    height: int | None = Field(None, gt=0, le=16384, description="override; default 720")
    fps: float | None = Field(None, gt=0, le=1000, allow_inf_nan=False, description="default 30")
    duration: float | None = Field(None, gt=0, allow_inf_nan=False, description="seconds")
    latency_s: float = Field(
        0.0,
        ge=0,
        le=5,
        allow_inf_nan=False,
        description="the simulated camera-to-detection delay, s: each frame shows the scene "
        "latency_s before the frame's time (`t_capture` then, `t_received` the frame's "
        "time), so the delay is in the frame's age as a real camera's is, and "
        "`horizon_s: auto` sees it",
    )

    @model_validator(mode="after")
    def _one_scene(self) -> ScenarioSettings:
        if (self.path is None) == (self.people is None):
            raise ValueError("give exactly one of `path` (a scenario file) or `people` (inline)")
        self.spec()
        return self

    def spec(self) -> ScenarioSpec:
        overrides = {
            k: v
            for k in ("width", "height", "fps", "duration")
            if (v := getattr(self, k)) is not None
        }
        if self.path is not None:
            if not self.path.is_file():
                raise ValueError(f"scenario file not found: {self.path}")
            try:
                return load_spec(self.path, overrides)
            except FencekitError as exc:
                raise ValueError(str(exc)) from None
        return ScenarioSpec(people=self.people or [], **overrides)


@lru_cache(maxsize=4)
def _black(height: int, width: int) -> np.ndarray:
    pixels = np.zeros((height, width, 3), np.uint8)
    pixels.flags.writeable = False
    return pixels


class ScenarioSource:
    """People on timed paths (a YAML scenario), with ground-truth boxes in every frame."""

    live = False

    def __init__(self, settings: ScenarioSettings):
        self.scenario = Scenario(settings.spec())
        self.latency_s = settings.latency_s
        self.fps = self.scenario.fps
        self.index = 0
        self._open = False

    def open(self) -> None:
        self.index = 0
        self._open = True

    def read(self) -> Frame | None:
        if not self._open:
            raise StageFault("scenario source is not open")
        if self.index >= self.scenario.n_frames:
            return None
        t = self.index / self.fps
        s = self.scenario
        if self.latency_s:
            seen = t - self.latency_s
            frame = Frame(
                _black(s.height, s.width), self.index, seen, s.boxes_at(seen), t_received=t
            )
        else:
            frame = Frame(_black(s.height, s.width), self.index, t, s.boxes_at(t))
        self.index += 1
        return frame

    def truth_at(self, t: float) -> tuple[Detection, ...]:
        """Ground truth between frames, for metrics that refine event times."""
        return self.scenario.boxes_at(t)

    @property
    def people_until(self) -> float:
        """The last time anyone is in the scene (an experiment runs at least this long)."""
        return self.scenario.people_until

    def close(self) -> None:
        self._open = False

    @staticmethod
    def random_people(seed: int, **options: Any) -> list[dict[str, Any]]:
        """Seeded random people walking in and out; see `random_people`."""
        return random_people(np.random.default_rng(seed), **options)


def random_people(
    rng: np.random.Generator,
    *,
    duration: float = 90.0,
    width: int = 1280,
    height: int = 720,
    people: tuple[int, int] = (1, 3),
    stops: tuple[int, int] = (1, 3),
    dwell_s: tuple[float, float] = (1.0, 8.0),
    speed_px_s: tuple[float, float] = (200.0, 500.0),
    size_px: tuple[float, float] = (120.0, 220.0),
) -> list[dict[str, Any]]:
    """People who walk in from a side, stop at random places, and walk out at a side.

    Returns plain `people` entries (the scenario file's format), so a Monte-Carlo
    run is an ordinary scenario config that can be saved and replayed.
    """
    out = []
    for k in range(int(rng.integers(people[0], people[1] + 1))):
        w = float(rng.uniform(*size_px))
        h = min(w * rng.uniform(2.2, 3.2), height * 0.95)
        y = float(rng.uniform(h / 2, height - h / 2))
        outside = (-w / 2, width + w / 2)
        t = float(rng.uniform(0.0, duration * 0.7))
        x = outside[int(rng.integers(2))]
        path = [[round(t, 3), round(x, 1), round(y, 1)]]
        for _ in range(int(rng.integers(stops[0], stops[1] + 1))):
            nxt = float(rng.uniform(0.0, width))
            t += abs(nxt - x) / rng.uniform(*speed_px_s)
            path.append([round(t, 3), round(nxt, 1), round(y, 1)])
            t += float(rng.uniform(*dwell_s))
            path.append([round(t, 3), round(nxt, 1), round(y, 1)])
            x = nxt
        exit_x = outside[int(rng.integers(2))]
        t += abs(exit_x - x) / rng.uniform(*speed_px_s)
        path.append([round(t, 3), round(exit_x, 1), round(y, 1)])
        out.append({"name": f"walker-{k}", "size": [round(w, 1), round(h, 1)], "path": path})
    return out


@hookimpl
def register_sources(register: Register[Source]) -> None:
    register("scenario", ScenarioSource, ScenarioSettings)
