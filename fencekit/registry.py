"""Plugin discovery: entry points in group `fencekit`, loaded through pluggy.

The built-in plugins ship as ordinary entry points of the `fencekit` distribution,
so they load exactly as a third-party package does. A broken plugin is reported
with its name and distribution and skipped; it does not take the others down.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

import pluggy
from pydantic import BaseModel, ConfigDict

from fencekit import hookspecs

KINDS: tuple[str, ...] = ("sources", "detectors", "zoners", "policies", "optimizers", "robots")
"""Plugin kinds, named as their `register_*` hooks."""

ENTRY_POINT_GROUP = "fencekit"
LOAD_PLUGINS_ENV = "FENCEKIT_LOAD_PLUGINS"


class PluginSettings(BaseModel):
    """Base for every plugin's settings model: unknown keys are errors, not silent."""

    model_config = ConfigDict(extra="forbid", frozen=True)


@dataclass(frozen=True)
class PluginInfo:
    kind: str
    name: str
    factory: Callable[[Any], Any]
    settings_model: type[BaseModel]
    description: str
    module: str
    distribution: str
    version: str

    def build(self, settings: BaseModel) -> Any:
        return self.factory(settings)


@dataclass
class Registry:
    """Every plugin that registered, by kind and name, plus what failed to load."""

    plugins: dict[str, dict[str, PluginInfo]] = field(
        default_factory=lambda: {kind: {} for kind in KINDS}
    )
    errors: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    """Entry-point name -> why it failed to import."""
    plugin_manager: pluggy.PluginManager | None = None

    def get(self, kind: str, name: str) -> PluginInfo | None:
        return self.plugins[kind].get(name)

    def names(self, kind: str) -> list[str]:
        return sorted(self.plugins[kind])

    def add_commands(self, cli: Any) -> list[str]:
        """Call every `register_commands` hook with the click group; the problems, if any."""
        problems: list[str] = []
        if self.plugin_manager is None:
            return problems
        for impl in self.plugin_manager.hook.register_commands.get_hookimpls():
            try:
                impl.function(cli=cli)
            except Exception as exc:
                problems.append(
                    f"plugin {impl.plugin_name!r} failed in register_commands: "
                    f"{type(exc).__name__}: {exc}"
                )
        return problems

    def all(self) -> Iterable[PluginInfo]:
        for kind in KINDS:
            yield from (self.plugins[kind][n] for n in self.names(kind))


@dataclass(frozen=True)
class _Origin:
    module: str
    distribution: str
    version: str


def _first_line(obj: object) -> str:
    doc = (getattr(obj, "__doc__", None) or "").strip()
    return doc.splitlines()[0] if doc else ""


def _allowed_external() -> set[str] | None:
    """Names in FENCEKIT_LOAD_PLUGINS, or None when every plugin may load."""
    raw = os.environ.get(LOAD_PLUGINS_ENV)
    if raw is None:
        return None
    return {part.strip() for part in raw.split(",") if part.strip()}


def _entry_points() -> list[tuple[metadata.EntryPoint, str, str]]:
    allowed = _allowed_external()
    found = []
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = ep.dist.name if ep.dist else "?"
        version = ep.dist.version if ep.dist else "?"
        builtin = dist == "fencekit"
        if not builtin and allowed is not None and not ({dist, ep.name} & allowed):
            continue
        found.append((ep, dist, version))
    return sorted(found, key=lambda item: item[1] != "fencekit")


def _register_into(registry: Registry, kind: str, origin: _Origin) -> Callable[..., None]:
    def register(
        name: str,
        factory: Callable[[Any], Any],
        settings_model: type[BaseModel],
        description: str | None = None,
    ) -> None:
        who = f"plugin module {origin.module!r} from {origin.distribution} {origin.version}"
        if not (isinstance(settings_model, type) and issubclass(settings_model, BaseModel)):
            registry.errors.append(
                f"{who}: {kind} {name!r} has a settings model that is not a pydantic model"
            )
            return
        existing = registry.plugins[kind].get(name)
        if existing is not None:
            registry.errors.append(
                f"{kind} {name!r} is registered twice: by {existing.module!r} from "
                f"{existing.distribution} {existing.version} and by {who}; keeping the first"
            )
            return
        registry.plugins[kind][name] = PluginInfo(
            kind=kind,
            name=name,
            factory=factory,
            settings_model=settings_model,
            description=description or _first_line(factory),
            module=origin.module,
            distribution=origin.distribution,
            version=origin.version,
        )

    return register


def load_registry(extra_modules: Iterable[object] = ()) -> Registry:
    """Load every allowed entry-point plugin (and `extra_modules`) and collect registrations."""
    pm = pluggy.PluginManager(ENTRY_POINT_GROUP)
    pm.add_hookspecs(hookspecs)
    registry = Registry(plugin_manager=pm)
    origins: dict[str, _Origin] = {}
    for ep, dist, version in _entry_points():
        try:
            module = ep.load()
        except Exception as exc:  # a broken plugin must not take the others down
            why = f"{type(exc).__name__}: {exc}"
            registry.failed[ep.name] = why
            registry.errors.append(
                f"plugin {ep.name!r} from {dist} {version} failed to import: {why}"
            )
            continue
        _add(pm, module, ep.name, _Origin(ep.value, dist, version), origins, registry)
    for module in extra_modules:
        name = getattr(module, "__name__", repr(module))
        _add(pm, module, name, _Origin(name, "(local)", "-"), origins, registry)
    for kind in KINDS:
        hook = getattr(pm.hook, f"register_{kind}")
        impls = sorted(
            hook.get_hookimpls(), key=lambda i: origins[i.plugin_name].distribution != "fencekit"
        )
        for impl in impls:
            origin = origins[impl.plugin_name]
            try:
                impl.function(register=_register_into(registry, kind, origin))
            except Exception as exc:
                registry.errors.append(
                    f"plugin module {origin.module!r} from {origin.distribution} "
                    f"{origin.version} failed in register_{kind}: {type(exc).__name__}: {exc}"
                )
    return registry


def _add(
    pm: pluggy.PluginManager,
    module: object,
    name: str,
    origin: _Origin,
    origins: dict[str, _Origin],
    registry: Registry,
) -> None:
    if pm.is_registered(module):
        return
    try:
        pm.register(module, name=name)
    except Exception as exc:
        registry.errors.append(
            f"plugin {name!r} from {origin.distribution} {origin.version} is invalid: {exc}"
        )
        return
    origins[name] = origin
