"""The folders are the architecture: core, built-in plugins, tools, each a layer on the last."""

from __future__ import annotations

import ast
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


def _module_imports(path: Path, modules: set[str]) -> set[str]:
    """The fencekit modules `path` imports when it is imported: its module-level imports
    (inside `if`/`try` blocks too), not those under TYPE_CHECKING or inside functions (the
    lazy imports of optional extras, made when a feature is used)."""
    found: set[str] = set()

    def visit(nodes: list[ast.stmt]) -> None:
        for node in nodes:
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                continue
            if isinstance(node, ast.ImportFrom) and node.module:
                found.add(node.module)
                found.update(f"{node.module}.{alias.name}" for alias in node.names)
            elif isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
            elif isinstance(node, ast.If | ast.Try | ast.With):
                for block in ("body", "orelse", "finalbody"):
                    visit(getattr(node, block, []))
                for handler in getattr(node, "handlers", []):
                    visit(handler.body)

    visit(ast.parse(path.read_text()).body)
    return found & modules


def _module_graph() -> dict[str, set[str]]:
    paths = {}
    for path in (ROOT / "fencekit").rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        paths[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return {name: _module_imports(path, set(paths)) - {name} for name, path in paths.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, str] = {}

    def visit(name: str, path: list[str]) -> list[str] | None:
        state[name] = "open"
        for dep in sorted(graph[name]):
            if state.get(dep) == "open":
                return [*path[path.index(dep) :], dep] if dep in path else [name, dep]
            if dep not in state and (found := visit(dep, [*path, dep])):
                return found
        state[name] = "done"
        return None

    for name in sorted(graph):
        if name not in state and (found := visit(name, [name])):
            return found
    return None


def test_the_core_import_graph_has_no_circle():
    """A module never needs, to be imported, a module that needs it: the pipeline, the gate,
    the results and the views can each be read (and imported) without the others' help."""
    graph = _module_graph()
    assert {"fencekit.pipeline", "fencekit.step", "fencekit.gate"} <= set(graph)
    assert _cycle(graph) is None, " -> ".join(_cycle(graph) or [])


def test_the_circle_check_finds_a_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_core_module_is_longer_than_a_reader_can_hold():
    """~400 lines: past that a module is doing two things (pipeline.py was 1,100)."""
    long = {
        str(path.relative_to(ROOT)): n
        for path in (ROOT / "fencekit").rglob("*.py")
        if (n := len(path.read_text().splitlines())) > 460
    }
    assert not long, long
