"""Every built-in plugin, and the polygon example, against the conformance kit.

Plugins are built through the registry from their settings, as a config builds them: a
factory where the check needs fresh instances, one instance for a stateless detector. The
kit's first run found four rule breaks in built-ins (a NaN time released the paper policy's
holds, the log and sim robots took commands after close, a 3840x1 frame crashed the letterbox);
all are fixed, so every test here is a plain pass.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from conftest import shared_path

from fencekit.testing import (
    build_plugin,
    check_detector,
    check_policy,
    check_robot,
    check_zoner,
    plugin_factory,
)
from fencekit.types import Mode


# ---------------------------------------------------------------------------------- zoners
@pytest.mark.parametrize("rule", ["overlap", "center", "bottom-center"])
def test_vertical_three(rule: str) -> None:
    check_zoner(
        plugin_factory("zoner", "vertical-three", {"rule": rule}), monotone_toward=(0.5, None)
    )


def test_vertical_three_off_centre_band() -> None:
    band = {"critical_left": 0.05, "critical_right": 0.3, "rule": "overlap"}
    check_zoner(plugin_factory("zoner", "vertical-three", band), monotone_toward=(0.175, None))


@pytest.mark.parametrize("level", ["stop", "slow"])
def test_whole_frame(level: str) -> None:
    check_zoner(
        plugin_factory("zoner", "whole-frame", {"level": level}), monotone_toward=(0.5, 0.5)
    )


def test_polygon_example() -> None:
    pytest.importorskip(
        "fencekit_polygon_zoner", reason="pip install ./examples/fencekit-polygon-zoner"
    )
    zones = [
        {"name": "cell", "level": "stop", "points": [[0.3, 0.2], [0.7, 0.2], [0.7, 1], [0.3, 1]]},
        {"name": "aisle", "level": "slow", "points": [[0, 0], [1, 0], [1, 1], [0, 1]]},
    ]
    check_zoner(plugin_factory("zoner", "polygon", {"zones": zones}))
    check_zoner(plugin_factory("zoner", "polygon", {"zones": zones[:1]}), covers_frame=False)


# -------------------------------------------------------------------------------- policies
@pytest.mark.parametrize(
    "options",
    [{}, {"t_buffer_s": 2.0, "stop_release_s": 0.0}],
    ids=["defaults", "the-paper's-code"],
)
def test_paper_policy(options: dict[str, float]) -> None:
    settings = {"t_buffer_s": 3.0, "stop_release_s": 1.0, **options}
    holds = {Mode.STOP: settings["stop_release_s"], Mode.SLOW: settings["t_buffer_s"]}
    check_policy(plugin_factory("policy", "paper", settings), holds=holds)


# ---------------------------------------------------------------------------------- robots
def test_log_robot(tmp_path: Path) -> None:
    check_robot(plugin_factory("robot", "log", {"output": str(tmp_path / "commands.jsonl")}))


def test_sim_robot() -> None:
    check_robot(plugin_factory("robot", "sim", {"stop_decel": 0.5}))


def test_ur_rtde_robot_against_the_emulator() -> None:
    pytest.importorskip("rtde_receive", reason="ur_rtde is not installed")
    from fencekit_tools.ursim.emulator import emulator

    a = (0.0, -1.57, 1.57, -1.57, -1.57, 0.0)
    b = (0.6, -1.2, 1.2, -1.4, -1.57, 0.3)
    fast = {"acceleration": 6.0, "stop_deceleration": 3.0, "watchdog_hz": 4.0}
    with emulator(q0=a) as emu:
        options = {"host": emu.host, "waypoint_a": a, "waypoint_b": b, "lost_connection_s": 0.25}
        check_robot(
            plugin_factory("robot", "ur-rtde", {**options, **fast}), realtime=True, max_examples=2
        )


# ------------------------------------------------------------------------------- detectors
def test_simulated_detector() -> None:
    noisy = {"miss_rate": 0.2, "fp_per_frame": 1.5, "jitter_px": 4.0}
    check_detector(plugin_factory("detector", "simulated", noisy), truth=True)


@pytest.fixture(scope="module")
def fixture_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("onnx", reason="the fixture model is built with onnx (the test extra)")
    from onnx_fixture import FakeBox, build_model

    people = [
        FakeBox(320, 320, 100, 200, 0, 0.9),  # in the middle
        FakeBox(10, 630, 40, 40, 0, 0.8),  # in a corner, partly in the letterbox pad
        FakeBox(639, 320, 30, 700, 0, 0.95),  # past the right and both vertical edges
    ]
    return build_model(tmp_path_factory.mktemp("onnx") / "people.onnx", people)


@pytest.mark.parametrize(
    "resize",
    ["letterbox", "stretch"],
)
def test_yolov8_onnx_with_the_fixture_model(fixture_model: Path, resize: str) -> None:
    check_detector(build_plugin("detector", "yolov8-onnx", _model(fixture_model, resize)))


@pytest.mark.shared
def test_yolov8_onnx_with_the_real_model() -> None:
    model = shared_path("models", "yolov8n_int8.onnx")
    check_detector(build_plugin("detector", "yolov8-onnx", _model(model)), max_examples=4)


def _model(path: Path, resize: str = "letterbox") -> dict[str, Any]:
    return {"model": str(path), "resize": resize, "intra_op_threads": 1}
