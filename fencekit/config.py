"""The typed YAML configuration: one pydantic model per section.

A plugin section is `{plugin: NAME, ...options}`; its options are validated by that
plugin's own settings model, so every error names its YAML path, e.g.
`detector.tau: must be <= 1, got 1.7`.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, cast

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    create_model,
)

from fencekit.config_sections import (
    CAMERA_FAULT_STAGES,
    PLAIN_SECTIONS,
    FaultsConfig,
    MetricsConfig,
    MotionConfig,
    RuntimeConfig,
    SafetyConfig,
    TelemetryConfig,
    WebConfig,
)
from fencekit.contracts import show, what
from fencekit.errors import ConfigError
from fencekit.registry import STAGE_KINDS, PluginInfo, Registry
from fencekit.yamlfile import key_text, read_yaml_file

__all__ = [
    "CAMERA_SECTIONS",
    "PLAIN_SECTIONS",
    "PLUGIN_SECTIONS",
    "SECTIONS",
    "SECTION_DEFAULTS",
    "Config",
    "ConfigError",
    "FaultsConfig",
    "MetricsConfig",
    "MotionConfig",
    "RuntimeConfig",
    "SafetyConfig",
    "StageChoice",
    "TelemetryConfig",
    "WebConfig",
    "format_errors",
    "json_schema",
    "load_config",
    "parse_config",
    "read_yaml",
]

PLUGIN_SECTIONS: dict[str, str] = {k.section: k.name for k in STAGE_KINDS}
"""YAML section -> plugin kind."""

SECTION_DEFAULTS: dict[str, str] = {k.section: k.default for k in STAGE_KINDS if k.default}
"""The plugin each section gets when the file leaves it out: the paper's method."""


CAMERA_SECTIONS = tuple(k.section for k in STAGE_KINDS if k.per_camera)
"""The sections each camera of `cameras:` may set; the others are the cell's, shared."""
SECTIONS = (*PLUGIN_SECTIONS, "cameras", *PLAIN_SECTIONS)
MAX_CAMERAS = 8
_CAMERA_NAME = re.compile(r"[A-Za-z0-9_-]{1,32}")


@dataclass(frozen=True)
class StageChoice:
    plugin: PluginInfo
    settings: BaseModel

    def build(self) -> Any:
        return self.plugin.build(self.settings)

    def as_dict(self) -> dict[str, Any]:
        return {"plugin": self.plugin.name, **self.settings.model_dump(mode="json")}


@dataclass(frozen=True)
class Config:
    """A validated configuration with every plugin resolved and every default filled in."""

    stages: dict[str, StageChoice]
    """The plugin of every section; with `cameras:`, only the shared ones (policy, optimizer,
    robot): each camera's source, detector, tracker and zoner are in `cameras`."""
    motion: MotionConfig
    telemetry: TelemetryConfig
    safety: SafetyConfig
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    path: str | None = None
    cameras: dict[str, dict[str, StageChoice]] = field(default_factory=dict)
    """With several cameras: name -> its sections (its own, or the top-level ones)."""

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {n: c.as_dict() for n, c in self.stages.items()}
        if self.cameras:
            out["cameras"] = {
                name: {n: c.as_dict() for n, c in sections.items()}
                for name, sections in self.cameras.items()
            }
        out["motion"] = self.motion.model_dump(mode="json")
        out["telemetry"] = self.telemetry.model_dump(mode="json")
        out["safety"] = self.safety.model_dump(mode="json")
        out["faults"] = self.faults.model_dump(mode="json")
        out["runtime"] = self.runtime.model_dump(mode="json")
        return out

    @property
    def sha256(self) -> str:
        canonical = json.dumps(self.as_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()

    def perception(self) -> dict[str, dict[str, StageChoice]]:
        """Each camera's source, detector, tracker and zoner: `cameras`, or the one camera
        of a `source:` config (named "main")."""
        one = {k: c for k, c in self.stages.items() if k in CAMERA_SECTIONS}
        return self.cameras or {"main": one}

    def with_telemetry(self, events: str | None = None, every: str | None = None) -> Config:
        """A copy with command-line overrides of the telemetry section."""
        updates = {k: v for k, v in (("events", events), ("events_every", every)) if v}
        return replace(self, telemetry=self.telemetry.model_copy(update=updates))

    def plugin_versions(self) -> dict[str, str]:
        every = [
            *self.stages.items(),
            *(
                (f"cameras.{camera}.{n}", c)
                for camera, sections in self.cameras.items()
                for n, c in sections.items()
            ),
        ]
        return {
            name: f"{c.plugin.name} ({c.plugin.distribution} {c.plugin.version})"
            for name, c in every
        }


_SHOWN_CHARS = 60
_LINE_CHARS = 400
_MESSAGES = {
    "greater_than": "must be > {gt}",
    "greater_than_equal": "must be >= {ge}",
    "less_than": "must be < {lt}",
    "less_than_equal": "must be <= {le}",
    "extra_forbidden": "unknown key",
    "missing": "required",
    "finite_number": "must be a finite number",
}


def format_errors(exc: ValidationError, prefix: tuple[str | int, ...] = ()) -> list[str]:
    """pydantic errors as `yaml.path: message` lines."""
    lines = []
    for err in exc.errors():
        loc = prefix + tuple(err["loc"])
        path = ".".join(_key(p) for p in loc) or "(top level)"
        template = _MESSAGES.get(err["type"])
        ctx = {k: _show(v) for k, v in err.get("ctx", {}).items()}
        message = template.format(**ctx) if template else _plain(err["msg"])
        if err["type"] not in ("missing", "extra_forbidden", "value_error") and not isinstance(
            err.get("input"), dict
        ):
            message += f", got {_show(err.get('input'))}"
        lines.append(_one_line(f"{path}: {message}"))
    return lines


def _one_line(text: str) -> str:
    """An error as one line of bounded length, whatever a plugin's validator wrote."""
    text = " ".join(text.split())
    return text if len(text) <= _LINE_CHARS else text[: _LINE_CHARS - 3] + "..."


def _key(part: object) -> str:
    """A YAML key as it can be printed on one line of a path."""
    return key_text(part)


def _plain(msg: str) -> str:
    for lead in ("Value error, ", "Assertion failed, "):
        msg = msg.removeprefix(lead)
    return msg[:1].lower() + msg[1:]


def _show(value: Any) -> str:
    """A value inside an error line: bounded whatever it is (an alias bomb is never rendered)."""
    if isinstance(value, float) and math.isfinite(value) and value == int(value):
        return show(int(value), _SHOWN_CHARS)
    return "a mapping" if isinstance(value, dict) else show(value, _SHOWN_CHARS)


def read_yaml(path: str | Path) -> Any:
    """The YAML tree of a config file, read under fencekit.yamlfile's caps."""
    return read_yaml_file(path)


def load_config(path: str | Path, registry: Registry) -> Config:
    return replace(parse_config(read_yaml(path), registry), path=str(path))


def parse_config(data: Any, registry: Registry) -> Config:
    """Validate a YAML tree; raise ConfigError listing every problem found."""
    if not isinstance(data, dict):
        kind = "empty" if data is None else f"a {type(data).__name__}"
        raise ConfigError([f"(top level): the config must be a mapping of sections, got {kind}"])
    errors = [
        f"{_key(k)}: unknown section; expected one of {', '.join(SECTIONS)}"
        for k in data
        if k not in SECTIONS
    ]
    data = {k: v for k, v in data.items() if isinstance(k, str)}
    several = data.get("cameras") is not None
    if "source" not in data and not several:
        errors.append("source: required (fencekit never guesses a camera)")
    if "source" in data and several:
        errors.append("cameras: give `source` (one camera) or `cameras` (several), not both")
    stages: dict[str, StageChoice] = {}
    for section, kind in PLUGIN_SECTIONS.items():
        value = data.get(section, SECTION_DEFAULTS.get(section))
        if value is None or (several and section in CAMERA_SECTIONS and section not in data):
            continue  # with cameras, a default is resolved only if a camera needs it
        choice = _resolve((section,), kind, value, registry, errors)
        if choice is not None:
            stages[section] = choice
    cameras = _cameras(data["cameras"], stages, registry, errors) if several else {}
    if several:
        stages = {k: v for k, v in stages.items() if k not in CAMERA_SECTIONS}
    plain: dict[str, Any] = {}
    for section, model in PLAIN_SECTIONS.items():
        try:
            plain[section] = model.model_validate(data.get(section) or {})
        except ValidationError as exc:
            errors.extend(format_errors(exc, (section,)))
    if "faults" in plain:
        errors.extend(_fault_cameras(plain["faults"], cameras))
    if errors:
        raise ConfigError(list(dict.fromkeys(errors)))
    return Config(
        stages,
        plain["motion"],
        plain["telemetry"],
        plain["safety"],
        plain["faults"],
        plain["runtime"],
        cameras=cameras,
    )


def _cameras(
    value: Any, shared: dict[str, StageChoice], registry: Registry, errors: list[str]
) -> dict[str, dict[str, StageChoice]]:
    """`cameras: {name: {source, detector?, tracker?, zoner?}}`; a section a camera leaves out
    is the top-level one (or its default)."""
    if not isinstance(value, dict) or not value:
        errors.append("cameras: a mapping of camera name -> {source, detector, tracker, zoner}")
        return {}
    if len(value) > MAX_CAMERAS:
        errors.append(f"cameras: {len(value)} cameras (at most {MAX_CAMERAS})")
        return {}
    cameras: dict[str, dict[str, StageChoice]] = {}
    for name, sections in value.items():
        where = f"cameras.{_key(name)}"
        if not isinstance(name, str) or not _CAMERA_NAME.fullmatch(name):
            errors.append(f"{where}: a camera name is 1-32 letters, digits, '-' or '_'")
            continue
        if not isinstance(sections, dict) or "source" not in sections:
            errors.append(f"{where}.source: required (fencekit never guesses a camera)")
            continue
        errors.extend(
            f"{where}.{_key(k)}: unknown key; a camera has {', '.join(CAMERA_SECTIONS)}"
            for k in sections
            if k not in CAMERA_SECTIONS
        )
        chosen: dict[str, StageChoice] = {}
        for section in CAMERA_SECTIONS:
            if section in sections:
                own = _resolve(
                    ("cameras", name, section),
                    PLUGIN_SECTIONS[section],
                    sections[section],
                    registry,
                    errors,
                )
                if own is not None:
                    chosen[section] = own
            elif (common := _shared(section, shared, registry, errors)) is not None:
                chosen[section] = common
        cameras[name] = chosen
    return cameras


def _shared(
    section: str, shared: dict[str, StageChoice], registry: Registry, errors: list[str]
) -> StageChoice | None:
    """The top-level section a camera falls back to, its default resolved on first need."""
    default = SECTION_DEFAULTS.get(section)
    if section not in shared and default is not None:
        choice = _resolve((section,), PLUGIN_SECTIONS[section], default, registry, errors)
        if choice is not None:
            shared[section] = choice
    return shared.get(section)


def _fault_cameras(faults: FaultsConfig, cameras: dict[str, Any]) -> list[str]:
    """A fault that names a camera must name one of them, and be of a stage it has."""
    errors = []
    for i, spec in enumerate(faults.inject):
        where = f"faults.inject.{i}.camera"
        if spec.camera is None:
            continue
        if spec.stage not in CAMERA_FAULT_STAGES:
            errors.append(
                f"{where}: a {spec.stage} fault is the cell's, not one camera's; only "
                f"{' and '.join(CAMERA_FAULT_STAGES)} faults name a camera"
            )
        elif spec.camera not in cameras:
            errors.append(
                f"{where}: unknown camera {show(spec.camera, 40)}; "
                f"cameras: {', '.join(cameras) or 'none (no cameras: section)'}"
            )
    return errors


def _resolve(
    path: tuple[str, ...], kind: str, value: Any, registry: Registry, errors: list[str]
) -> StageChoice | None:
    section, noun = ".".join(path), path[-1]
    if isinstance(value, str):
        value = {"plugin": value}
    if not isinstance(value, dict) or not isinstance(value.get("plugin"), str):
        errors.append(f"{section}.plugin: required, the name of a {noun} plugin")
        return None
    odd = [k for k in value if not isinstance(k, str)]
    errors.extend(f"{section}.{_key(k)}: option names are strings" for k in odd)
    options = {k: v for k, v in value.items() if k != "plugin" and k not in odd}
    name = value["plugin"]
    info = registry.get(kind, name)
    if info is None:
        choices = ", ".join(registry.names(kind)) or "none installed"
        why = registry.why_missing(name)
        errors.append(
            _one_line(f"{section}.plugin: unknown {noun} {show(name)}{why}; installed: {choices}")
        )
        return None
    try:
        settings = info.settings_model.model_validate(options)
    except ValidationError as exc:
        errors.extend(format_errors(exc, path))
        return None
    except Exception as exc:  # a plugin's own validator failed: its fault, said in one line
        errors.append(
            _one_line(
                f"{section}: the settings of {noun} {show(name)} could not be checked: {what(exc)}"
            )
        )
        return None
    return StageChoice(info, settings)


def json_schema(registry: Registry) -> dict[str, Any]:
    """A JSON Schema of the whole file, each plugin section a union over installed plugins."""
    fields: dict[str, Any] = {}
    for section, kind in PLUGIN_SECTIONS.items():
        variants = [
            create_model(
                f"{section}:{info.name}",
                __base__=info.settings_model,
                plugin=(cast(Any, Literal)[info.name], ...),
            )
            for info in (registry.plugins[kind][n] for n in registry.names(kind))
        ]
        if not variants:
            continue
        fields[section] = (variants[0] if len(variants) == 1 else _union(variants)) | None, None
    per_camera = {k: v for k, v in fields.items() if k in CAMERA_SECTIONS}
    if "source" in per_camera:
        per_camera["source"] = (per_camera["source"][0], ...)
    camera = create_model("Camera", __config__=ConfigDict(extra="forbid"), **per_camera)
    fields["cameras"] = (dict[str, camera] | None, None)
    for section, section_model in PLAIN_SECTIONS.items():
        fields[section] = (section_model, section_model())
    model = create_model("FencekitConfig", __config__=ConfigDict(extra="forbid"), **fields)
    schema = model.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "fencekit configuration"
    schema["oneOf"] = [{"required": ["source"]}, {"required": ["cameras"]}]
    return schema


def _union(variants: list[type[BaseModel]]) -> Any:
    from functools import reduce
    from operator import or_
    from typing import Annotated

    return Annotated[reduce(or_, variants), Field(discriminator="plugin")]
