"""An operator's Ctrl-C or SIGTERM ends `fencekit run` with STOP, flushed logs and exit 0.

With the real runtimes loaded and an inference in flight on the perception worker, the
process used to abort as it exited ("terminate called without an active exception", exit
134: 6 of 6 Ctrl-C and 3 of 6 SIGTERM on onnxruntime). The run now lets the interrupted
inference finish before the interpreter tears the runtime down. Each case here is 10 runs
of the shared video, signalled at a random moment once frames are being decided.
"""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import yaml
from conftest import shared_path

RUNS = 10
RUNTIMES = {
    "onnxruntime": ("yolov8n_int8.onnx", "onnxruntime"),
    "openvino": ("yolov8n_f32.onnx", "openvino"),
}


def one_stopped_run(folder: Path, model: Path, runtime: str, sig: signal.Signals, seed: int):
    folder.mkdir()
    events, audit, robot = folder / "events.jsonl", folder / "audit.jsonl", folder / "robot.jsonl"
    config = folder / "config.yaml"
    video = shared_path("video", "one-by-one-person-detection.mp4")
    config.write_text(
        yaml.safe_dump(
            {
                "source": {"plugin": "video", "path": str(video)},
                "detector": {"plugin": "yolov8-onnx", "model": str(model), "runtime": runtime},
                "robot": {"plugin": "log", "output": str(robot)},
                "telemetry": {"events": str(events), "audit": str(audit), "summary": False},
            }
        )
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "fencekit", "-q", "run", str(config)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        # a run started as a shell background job inherits SIG_IGN for SIGINT: reset it
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 120
        while not events.exists() or events.read_text().count("\n") < 3:
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "no frame decided within 120 s"
            time.sleep(0.02)
        time.sleep(random.Random(seed).uniform(0.0, 0.3))  # inside some inference
        proc.send_signal(sig)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    stderr = proc.communicate()[1]
    lines = [json.loads(line) for line in robot.read_text().splitlines() if line.strip()]
    commands = [line["command"] for line in lines if "command" in line]
    last_record = json.loads(audit.read_text().splitlines()[-1])
    return proc.returncode, stderr, commands[-1], last_record


@pytest.mark.shared
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
@pytest.mark.parametrize("runtime", list(RUNTIMES))
def test_a_signal_mid_inference_ends_with_stop_logs_and_exit_0_every_time(tmp_path, runtime, sig):
    if runtime == "openvino":
        pytest.importorskip("openvino", reason="the openvino extra is not installed")
    name, runtime_setting = RUNTIMES[runtime]
    model = shared_path("models", name)
    with ThreadPoolExecutor(2) as pool:  # two at a time: a loaded machine, as in a cell PC
        outcomes = list(
            pool.map(
                lambda i: one_stopped_run(tmp_path / f"run{i}", model, runtime_setting, sig, i),
                range(RUNS),
            )
        )
    for code, stderr, last_command, last_record in outcomes:
        assert code == 0, f"exit {code}: {stderr[-2000:]}"
        assert "terminate called" not in stderr and "Traceback" not in stderr, stderr[-2000:]
        assert last_command["mode"] == "stop", last_command
        assert last_command["reason"] == f"run ended: signal {sig.name}", last_command
        assert last_record["kind"] == "end" and last_record["reason"] == f"signal {sig.name}"
