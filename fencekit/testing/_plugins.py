"""Build plugins the way a config does (registry + settings model), and name them in messages."""

from __future__ import annotations

import contextlib
import os
import weakref
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from fencekit.registry import LOAD_PLUGINS_ENV, STAGE_KINDS, Registry, load_registry

KIND_OF = {k.section: k.name for k in STAGE_KINDS}
SINGULAR = {plural: singular for singular, plural in KIND_OF.items()}

_labels: weakref.WeakKeyDictionary[object, str] = weakref.WeakKeyDictionary()
_labels_by_id: dict[int, str] = {}


def _remember(obj: object, label: str) -> None:
    try:
        _labels[obj] = label
    except TypeError:  # no __weakref__ (slots): a small leak is fine in a test run
        _labels_by_id[id(obj)] = label


def describe(obj: object, kind: str, name: str | None = None) -> str:
    """'zoner 'polygon' from fencekit-polygon-zoner 0.1.0', or the class when not built here."""
    if name:
        return f"{kind} {name!r}"
    label = getattr(obj, "fencekit_label", None)
    if isinstance(label, str):
        return label
    try:
        label = _labels.get(obj)
    except TypeError:
        label = None
    label = label or _labels_by_id.get(id(obj))
    if label:
        return label
    cls = type(obj)
    return f"{kind} {cls.__qualname__} (from {cls.__module__})"


@contextlib.contextmanager
def _every_installed_plugin() -> Iterator[None]:
    saved = os.environ.pop(LOAD_PLUGINS_ENV, None)
    try:
        yield
    finally:
        if saved is not None:
            os.environ[LOAD_PLUGINS_ENV] = saved


def installed_registry() -> Registry:
    """A fresh registry of every installed plugin, whatever FENCEKIT_LOAD_PLUGINS says."""
    with _every_installed_plugin():
        return load_registry()


def plugin_factory(
    kind: str,
    name: str,
    settings: Mapping[str, Any] | None = None,
    *,
    registry: Registry | None = None,
) -> Callable[[], Any]:
    """A zero-argument callable building a fresh `name` plugin of `kind` from `settings`.

    The settings are validated once by the plugin's own model, exactly as a config is; each
    call builds a new instance (policies and robots keep state, so checks need fresh ones).
    `kind` is singular or plural ("zoner" or "zoners"). FENCEKIT_LOAD_PLUGINS does not apply:
    a test names the plugin it wants.
    """
    plural = KIND_OF.get(kind, kind)
    if plural not in SINGULAR:
        raise ValueError(f"unknown plugin kind {kind!r}; one of {sorted(KIND_OF)}")
    reg = registry if registry is not None else installed_registry()
    info = reg.get(plural, name)
    if info is None:
        why_missing = getattr(reg, "why_missing", None)
        why = why_missing(name) if callable(why_missing) else ""
        problems = "".join(f"\n  {e}" for e in reg.errors if repr(name) in e)
        raise LookupError(
            f"no {SINGULAR[plural]} plugin named {name!r} is installed{why}; "
            f"installed: {', '.join(reg.names(plural)) or 'none'}{problems}"
        )
    validated = info.settings_model.model_validate(dict(settings or {}))
    label = f"{SINGULAR[plural]} {name!r} from {info.distribution} {info.version}"

    def build() -> Any:
        obj = info.build(validated)
        _remember(obj, label)
        return obj

    build.fencekit_label = label  # type: ignore[attr-defined]
    build.__doc__ = f"Build a fresh {label}."
    return build


def build_plugin(
    kind: str,
    name: str,
    settings: Mapping[str, Any] | None = None,
    *,
    registry: Registry | None = None,
) -> Any:
    """One `name` plugin of `kind`, built through the registry from validated `settings`."""
    return plugin_factory(kind, name, settings, registry=registry)()
