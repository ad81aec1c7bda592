"""Fault drill: inject each fault into a real replay and time how long STOP takes.

The scene is the shared empty-room frame replayed at 10 fps through the real model,
so the cell is empty (NORMAL) until the fault strikes. The time is measured from
the moment the injected fault first acts to the moment the robot backend receives
STOP (a STOP command or a direct halt).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import yaml

from fencekit.config import parse_config
from fencekit.pipeline import Pipeline, build_stages
from fencekit.registry import load_registry
from fencekit.types import Command, Detection, Mode

DRILLS: list[tuple[dict[str, Any], dict[str, Any]]] = [
    ({"stage": "source", "kind": "eof", "at_frame": 20}, {}),
    ({"stage": "source", "kind": "stall", "at_frame": 20, "seconds": 0.6}, {"watchdog_s": 0.3}),
    ({"stage": "source", "kind": "disconnect", "at_frame": 20}, {}),
    ({"stage": "source", "kind": "bad_shape", "at_frame": 20}, {}),
    ({"stage": "source", "kind": "bad_dtype", "at_frame": 20}, {}),
    ({"stage": "source", "kind": "empty", "at_frame": 20}, {}),
    ({"stage": "source", "kind": "stale", "at_frame": 20}, {"max_frame_age_s": 0.5}),
    ({"stage": "detector", "kind": "raise", "at_frame": 20}, {}),
    ({"stage": "detector", "kind": "nan", "at_frame": 20}, {}),
    ({"stage": "detector", "kind": "inf", "at_frame": 20}, {}),
    ({"stage": "detector", "kind": "wrong_type", "at_frame": 20}, {}),
    ({"stage": "detector", "kind": "slow", "at_frame": 20, "seconds": 0.6}, {"watchdog_s": 0.3}),
    ({"stage": "optimizer", "kind": "raise", "at_frame": 50}, {}),
    ({"stage": "optimizer", "kind": "nan", "at_frame": 50}, {}),
    ({"stage": "optimizer", "kind": "status", "at_frame": 50}, {}),
    ({"stage": "robot", "kind": "disconnect", "at_frame": 20}, {}),
    ({"stage": "robot", "kind": "raise", "at_frame": 50}, {}),
    ({"stage": "robot", "kind": "timeout", "at_frame": 50, "seconds": 0.6}, {"watchdog_s": 0.3}),
    ({"stage": "events", "kind": "disk_full", "at_frame": 20}, {}),
]


class StopClock:
    """Wraps a robot backend and notes every time it receives STOP."""

    def __init__(self, inner: Any):
        self.inner = inner
        self.stops: list[tuple[float, int | None]] = []
        self.received: list[tuple[float, Command]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def execute(self, command: Command) -> None:
        self.received.append((time.monotonic(), command))
        if command.mode == Mode.STOP:
            frame = command.frame_index if command.frame_index >= 0 else None
            self.stops.append((time.monotonic(), frame))
        self.inner.execute(command)

    def halt(self, reason: str) -> None:
        self.stops.append((time.monotonic(), None))
        self.inner.halt(reason)

    def first_after(self, onset: float | None) -> tuple[float, int | None] | None:
        if onset is None:
            return None
        return next(((t, f) for t, f in self.stops if t >= onset), None)


def drill(
    model: Path, empty_frame: Path, fault: dict[str, Any], safety: dict[str, Any], workdir: Path
) -> dict[str, Any]:
    config = parse_config(
        {
            "source": {"plugin": "images", "path": str(workdir / "scene"), "fps": 10},
            "detector": {"plugin": "yolov8-onnx", "model": str(model)},
            "robot": {"plugin": "log", "output": str(workdir / "robot.jsonl")},
            "telemetry": {"events": str(workdir / "events.jsonl"), "summary": False},
            "safety": safety,
            "runtime": {"capture_thread": False},
            "faults": {"inject": [fault]},
        },
        load_registry(),
    )
    stages = build_stages(config)
    clock = StopClock(stages.robot)
    stages.robot = clock
    results: list[Any] = []
    summary = Pipeline(config, stages=stages, on_frame=results.append, max_frames=80).run()
    onset = stages.frame_counter.onsets.get(f"{fault['stage']}:{fault['kind']}")
    causes = [f for r in results for f in r.faults]
    stop = clock.first_after(onset)
    return {
        "fault": f"{fault['stage']} {fault['kind']}",
        "time_to_stop_ms": None
        if onset is None or stop is None
        else round((stop[0] - onset) * 1e3, 2),
        "frames_to_stop": None if stop is None or stop[1] is None else stop[1] - fault["at_frame"],
        "cause": causes[0] if causes else summary["end"],
        "end": summary["end"],
    }


def run(model: Path, empty_frame: Path) -> list[dict[str, Any]]:
    rows = []
    for fault, safety in DRILLS:
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            write_scene(work, empty_frame, 80)
            rows.append(drill(model, empty_frame, fault, safety, work))
    return rows


def write_scene(work: Path, empty_frame: Path, frames: int) -> None:
    """work/scene/: `frames` copies of the empty-room frame, the replay every drill runs."""
    (work / "scene").mkdir()
    pixels = cv2.imread(str(empty_frame))
    if pixels is None:
        raise FileNotFoundError(f"cannot read {empty_frame}")
    for i in range(frames):
        cv2.imwrite(str(work / "scene" / f"{i:03d}.png"), pixels)


# --- adversity drills: plugins that misbehave in ways `faults:` cannot inject -------------

PERSON_LEFT = Detection(10.0, 50.0, 60.0, 300.0, 0.9)
"""A person in the left attention zone: the answer that would move the arm (SLOW)."""
AT = 20


class Adversary:
    """Wraps a stage; at its first call from frame AT on, it calls `act(real, *args)`."""

    def __init__(self, inner: Any, method: str, act: Any):
        self.inner, self.method, self.act = inner, method, act
        self.onset: float | None = None
        self.frame = self.struck = -1
        setattr(self, method, self._call)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def _call(self, *args: Any) -> Any:
        real = getattr(self.inner, self.method)
        if self.frame < AT or self.onset is not None:
            return real(*args)
        self.onset, self.struck = time.monotonic(), self.frame
        return self.act(real, *args)


def _stall_then_person(real: Any, frame: Any) -> list[Detection]:
    time.sleep(3.0)
    return [PERSON_LEFT]


def _slow_solve(real: Any, problem: Any) -> Any:
    time.sleep(0.5)
    return real(problem)


ADVERSITY: list[tuple[str, str, str, Any, dict[str, Any]]] = [
    (
        "detector stalls 3 s, then answers 'person'",
        "detector",
        "detect",
        _stall_then_person,
        {"watchdog_s": 0.3},
    ),
    (
        "detector returns x1 = '12.5'",
        "detector",
        "detect",
        lambda real, f: [Detection("12.5", 0, 10, 10, 0.9)],  # type: ignore[arg-type]
        {},
    ),
    ("detector returns None", "detector", "detect", lambda real, f: None, {}),
    (
        "detector returns x1 = 10**400",
        "detector",
        "detect",
        lambda real, f: [Detection(10**400, 0, 10, 10, 0.9)],
        {},
    ),
    (
        "detector returns score 1.5",
        "detector",
        "detect",
        lambda real, f: [Detection(0, 0, 10, 10, 1.5)],
        {},
    ),
    (
        "detector returns a box outside the frame",
        "detector",
        "detect",
        lambda real, f: [Detection(5000, 0, 6000, 10, 0.9)],
        {},
    ),
    ("zoner returns None", "zoner", "zones", lambda real, *a: None, {}),
    ("policy returns a str", "policy", "decide", lambda real, *a: "normal", {}),
    ("robot poll returns a dict", "robot", "poll", lambda real, now: {"t": now}, {}),
    ("optimizer 0.5 s over a 0.3 s bound", "optimizer", "solve", _slow_solve, {"watchdog_s": 0.3}),
]


def adversity_drill(
    workdir: Path, model: Path, stage: str, method: str, act: Any, safety: dict[str, Any]
) -> dict[str, Any]:
    config = parse_config(
        {
            "source": {"plugin": "images", "path": str(workdir / "scene"), "fps": 10},
            "detector": {"plugin": "yolov8-onnx", "model": str(model)},
            "robot": {"plugin": "log", "output": str(workdir / "robot.jsonl")},
            "telemetry": {"summary": False},
            "safety": safety,
            "runtime": {"capture_thread": False},
        },
        load_registry(),
    )
    stages = build_stages(config)
    clock = StopClock(stages.robot)
    stages.robot = clock
    target = stages.controller.solver if stage == "optimizer" else getattr(stages, stage)
    adversary = Adversary(clock.inner if stage == "robot" else target, method, act)
    if stage == "robot":
        clock.inner = adversary
    elif stage == "optimizer":
        stages.controller.solver = adversary
    else:
        setattr(stages, stage, adversary)
    results: list[Any] = []

    def on_frame(result: Any) -> None:
        results.append(result)
        adversary.frame = result.frame.index + 1

    adversary.frame = 0
    Pipeline(config, stages=stages, on_frame=on_frame, max_frames=80).run()
    stop = clock.first_after(adversary.onset)
    onset, struck = adversary.onset or 0.0, adversary.struck
    moves = [
        c
        for t, c in clock.received
        if c.mode != Mode.STOP and t > onset and c.frame_index <= struck
    ]
    causes = [f for r in results for f in r.faults]
    return {
        "time_to_stop_ms": None
        if stop is None or adversary.onset is None
        else round((stop[0] - adversary.onset) * 1e3, 2),
        "stale_moves": len(moves),
        "cause": causes[0] if causes else "",
    }


def signal_drill(workdir: Path, model: Path) -> dict[str, float]:
    """`fencekit run` with an 8 s detector stall, then SIGTERM: time to halt and to exit."""
    scene = workdir / "scene"
    audit, robot = workdir / "audit.jsonl", workdir / "sig-robot.jsonl"
    config = workdir / "sig.yaml"
    stall = {"stage": "detector", "kind": "slow", "at_frame": 5, "seconds": 8}
    config.write_text(
        yaml.safe_dump(
            {
                "source": {"plugin": "images", "path": str(scene), "fps": 10},
                "detector": {"plugin": "yolov8-onnx", "model": str(model)},
                "robot": {"plugin": "log", "output": str(robot)},
                "telemetry": {"audit": str(audit), "summary": False},
                "safety": {"watchdog_s": 0.3},
                "faults": {"inject": [stall]},
            }
        )
    )
    cmd = [sys.executable, "-m", "fencekit", "-q", "run", str(config), "--realtime"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait(lambda: audit.exists() and "gave no answer" in audit.read_text(), 120)
        time.sleep(0.3)
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _wait(lambda: "signal SIGTERM" in robot.read_text(), 10)
        halted = time.monotonic() - sent
        proc.wait(timeout=10)
        exited = time.monotonic() - sent
    finally:
        proc.kill()
    return {"halt_s": round(halted, 3), "exit_s": round(exited, 3)}


def _wait(condition: Any, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError("the drill's run did not get there")
        time.sleep(0.005)


def main() -> None:
    """python -m fencekit_tools.bench.faults MODEL EMPTY_FRAME: the adversity drills."""
    model, empty_frame = Path(sys.argv[1]), Path(sys.argv[2])
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        write_scene(work, empty_frame, 200)
        for name, stage, method, act, safety in ADVERSITY:
            print(f"{name}: {adversity_drill(work, model, stage, method, act, safety)}", flush=True)
        signals = [signal_drill(work, model) for _ in range(2)]
        print(f"SIGTERM during an 8 s detector stall: {signals}", flush=True)


if __name__ == "__main__":
    main()
