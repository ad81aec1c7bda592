"""Errors a user can act on, and the one way the CLI shows them: one line each, exit 2."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from functools import wraps
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])
EXIT_USAGE = 2
MAX_PATH_CHARS = 120
"""Longest path shown in a message; a longer one keeps its start and its file name."""
MAX_LINE_CHARS = 1000
"""Longest error line printed, whatever a message holds."""


class FencekitError(Exception):
    """An error a user can act on; the CLI prints it as one line, without a traceback."""


class StageFault(FencekitError):
    """A stage failed at run time; the pipeline turns it into STOP with this cause."""


class ConfigError(FencekitError):
    """One or more config problems, each `path: message`."""

    def __init__(self, errors: list[str]):
        self.errors = errors
        super().__init__("\n".join(errors))


def shown_path(path: object, limit: int = MAX_PATH_CHARS) -> str:
    """A path (str, bytes or PathLike) as it can be printed inside a one-line message.

    Why: a path is user input like any value. One with a newline would forge a second error
    line, control characters would drive the terminal, a 10,000-character one would be the
    whole screen. A printable path is shown as it is; any other is shown as its Python repr
    (quoted, every control character, undecodable byte and lone surrogate escaped); either is
    cut in the middle to `limit` characters, keeping the file name.
    """
    try:
        raw = os.fspath(path)  # type: ignore[call-overload]
    except TypeError:
        raw = str(path)
    text = os.fsdecode(raw) if isinstance(raw, bytes) else str(raw)
    if not text or not text.isprintable() or text.strip() != text:
        text = repr(text)
    if len(text) > limit:
        keep = max(limit - 3, 2)
        text = text[: keep // 2] + "..." + text[len(text) - (keep - keep // 2) :]
    return text


def os_reason(exc: OSError) -> str:
    """What went wrong, without the file name an OSError's str() repeats unbounded."""
    return exc.strerror or type(exc).__name__


def one_line(text: str, limit: int = MAX_LINE_CHARS) -> str:
    """`text` as one printable line of at most `limit` characters (control characters escaped)."""
    if not text.isprintable():
        text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def user_errors(func: F) -> F:
    """Print a FencekitError as one line per problem and exit 2, with no traceback.

    Each line is escaped and bounded (one_line) whatever the message holds, so a value that
    slipped into a message unescaped still cannot forge a line."""
    import click

    @wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except ConfigError as exc:
            for line in exc.errors:
                click.echo(one_line(f"error: {line}"), err=True)
            sys.exit(EXIT_USAGE)
        except FencekitError as exc:
            click.echo(one_line(f"error: {exc}"), err=True)
            sys.exit(EXIT_USAGE)

    return wrapper  # type: ignore[return-value]
