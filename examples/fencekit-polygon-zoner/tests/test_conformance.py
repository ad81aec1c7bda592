"""The fencekit conformance kit on this plugin. Copy this file to start your own plugin's tests.

    pip install 'fencekit[testing]' .   # the kit, and this package as users install it
    pytest

`plugin_factory` builds the plugin through fencekit's registry from the installed entry point
and validates the settings with the plugin's own model, exactly as a config would.
"""

from fencekit.testing import check_zoner, plugin_factory

CELL_IN_AN_AISLE = {
    "zones": [
        {"name": "cell", "level": "stop", "points": [[0.3, 0.2], [0.7, 0.2], [0.7, 1], [0.3, 1]]},
        {"name": "aisle", "level": "slow", "points": [[0, 0], [1, 0], [1, 1], [0, 1]]},
    ]
}


def test_polygon_zoner_keeps_the_zoner_rules():
    check_zoner(plugin_factory("zoner", "polygon", CELL_IN_AN_AISLE))


def test_a_layout_with_free_space_keeps_the_other_rules():
    cell_only = {"zones": CELL_IN_AN_AISLE["zones"][:1]}
    check_zoner(plugin_factory("zoner", "polygon", cell_only), covers_frame=False)
