"""Read a YAML config file that may be hostile, in bounded time and memory.

A config is small, hand-written text. Anything far outside that (alias bombs, deep nesting,
huge or binary files, wrong encodings, tags, duplicate keys, several documents) is refused with
one line naming the file or the YAML path and the line, before it can cost time, memory or a
traceback, or silently change a safety setting (a duplicate key would otherwise win).
"""

from __future__ import annotations

import codecs
import os
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import yaml
from yaml.composer import Composer
from yaml.constructor import ConstructorError, SafeConstructor
from yaml.events import StreamEndEvent
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode
from yaml.resolver import Resolver

from fencekit.errors import ConfigError, os_reason, shown_path

try:
    from yaml._yaml import CParser

    _PARSERS: tuple[Any, ...] = (CParser,)
    """libyaml: scanning 1 MiB takes milliseconds, not the pure-Python parser's second."""
except ImportError:
    from yaml.parser import Parser
    from yaml.reader import Reader
    from yaml.scanner import Scanner

    _PARSERS = (Reader, Scanner, Parser)

MAX_BYTES = 1 << 20
"""Largest config file read (1 MiB); a larger one is refused unread."""
MAX_DEPTH = 32
"""Most nested lists and mappings, counted after alias expansion."""
MAX_NODES = 20_000
"""Most keys and values in one file, counted after alias expansion (an alias bomb's size)."""

_ALLOWED_TAGS = frozenset(
    [t for t in SafeConstructor.yaml_constructors if t is not None]
    + ["tag:yaml.org,2002:merge", "tag:yaml.org,2002:value"]
)
_MERGE = "tag:yaml.org,2002:merge"
_UNICODE_BOMS = {
    codecs.BOM_UTF32_LE: "UTF-32",
    codecs.BOM_UTF32_BE: "UTF-32",
    codecs.BOM_UTF16_LE: "UTF-16",
    codecs.BOM_UTF16_BE: "UTF-16",
}
_KEY_CHARS = 40


def read_yaml_file(path: str | Path) -> Any:
    """The one YAML document in a config file, or ConfigError with one line per problem."""
    p = Path(os.fsdecode(path))
    return loads(_decode(shown_path(p), _read_bytes(p)), shown_path(p))


def loads(text: str, name: str = "<config>") -> Any:
    """Parse YAML text from `name` under the same limits as a file."""
    loader = _Loader(text, name)
    try:
        node = loader.get_single_node()
        return None if node is None else loader.construct_document(node)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        problem = exc.problem or exc.context or "invalid syntax"
        raise ConfigError([f"{name}: invalid YAML{_where(mark)}: {problem}"]) from None
    except yaml.reader.ReaderError as exc:
        line = text.count("\n", 0, exc.position) + 1
        reason = str(exc).splitlines()[0]
        raise ConfigError([f"{name}: invalid YAML (line {line}): {reason}"]) from None
    finally:
        loader.dispose()


def key_text(part: object) -> str:
    """A YAML key as it can be printed inside a one-line path: printable, short."""
    text = str(part)
    if not (text.isprintable() and text.strip() == text and text):
        text = repr(text)
    return text if len(text) <= _KEY_CHARS else text[: _KEY_CHARS - 3] + "..."


def path_text(parts: tuple[object, ...]) -> str:
    return ".".join(key_text(p) for p in parts) or "(top level)"


def _read_bytes(p: Path) -> bytes:
    """At most MAX_BYTES + 1 bytes of a regular file; never opens a FIFO or a device.

    Every way a path can fail (missing, a directory, a loop of symlinks, too long, a NUL in
    it, a /proc file whose read says EIO or EINVAL) is one line naming the path, escaped and
    bounded (errors.shown_path)."""
    shown = shown_path(p)
    try:
        _check_regular(shown, os.stat(p))
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise ConfigError([f"{shown}: config file not found"]) from None
    except OSError as exc:
        raise ConfigError([f"{shown}: cannot read config: {os_reason(exc)}"]) from None
    except ValueError as exc:  # a NUL byte in the path
        raise ConfigError([f"{shown}: not a usable path: {exc}"]) from None
    try:
        with os.fdopen(fd, "rb") as file:
            _check_regular(shown, os.fstat(file.fileno()))
            data = file.read(MAX_BYTES + 1)
    except OSError as exc:
        raise ConfigError([f"{shown}: cannot read config: {os_reason(exc)}"]) from None
    if len(data) > MAX_BYTES:
        raise ConfigError([f"{shown}: config file larger than {MAX_BYTES} bytes (MAX_BYTES)"])
    return data


def _check_regular(shown: str, info: os.stat_result) -> None:
    if stat.S_ISDIR(info.st_mode):
        raise ConfigError([f"{shown}: is a directory, not a config file"])
    if not stat.S_ISREG(info.st_mode):
        raise ConfigError(
            [f"{shown}: not a regular file (a FIFO, socket or device); give a YAML file"]
        )
    if info.st_size > MAX_BYTES:
        raise ConfigError(
            [f"{shown}: config file is {info.st_size} bytes, more than {MAX_BYTES} (MAX_BYTES)"]
        )


def _decode(p: str, data: bytes) -> str:
    for bom, encoding in _UNICODE_BOMS.items():
        if data.startswith(bom):
            raise ConfigError([f"{p}: the file is {encoding} text; save it as UTF-8"])
    if (nul := data.find(b"\0")) >= 0:
        line = data.count(b"\n", 0, nul) + 1
        raise ConfigError(
            [f"{p}: NUL byte at line {line}: a binary file or UTF-16/32 text, not a UTF-8 config"]
        )
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        byte = data[exc.start]
        raise ConfigError(
            [f"{p}: not UTF-8 text (byte 0x{byte:02x} at line {line}); save it as UTF-8"]
        ) from None


def _where(mark: Any) -> str:
    return f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""


def _line(node: Node) -> int:
    return int(node.start_mark.line) + 1


def _tag_text(tag: str) -> str:
    return tag.replace("tag:yaml.org,2002:", "!!", 1)


class _Loader(Composer, *_PARSERS, SafeConstructor, Resolver):  # type: ignore[misc]
    """PyYAML's safe loader with caps and checks between composing and constructing."""

    def __init__(self, text: str, name: str):
        first, *rest = _PARSERS
        first.__init__(self, text)
        for base in rest:
            base.__init__(self)
        Composer.__init__(self)
        SafeConstructor.__init__(self)
        Resolver.__init__(self)
        self.name = name
        self._depth = 0
        self._composed = 0

    def refuse(self, message: str) -> ConfigError:
        return ConfigError([f"{self.name}: {message}"])

    def get_single_node(self) -> Node | None:
        self.get_event()
        document = None
        if not self.check_event(StreamEndEvent):
            document = self.compose_document()
        if not self.check_event(StreamEndEvent):
            second = self.get_event().start_mark.line + 1
            raise self.refuse(
                f"more than one YAML document (the second starts at line {second}); "
                "a config is one document"
            )
        self.get_event()
        if document is not None:
            _Checker(self).check(document)
        return document

    def compose_node(self, parent: Node | None, index: Any) -> Node | None:
        self._composed += 1
        if self._composed > MAX_NODES:
            line = self.peek_event().start_mark.line + 1
            raise self.refuse(f"more than {MAX_NODES} keys and values (MAX_NODES) at line {line}")
        return super().compose_node(parent, index)

    def compose_sequence_node(self, anchor: Any) -> SequenceNode:
        with self._nested():
            return super().compose_sequence_node(anchor)

    def compose_mapping_node(self, anchor: Any) -> MappingNode:
        with self._nested():
            return super().compose_mapping_node(anchor)

    @contextmanager
    def _nested(self) -> Iterator[None]:
        self._depth += 1
        if self._depth > MAX_DEPTH:
            mark = self.peek_event().start_mark
            raise self.refuse(
                f"nested deeper than {MAX_DEPTH} lists and mappings (MAX_DEPTH){_where(mark)}"
            )
        try:
            yield
        finally:
            self._depth -= 1

    def construct_object(self, node: Node, deep: bool = False) -> Any:
        """SafeConstructor, with a bad scalar (2024-13-45, a 5000-digit int) as a marked error."""
        try:
            return super().construct_object(node, deep)
        except (ValueError, TypeError, OverflowError) as exc:
            raise ConstructorError(None, None, f"invalid value: {exc}", node.start_mark) from None


class _Checker:
    """One walk over the composed graph: tags, duplicate keys, recursion, expanded size."""

    def __init__(self, loader: _Loader) -> None:
        self.loader = loader
        self.measured: dict[int, tuple[int, int]] = {}
        """id(node) -> (keys and values below it, aliases expanded; nesting height)."""
        self.on_path: set[int] = set()

    def check(self, root: Node) -> None:
        nodes, _ = self.measure(root, (), 0)
        if nodes > MAX_NODES:
            where, node = self.smallest_over_cap(root, ())
            raise ConfigError(
                [
                    f"{path_text(where)}: expands through aliases to more than {MAX_NODES} "
                    f"keys and values (MAX_NODES), line {_line(node)}"
                ]
            )

    def measure(self, node: Node, where: tuple[object, ...], depth: int) -> tuple[int, int]:
        if id(node) in self.on_path:
            raise ConfigError([f"{path_text(where)}: recursive alias (line {_line(node)})"])
        if id(node) not in self.measured:
            self.on_path.add(id(node))
            self.measured[id(node)] = self.first_visit(node, where, depth)
            self.on_path.discard(id(node))
        nodes, height = self.measured[id(node)]
        if depth + height > MAX_DEPTH:
            raise ConfigError(
                [
                    f"{path_text(where)}: nested deeper than {MAX_DEPTH} lists and mappings "
                    f"(MAX_DEPTH) through an alias to line {_line(node)}"
                ]
            )
        return nodes, height

    def first_visit(self, node: Node, where: tuple[object, ...], depth: int) -> tuple[int, int]:
        if node.tag not in _ALLOWED_TAGS:
            raise ConfigError(
                [
                    f"{path_text(where)}: YAML tag {_tag_text(node.tag)!r} is not allowed "
                    f"(line {_line(node)})"
                ]
            )
        if isinstance(node, ScalarNode):
            return 1, 0
        sizes = [self.measure(child, at, depth + 1) for at, child in _children(node, where)]
        if isinstance(node, MappingNode):
            self.no_duplicates(node, where)
        return 1 + sum(n for n, _ in sizes), 1 + max((h for _, h in sizes), default=0)

    def no_duplicates(self, node: MappingNode, where: tuple[object, ...]) -> None:
        seen: dict[Any, int] = {}
        for key, _ in node.value:
            if not isinstance(key, ScalarNode) or key.tag == _MERGE:
                continue
            identity = self.loader.construct_object(key)
            if identity in seen:
                raise ConfigError(
                    [
                        f"{path_text((*where, key.value))}: duplicate key "
                        f"(lines {seen[identity]} and {_line(key)})"
                    ]
                )
            seen[identity] = _line(key)

    def smallest_over_cap(self, node: Node, where: tuple[object, ...]) -> tuple[tuple, Node]:
        for at, child in _children(node, where):
            if self.measured[id(child)][0] > MAX_NODES:
                return self.smallest_over_cap(child, at)
        return where, node


def _children(node: Node, where: tuple[object, ...]) -> Iterator[tuple[tuple[object, ...], Node]]:
    if isinstance(node, SequenceNode):
        for index, item in enumerate(node.value):
            yield (*where, index), item
    elif isinstance(node, MappingNode):
        for key, value in node.value:
            name = key.value if isinstance(key, ScalarNode) else "(key)"
            yield (*where, name), key
            yield (*where, name), value
