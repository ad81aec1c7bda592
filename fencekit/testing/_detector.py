"""check_detector: a detector on blank, extreme and random frames, from 1x1 to 4K.

A detector's answer feeds every later stage, so it must be a list (never None) of finite
boxes inside the frame, and must leave the frame's pixels as they were.
"""

from __future__ import annotations

from typing import Any

from hypothesis import strategies as st

from fencekit import contracts
from fencekit.contracts import show
from fencekit.testing._checks import _broke, _budget, _call, _contract, _instance, _run, _who
from fencekit.testing._strategies import EXTREME_SIZES, frames, pattern_pixels
from fencekit.types import Detection, Frame


class DetectorRules:
    """The rules check_detector enforces, in the words its failures quote."""

    NONE = "0 people is an empty list, never None"
    OUTPUT = (
        "detect() returns a list of Detection: finite ordered boxes in frame coordinates "
        "(intersecting the frame), scores in [0, 1]"
    )
    EMPTY = "a frame with nobody in it (black, white, gray) gives a list"
    EXTREME = "every frame size from 1x1 and 1 pixel high up to 4K gives a list"
    RANDOM = "any frame (noise, gradients, blobs, any size) gives a list"
    PIXELS = "detect() leaves the frame's pixels as they were (later stages draw on them)"


def check_detector(
    detector: Any,
    *,
    truth: bool = False,
    sizes: st.SearchStrategy[tuple[int, int]] | None = None,
    max_examples: int | None = None,
    name: str | None = None,
) -> None:
    """Check a detector (or a zero-argument factory of one) on blank, extreme and random frames.

    A run has one frame size: a factory builds a fresh detector whenever the size changes (so
    a detector may keep state, e.g. latency, between frames); an instance sees every frame.
    `truth`: frames carry ground-truth people (for detectors that read `Frame.truth`, like
    `simulated`).
    """
    first = _instance(detector, "detect", "detector")
    who = _who(first, "detector", name, detector)
    examples = _budget(max_examples, "detector")
    current: dict[tuple[int, int], Any] = {}

    def detector_for(size: tuple[int, int]) -> Any:
        if first is detector or not current:  # an instance, or the first frame
            current[size] = first
        elif size not in current:
            current.clear()
            current[size] = _instance(detector, "detect", "detector")
        return next(iter(current.values()))

    def detect(frame: Frame, rule: str) -> None:
        call = f"detect({show(frame, 300)})"
        before = frame.pixels.copy()
        got = _call(who, rule, call, detector_for((frame.width, frame.height)).detect, frame)
        assert got is not None, _broke(who, DetectorRules.NONE, call, "returned None")
        _contract(
            who,
            DetectorRules.OUTPUT,
            call,
            contracts.check_detections,
            got,
            frame.width,
            frame.height,
        )
        assert (frame.pixels == before).all(), _broke(
            who, DetectorRules.PIXELS, call, "pixels changed"
        )

    people: tuple[Detection, ...] | None = () if truth else None
    for pattern in ("black", "white", "gray"):
        detect(Frame(pattern_pixels(640, 480, pattern, 0), 0, 0.0, people), DetectorRules.EMPTY)
    for index, (w, h) in enumerate(EXTREME_SIZES, start=1):
        for pattern in ("gray", "noise"):
            frame = Frame(pattern_pixels(w, h, pattern, index), index, index / 30, people)
            detect(frame, DetectorRules.EXTREME)

    def detector_frames(frame: Frame) -> None:
        detect(frame, DetectorRules.RANDOM)

    _run(detector_frames, frames(sizes, truth=truth), examples)
