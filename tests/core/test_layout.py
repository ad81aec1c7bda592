"""The folders are the architecture: core, built-in plugins, tools, each a layer on the last."""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

from conftest import modules_loaded_by, top_level

ROOT = Path(__file__).resolve().parents[2]
PACKAGE_DIRS = {"fencekit_plugins": ROOT / "plugins", "fencekit_tools": ROOT / "tools"}


def _declared_modules() -> set[str]:
    return {
        ep.value for ep in metadata.entry_points(group="fencekit") if ep.dist.name == "fencekit"
    }


def test_the_core_loads_no_plugin_no_tool_and_no_plotting():
    loaded = modules_loaded_by("import fencekit.pipeline, fencekit.config, fencekit.cli")
    assert not top_level(loaded) & {"fencekit_plugins", "fencekit_tools", "matplotlib"}


def test_plugins_import_the_core_only_never_a_tool():
    for path in (ROOT / "plugins").rglob("*.py"):
        text = path.read_text()
        assert "fencekit_tools" not in text, path


def test_every_plugin_module_is_an_entry_point():
    """A module in plugins/<kind>/ without an entry point would be silently absent."""
    declared = _declared_modules()
    for path in (ROOT / "plugins").glob("*/*.py"):
        if path.name.startswith("_"):
            continue
        module = "fencekit_plugins." + ".".join(
            path.relative_to(ROOT / "plugins").with_suffix("").parts
        )
        assert module in declared, f"{path} has no entry point in pyproject.toml"


def test_every_package_folder_is_shipped():
    import tomllib

    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = set(config["packages"])
    for name, folder in {"fencekit": ROOT / "fencekit", **PACKAGE_DIRS}.items():
        assert config["package-dir"][name] == folder.name
        for init in folder.rglob("__init__.py"):
            dotted = ".".join((name, *init.parent.relative_to(folder).parts))
            assert dotted in packages, f"{init.parent} is not in [tool.setuptools] packages"


def test_the_built_in_plugins_import_fencekit_only_through_its_plugin_api():
    """Authors copy the built-ins: each imports from `fencekit.plugin` and nothing else of
    fencekit's (the core's internals are free to change), but for a plugin that speaks an
    integration's wire, which may use that integration's module (the ROS 2 camera source
    names its DDS topics as `fencekit.integrations.ros2` does)."""
    import re

    offenders = []
    for path in sorted((ROOT / "plugins").rglob("*.py")):
        for line in path.read_text().splitlines():
            m = re.match(r"\s*(?:from|import) (fencekit(?:\.\w+)*)(?!\w)", line)
            allowed = m is not None and (
                m.group(1) == "fencekit.plugin" or m.group(1).startswith("fencekit.integrations.")
            )
            if m and not allowed:
                offenders.append(f"{path.relative_to(ROOT)}: {line.strip()}")
    assert offenders == []
