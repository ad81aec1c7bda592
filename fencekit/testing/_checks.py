"""What every conformance check shares: the budget, the hypothesis run, the failure message.

Each check (one module per plugin kind: _zoner, _policy, _robot, _detector, _tracker) is a
plain function a plugin author calls from a test. It runs hypothesis itself (a modest budget
by default; `max_examples=` or FENCEKIT_MAX_EXAMPLES raises it) and fails with an
AssertionError that names the plugin, the broken rule and the (shrunk) input. The rules are
the stage Protocols' contracts (fencekit/types.py); the output checks are the pipeline's own
(fencekit/contracts.py), so a plugin that passes here is not a fault there.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from fencekit.contracts import ContractViolation, show
from fencekit.testing._plugins import describe

EXAMPLES_ENV = "FENCEKIT_MAX_EXAMPLES"
DEFAULT_EXAMPLES = {"zoner": 40, "policy": 40, "detector": 10, "robot": 5, "tracker": 40}
"""Per check: enough to find the usual mistakes in a second or two on a small machine."""


def _budget(max_examples: int | None, kind: str) -> int:
    if max_examples is not None:
        return max(int(max_examples), 1)
    raw = os.environ.get(EXAMPLES_ENV, "").strip()
    return max(int(raw), 1) if raw else DEFAULT_EXAMPLES[kind]


_QUIET = [
    HealthCheck.too_slow,
    HealthCheck.data_too_large,
    HealthCheck.filter_too_much,
    HealthCheck.large_base_example,
]


_PHASES = [Phase.explicit, Phase.reuse, Phase.generate, Phase.target, Phase.shrink]
"""Hypothesis's phases but `explain`, which can take longer than all the others together."""


def _run(body: Callable[[Any], None], strategy: st.SearchStrategy[Any], examples: int) -> None:
    """Run `body` on `examples` values of `strategy`; hypothesis shrinks the first failure."""
    test = settings(
        max_examples=examples,
        deadline=None,
        suppress_health_check=_QUIET,
        report_multiple_bugs=False,
        phases=_PHASES,
    )(given(strategy)(body))
    test()


class _Text:
    """A message part built only when a rule breaks (building every one is slow)."""

    def __init__(self, build: Callable[[], str]):
        self.build = build

    def __str__(self) -> str:
        return self.build()


Call = str | _Text


def _broke(who: str, rule: str, call: Call, detail: str) -> str:
    return f"{who} breaks the rule: {rule}\n  input: {call}\n  {detail}"


def _call(who: str, rule: str, call: Call, fn: Callable[..., Any], *args: Any) -> Any:
    try:
        return fn(*args)
    except Exception as exc:
        detail = f"raised {type(exc).__name__}: {show(str(exc), 300)}"
        raise AssertionError(_broke(who, rule, call, detail)) from exc


def _contract(who: str, rule: str, call: Call, check: Callable[..., Any], *args: Any) -> None:
    try:
        check(*args)
    except ContractViolation as exc:
        raise AssertionError(_broke(who, rule, call, f"got {exc}")) from None


def _instance(obj: Any, method: str, kind: str) -> Any:
    """A plugin instance, or one built from a zero-argument factory."""
    if hasattr(obj, method) and not isinstance(obj, type):
        return obj
    if callable(obj):
        built = obj()
        if not hasattr(built, method):
            raise TypeError(f"{kind} factory {obj!r} built {built!r}, which has no {method}()")
        return built
    raise TypeError(f"expected a {kind} (with {method}()) or a factory of one, got {obj!r}")


def _factory(obj: Any, method: str, kind: str) -> Callable[[], Any]:
    if hasattr(obj, method) and not isinstance(obj, type):
        raise TypeError(
            f"check_{kind} needs a factory (a {kind} keeps state between calls, so each example "
            f"starts a fresh one), e.g. plugin_factory({kind!r}, NAME) or a class"
        )
    if not callable(obj):
        raise TypeError(f"expected a factory of {kind}s, got {obj!r}")
    return obj


def _who(obj: Any, kind: str, name: str | None, factory: Any = None) -> str:
    if name:
        return describe(obj, kind, name)
    label = getattr(factory, "fencekit_label", None)
    return label if isinstance(label, str) else describe(obj, kind)
