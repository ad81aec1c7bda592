"""A detector that reads the scenario's ground truth and adds seeded errors.

It lets the experiment ask "what if the detector missed 5 % of frames?" without a model, a
camera or a GPU.

Latency is not here: a detector that handed back an older frame's boxes on a frame stamped
now would hide its lag from the frame's age, the send-time bound and `horizon_s: auto`. A
simulated delay is the `scenario` source's `latency_s`, which stamps each frame with the time
the scene it shows was true, so the age carries it as a camera's carries its delay
(docs/CAMERAS.md). The old `latency_frames` key is a config error that says so.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field, field_validator, model_validator

from fencekit.plugin import (
    Detection,
    Detector,
    Frame,
    PluginSettings,
    Register,
    StageFault,
    hookimpl,
)


class SimulatedSettings(PluginSettings):
    seed: int = Field(0, description="random seed; the same seed and frames give the same output")
    miss_rate: float = Field(
        0.0, ge=0, le=1, description="probability a true person is missed in a frame"
    )
    fp_per_frame: float = Field(
        0.0, ge=0, le=100, allow_inf_nan=False, description="mean false boxes per frame (Poisson)"
    )
    jitter_px: float = Field(
        0.0, ge=0, allow_inf_nan=False, description="std of Gaussian noise on each box edge, px"
    )
    score: float = Field(0.9, gt=0, le=1, description="score of a true detection")
    fp_score: float = Field(0.7, gt=0, le=1, description="score of a false detection")
    fp_size_px: tuple[float, float] = Field(
        (60.0, 300.0), description="range of a false box's width and height"
    )

    @model_validator(mode="before")
    @classmethod
    def _latency_moved(cls, data: Any) -> Any:
        """The old hidden lag is refused with its replacement named, never ignored."""
        if isinstance(data, dict) and "latency_frames" in data:
            raise ValueError(
                "`latency_frames` was removed: set the `scenario` source's `latency_s` "
                "(frames / fps seconds), so the delay is in the frame's age and "
                "`horizon_s: auto` sees it"
            )
        return data

    @field_validator("fp_size_px")
    @classmethod
    def _range(cls, size: tuple[float, float]) -> tuple[float, float]:
        if not 0 < size[0] <= size[1]:
            raise ValueError(f"must be [min, max] with 0 < min <= max, got {list(size)}")
        return size


class SimulatedDetector:
    """Ground truth with seeded misses, false boxes and jitter (needs a scenario)."""

    def __init__(self, settings: SimulatedSettings):
        self.settings = settings
        self.rng = np.random.default_rng(settings.seed)

    def detect(self, frame: Frame) -> list[Detection]:
        if frame.truth is None:
            raise StageFault(
                f"simulated detector: frame {frame.index} has no ground truth; it needs a "
                "source that knows where people are (the `scenario` source)"
            )
        return self._corrupt(frame)

    def _corrupt(self, frame: Frame) -> list[Detection]:
        s, rng = self.settings, self.rng
        w, h = float(frame.width), float(frame.height)
        kept = rng.random(len(frame.truth or ())) >= s.miss_rate
        out = []
        for det, keep in zip(frame.truth or (), kept, strict=True):
            noise = rng.normal(0.0, s.jitter_px, 4) if s.jitter_px > 0 else np.zeros(4)
            if keep:
                out.append(_box(det.x1, det.y1, det.x2, det.y2, noise, w, h, s.score))
        for _ in range(int(rng.poisson(s.fp_per_frame)) if s.fp_per_frame > 0 else 0):
            bw, bh = rng.uniform(*s.fp_size_px, 2)
            x, y = rng.uniform(0, w), rng.uniform(0, h)
            out.append(_box(x - bw / 2, y - bh / 2, x + bw / 2, y + bh / 2, None, w, h, s.fp_score))
        return [d for d in out if d is not None]


def _box(
    x1: float,
    y1: float,
    x2: float,
    y2: float,
    noise: np.ndarray | None,
    w: float,
    h: float,
    score: float,
) -> Detection | None:
    if noise is not None:
        x1, y1, x2, y2 = x1 + noise[0], y1 + noise[1], x2 + noise[2], y2 + noise[3]
    x1, x2 = sorted((min(max(x1, 0.0), w), min(max(x2, 0.0), w)))
    y1, y2 = sorted((min(max(y1, 0.0), h), min(max(y2, 0.0), h)))
    if x2 - x1 < 1.0 or y2 - y1 < 1.0:
        return None
    return Detection(float(x1), float(y1), float(x2), float(y2), score)


@hookimpl
def register_detectors(register: Register[Detector]) -> None:
    register("simulated", SimulatedDetector, SimulatedSettings)
