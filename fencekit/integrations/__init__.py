"""The integrations a config asks for, as frame observers (fencekit.observers).

One integration, one module, one pip extra of the same name (hypothesis' `extra/` layout):
each module imports its library, the core never imports the module unless the config names
it. Every integration watches the run from its own thread: it may make the cell stricter
(`RunContext.hold_stop`), never release it, and it cannot slow the control loop.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fencekit.config import Config
    from fencekit.observers import FrameObserver


def observers_for(config: Config) -> list[FrameObserver]:
    """The observers the config's `telemetry` section names, built (none opened yet)."""
    observers: list[FrameObserver] = []
    if config.telemetry.metrics is not None:
        from fencekit.integrations.metrics import MetricsObserver

        observers.append(MetricsObserver(config))
    return observers
