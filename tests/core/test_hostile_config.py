"""Hostile configs: every one gives exactly one error line naming its problem, fast, in bounded
memory, never a traceback (bombs, nesting, duplicates, encodings, tags, fake videos)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fencekit.config import Config, ConfigError, load_config
from fencekit.yamlfile import MAX_BYTES, MAX_DEPTH, MAX_NODES

CORPUS = Path(__file__).parents[1] / "hostile_configs"
SECONDS = 2.0
PEAK_BYTES = 32 << 20
CONTAINERS = "(MP4/MOV, AVI, Matroska/WebM, MPEG-TS, MPEG-PS, GIF, FLV, Ogg, ASF/WMV)"
NODES_CAP = f"expands through aliases to more than {MAX_NODES} keys and values (MAX_NODES)"
DEPTH_CAP = f"nested deeper than {MAX_DEPTH} lists and mappings (MAX_DEPTH)"

EXPECTED = {
    "alias_bomb.yaml": f"zoner.critical_left.0.0.0.0: {NODES_CAP}, line 6",
    "alias_bomb_tau.yaml": f"detector.score.3: {NODES_CAP}, line 10",
    "alias_bomb_unknown_section.yaml": f"x-bomb.e: {NODES_CAP}, line 8",
    "alias_bomb_keys.yaml": f"y: {NODES_CAP}, line 6",
    "recursive_alias.yaml": "zoner.rule.0: recursive alias (line 3)",
    "undefined_alias.yaml": "{f}: invalid YAML (line 3, column 22): found undefined alias "
    "'nothing'",
    "deep_flow_nesting.yaml": "{f}: invalid YAML (line 1, column 1008): exceeded maximum "
    "nesting depth",
    "deep_flow_nesting_100.yaml": f"{{f}}: {DEPTH_CAP} (line 3, column 39)",
    "deep_flow_mappings.yaml": f"{{f}}: {DEPTH_CAP} (line 3, column 132)",
    "deep_block_nesting.yaml": f"{{f}}: {DEPTH_CAP} (line 35, column 65)",
    "deep_nesting_via_aliases.yaml": f"zoner{'.0' * 20}: {DEPTH_CAP} through an alias to line 3",
    "duplicate_key.yaml": "safety.watchdog_s: duplicate key (lines 3 and 5)",
    "duplicate_section.yaml": "robot: duplicate key (lines 3 and 4)",
    "duplicate_quoted_key.yaml": "detector.score: duplicate key (lines 2 and 2)",
    "duplicate_in_list_item.yaml": "faults.inject.0.kind: duplicate key (lines 6 and 8)",
    "duplicate_equal_numbers.yaml": "x-table.1.0: duplicate key (lines 3 and 3)",
    "python_object_tag.yaml": "robot: YAML tag '!!python/object/apply:os.system' is not allowed "
    "(line 3)",
    "python_name_tag_key.yaml": "safety.watchdog_s: YAML tag '!!python/name:os.system' is not "
    "allowed (line 3)",
    "unknown_tag.yaml": "telemetry.events: YAML tag '!vault' is not allowed (line 3)",
    "multiple_documents.yaml": "{f}: more than one YAML document (the second starts at line 3); "
    "a config is one document",
    "utf16_bom.yaml": "{f}: the file is UTF-16 text; save it as UTF-8",
    "utf32_bom.yaml": "{f}: the file is UTF-32 text; save it as UTF-8",
    "utf16_no_bom.yaml": "{f}: NUL byte at line 1: a binary file or UTF-16/32 text, not a UTF-8 "
    "config",
    "latin1.yaml": "{f}: not UTF-8 text (byte 0xe9 at line 3); save it as UTF-8",
    "nul_byte.yaml": "{f}: NUL byte at line 3: a binary file or UTF-16/32 text, not a UTF-8 config",
    "binary_png.yaml": "{f}: NUL byte at line 3: a binary file or UTF-16/32 text, not a UTF-8 "
    "config",
    "binary_no_nul.yaml": "{f}: not UTF-8 text (byte 0x80 at line 1); save it as UTF-8",
    "control_chars.yaml": "{f}: invalid YAML (line 3): unacceptable character #x0007: control "
    "characters are not allowed",
    "invalid_timestamp.yaml": "{f}: invalid YAML (line 3, column 9): invalid value: month must be "
    "in 1..12",
    "huge_integer.yaml": re.compile(
        r"\{f\}: invalid YAML \(line 3, column 22\): invalid value: "
        r"Exceeds the limit \(4300 digits\)"
    ),
    "unhashable_key.yaml": "{f}: invalid YAML (line 4, column 5): found unhashable key",
    "syntax_error_tab.yaml": "{f}: invalid YAML (line 2, column 1): found character that cannot "
    "start any token",
    "empty.yaml": "(top level): the config must be a mapping of sections, got empty",
    "only_comment.yaml": "(top level): the config must be a mapping of sections, got empty",
    "top_level_list.yaml": "(top level): the config must be a mapping of sections, got a list",
    "top_level_scalar.yaml": "(top level): the config must be a mapping of sections, got a str",
    "text_as_video.yaml": "source.path: media/notes.txt is not a video file: its first bytes "
    f"match no known container {CONTAINERS}",
    "text_renamed_mp4.yaml": "source.path: media/not_a_video.mp4 is not a video file: its first "
    f"bytes match no known container {CONTAINERS}",
    "empty_video.yaml": "source.path: media/empty.mp4 is empty, not a video",
    "video_is_directory.yaml": "source.path: media is not a regular file (a directory, FIFO or "
    "device)",
    "video_is_device.yaml": "source.path: /dev/zero is not a regular file (a directory, FIFO or "
    "device)",
    "video_infinite_fps.yaml": "source.fps: must be a finite number, got inf",
    "images_match_nothing.yaml": "source.path: no images match 'media/*.png'",
    "images_folder_without_images.yaml": "source.path: no images match 'media'",
    "scenario_file_is_bomb.yaml": "source: scenario file alias_bomb.yaml: "
    f"zoner.critical_left.0.0.0.0: {NODES_CAP}, line 6",
}
"""Corpus file -> its one error line ({f} is the file's path as given)."""

THROUGH_THE_CLI = [
    "alias_bomb_tau.yaml",
    "deep_flow_nesting.yaml",
    "duplicate_key.yaml",
    "python_object_tag.yaml",
    "text_as_video.yaml",
]


def matches(expected: str | re.Pattern[str], line: str, name: str) -> bool:
    if isinstance(expected, re.Pattern):
        return re.match(expected.pattern.replace(r"\{f\}", re.escape(name)), line) is not None
    return line == expected.format(f=name)


def errors_within_bounds(path: Path, registry) -> list[str]:
    """load_config's error lines, asserting the time and the peak memory it took."""
    start = time.perf_counter()
    with pytest.raises(ConfigError) as first:
        load_config(path, registry)
    elapsed = time.perf_counter() - start
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError):
            load_config(path, registry)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert elapsed < SECONDS, f"{path.name}: {elapsed:.2f} s"
    assert peak < PEAK_BYTES, f"{path.name}: peak {peak / 1e6:.1f} MB"
    return first.value.errors


def test_every_corpus_file_has_an_expected_line():
    assert sorted(p.name for p in CORPUS.glob("*.yaml")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_corpus_file_gives_one_line_naming_the_problem(name, registry, monkeypatch):
    monkeypatch.chdir(CORPUS)
    errors = errors_within_bounds(Path(name), registry)
    assert len(errors) == 1 and matches(EXPECTED[name], errors[0], name), errors


def write_large(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


GOOD = "source: {plugin: scenario, duration: 1, people: []}\ndetector: simulated\n"


def large_files(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Files too big to commit: name -> (path, the start of its one error line)."""
    fanout = "x-a: &a [" + "0, " * 999 + "0]\nx-b: [" + "*a, " * 99 + "*a]\n"
    cases = {
        "huge.yaml": (GOOD + "#" * MAX_BYTES, "{f}: config file is "),
        "many_values.yaml": (
            GOOD + "x-list: [" + "0, " * MAX_NODES + "0]\n",
            f"{{f}}: more than {MAX_NODES} keys and values (MAX_NODES) at line 3",
        ),
        "fanout.yaml": (GOOD + fanout, f"x-b: {NODES_CAP}"),
        "long_key.yaml": (GOOD + "safety:\n  ? " + "k" * 500_000 + "\n  : 1\n", "safety.kkkkk"),
        "long_value.yaml": (
            GOOD.replace("simulated", "{plugin: simulated, score: " + "9" * 4000 + ".5}"),
            "detector.score: ",
        ),
        "long_string.yaml": (
            GOOD + "runtime: {prefetch_frames: " + "x" * 500_000 + "}\n",
            "runtime.prefetch_frames: ",
        ),
        "blank_lines.yaml": ("\n" * (MAX_BYTES - 200) + "source: [", "{f}: invalid YAML"),
    }
    return {name: (write_large(tmp_path, name, text), line) for name, (text, line) in cases.items()}


def test_large_generated_files_give_one_short_line(tmp_path, registry):
    for name, (path, start) in large_files(tmp_path).items():
        errors = errors_within_bounds(path, registry)
        assert len(errors) == 1, (name, errors)
        assert errors[0].startswith(start.format(f=path)), (name, errors[0][:200])
        assert len(errors[0]) <= 400, (name, len(errors[0]))


def test_a_directory_a_fifo_and_a_device_are_refused_unread(tmp_path, registry):
    fifo = tmp_path / "config.fifo"
    os.mkfifo(fifo)
    link = tmp_path / "link.yaml"
    link.symlink_to(fifo)
    for path, why in (
        (tmp_path, "is a directory, not a config file"),
        (fifo, "not a regular file (a FIFO, socket or device); give a YAML file"),
        (link, "not a regular file (a FIFO, socket or device); give a YAML file"),
        (Path("/dev/zero"), "not a regular file (a FIFO, socket or device); give a YAML file"),
        (tmp_path / "absent.yaml", "config file not found"),
    ):
        assert errors_within_bounds(path, registry) == [f"{path}: {why}"]


def run_validate(path: Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fencekit", "validate", str(path)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=60,
    )


@pytest.mark.parametrize("name", THROUGH_THE_CLI)
def test_cli_validate_prints_the_one_line_and_exits_2(name):
    start = time.perf_counter()
    proc = run_validate(Path(name), CORPUS)
    elapsed = time.perf_counter() - start
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if not line.startswith("warning:")]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert matches(EXPECTED[name], lines[0].removeprefix("error: "), name), lines
    assert elapsed < 10, f"{elapsed:.1f} s for the whole process"


def test_cli_validate_refuses_a_fifo_without_blocking(tmp_path):
    fifo = tmp_path / "config.yaml"
    os.mkfifo(fifo)
    proc = run_validate(fifo, tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"error: {fifo}: not a regular file (a FIFO, socket or device); give a YAML file"
    ]


def test_the_experiment_tool_reads_through_the_same_loader(tmp_path, registry):
    from fencekit_tools.experiment import load_experiment

    with pytest.raises(ConfigError) as info:
        load_experiment(CORPUS / "duplicate_key.yaml", registry)
    assert info.value.errors == ["safety.watchdog_s: duplicate key (lines 3 and 5)"]


# --- random adversity: mutations of a valid config's text ------------------------------

VALID = b"""\
source:
  plugin: scenario
  duration: 2
  people:
    - {size: [100, 300], path: [[0, 100, 360], [1.5, 600, 360]]}
detector: {plugin: simulated, miss_rate: 0.1, seed: 3}
zoner: {plugin: vertical-three, rule: center}
policy: {plugin: paper, t_buffer_s: 2}
optimizer: closed-form
motion: {d_min: 4, d_max: 11}
safety:
  watchdog_s: 0.2
faults:
  inject:
    - {stage: detector, kind: raise, at_frame: 3}
"""

mutations = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10**6), st.integers(1, 255)),
    st.tuples(st.just("duplicate_line"), st.integers(0, 10**6), st.just(0)),
    st.tuples(st.just("delete_line"), st.integers(0, 10**6), st.just(0)),
    st.tuples(st.just("anchor"), st.integers(0, 10**6), st.integers(0, 10**6)),
    st.tuples(st.just("nest"), st.integers(0, 10**6), st.integers(1, 3 * MAX_DEPTH)),
    st.tuples(st.just("insert"), st.integers(0, 10**6), st.sampled_from(list(b"&*!:{}[]-?#'\"\t"))),
    st.tuples(st.just("truncate"), st.integers(0, 10**6), st.just(0)),
)


def mutate(data: bytes, kind: str, at: int, arg: int) -> bytes:
    lines = data.splitlines(keepends=True) or [b""]
    line = at % len(lines)
    pos = at % (len(data) + 1)
    if kind == "flip":
        return data[:pos] + bytes([(data[pos : pos + 1] or b"\0")[0] ^ arg]) + data[pos + 1 :]
    if kind == "duplicate_line":
        return b"".join(lines[: line + 1] + lines[line:])
    if kind == "delete_line":
        return b"".join(lines[:line] + lines[line + 1 :])
    if kind == "anchor":
        other = arg % (len(data) + 1)
        first, second = sorted((pos, other))
        return data[:first] + b"&x " + data[first:second] + b"*x" + data[second:]
    if kind == "nest":
        return data[:pos] + b"[" * arg + b"0" + b"]" * arg + data[pos:]
    if kind == "insert":
        return data[:pos] + bytes([arg]) + data[pos:]
    return data[:pos]


@settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(st.lists(mutations, max_size=6))
@example([])
@example([("truncate", 0, 0)])
@example([("nest", VALID.index(b"duration: 2") + 10, MAX_DEPTH - 3)])
@example([("nest", VALID.index(b"duration: 2") + 10, MAX_DEPTH - 2)])
@example([("flip", VALID.index(b"watchdog_s") - 1, 0x20 ^ 0x00)])
@example([("duplicate_line", VALID.count(b"\n", 0, VALID.index(b"  watchdog_s")), 0)])
@example([("anchor", VALID.index(b"[100, 300]"), VALID.index(b"[100, 300]") + 10)])
@example([("insert", 0, ord("\t"))])
def test_mutated_config_is_a_config_or_a_config_error(tmp_path, registry, steps):
    data = VALID
    for kind, at, arg in steps:
        data = mutate(data, kind, at, arg)
    path = tmp_path / "mutated.yaml"
    path.write_bytes(data)
    start = time.perf_counter()
    try:
        assert isinstance(load_config(path, registry), Config)
    except ConfigError as exc:
        assert exc.errors
        for line in exc.errors:
            assert line and "\n" not in line and len(line) <= 400, line
    assert time.perf_counter() - start < SECONDS


# --- each cap at its boundary: the cap passes, one more fails --------------------------


def nested(levels: int) -> str:
    return "[" * levels + "]" * levels


def test_max_depth_boundary():
    from fencekit.yamlfile import loads

    assert loads(nested(MAX_DEPTH)) is not None
    with pytest.raises(ConfigError) as info:
        loads(nested(MAX_DEPTH + 1))
    assert info.value.errors == [f"<config>: {DEPTH_CAP} (line 1, column {MAX_DEPTH + 1})"]
    inside = nested(MAX_DEPTH - 2)
    assert loads(f"a: &a {inside}\nb: [*a]\n")["b"]
    through_alias = f"b.0.0: {DEPTH_CAP} through an alias to line 1"
    with pytest.raises(ConfigError, match=re.escape(through_alias)):
        loads(f"a: &a {inside}\nb: [[*a]]\n")


def test_max_nodes_boundary():
    from fencekit.yamlfile import loads

    assert len(loads("[" + "0, " * (MAX_NODES - 1) + "]")) == MAX_NODES - 1
    with pytest.raises(ConfigError) as info:
        loads("[" + "0, " * MAX_NODES + "]")
    assert info.value.errors == [
        f"<config>: more than {MAX_NODES} keys and values (MAX_NODES) at line 1"
    ]
    # 1 outer list + 2857 uses of a 7-value list = MAX_NODES after expansion
    assert MAX_NODES == 1 + 7 * 2857
    uses = "&a [0, 0, 0, 0, 0, 0], " + "*a, " * 2856
    assert len(loads(f"[{uses}]")) == 2857
    with pytest.raises(ConfigError, match=re.escape(f"(top level): {NODES_CAP}")):
        loads(f"[{uses}0]")


def test_max_bytes_boundary(tmp_path, registry, monkeypatch):
    from fencekit import yamlfile

    at_cap = tmp_path / "at_cap.yaml"
    at_cap.write_bytes(GOOD.encode() + b"#" * (MAX_BYTES - len(GOOD)))
    assert at_cap.stat().st_size == MAX_BYTES
    assert isinstance(load_config(at_cap, registry), Config)
    over = tmp_path / "over.yaml"
    over.write_bytes(at_cap.read_bytes() + b"#")
    with pytest.raises(ConfigError) as info:
        load_config(over, registry)
    assert info.value.errors == [
        f"{over}: config file is {MAX_BYTES + 1} bytes, more than {MAX_BYTES} (MAX_BYTES)"
    ]
    # a file whose size stat cannot tell (procfs reports 0) is capped while reading
    cmdline = Path("/proc/self/cmdline")
    size = len(cmdline.read_bytes())
    monkeypatch.setattr(yamlfile, "MAX_BYTES", size)
    with pytest.raises(ConfigError, match="NUL byte"):
        yamlfile.read_yaml_file(cmdline)
    monkeypatch.setattr(yamlfile, "MAX_BYTES", size - 1)
    with pytest.raises(ConfigError, match=re.escape(f"larger than {size - 1} bytes (MAX_BYTES)")):
        yamlfile.read_yaml_file(cmdline)


def test_without_libyaml_the_pure_python_parser_gives_the_same_lines():
    names = [
        "alias_bomb_tau.yaml",
        "deep_flow_nesting_100.yaml",
        "duplicate_key.yaml",
        "python_object_tag.yaml",
        "recursive_alias.yaml",
        "multiple_documents.yaml",
    ]
    code = (
        "import sys; sys.modules['yaml._yaml'] = None\n"
        "from fencekit.yamlfile import _PARSERS, read_yaml_file\n"
        "from fencekit.errors import ConfigError\n"
        "assert 'CParser' not in repr(_PARSERS), _PARSERS\n"
        "for name in sys.argv[1:]:\n"
        "    try:\n"
        "        read_yaml_file(name)\n"
        "    except ConfigError as exc:\n"
        "        print(*exc.errors, sep='\\n')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, *names],
        capture_output=True,
        text=True,
        cwd=CORPUS,
        timeout=60,
        check=True,
    )
    lines = out.stdout.splitlines()
    assert len(lines) == len(names), out.stdout
    for name, line in zip(names, lines, strict=True):
        assert matches(EXPECTED[name], line, name), (name, line)
