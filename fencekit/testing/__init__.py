"""fencekit's conformance kit: prove a plugin keeps the safety rules, with hypothesis.

    pip install 'fencekit[testing]'

    from fencekit.testing import check_zoner, plugin_factory

    def test_my_zoner_keeps_the_rules():
        check_zoner(plugin_factory("zoner", "my-zoner", {"margin_px": 20}))

One check per plugin kind (`check_detector`, `check_tracker`, `check_zoner`, `check_policy`,
`check_robot`, `check_duration_solver`), each a plain function that runs hypothesis itself
with a modest budget (`max_examples=`, or FENCEKIT_MAX_EXAMPLES / `pytest
--fencekit-max-examples` for all) and fails with a message naming the plugin, the rule and the
shrunk input. The strategies they draw from are public, for an author's own properties. The
rules are the stage Protocols' contracts in fencekit/types.py; the output checks are the
pipeline's (fencekit/contracts.py).
"""

from fencekit.testing._checks import DEFAULT_EXAMPLES, EXAMPLES_ENV
from fencekit.testing._detector import DetectorRules, check_detector
from fencekit.testing._plugins import build_plugin, installed_registry, plugin_factory
from fencekit.testing._policy import PolicyRules, check_policy
from fencekit.testing._robot import RobotRules, check_robot
from fencekit.testing._strategies import (
    BOX_KINDS,
    EXTREME_SIZES,
    Instant,
    RobotStep,
    TrackStep,
    command_scripts,
    detection_lists,
    detections,
    frame_sizes,
    frames,
    mode_sequences,
    modes,
    timelines,
    track_scripts,
    zone_hits,
    zone_layouts,
)
from fencekit.testing._tracker import TrackerRules, check_tracker
from fencekit.testing._zoner import ZonerRules, check_zoner
from fencekit.testing.duration import check_duration_solver, duration_problems, qp_weights

__all__ = [
    "BOX_KINDS",
    "DEFAULT_EXAMPLES",
    "EXAMPLES_ENV",
    "EXTREME_SIZES",
    "DetectorRules",
    "Instant",
    "PolicyRules",
    "RobotRules",
    "RobotStep",
    "TrackStep",
    "TrackerRules",
    "ZonerRules",
    "build_plugin",
    "check_detector",
    "check_duration_solver",
    "check_policy",
    "check_robot",
    "check_tracker",
    "check_zoner",
    "command_scripts",
    "detection_lists",
    "detections",
    "duration_problems",
    "frame_sizes",
    "frames",
    "installed_registry",
    "mode_sequences",
    "modes",
    "plugin_factory",
    "qp_weights",
    "timelines",
    "track_scripts",
    "zone_hits",
    "zone_layouts",
]
