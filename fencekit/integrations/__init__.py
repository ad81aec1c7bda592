"""The integrations a config asks for, as frame observers (fencekit.observers).

One integration, one module, one pip extra of the same name (hypothesis' `extra/` layout):
each module imports its library, the core never imports the module unless the config names
it. Every integration watches the run from its own thread: it may make the cell stricter
(`RunContext.hold_stop`), never release it, and it cannot slow the control loop.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fencekit.config import Config
    from fencekit.observers import FrameObserver, RunContext


def observers_for(config: Config) -> list[FrameObserver]:
    """The observers the config's `telemetry` section names, built (none opened yet)."""
    observers: list[FrameObserver] = []
    telemetry = config.telemetry
    if telemetry.metrics is not None:
        from fencekit.integrations.metrics import MetricsObserver

        observers.append(MetricsObserver(config))
    if telemetry.mqtt is not None:
        from fencekit.integrations.mqtt import MqttEvents

        observers.append(MqttEvents(telemetry.mqtt))
    if telemetry.opcua is not None:
        from fencekit.integrations.opcua import OpcUaCell

        observers.append(OpcUaCell(telemetry.opcua))
    if config.telemetry.mcap is not None:
        from fencekit.integrations.mcap import McapRecorder

        observers.append(McapRecorder(config.telemetry.mcap))
    return observers


def zone_names(run: RunContext, log: logging.Logger) -> list[str]:
    """The zones the first camera's zoner draws, so a publisher can show each one empty
    before anyone enters it (a zoner without a layout: zones appear as they are hit)."""
    width = int(getattr(run.source, "width", 0) or 1280)
    height = int(getattr(run.source, "height", 0) or 720)
    try:
        return [str(name) for name in run.zoner.layout(width, height)]
    except Exception as exc:
        log.warning("the zoner has no layout (%s); zones appear as they are hit", exc)
        return []
