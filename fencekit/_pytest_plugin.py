"""fencekit's pytest plugin: readable failures from the conformance kit, and two fixtures.

What it does: registers `fencekit.testing` for pytest's assertion rewriting (so a broken rule
shows the values compared, like pytest's own helpers), adds the `fencekit_registry` and
`fencekit_plugin` fixtures, and the option `--fencekit-max-examples N`, which raises the
budget of every kit check that does not set its own.

Why here: pytest rewrites assertions only in test modules, conftests and modules registered
before they are imported; pytest loads this module (the `pytest11` entry point of every
fencekit install) before any test imports the kit.

It imports nothing heavy (no hypothesis, numpy or plugin: pytest imports it in every test run
of anyone who has fencekit installed) and does nothing until a test uses a fixture or the kit,
but for what importing fencekit always does: switch off OpenVINO's and onnxruntime's usage
telemetry in the process environment (`fencekit.LIBRARY_OPT_OUTS`).
Turn it off with `pytest -p no:fencekit` (or PYTEST_DISABLE_PLUGIN_AUTOLOAD=1).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from fencekit.registry import Registry

pytest.register_assert_rewrite("fencekit.testing")

EXAMPLES_ENV = "FENCEKIT_MAX_EXAMPLES"  # the kit's fencekit.testing.EXAMPLES_ENV


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("fencekit", "fencekit conformance kit")
    group.addoption(
        "--fencekit-max-examples",
        type=int,
        default=None,
        metavar="N",
        help="examples per fencekit.testing check that sets no max_examples (default: the "
        f"kit's modest budget; also ${EXAMPLES_ENV})",
    )


def pytest_configure(config: pytest.Config) -> None:
    examples = config.getoption("fencekit_max_examples", None)
    if examples is not None:
        os.environ[EXAMPLES_ENV] = str(examples)


@pytest.fixture
def fencekit_registry() -> Registry:
    """A fresh registry of every installed plugin (FENCEKIT_LOAD_PLUGINS does not apply)."""
    from fencekit.testing import installed_registry

    return installed_registry()


@pytest.fixture
def fencekit_plugin(fencekit_registry: Registry) -> Callable[..., Any]:
    """`fencekit_plugin(kind, name, settings)`: a plugin built as a config would build it."""
    from fencekit.testing import build_plugin

    def build(kind: str, name: str, settings: dict[str, Any] | None = None) -> Any:
        return build_plugin(kind, name, settings, registry=fencekit_registry)

    return build
