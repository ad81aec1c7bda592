"""A detector that reads the scenario's ground truth and adds seeded errors.

It lets the experiment ask "what if the detector missed 5 % of frames, or ran
two frames late?" without a model, a camera or a GPU.

Latency: `latency_frames` hands back an older frame's boxes on the current frame, whose
capture time is now, so the pipeline cannot see the lag (its frame age and its measured
latency miss it, and `horizon_s: auto` with them). A camera's delay is in its frame's age
because the frame itself is old; the simulated counterpart is the `scenario` source's
`latency_s`, which stamps each frame when the scene it shows was true (docs/CAMERAS.md).
"""

from __future__ import annotations

from collections import deque

import numpy as np
from pydantic import Field, field_validator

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
    latency_frames: int = Field(
        0,
        ge=0,
        le=300,
        description="report the detections of this many frames ago: a lag the frame's age "
        "does not show (the frame is stamped now); for a delay the age, the send-time bound "
        "and `horizon_s: auto` see, as they see a camera's, set the scenario source's "
        "`latency_s` instead",
    )
    score: float = Field(0.9, gt=0, le=1, description="score of a true detection")
    fp_score: float = Field(0.7, gt=0, le=1, description="score of a false detection")
    fp_size_px: tuple[float, float] = Field(
        (60.0, 300.0), description="range of a false box's width and height"
    )

    @field_validator("fp_size_px")
    @classmethod
    def _range(cls, size: tuple[float, float]) -> tuple[float, float]:
        if not 0 < size[0] <= size[1]:
            raise ValueError(f"must be [min, max] with 0 < min <= max, got {list(size)}")
        return size


class SimulatedDetector:
    """Ground truth with seeded misses, false boxes, jitter and latency (needs a scenario)."""

    def __init__(self, settings: SimulatedSettings):
        self.settings = settings
        self.rng = np.random.default_rng(settings.seed)
        self._past: deque[list[Detection]] = deque(maxlen=settings.latency_frames + 1)

    def detect(self, frame: Frame) -> list[Detection]:
        if frame.truth is None:
            raise StageFault(
                f"simulated detector: frame {frame.index} has no ground truth; it needs a "
                "source that knows where people are (the `scenario` source)"
            )
        now = self._corrupt(frame)
        if not self._past:
            self._past.extend([now] * (self.settings.latency_frames + 1))
        else:
            self._past.append(now)
        return list(self._past[0])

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
