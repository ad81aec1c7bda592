"""Hostile paths: the config, audit log and events paths a user gives are shown escaped and
bounded, and every path that cannot be used is exit 2 with one line, never a traceback.

Paths are generated (newlines, control characters, non-UTF-8 bytes, very long names) and made
real where they can be: directories, FIFOs, paths under a file, loops of symlinks, /proc files
whose reads fail with EIO or EINVAL. `fencekit` runs in-process through click's CliRunner.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner, Result
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fencekit import telemetry
from fencekit.cli import cli
from fencekit.errors import MAX_PATH_CHARS, shown_path

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "examples" / "scenarios" / "paper.yaml"
LINE_LIMIT = MAX_PATH_CHARS + 200
"""An error line holds one shown path and a short reason."""
PROC_FILES = ["/proc/self/mem", "/proc/self/clear_refs"]
"""A read of the first fails with EIO, of the second with EINVAL (Linux)."""

names = st.one_of(
    st.text(
        st.characters(blacklist_characters="/\0", blacklist_categories=("Cs",)),
        min_size=1,
        max_size=40,
    ),
    st.binary(min_size=1, max_size=40).map(os.fsdecode),  # undecodable bytes: surrogates
    st.sampled_from(["a\nerror: forged", "\x1b[2J\r", " lead", "\u202eevil"]),
).filter(lambda n: "/" not in n and "\0" not in n and n not in (".", ".."))

KINDS = ["missing", "fifo", "under_a_file", "loop", "long"]
"""Ways a path cannot be used; a directory is tested apart (click checks CONFIG first)."""
IN_YAML = ["dir", *KINDS[1:], "nul"]
"""Ways a path in a config cannot be used: a NUL byte can come only from a file (an argv
string cannot hold one)."""


def hostile(root: Path, name: str, kind: str) -> str:
    """A path of `kind` named with `name`, made real in `root`."""
    try:
        base = root / name
        os.fsencode(base)
    except UnicodeEncodeError:
        base = root / name.encode("utf-8", "surrogatepass").hex()
    base = Path(tempfile.mkdtemp(dir=root)) / base.name[:200]
    if kind == "fifo":
        os.mkfifo(base)
    elif kind == "dir":
        base.mkdir()
    elif kind == "under_a_file":
        base.write_text("a file")
        return str(base / "x.yaml")
    elif kind == "loop":
        base.symlink_to(base)
    elif kind == "long":
        return str(base) + "/" + "x" * 10_000
    elif kind == "nul":
        return str(base) + "\0.yaml"
    return str(base)


def one_line(result: Result) -> str:
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert result.exit_code == 2, (result.exit_code, result.output)
    lines = result.stderr.splitlines()
    assert len(lines) == 1, lines
    [line] = lines
    assert len(line) <= LINE_LIMIT and line.isprintable() and "Traceback" not in line, line
    return line


def config(tmp: Path, **telemetry_options: str) -> Path:
    path = Path(tempfile.mkdtemp(dir=tmp)) / "config.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "source": {"plugin": "scenario", "path": str(SCENARIO), "duration": 1},
                "detector": "simulated",
                "robot": {"plugin": "log", "output": str(path.parent / "robot.jsonl")},
                "telemetry": {"summary": False, **telemetry_options},
            }
        )
    )
    return path


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("hostile")


@pytest.fixture(autouse=True)
def short_fifo_wait(monkeypatch: pytest.MonkeyPatch) -> None:
    """An events FIFO nobody reads is refused after this wait (5 s by default)."""
    monkeypatch.setattr(telemetry, "FIFO_READER_WAIT_S", 0.05)


SETTINGS = settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
"""Each example is a whole `fencekit` command (the run ones build every plugin)."""


@SETTINGS
@given(name=names, kind=st.sampled_from(KINDS), command=st.sampled_from(["validate", "run"]))
@example(name="a\nerror: forged", kind="missing", command="validate")
@example(name="x", kind="long", command="run")
def test_a_config_path_that_cannot_be_used_is_one_bounded_line(
    root: Path, name: str, kind: str, command: str
) -> None:
    path = hostile(root, name, kind)
    line = one_line(CliRunner().invoke(cli, [command, path]))
    assert line.startswith("error: ") and shown_path(path) in line


@pytest.mark.parametrize("path", PROC_FILES)
@pytest.mark.parametrize("command", ["validate", "run"])
def test_a_proc_file_whose_read_fails_is_one_line(path: str, command: str) -> None:
    if not os.path.exists(path):
        pytest.skip(f"needs {path} (Linux)")
    line = one_line(CliRunner().invoke(cli, [command, path]))
    assert line.startswith(f"error: {path}: cannot read config: "), line


@pytest.mark.parametrize("command", ["validate", "run"])
def test_a_directory_as_the_config_is_one_line(root: Path, command: str) -> None:
    one_line(CliRunner().invoke(cli, [command, hostile(root, "a\nb", "dir")]))


@SETTINGS
@given(
    name=names,
    kind=st.sampled_from(IN_YAML),
    where=st.sampled_from(["audit", "events", "--events"]),
)
@example(name="a\nerror: forged", kind="dir", where="audit")
@example(name="x", kind="fifo", where="--events")
def test_an_audit_or_events_path_that_cannot_be_used_is_one_bounded_line(
    root: Path, name: str, kind: str, where: str
) -> None:
    if where == "--events" and kind == "nul":
        where = "events"
    if where != "--events":  # a UTF-8 config cannot name a file that is not UTF-8
        name = name.encode("utf-8", "surrogateescape").decode("utf-8", "replace")
    path = hostile(root, name, kind)
    if where == "--events":
        args = ["run", str(config(root)), "--events", path]
    else:
        args = ["run", str(config(root, **{where: path}))]
    line = one_line(CliRunner().invoke(cli, args))
    section = "audit" if where == "audit" else "events"
    assert line.startswith(f"error: telemetry.{section}: ") and shown_path(path) in line, line


@pytest.mark.parametrize("path", PROC_FILES)
def test_a_proc_file_as_the_audit_log_is_one_line(root: Path, path: str) -> None:
    if not os.path.exists(path):
        pytest.skip(f"needs {path} (Linux)")
    line = one_line(CliRunner().invoke(cli, ["run", str(config(root, audit=path))]))
    assert path in line, line


@SETTINGS
@given(name=names, kind=st.sampled_from(["dir", *KINDS]))
def test_fencekit_audit_on_a_path_that_cannot_be_read_is_one_bounded_line(
    root: Path, name: str, kind: str
) -> None:
    path = hostile(root, name, kind)
    line = one_line(CliRunner().invoke(cli, ["audit", path]))
    assert shown_path(path) in line, line


@given(st.one_of(names, st.text(min_size=1, max_size=20_000)))
@example("x" * 10_000)
@example("a\nb\rc\x1b")
def test_a_shown_path_is_one_printable_bounded_line(name: str) -> None:
    shown = shown_path(name)
    assert len(shown) <= MAX_PATH_CHARS and shown.isprintable()
    assert shown == name or shown[0] in "'\"" or "..." in shown  # as given, or a repr
