"""Plugin discovery through real entry points (dist-info folders on sys.path)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import modules_loaded_by, top_level
from fake_dist import install_fake_dist

from fencekit.config import ConfigError, parse_config
from fencekit.registry import KINDS, load_registry
from fencekit.types import Detection, Mode

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "fencekit-polygon-zoner"


GOOD = '''
from fencekit import hookimpl
from fencekit.registry import PluginSettings

class Settings(PluginSettings):
    level: int = 1

class EveryoneIsCritical:
    """A test zoner from a third-party package."""
    def __init__(self, settings): ...

@hookimpl
def register_zoners(register):
    register("everyone-critical", EveryoneIsCritical, Settings)
'''

CLASH = """
from fencekit import hookimpl
from fencekit.registry import PluginSettings

@hookimpl
def register_zoners(register):
    register("vertical-three", object, PluginSettings)
"""

BAD_MODEL = """
from fencekit import hookimpl

@hookimpl
def register_detectors(register):
    register("no-model", object, dict)
"""


SIM_STAGES = {
    "source": {"plugin": "scenario", "people": [], "duration": 1},
    "detector": "simulated",
}
"""A config needing no file, camera or model, so only the section under test can fail."""


@pytest.fixture
def site(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def test_builtins_load_through_entry_points(registry):
    assert set(KINDS) == set(registry.plugins)
    for kind, name in [
        ("sources", "video"),
        ("zoners", "vertical-three"),
        ("policies", "paper"),
        ("optimizers", "closed-form"),
        ("robots", "log"),
    ]:
        info = registry.get(kind, name)
        assert info is not None and info.distribution == "fencekit", (kind, name)
        assert info.module.startswith("fencekit_plugins.")
        assert info.description


def test_third_party_plugins_load_and_broken_ones_are_isolated(site, monkeypatch):
    install_fake_dist(site, "fk-good", {"good": "fk_good"}, {"fk_good": GOOD})
    install_fake_dist(site, "fk-clash", {"clash": "fk_clash"}, {"fk_clash": CLASH})
    install_fake_dist(
        site,
        "fk-broken",
        {"broken": "fk_broken"},
        {"fk_broken": "import does_not_exist_anywhere\n"},
    )
    install_fake_dist(site, "fk-badmodel", {"badmodel": "fk_badmodel"}, {"fk_badmodel": BAD_MODEL})
    monkeypatch.setenv("FENCEKIT_LOAD_PLUGINS", "fk-good,fk-clash,fk-broken,fk-badmodel")
    registry = load_registry()
    good = registry.get("zoners", "everyone-critical")
    assert good is not None
    assert (good.distribution, good.version) == ("fk-good", "1.2.3")
    assert good.description == "A test zoner from a third-party package."
    text = "\n".join(registry.errors)
    assert "'broken' from fk-broken 1.2.3 failed to import: ModuleNotFoundError" in text
    assert (
        "zoners 'vertical-three' is registered by fencekit 0.1.0 and by fk-clash 1.2.3; "
        "using the one from fencekit"
    ) in text
    assert "'no-model' has a settings model that is not a pydantic model" in text
    assert registry.get("zoners", "vertical-three").distribution == "fencekit"
    assert registry.get("sources", "video") is not None, "the others still load"


def test_load_plugins_env_limits_external_plugins(site, monkeypatch):
    install_fake_dist(site, "fk-good", {"good": "fk_good"}, {"fk_good": GOOD})
    monkeypatch.setenv("FENCEKIT_LOAD_PLUGINS", "")
    assert load_registry().get("zoners", "everyone-critical") is None
    monkeypatch.setenv("FENCEKIT_LOAD_PLUGINS", "good")  # an entry-point name works too
    assert load_registry().get("zoners", "everyone-critical") is not None
    monkeypatch.delenv("FENCEKIT_LOAD_PLUGINS")
    assert load_registry().get("zoners", "everyone-critical") is not None


def test_failed_plugin_is_named_in_config_errors(site, monkeypatch):
    install_fake_dist(
        site, "fk-broken", {"broken": "fk_broken"}, {"fk_broken": "raise RuntimeError('boom')\n"}
    )
    monkeypatch.setenv("FENCEKIT_LOAD_PLUGINS", "fk-broken")
    from fencekit.config import ConfigError

    with pytest.raises(ConfigError) as info:
        parse_config({**SIM_STAGES, "zoner": "broken"}, load_registry())
    assert info.value.errors == [
        "zoner.plugin: unknown zoner 'broken'; it failed to load: RuntimeError: boom; "
        "installed: approach, polygons, separation, vertical-three, whole-frame"
    ]


def test_example_polygon_plugin_package(site, monkeypatch):
    """The shipped example package, discovered through its own entry point."""
    install_fake_dist(site, "fencekit-polygon-zoner", {"polygon": "fencekit_polygon_zoner"}, {})
    monkeypatch.syspath_prepend(str(EXAMPLE))
    monkeypatch.setenv("FENCEKIT_LOAD_PLUGINS", "fencekit-polygon-zoner")
    registry = load_registry()
    config = parse_config(
        {
            **SIM_STAGES,
            "zoner": {
                "plugin": "polygon",
                "zones": [
                    {
                        "name": "cell",
                        "level": "stop",
                        "points": [[0.25, 0], [0.75, 0], [0.75, 1], [0.25, 1]],
                    },
                    {"name": "all", "level": "slow", "points": [[0, 0], [1, 0], [1, 1], [0, 1]]},
                ],
            },
        },
        registry,
    )
    zoner = config.stages["zoner"].build()
    inside = zoner.zones([Detection(600, 100, 700, 500, 0.9)], 1280, 720)
    outside = zoner.zones([Detection(10, 100, 100, 500, 0.9)], 1280, 720)
    assert {(h.zone, h.level) for h in inside} == {("cell", Mode.STOP), ("all", Mode.SLOW)}
    assert {(h.zone, h.level) for h in outside} == {("all", Mode.SLOW)}


def test_cli_plugins_lists_every_kind_as_json():
    proc = subprocess.run(
        [sys.executable, "-m", "fencekit", "plugins", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    listing = json.loads(proc.stdout)
    kinds = {p["kind"] for p in listing["plugins"]}
    assert kinds == set(KINDS)
    row = next(p for p in listing["plugins"] if p["name"] == "vertical-three")
    assert row["distribution"] == "fencekit" and row["version"]


def _errors_of(registry, who: str) -> list[str]:
    """The registry's errors about one plugin (the built-ins' own are other tests' business)."""
    return [e for e in registry.errors if who in e]


def _detector_module(plugin_name: str, hook: str = "register_detectors") -> str:
    return f'''
from fencekit.plugin import PluginSettings, hookimpl

class Hog:
    """A detector from {plugin_name}."""
    def __init__(self, settings): ...
    def detect(self, frame):
        return []

@hookimpl
def {hook}(register):
    register("{plugin_name}", Hog, PluginSettings)
'''


def test_entry_point_names_never_collide_across_distributions(site, monkeypatch):
    """Vendors may reuse an entry-point name, even a built-in's: pluggy sees DIST:NAME."""
    install_fake_dist(
        site, "vendor-a", {"hog": "vendor_a"}, {"vendor_a": _detector_module("hog-a")}
    )
    install_fake_dist(
        site, "vendor-b", {"hog": "vendor_b"}, {"vendor_b": _detector_module("hog-b")}
    )
    install_fake_dist(site, "vendor-c", {"log": "vendor_c"}, {"vendor_c": _detector_module("c")})
    install_fake_dist(site, "vendor-d", {"sim": "vendor_d"}, {"vendor_d": _detector_module("d")})
    monkeypatch.delenv("FENCEKIT_LOAD_PLUGINS")
    registry = load_registry()
    assert not [e for e in registry.errors if "vendor" in e], registry.errors
    for name, dist in [("hog-a", "vendor-a"), ("hog-b", "vendor-b"), ("c", "vendor-c")]:
        assert registry.get("detectors", name).distribution == dist
    assert registry.get("detectors", "d") is not None
    assert registry.get("robots", "log").distribution == "fencekit"


@pytest.mark.parametrize("order", [("vendor-a", "vendor-b"), ("vendor-b", "vendor-a")])
def test_a_plugin_name_clash_is_one_line_and_does_not_depend_on_sys_path(
    tmp_path, monkeypatch, order
):
    for dist in order:  # the later folder lands first on sys.path
        folder = tmp_path / dist
        module = "clash_" + dist.replace("-", "_")
        install_fake_dist(folder, dist, {"hog": module}, {module: _detector_module("hog")})
        monkeypatch.syspath_prepend(str(folder))
    monkeypatch.setenv("FENCEKIT_LOAD_PLUGINS", "vendor-a,vendor-b")
    registry = load_registry()
    assert [e for e in registry.errors if "vendor" in e] == [
        "detectors 'hog' is registered by vendor-a 1.2.3 and by vendor-b 1.2.3; "
        "using the one from vendor-a"
    ]
    assert registry.get("detectors", "hog").distribution == "vendor-a"


def test_a_misspelled_hook_is_reported_and_registers_nothing(site, monkeypatch):
    install_fake_dist(
        site,
        "fk-typo",
        {"typo": "fk_typo"},
        {"fk_typo": _detector_module("t", "register_detector")},
    )
    monkeypatch.setenv("FENCEKIT_LOAD_PLUGINS", "fk-typo")
    registry = load_registry()
    assert _errors_of(registry, "fk-typo") == [
        "plugin 'typo' from fk-typo 1.2.3 has a hook 'register_detector' that matches no "
        "fencekit hook; did you mean 'register_detectors'?"
    ]
    assert registry.get("detectors", "t") is None
    assert "typo" in registry.failed


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("import sys\nsys.exit(3)\n", "failed to import: SystemExit: 3"),
        ("x = 1\n", "defines no @hookimpl function: it registers nothing"),
        (
            "from fencekit import hookimpl\n@hookimpl\ndef register_zoners(registr): ...\n",
            "is invalid: ",
        ),
    ],
)
def test_a_broken_module_is_one_line_and_the_others_still_load(site, monkeypatch, source, expected):
    module = f"fk_bad_{abs(hash(source))}"  # a fresh module per case, not one cached by import
    install_fake_dist(site, "fk-bad", {"bad": module}, {module: source})
    monkeypatch.setenv("FENCEKIT_LOAD_PLUGINS", "fk-bad")
    registry = load_registry()
    errors = _errors_of(registry, "fk-bad")
    assert len(errors) == 1 and "\n" not in errors[0], errors
    assert errors[0].startswith(f"plugin 'bad' from fk-bad 1.2.3 {expected}")
    assert len(errors[0]) < 300
    assert registry.get("robots", "log") is not None


def test_a_hook_may_take_fewer_arguments_than_its_spec(site, monkeypatch):
    source = "from fencekit import hookimpl\n@hookimpl\ndef register_zoners():\n    pass\n"
    install_fake_dist(site, "fk-noargs", {"noargs": "fk_noargs"}, {"fk_noargs": source})
    monkeypatch.setenv("FENCEKIT_LOAD_PLUGINS", "fk-noargs")
    assert _errors_of(load_registry(), "noargs") == []


def test_load_plugins_names_are_normalized_and_unmatched_names_are_said(site, monkeypatch):
    install_fake_dist(
        site, "fencekit-hog", {"hog": "fencekit_hog"}, {"fencekit_hog": _detector_module("hog")}
    )
    monkeypatch.setenv("FENCEKIT_LOAD_PLUGINS", "Fencekit_Hog, fencekit-pig")
    registry = load_registry()
    assert registry.get("detectors", "hog") is not None
    assert _errors_of(registry, "FENCEKIT_LOAD_PLUGINS") == [
        "FENCEKIT_LOAD_PLUGINS names 'fencekit-pig', which matches no installed plugin "
        "distribution or entry point"
    ]


def test_a_filtered_out_plugin_is_not_called_unknown(site, monkeypatch):
    install_fake_dist(
        site, "fencekit-hog", {"hog": "fencekit_hog"}, {"fencekit_hog": _detector_module("hog")}
    )
    monkeypatch.setenv("FENCEKIT_LOAD_PLUGINS", "")
    with pytest.raises(ConfigError) as info:
        parse_config({**SIM_STAGES, "detector": "hog"}, load_registry())
    assert info.value.errors[0].startswith(
        "detector.plugin: unknown detector 'hog'; it is installed (fencekit-hog 1.2.3) but "
        "FENCEKIT_LOAD_PLUGINS = '' does not load it; installed: "
    )


def test_each_builtin_entry_point_is_named_as_the_plugin_it_registers(registry):
    from importlib import metadata

    registered = {(p.module, p.name) for p in registry.all()}
    for ep in metadata.entry_points(group="fencekit"):
        if ep.dist.name != "fencekit" or ep.value.startswith("fencekit_tools."):
            continue
        assert (ep.value, ep.name) in registered, f"entry point {ep.name} = {ep.value}"


def test_listing_and_validating_import_no_heavy_library():
    """`fencekit plugins`, `validate` and `schema` must start fast: no model runtime, no solver."""
    code = (
        "from fencekit.config import parse_config, json_schema\n"
        "from fencekit.registry import load_registry\n"
        "r = load_registry()\n"
        "json_schema(r)\n"
        "try:\n"
        "    parse_config({'source': 'scenario', 'detector': {'tau': 7}}, r)\n"
        "except Exception:\n"
        "    pass\n"
    )
    heavy = {
        "cvxpy",
        "osqp",
        "scipy",
        "onnxruntime",
        "openvino",
        "cv2",
        "matplotlib",
        "rtde_receive",
    }
    assert top_level(modules_loaded_by(code)) & heavy == set()
