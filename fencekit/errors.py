"""Errors a user can act on, and the one way the CLI shows them: one line each, exit 2."""

from __future__ import annotations

import sys
from collections.abc import Callable
from functools import wraps
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])
EXIT_USAGE = 2


class FencekitError(Exception):
    """An error a user can act on; the CLI prints it as one line, without a traceback."""


class StageFault(FencekitError):
    """A stage failed at run time; the pipeline turns it into STOP with this cause."""


class ConfigError(FencekitError):
    """One or more config problems, each `path: message`."""

    def __init__(self, errors: list[str]):
        self.errors = errors
        super().__init__("\n".join(errors))


def user_errors(func: F) -> F:
    """Print a FencekitError as one line per problem and exit 2, with no traceback."""
    import click

    @wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except ConfigError as exc:
            for line in exc.errors:
                click.echo(f"error: {line}", err=True)
            sys.exit(EXIT_USAGE)
        except FencekitError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(EXIT_USAGE)

    return wrapper  # type: ignore[return-value]
