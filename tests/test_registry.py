"""Plugin discovery through real entry points (dist-info folders on sys.path)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from fencekit.config import parse_config
from fencekit.registry import KINDS, load_registry
from fencekit.types import Detection, Mode

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "fencekit-polygon-zoner"


def install_fake_dist(
    site: Path, dist: str, entry_points: dict[str, str], modules: dict[str, str]
) -> None:
    """Lay out what pip would: a module and a dist-info with entry_points.txt."""
    info = site / f"{dist.replace('-', '_')}-1.2.3.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 1.2.3\n")
    lines = "\n".join(f"{k} = {v}" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[fencekit]\n{lines}\n")
    for name, source in modules.items():
        (site / f"{name}.py").write_text(textwrap.dedent(source))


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
    assert "zoners 'vertical-three' is registered twice: by 'fencekit_plugins.zoners" in text
    assert "from fk-clash 1.2.3; keeping the first" in text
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
        parse_config(
            {
                "source": {"plugin": "images", "path": "x"},
                "zoner": "broken",
                "detector": {"plugin": "yolov8-onnx", "model": __file__},
            },
            load_registry(),
        )
    assert (
        "zoner.plugin: unknown zoner 'broken'; it failed to load: RuntimeError: boom"
        in (info.value.errors[0])
    )


def test_example_polygon_plugin_package(site, monkeypatch):
    """The shipped example package, discovered through its own entry point."""
    install_fake_dist(site, "fencekit-polygon-zoner", {"polygon": "fencekit_polygon_zoner"}, {})
    monkeypatch.syspath_prepend(str(EXAMPLE))
    monkeypatch.setenv("FENCEKIT_LOAD_PLUGINS", "fencekit-polygon-zoner")
    registry = load_registry()
    config = parse_config(
        {
            "source": {"plugin": "images", "path": "x"},
            "detector": {"plugin": "yolov8-onnx", "model": __file__},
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
