"""Plugin discovery: entry points in group `fencekit`, loaded through pluggy.

The built-in plugins ship as ordinary entry points of the `fencekit` distribution, so they
load exactly as a third-party package does. Each entry point is registered with pluggy as
`DISTRIBUTION:ENTRY_POINT`, so two vendors' entry points never collide; plugin names clash
only within a kind, and then one short line names both distributions. A broken plugin (an
import error, a SystemExit on import, a misspelled hook, a hook that raises) is reported by
name and distribution and skipped; it does not take the others down.
"""

from __future__ import annotations

import difflib
import os
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

import pluggy
from pydantic import BaseModel, ConfigDict

from fencekit import hookspecs
from fencekit.types import (
    Detector,
    DurationSolver,
    Policy,
    RobotBackend,
    Source,
    Tracker,
    Zoner,
)

ENTRY_POINT_GROUP = "fencekit"
LOAD_PLUGINS_ENV = "FENCEKIT_LOAD_PLUGINS"
BUILTIN_DISTRIBUTION = "fencekit"


@dataclass(frozen=True)
class Kind:
    """One plugin kind: the hook that registers it, its YAML section, its Protocol."""

    name: str
    section: str
    protocol: type
    default: str | None
    """The plugin a config gets when it leaves the section out (None: the section is required)."""
    per_camera: bool = False
    """Each camera of `cameras:` has its own (source, detector, tracker, zoner)."""

    @property
    def hook(self) -> str:
        return f"register_{self.name}"


STAGE_KINDS: tuple[Kind, ...] = (
    Kind("sources", "source", Source, None, per_camera=True),
    Kind("detectors", "detector", Detector, "yolov8-onnx", per_camera=True),
    Kind("trackers", "tracker", Tracker, None, per_camera=True),
    Kind("zoners", "zoner", Zoner, "vertical-three", per_camera=True),
    Kind("policies", "policy", Policy, "paper"),
    Kind("optimizers", "optimizer", DurationSolver, "cvxpy-osqp"),
    Kind("robots", "robot", RobotBackend, "log"),
)
"""The one table of kinds, in data-flow order; `source` has no default (no guessed camera),
`tracker` none because it is optional (without one, detections go straight to the zoner)."""

KINDS: tuple[str, ...] = tuple(k.name for k in STAGE_KINDS)


class PluginSettings(BaseModel):
    """Base for every plugin's settings model: unknown keys are errors, values are frozen."""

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
    """Every plugin that registered, by kind and name, plus what failed or was left out."""

    plugins: dict[str, dict[str, PluginInfo]] = field(
        default_factory=lambda: {kind: {} for kind in KINDS}
    )
    errors: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    """Entry-point name -> why it failed to load."""
    filtered: dict[str, str] = field(default_factory=dict)
    """Entry-point name -> its distribution, for plugins FENCEKIT_LOAD_PLUGINS left out."""
    plugin_manager: pluggy.PluginManager | None = None

    def get(self, kind: str, name: str) -> PluginInfo | None:
        return self.plugins[kind].get(name)

    def names(self, kind: str) -> list[str]:
        return sorted(self.plugins[kind])

    def all(self) -> Iterable[PluginInfo]:
        for kind in KINDS:
            yield from (self.plugins[kind][n] for n in self.names(kind))

    def why_missing(self, name: str) -> str:
        """Why a plugin name is not registered, when the registry knows: '' otherwise."""
        if name in self.failed:
            return f"; it failed to load: {self.failed[name]}"
        if name in self.filtered:
            return (
                f"; it is installed ({self.filtered[name]}) but {LOAD_PLUGINS_ENV} "
                f"= {os.environ.get(LOAD_PLUGINS_ENV, '')!r} does not load it"
            )
        return ""

    def add_commands(self, cli: Any) -> list[str]:
        """Call every `register_commands` hook with the click group; the problems, if any."""
        if self.plugin_manager is None:
            return []
        hook = self.plugin_manager.hook.register_commands
        return [p for impl in hook.get_hookimpls() if (p := _call(impl, {"cli": cli}))]


@dataclass(frozen=True)
class _Origin:
    module: str
    distribution: str
    version: str

    def __str__(self) -> str:
        return f"{self.distribution} {self.version}"


def normalize(name: str) -> str:
    """A distribution or entry-point name as PEP 503 compares them (fencekit_hog = Fencekit-Hog)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def _allowed_external() -> set[str] | None:
    """Normalized names in FENCEKIT_LOAD_PLUGINS, or None when every plugin may load."""
    raw = os.environ.get(LOAD_PLUGINS_ENV)
    if raw is None:
        return None
    return {normalize(part.strip()) for part in raw.split(",") if part.strip()}


def _entry_points(registry: Registry) -> list[tuple[metadata.EntryPoint, _Origin]]:
    """The entry points to load: built-ins first, then third parties in a fixed order."""
    allowed = _allowed_external()
    matched: set[str] = set()
    found = []
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        origin = _Origin(
            ep.value, ep.dist.name if ep.dist else "?", ep.dist.version if ep.dist else "?"
        )
        if origin.distribution != BUILTIN_DISTRIBUTION and allowed is not None:
            names = {normalize(origin.distribution), normalize(ep.name)}
            if not names & allowed:
                registry.filtered.setdefault(ep.name, str(origin))
                continue
            matched |= names & allowed
        found.append((ep, origin))
    for name in sorted((allowed or set()) - matched):
        registry.errors.append(
            f"{LOAD_PLUGINS_ENV} names {name!r}, which matches no installed plugin distribution "
            "or entry point"
        )
    return sorted(
        found,
        key=lambda item: (
            item[1].distribution != BUILTIN_DISTRIBUTION,
            normalize(item[1].distribution),
            item[0].name,
        ),
    )


def _first_line(obj: object) -> str:
    doc = (getattr(obj, "__doc__", None) or "").strip()
    return doc.splitlines()[0] if doc else ""


def _register_into(registry: Registry, kind: str, origin: _Origin) -> Callable[..., None]:
    """The `register` callable one hook implementation receives (see fencekit.types.Register)."""

    def register(
        name: str,
        factory: Callable[[Any], Any],
        settings_model: type[BaseModel],
        description: str | None = None,
    ) -> None:
        who = f"plugin module {origin.module!r} from {origin}"
        if not isinstance(name, str) or not name:
            registry.errors.append(f"{who}: {kind} name must be a non-empty string, got {name!r}")
            return
        if not (isinstance(settings_model, type) and issubclass(settings_model, BaseModel)):
            registry.errors.append(
                f"{who}: {kind} {name!r} has a settings model that is not a pydantic model"
            )
            return
        if not callable(factory):
            registry.errors.append(f"{who}: {kind} {name!r} has a factory that is not callable")
            return
        existing = registry.plugins[kind].get(name)
        if existing is not None:
            registry.errors.append(
                f"{kind} {name!r} is registered by {existing.distribution} {existing.version} "
                f"and by {origin}; using the one from {existing.distribution}"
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
    """Load every allowed entry-point plugin (and `extra_modules`) and collect registrations.

    Each call builds its own PluginManager, so registries never leak into each other.
    """
    pm = pluggy.PluginManager(ENTRY_POINT_GROUP)
    pm.add_hookspecs(hookspecs)
    registry = Registry(plugin_manager=pm)
    origins: dict[str, _Origin] = {}
    for ep, origin in _entry_points(registry):
        who = f"plugin {ep.name!r} from {origin}"
        try:
            module = ep.load()
        except (Exception, SystemExit) as exc:  # a broken plugin must not take the others down
            why = f"{type(exc).__name__}: {exc}"
            registry.failed[ep.name] = why
            registry.errors.append(f"{who} failed to import: {why}")
            continue
        if (problem := _add(pm, module, f"{origin.distribution}:{ep.name}", who)) is not None:
            registry.failed[ep.name] = problem
            registry.errors.append(f"{who} {problem}")
            continue
        origins[f"{origin.distribution}:{ep.name}"] = origin
    for module in extra_modules:
        name = getattr(module, "__name__", repr(module))
        if (problem := _add(pm, module, f"(local):{name}", f"module {name!r}")) is not None:
            registry.errors.append(f"module {name!r} {problem}")
            continue
        origins[f"(local):{name}"] = _Origin(name, "(local)", "-")
    for kind in KINDS:
        for impl in getattr(pm.hook, f"register_{kind}").get_hookimpls():
            register = _register_into(registry, kind, origins[impl.plugin_name])
            if problem := _call(impl, {"register": register}):
                registry.errors.append(problem)
    return registry


def _add(pm: pluggy.PluginManager, module: object, name: str, who: str) -> str | None:
    """Register one plugin module with pluggy; what is wrong with it, if anything."""
    if pm.is_registered(module):
        return None
    try:
        pm.register(module, name=name)
    except pluggy.PluginValidationError as exc:
        return f"is invalid: {str(exc).splitlines()[0][:200]}"
    except ValueError as exc:
        return f"is invalid: {exc}"
    unknown = [c.name for c in pm.get_hookcallers(module) or [] if not c.has_spec()]
    if unknown or not pm.get_hookcallers(module):
        pm.unregister(module)
        if not unknown:
            return "defines no @hookimpl function: it registers nothing"
        return "; ".join(f"has a hook {name!r} that {_no_such_hook(name)}" for name in unknown)
    return None


def _no_such_hook(name: str) -> str:
    specs = [n for n in dir(hookspecs) if n.startswith("register_")]
    close = difflib.get_close_matches(name, specs, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else f"; the hooks are {', '.join(specs)}"
    return f"matches no fencekit hook{hint}"


def _call(impl: Any, available: dict[str, Any]) -> str | None:
    """Call one hook implementation with the arguments it asks for; the failure, if any."""
    try:
        impl.function(**{arg: available[arg] for arg in impl.argnames if arg in available})
    except (Exception, SystemExit) as exc:
        return (
            f"plugin {impl.plugin_name!r} failed in {impl.function.__name__}: "
            f"{type(exc).__name__}: {exc}"
        )
    return None
