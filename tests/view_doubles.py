"""Shared by the view, hub, browser, progress and fleet-metrics tests: a scenario config of a
person walking through every zone, a pipeline with its views fed from on_frame, and a plain HTTP
request that shows the status, headers and body whatever they are."""

from __future__ import annotations

import dataclasses
import http.client
import urllib.parse
from pathlib import Path
from typing import Any

from fencekit.config import Config, parse_config
from fencekit.pipeline import FrameResult, Pipeline
from fencekit.registry import load_registry
from fencekit.views.hub import Views

TOKEN = "a-test-token-0123456789"
WALK = [  # in from the left, 1 s in the critical band, out to the right
    [0.2, -60, 200],
    [0.8, 100, 200],
    [1.2, 320, 200],
    [2.2, 320, 200],
    [2.8, 700, 200],
]


def scenario(
    tmp_path: Path,
    *,
    fps: float = 20,
    duration: float = 4.0,
    size: tuple[int, int] = (640, 360),
    walk: list[list[float]] = WALK,
    t_buffer_s: float = 0.5,
    inject: list[dict[str, Any]] | None = None,
    **telemetry: Any,
) -> Config:
    """A person walking through every zone; simulated detector; the log robot."""
    data = {
        "source": {
            "plugin": "scenario",
            "people": [{"size": [120, 300], "path": walk}],
            "width": size[0],
            "height": size[1],
            "fps": fps,
            "duration": duration,
        },
        "detector": "simulated",
        "policy": {"plugin": "paper", "t_buffer_s": t_buffer_s, "stop_release_s": 0.25},
        "robot": {"plugin": "log", "output": str(tmp_path / "robot.jsonl")},
        "telemetry": {"summary": False, **telemetry},
        "safety": {"watchdog_s": 1.0},
        "faults": {"inject": inject or []},
    }
    return parse_config(data, load_registry())


def watched(config: Config, realtime: bool = False) -> tuple[Pipeline, Views]:
    """A pipeline and the views its telemetry section asks for, fed from its on_frame hook
    (the pipeline itself gets none), so they outlive the run for the test to ask."""
    without = config.telemetry.model_copy(update={"web": None, "video": None})
    pipeline = Pipeline(dataclasses.replace(config, telemetry=without), realtime=realtime)
    views = Views(
        config.telemetry,
        pipeline.stages.zoner,
        pipeline.stages.source,
        pipeline.counts,
    )
    pipeline.on_frame = views.publish
    return pipeline, views


def decisions(results: list[FrameResult]) -> list[tuple[Any, ...]]:
    return [
        (r.frame.index, str(r.decision.mode), r.decision.reason, r.command and r.command.as_dict())
        for r in results
    ]


def recorded(pipeline: Pipeline) -> list[FrameResult]:
    """Collect every result the loop produced, before it reaches the views."""
    results: list[FrameResult] = []
    forward = pipeline.on_frame

    def on_frame(result: FrameResult) -> None:
        results.append(result)
        if forward is not None:
            forward(result)

    pipeline.on_frame = on_frame
    return results


def request(url: str, method: str = "GET", headers: dict[str, str] | None = None):
    parts = urllib.parse.urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=5)
    conn.request(
        method, parts.path + (f"?{parts.query}" if parts.query else ""), headers=headers or {}
    )
    response = conn.getresponse()
    body = response.read()
    conn.close()
    return response.status, dict(response.getheaders()), body
