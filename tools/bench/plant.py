"""What a plant's systems see of a cell, and what watching costs the control loop.

Two numbers per integration, with a live counterpart attached:

- the OPC UA Mode-change latency: from the decision (the moment the control thread hands the
  frame's result to the observers) to an asyncua client in another process, subscribed to
  `Cell.Mode` with a 10 ms publishing interval and a 0 ms sampling interval (asyncua samples
  every 50 ms unless asked for less); the same for MQTT, from the decision to a paho
  subscriber of `<prefix>/events` in another process;
- what each integration's `observe()` costs the control thread per frame (p50, p99).

A scripted scene (640x360 at 30 fps, a person stepping in and out of the critical zone every
`--period` seconds, the simulated detector, the log robot) runs paced at its frame rate with
both integrations on. Clocks: both processes read `time.time()` on the same machine.

Run: `python -m fencekit_tools.bench.plant [--changes N] [--out docs/measurements/plant-DATE.md]`
(needs the `mqtt` and `opcua` extras and /usr/sbin/mosquitto). `client URL` runs the OPC UA
client alone (the tests use it): JSON lines on stdout, `stop` on stdin calls RequestStop.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import os
import queue
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from .common import cpu_name

FPS = 30.0
WIDTH, HEIGHT = 640, 360


# --- the OPC UA client (its own process) ---------------------------------------------------


async def _client(url: str, period_ms: float) -> None:
    from asyncua import Client, ua

    def say(**fields: Any) -> None:
        print(json.dumps(fields), flush=True)

    class Changes:
        def datachange_notification(self, node: Any, value: Any, data: Any) -> None:
            stamp = data.monitored_item.Value.SourceTimestamp
            say(event="mode", value=value, t=time.time(), source=stamp and stamp.timestamp())

    async with Client(url, timeout=10) as client:
        idx = await client.get_namespace_index("urn:fencekit:cell")
        cell = client.get_node(f"ns={idx};s=Cell")
        children = [(await child.read_browse_name()).Name for child in await cell.get_children()]
        mode = client.get_node(f"ns={idx};s=Cell.Mode")
        attempts = {
            "Mode": ua.Variant(0, ua.VariantType.Int32),
            "Reason": ua.Variant("released", ua.VariantType.String),
            "SpeedOverride": ua.Variant(1.0, ua.VariantType.Double),
            "Heartbeat": ua.Variant(7, ua.VariantType.UInt32),
            "Faults": ua.Variant([], ua.VariantType.String),
        }
        writes = {}
        for name, value in attempts.items():  # a client that tries to release the cell
            try:
                await client.get_node(f"ns={idx};s=Cell.{name}").write_value(ua.DataValue(value))
                writes[name] = "Good"
            except ua.UaStatusCodeError as exc:
                writes[name] = type(exc).__name__
        say(event="ready", children=sorted(children), writes=writes)
        subscription = await client.create_subscription(period_ms, Changes())
        await subscription.subscribe_data_change(mode, sampling_interval=ua.Double(0.0))
        say(event="subscribed")
        lines: asyncio.Queue[str] = asyncio.Queue()
        loop = asyncio.get_running_loop()
        threading.Thread(
            target=lambda: (
                [loop.call_soon_threadsafe(lines.put_nowait, x) for x in sys.stdin]
                + [loop.call_soon_threadsafe(lines.put_nowait, "")]
            ),
            daemon=True,
        ).start()
        while (line := await lines.get()) != "":
            if line.strip() == "stop":
                await cell.call_method(f"{idx}:RequestStop")
                say(event="called")


def client_main(url: str, period_ms: float = 10.0) -> None:
    asyncio.run(_client(url, period_ms))


class ClientProcess:
    """`python -m fencekit_tools.bench.plant client URL`, its JSON lines read on a thread."""

    def __init__(self, url: str):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "fencekit_tools.bench.plant", "client", url],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[dict[str, Any]] = queue.Queue()
        self.seen: list[dict[str, Any]] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(json.loads(line))
        self.lines.put({"event": "exit"})

    def wait_for(self, event: str, timeout: float, since: int = 0, **match: Any) -> dict[str, Any]:
        """The first `event` (with fields `match`) the client said at or after line `since`."""
        deadline = time.monotonic() + timeout
        for got in self.seen[since:]:
            if got["event"] == event and match.items() <= got.items():
                return got
        while True:
            left = deadline - time.monotonic()
            try:
                got = self.lines.get(timeout=max(left, 0.0))
            except queue.Empty:
                raise TimeoutError(f"no {event} {match} within {timeout} s") from None
            self.seen.append(got)
            if got["event"] == "exit":
                raise RuntimeError(f"the OPC UA client ended: {self.stderr()}")
            if got["event"] == event and match.items() <= got.items():
                return got

    def drain(self) -> list[dict[str, Any]]:
        """Everything the client said so far (after it ended: all of it)."""
        while True:
            try:
                self.seen.append(self.lines.get_nowait())
            except queue.Empty:
                return self.seen

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def stderr(self) -> str:
        if self.proc.poll() is None:
            return ""
        assert self.proc.stderr is not None
        return self.proc.stderr.read()[-2000:]

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


# --- the bench -------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_listening(port: int, timeout: float) -> None:
    """Until something accepts connections on 127.0.0.1:`port` (the server has started)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing listens on 127.0.0.1:{port}") from None
            time.sleep(0.05)


class Stamps:
    """The first observer: notes when each mode change was handed to the observers."""

    name = "stamps"

    def __init__(self) -> None:
        self.changes: list[tuple[int, float]] = []
        self._last: int | None = None

    def start(self, run: Any) -> None: ...
    def close(self) -> None: ...

    def observe(self, result: Any) -> None:
        mode = int(result.decision.mode)
        if mode != self._last:
            self._last = mode
            self.changes.append((mode, time.time()))


class Timed:
    """Wraps an observer and times its `observe` on the control thread."""

    def __init__(self, inner: Any):
        self.inner = inner
        self.name = inner.name
        self.ns: list[int] = []

    def start(self, run: Any) -> None:
        self.inner.start(run)

    def close(self) -> None:
        self.inner.close()

    def observe(self, result: Any) -> None:
        t0 = time.perf_counter_ns()
        self.inner.observe(result)
        self.ns.append(time.perf_counter_ns() - t0)


def _scene(changes: int, period: float) -> tuple[list[list[float]], float]:
    """A person stepping into the critical zone and out of the frame every `period` s."""
    path: list[list[float]] = []
    t = 1.0
    for _ in range(changes // 2 + 1):
        path += [[t, -200, 200], [t + 0.01, 320, 200], [t + period, 320, 200]]
        path += [[t + period + 0.01, -200, 200]]
        t += 2 * period + 1.2  # the paper's policy holds STOP for 1 s after the person left
    return path, t + 1.0


def _mosquitto(folder: Path, port: int) -> subprocess.Popen[bytes]:
    conf = folder / "mosquitto.conf"
    lines = [f"listener {port} 127.0.0.1", "allow_anonymous true", "persistence false"]
    if os.geteuid() == 0:
        lines.insert(0, "user root")
    conf.write_text("\n".join(lines) + "\n")
    proc = subprocess.Popen(
        ["/usr/sbin/mosquitto", "-c", str(conf)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    for _ in range(200):
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return proc
        except OSError:
            time.sleep(0.05)
    raise RuntimeError("mosquitto did not listen")


def _mqtt_listener(port: int, prefix: str) -> tuple[Any, list[tuple[str, float]]]:
    import paho.mqtt.client as paho

    got: list[tuple[str, float]] = []
    client = paho.Client(paho.CallbackAPIVersion.VERSION2)

    def on_message(client: Any, userdata: Any, msg: Any) -> None:
        body = json.loads(msg.payload)
        if body.get("type") == "mode":
            got.append((body["after"], time.time()))

    client.on_message = on_message
    client.connect("127.0.0.1", port)
    client.subscribe(f"{prefix}/events", qos=1)
    client.loop_start()
    return client, got


def _pairs(decided: list[tuple[int, float]], seen: list[tuple[int, float]]) -> list[float]:
    """Latency (ms) of each decided change the client saw, matched in order by value."""
    out, j = [], 0
    for value, t in decided:
        while j < len(seen) and seen[j][0] != value:
            j += 1
        if j == len(seen):
            break
        out.append((seen[j][1] - t) * 1e3)
        j += 1
    return out


def _stats(values: list[float]) -> dict[str, float]:
    arr = np.asarray(values, dtype=float)
    return {
        "p50": round(float(np.percentile(arr, 50)), 3),
        "p90": round(float(np.percentile(arr, 90)), 3),
        "max": round(float(arr.max()), 3),
        "n": int(arr.size),
    }


def bench(changes: int, period: float) -> dict[str, Any]:
    from fencekit.config import parse_config
    from fencekit.integrations import observers_for
    from fencekit.pipeline import Pipeline
    from fencekit.registry import load_registry

    names = {"normal": 0, "slow": 1, "stop": 2}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        port, ua_port, prefix = free_port(), free_port(), "bench/cell"
        broker = _mosquitto(folder, port)
        path, duration = _scene(changes, period)
        config = parse_config(
            {
                "source": {
                    "plugin": "scenario",
                    "duration": duration,
                    "fps": FPS,
                    "width": WIDTH,
                    "height": HEIGHT,
                    "people": [{"size": [80, 200], "path": path}],
                },
                "detector": {"plugin": "simulated"},
                "robot": {"plugin": "log", "output": str(folder / "robot.jsonl")},
                "safety": {"watchdog_s": 30},
                "telemetry": {
                    "summary": False,
                    "mqtt": {"port": port, "topic_prefix": prefix},
                    "opcua": {"port": ua_port},
                },
            },
            load_registry(),
        )
        mqtt, opcua = (Timed(o) for o in observers_for(config))
        stamps = Stamps()
        gate = threading.Event()
        pipeline = Pipeline(config, realtime=True, observers=[stamps, mqtt, opcua])
        source = pipeline.stages.source
        read = source.read

        def gated_read() -> Any:
            gate.wait()
            return read()

        source.read = gated_read  # type: ignore[method-assign]
        run = threading.Thread(target=pipeline.run)
        run.start()
        listener, mqtt_seen = _mqtt_listener(port, prefix)
        wait_listening(ua_port, 60)
        client = ClientProcess(f"opc.tcp://127.0.0.1:{ua_port}/")
        try:
            client.wait_for("subscribed", 60)
            gate.set()
            run.join(duration * 3 + 60)
        finally:
            pipeline.request_stop("bench over")
            gate.set()
            run.join(30)
            client.close()
            time.sleep(0.2)  # the reader thread takes the client's last lines
            listener.disconnect()
            listener.loop_stop()
            broker.terminate()
            broker.wait(10)
        client.drain()
        ua_seen = [(int(e["value"]), e["t"]) for e in client.seen if e["event"] == "mode"]
        decided = stamps.changes[1:]  # the first is the initial value, not a change
        return {
            "date": dt.date.today().isoformat(),
            "cpu": cpu_name(),
            "cores": os.cpu_count(),
            "load": [round(x, 2) for x in os.getloadavg()],
            "changes": len(decided),
            "frames": pipeline.stats.frames,
            "opcua_latency_ms": _stats(_pairs(decided, ua_seen[1:])),
            "mqtt_latency_ms": _stats(
                _pairs(decided, [(names[m], t) for m, t in mqtt_seen if m in names][1:])
            ),
            "observe_ms": {
                "mqtt": _stats([n / 1e6 for n in mqtt.ns]),
                "opcua": _stats([n / 1e6 for n in opcua.ns]),
            },
            "dropped": {"mqtt": mqtt.inner.dropped, "opcua": opcua.inner.dropped},
        }


def report(result: dict[str, Any], command: str) -> str:
    rows = [
        ("OPC UA: decision to client (`Cell.Mode` data change), ms", "opcua_latency_ms", "<= 100"),
        ("MQTT: decision to subscriber (`<prefix>/events`), ms", "mqtt_latency_ms", "-"),
        ("`observe()` on the control thread, MQTT, ms", ("observe_ms", "mqtt"), "<= 0.1"),
        ("`observe()` on the control thread, OPC UA, ms", ("observe_ms", "opcua"), "<= 0.1"),
    ]
    table = [
        "| what | p50 | p90 | max | n | target (p50) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for label, key, target in rows:
        got = result[key] if isinstance(key, str) else result[key[0]][key[1]]
        table.append(
            f"| {label} | {got['p50']} | {got['p90']} | {got['max']} | {got['n']} | {target} |"
        )
    rendered = "\n".join(table)
    return f"""# Plant integrations: decision-to-client latency and per-frame cost, {result["date"]}

Measured by `{command}` (tools/bench/plant.py) on {result["cpu"]}
({result["cores"]} cores, load average {result["load"]} at the end: shared with other work).
{result["frames"]} frames at {FPS:g} fps, paced, with {result["changes"]} mode changes; a real
mosquitto and an asyncua client in another process attached the whole time.

{rendered}

Results dropped by the observers' bounded queues: MQTT {result["dropped"]["mqtt"]}, OPC UA
{result["dropped"]["opcua"]}.

How: a first observer stamps `time.time()` when each mode change is handed to the observers;
the OPC UA client (subscription publishing interval 10 ms, sampling interval 0: asyncua's
default would sample every 50 ms) and the MQTT subscriber stamp `time.time()` on arrival,
and the n-th decided change is matched with the n-th change of the same value the client saw.
`observe()` is timed around each integration's call on the control thread; its work (JSON,
paho, asyncua's writes and subscriptions) runs on their own threads, which still share the
two cores and the GIL with the loop. `put_nowait` itself never waits for the consumer, so a
max far above the p90 is one frame where the control thread waited for the GIL.
"""


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m fencekit_tools.bench.plant")
    sub = parser.add_subparsers(dest="what")
    client = sub.add_parser("client", help="the OPC UA client alone (JSON lines on stdout)")
    client.add_argument("url")
    client.add_argument("--period-ms", type=float, default=10.0)
    parser.add_argument("--changes", type=int, default=20, help="mode changes to time")
    parser.add_argument("--period", type=float, default=0.6, help="seconds in the zone")
    parser.add_argument("--out", type=Path, help="write the Markdown report here")
    args = parser.parse_args(argv)
    if args.what == "client":
        client_main(args.url, args.period_ms)
        return
    result = bench(args.changes, args.period)
    print(json.dumps(result, indent=2))
    if args.out is not None:
        command = "python -m fencekit_tools.bench.plant " + " ".join(argv or sys.argv[1:])
        args.out.write_text(report(result, command.strip()))


if __name__ == "__main__":
    main()
