"""The replay manifest: recordings x candidate configs, checked before anything runs.

A recording names a `source` section, exactly as a pipeline config does, so every source
plugin (a video, an image folder, a scenario, a bag through a `rosbag` source once one is
installed) can be replayed. A candidate config is a fencekit config file (`path`), sections
given inline, or both (the inline sections override the file's, merged as
`fencekit experiment` merges a method over its base). Every problem is one line naming its
YAML path, as fencekit/config.py words them; nothing runs until there are none.

Each cell (recording, config) is identified by two digests: the recording's (its source
section and the bytes of the files it names) and the config's (every effective setting
but the source). A result written for the same two digests is the cell's result, and a
rerun keeps it.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from fencekit.config import Config, format_errors, parse_config, read_yaml
from fencekit.contracts import show, what
from fencekit.errors import ConfigError, shown_path
from fencekit.registry import Registry
from fencekit.yamlfile import key_text

ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
"""Ids name result files: letters, digits, `_`, `.`, `-`; at most 64; no leading dot."""
REPLAY_ROBOTS: dict[str, dict[str, Any]] = {
    "sim": {"plugin": "sim"},
    "log": {"plugin": "log", "output": os.devnull},
}
"""What every cell drives, by the manifest's `robot`: the simulated arm, or the log robot
writing nowhere. A replay never drives a real arm."""
REPLAY_ROBOT = REPLAY_ROBOTS["sim"]
REPLAY_TELEMETRY: dict[str, Any] = {"summary": False}
"""No events, audit log, video or web view per cell: the result file is the record, and
cells running side by side must not write to the same files or open a port."""
CONFIG_KEYS = ("id", "path")
HASH_CHUNK = 1 << 20


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RecordingSpec(_Model):
    id: str = Field(pattern=ID_PATTERN, description="names the recording's result folder")
    source: dict[str, Any] | str = Field(
        description="a source section, as in a pipeline config; `path` relative to the manifest"
    )
    max_frames: int | None = Field(
        None, ge=1, le=10**9, description="at most this many frames (default: the whole clip)"
    )


class ConfigSpec(BaseModel):
    """`id`, an optional `path` (a fencekit config file, relative to the manifest) and
    config sections that override the file's (or, without `path`, are the whole config)."""

    model_config = ConfigDict(extra="allow", frozen=True)

    id: str = Field(pattern=ID_PATTERN, description="names the config's result files")
    path: str | None = Field(None, description="a fencekit config file; its source is ignored")

    @field_validator("path")
    @classmethod
    def _not_empty(cls, path: str | None) -> str | None:
        return _a_path(path)


def _a_path(path: str | None) -> str | None:
    if path is not None and (not path.strip() or "\0" in path):
        raise ValueError("must name a file (not empty, no NUL character)")
    return path


class ManifestSpec(_Model):
    name: str = Field("replay", max_length=200, description="a label for the report")
    out: str | None = Field(
        None, description="result folder, relative to the manifest; --out overrides"
    )
    max_frames: int | None = Field(
        None, ge=1, le=10**9, description="default cap on each recording's frames"
    )
    time_limit_s: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        description="wall seconds a cell may run before it is stopped (and recorded as such)",
    )
    reference: str | None = Field(
        None, description="the config id the others are compared with; default the first"
    )
    robot: Literal["sim", "log"] = Field(
        "sim",
        description="what every cell drives: the simulated arm, or the log robot (keeps time "
        "like an arm, writes nowhere); log for recordings stamped far from 0 (a bag in ROS "
        "time: the simulated arm traces its motion from t = 0)",
    )
    recordings: list[RecordingSpec] = Field(min_length=1, max_length=100_000)
    configs: list[ConfigSpec] = Field(min_length=1, max_length=1000)

    @field_validator("out")
    @classmethod
    def _a_folder(cls, out: str | None) -> str | None:
        return _a_path(out)


@dataclass(frozen=True)
class Recording:
    id: str
    source: dict[str, Any]
    """The source section with every default filled in (what the cells get)."""
    sha256: str
    max_frames: int | None
    size_bytes: int = 0
    """The bytes of the files it names: the longest recordings are started first, so the
    last cell to finish is a short one."""


@dataclass(frozen=True)
class Candidate:
    id: str
    tree: dict[str, Any]
    """The effective config, every default filled in, without its source."""
    sha256: str
    notes: tuple[str, ...] = ()
    """What the replay changed in it (a robot or telemetry replaced), for the user."""


@dataclass(frozen=True)
class Cell:
    recording: Recording
    config: Candidate
    time_limit_s: float | None = None

    @property
    def name(self) -> str:
        return f"{self.recording.id} x {self.config.id}"

    @property
    def key(self) -> str:
        """A Dask task key: the same cell, the same key."""
        digest = hashlib.sha256(f"{self.recording.sha256}{self.config.sha256}".encode())
        return f"replay-{self.recording.id}-{self.config.id}-{digest.hexdigest()[:16]}"

    def task(self) -> dict[str, Any]:
        """What a worker needs to run the cell: plain data, re-validated there."""
        return {
            "recording": self.recording.id,
            "config": self.config.id,
            "tree": {**self.config.tree, "source": self.recording.source},
            "config_sha256": self.config.sha256,
            "max_frames": self.recording.max_frames,
            "time_limit_s": self.time_limit_s,
        }


@dataclass(frozen=True)
class Manifest:
    spec: ManifestSpec
    path: Path
    recordings: list[Recording]
    configs: list[Candidate]

    @property
    def reference(self) -> str:
        return self.spec.reference or self.configs[0].id

    def cells(self) -> Iterator[Cell]:
        """Every (recording, config), recordings outermost: a recording's configs together."""
        for recording in self.recordings:
            for config in self.configs:
                yield Cell(recording, config, self.spec.time_limit_s)

    def default_out(self) -> Path:
        if self.spec.out is None:
            return self.path.parent / "runs" / f"replay-{_slug(self.spec.name)}"
        return _relative_to(self.path.parent, self.spec.out)


def load_manifest(path: str | Path, registry: Registry) -> Manifest:
    """Read and check a manifest and everything it names; ConfigError lists every problem."""
    path = Path(path)
    return manifest_from_tree(read_yaml(path), path, registry)


def manifest_from_tree(data: Any, path: Path, registry: Registry) -> Manifest:
    """Check a manifest's YAML tree; `path` is where it was read (relative paths start at
    its folder)."""
    if not isinstance(data, dict):
        kind = "empty" if data is None else f"a {type(data).__name__}"
        raise ConfigError(
            [
                f"{shown_path(path)}: a manifest must be a mapping with `recordings` and "
                f"`configs`, got {kind}"
            ]
        )
    try:
        spec = ManifestSpec.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_errors(exc)) from None
    errors: list[str] = []
    _check_ids(spec, errors)
    base = path.parent
    recordings = [
        r
        for i, rec in enumerate(spec.recordings)
        if (r := _recording(i, rec, spec, base, registry, errors))
    ]
    first_source = recordings[0].source if recordings else None
    configs = [
        c
        for i, cfg in enumerate(spec.configs)
        if (c := _candidate(i, cfg, base, first_source, spec.robot, registry, errors))
    ]
    if spec.reference is not None and spec.reference not in {c.id for c in spec.configs}:
        ids = ", ".join(c.id for c in spec.configs)
        errors.append(f"reference: unknown config id {spec.reference!r}; ids: {ids}")
    if errors:
        raise ConfigError(list(dict.fromkeys(errors)))
    return Manifest(spec, path, recordings, configs)


def _check_ids(spec: ManifestSpec, errors: list[str]) -> None:
    lists: dict[str, list[str]] = {
        "recordings": [r.id for r in spec.recordings],
        "configs": [c.id for c in spec.configs],
    }
    for kind, ids in lists.items():
        seen: dict[str, int] = {}
        for i, ident in enumerate(ids):
            folded = ident.lower()  # result files must not clash on a case-blind disk
            if folded in seen:
                errors.append(
                    f"{kind}.{i}.id: {ident!r} is used by {kind}.{seen[folded]} too; "
                    "give each a distinct id (ids differing only in case clash)"
                )
            seen.setdefault(folded, i)


def _recording(
    i: int,
    rec: RecordingSpec,
    spec: ManifestSpec,
    base: Path,
    registry: Registry,
    errors: list[str],
) -> Recording | None:
    where = f"recordings.{i}"
    section = _with_path(rec.source, base)
    probe = {"source": section, "detector": "simulated", "robot": REPLAY_ROBOT}
    try:
        config = parse_config(probe, registry)
    except ConfigError as exc:
        errors.extend(f"{where}.{line}" for line in exc.errors if line.startswith("source"))
        return None
    choice = config.stages["source"]
    problem = _not_a_recording(choice)
    if problem is not None:
        sep = "" if problem.startswith(".") else ": "
        errors.append(f"{where}.source{sep}{problem}")
        return None
    effective = choice.as_dict()
    try:
        digest, size = _read_recording(effective)
    except OSError as exc:
        errors.append(f"{where}.source: cannot read the recording: {exc}")
        return None
    max_frames = rec.max_frames if rec.max_frames is not None else spec.max_frames
    return Recording(rec.id, effective, digest, max_frames, size)


def _not_a_recording(choice: Any) -> str | None:
    """Why the built source is no recording (live, or looping forever), or None. Building a
    source constructs it; only `open` touches a device."""
    try:
        source = choice.build()
    except Exception as exc:
        return f"plugin {choice.plugin.name!r} failed to start: {what(exc)}"
    try:
        if getattr(source, "live", False):
            return f"plugin {choice.plugin.name!r} is a live source; a replay needs a recording"
        if getattr(source, "loop", False):
            return ".loop: a replayed recording must end (set loop: false)"
        return None
    finally:
        close = getattr(source, "close", None)
        if callable(close):
            # a source never opened may refuse to close; it holds nothing
            with contextlib.suppress(Exception):
                close()


def _candidate(
    i: int,
    spec: ConfigSpec,
    base: Path,
    source: dict[str, Any] | None,
    robot: str,
    registry: Registry,
    errors: list[str],
) -> Candidate | None:
    from fencekit_tools.experiment import merge  # the same merge as an experiment's methods

    where = f"configs.{i}"
    overrides = {k: v for k, v in (spec.model_extra or {}).items()}
    file_tree: dict[str, Any] = {}
    label = where
    if spec.path is not None:
        file_path = _relative_to(base, spec.path)
        label = shown_path(file_path)
        try:
            loaded = read_yaml(file_path)
        except ConfigError as exc:
            errors.extend(f"{where}.path: {line}" for line in exc.errors)
            return None
        if not isinstance(loaded, dict):
            errors.append(f"{where}.path: {label}: a config must be a mapping of sections")
            return None
        file_tree = {k: v for k, v in loaded.items() if k != "source"}
    for key in overrides:
        if key in ("source", "cameras"):
            errors.append(
                f"{where}.{key_text(key)}: the source is each recording's (recordings.N.source)"
                if key == "source"
                else f"{where}.cameras: a replay runs one recording per cell; "
                "several cameras are not supported"
            )
    if any(k in ("source", "cameras") for k in overrides):
        return None
    if "cameras" in file_tree:
        errors.append(f"{where}.path: {label}: cameras: a replay runs one recording per cell")
        return None
    if source is None:
        return None  # no recording passed its checks: the config cannot be tried yet
    tree = merge(file_tree, overrides)
    notes = _replaced(tree, robot)
    replay = {"robot": REPLAY_ROBOTS[robot], "telemetry": REPLAY_TELEMETRY, "source": source}
    tree = {**tree, **replay}
    try:
        config = parse_config(tree, registry)
    except ConfigError as exc:
        for line in exc.errors:
            section = re.split(r"[.:]", line, maxsplit=1)[0]
            errors.append(f"{where}.{line}" if section in overrides else f"{label}: {line}")
        return None
    effective = {k: v for k, v in config.as_dict().items() if k != "source"}
    return Candidate(spec.id, effective, config_sha256(config), tuple(notes))


def _replaced(tree: dict[str, Any], replay_robot: str) -> list[str]:
    notes = []
    robot = tree.get("robot")
    name = robot.get("plugin", "sim") if isinstance(robot, dict) else robot
    if name not in (replay_robot, None):
        notes.append(
            f"robot {show(name)} replaced by the {replay_robot} robot (a replay drives no arm)"
        )
    telemetry = tree.get("telemetry") or {}
    outputs = ("events", "audit", "video", "web", "metrics")
    if isinstance(telemetry, dict) and any(telemetry.get(k) is not None for k in outputs):
        notes.append(
            "telemetry off (events, audit log, video, web view, metrics port): the result "
            "file is the record"
        )
    safety = tree.get("safety") or {}
    if isinstance(safety, dict) and any(safety.get(k) for k in ("watchdog_s", "max_frame_age_s")):
        notes.append(
            "safety bounds run on the wall clock: a loaded machine can trip them, so such "
            "cells are identical across runs only while no bound trips"
        )
    return notes


def config_sha256(config: Config) -> str:
    """Every effective setting but the source: the same config on every recording."""
    tree = {k: v for k, v in config.as_dict().items() if k != "source"}
    return _canonical_sha256(tree)


def recording_sha256(source: dict[str, Any]) -> str:
    """The source section and the bytes of every file it names (a file, a folder's files, a
    glob's matches): a recording changed on disk is a new recording."""
    return _read_recording(source)[0]


def _read_recording(source: dict[str, Any]) -> tuple[str, int]:
    """The recording's sha256 and how many bytes of files it names."""
    h = hashlib.sha256(_canonical(source).encode())
    total = 0
    for key in sorted(source):
        value = source[key]
        if isinstance(value, str):
            for name, file in _named_files(value):
                h.update(f"\0{key}\0{name}\0{file.stat().st_size}\0".encode())
                with file.open("rb") as f:
                    while chunk := f.read(HASH_CHUNK):
                        h.update(chunk)
                        total += len(chunk)
    return h.hexdigest(), total


def _named_files(value: str) -> list[tuple[str, Path]]:
    """The files a setting names: itself, a folder's files (recursively), a glob's matches."""
    if len(value) > 4096 or "\0" in value:
        return []
    path = Path(value)
    try:
        if path.is_file():
            return [(path.name, path)]
        if path.is_dir():
            return [(str(p.relative_to(path)), p) for p in sorted(path.rglob("*")) if p.is_file()]
    except OSError:
        return []
    if glob.has_magic(value):
        return [(p, Path(p)) for p in sorted(glob.glob(value)) if os.path.isfile(p)]
    return []


def _canonical(tree: Any) -> str:
    return json.dumps(tree, sort_keys=True, separators=(",", ":"), default=str)


def _canonical_sha256(tree: Any) -> str:
    return hashlib.sha256(_canonical(tree).encode()).hexdigest()


def _with_path(section: dict[str, Any] | str, base: Path) -> dict[str, Any] | str:
    """A recording's `path`, relative to the manifest's folder, made absolute."""
    if isinstance(section, dict) and isinstance(section.get("path"), str):
        return {**section, "path": str(_relative_to(base, section["path"]))}
    return section


def _relative_to(base: Path, value: str) -> Path:
    path = Path(value)
    return path if path.is_absolute() else (base / path).absolute()


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-.") or "replay"
