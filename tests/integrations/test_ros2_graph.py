"""fencekit on the ROS 2 graph: an independent DDS implementation hears the decision as ROS 2
typed messages, the heartbeat ends when fencekit dies, and by default nothing leaves the machine.

The listener is eProsima Fast DDS (ROS 2's default middleware; Debian's libfastrtps 2.9),
compiled here from tests/fastdds_listener.cpp, with the ROS 2 message layouts written there
by hand from the .msg definitions: it shares no code with fencekit's Cyclone DDS publisher.
No ROS 2 distribution runs here, so rclcpp/rclpy themselves are not what listens.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import example, given
from hypothesis import strategies as st

from fencekit.config import MotionConfig, parse_config
from fencekit.errors import ConfigError
from fencekit.integrations.ros2 import (
    NO_DECISION,
    TOPICS,
    Ros2Config,
    dds_topic,
    dds_type,
    speed_override,
    wire_state,
)
from fencekit.results import FrameResult
from fencekit.types import Command, Decision, Frame, Mode, RobotState, StageFault

pytest.importorskip(
    "cyclonedds", reason="the ros2 extra is not installed: pip install -e '.[ros2]'"
)

HERE = Path(__file__).parents[1]  # tests/, where the C++ sources live
LISTENER_SOURCE = HERE / "fastdds_listener.cpp"
CAMERA_SOURCE = HERE / "fastdds_camera.cpp"
DOMAIN_BASE = 100 + os.getpid() % 60
"""ROS domains for this run's tests (others running on the machine use other domains)."""
LIBRARIES = ("-lfastrtps", "-lfastcdr")
CDR_LE = 0x0001
"""RTPS encapsulation id of plain (XCDR1) little-endian CDR, what rmw writes."""
MARGIN_S = 0.5
"""Slack for a 2-core machine under load, on top of the heartbeat period."""
NAMESPACE = "/fencekit"
MOTION = MotionConfig()

RUN = "import sys; from fencekit.cli import main; sys.argv[0] = 'fencekit'; main()"


def topic(name: str) -> str:
    return dds_topic(f"{NAMESPACE}/{name}")


# -- the independent listener ----------------------------------------------------------------


@pytest.fixture(scope="module")
def dds_programs(tmp_path_factory) -> dict[str, Path]:
    """The Fast DDS listener and camera, built once, side by side (about 10 s with -O0)."""
    compiler = shutil.which("g++")
    if compiler is None or not Path("/usr/include/fastdds").is_dir():
        pytest.skip("needs g++ and Debian's libfastrtps-dev (.ci/apt-packages-ros2.txt)")
    root = tmp_path_factory.mktemp("fastdds")
    builds = {
        name: subprocess.Popen(
            [compiler, "-std=c++17", "-O0", "-o", str(root / name), str(source), *LIBRARIES]
        )
        for name, source in (("listener", LISTENER_SOURCE), ("camera", CAMERA_SOURCE))
    }
    for name, build in builds.items():
        assert build.wait(timeout=240) == 0, f"building the Fast DDS {name} failed"
    return {name: root / name for name in builds}


@pytest.fixture(scope="module")
def listener_binary(dds_programs) -> Path:
    return dds_programs["listener"]


@pytest.fixture(scope="module")
def camera_binary(dds_programs) -> Path:
    return dds_programs["camera"]


class Listener:
    """A running Fast DDS listener; its JSON lines (`t` is CLOCK_MONOTONIC at receipt, the
    clock of this process's time.monotonic) gathered by a thread."""

    def __init__(self, binary: Path, domain: int, *where: str, netns: str | None = None):
        args = [f"{topic(name)}={ros_type}" for name, ros_type in TOPICS.items()]
        cmd = [str(binary), str(domain), *where, *args]
        if netns is not None:
            cmd = ["ip", "netns", "exec", netns, *cmd]
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self.lines: list[dict[str, Any]] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.wait_for(lambda lines: any("ready" in line for line in lines), "start")

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(json.loads(line))

    def wait_for(self, predicate, what: str, timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while not predicate(list(self.lines)):
            if time.monotonic() > end or self.proc.poll() is not None:
                err = self.proc.stderr.read() if self.proc.poll() is not None else ""
                raise AssertionError(f"listener: no {what} within {timeout} s {err}")
            time.sleep(0.05)

    def samples(self, name: str) -> list[dict[str, Any]]:
        return [line for line in self.lines if line.get("topic") == topic(name) and "value" in line]

    def values(self, name: str) -> list[Any]:
        return [line["value"] for line in self.samples(name)]

    def close(self) -> None:
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(5)


def changes(values: list[Any]) -> list[Any]:
    """The values with repeats in a row collapsed."""
    return [v for i, v in enumerate(values) if i == 0 or v != values[i - 1]]


# -- a cell config ---------------------------------------------------------------------------


def cell(tmp_path: Path, ros2: dict[str, Any], duration: float, people: list) -> Path:
    config = {
        "source": {"plugin": "scenario", "fps": 20, "duration": duration, "people": people},
        "detector": {"plugin": "simulated", "seed": 0},
        "zoner": {"plugin": "vertical-three", "rule": "overlap"},
        "robot": {"plugin": "sim"},
        "runtime": {"capture_thread": False},
        "telemetry": {"summary": False, "events": str(tmp_path / "events.jsonl"), "ros2": ros2},
    }
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


WALK_IN = [
    {
        "name": "worker",
        "size": [160, 440],
        # clear until 2.5 s (normal), left attention zone (slow), critical from 4.0 s (stop)
        "path": [
            [2.5, -80, 420],
            [2.8, 160, 420],
            [3.8, 160, 420],
            [4.2, 640, 420],
            [99, 640, 420],
        ],
    }
]


def run_fencekit(config: Path, *extra: str, netns: str | None = None) -> subprocess.Popen:
    cmd = [sys.executable, "-c", RUN, "run", str(config), "--realtime", *extra]
    if netns is not None:
        cmd = ["ip", "netns", "exec", netns, *cmd]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


# -- on the graph ----------------------------------------------------------------------------


def test_an_independent_dds_listener_hears_mode_reason_and_override_as_ros2_types(
    tmp_path, listener_binary
):
    domain = DOMAIN_BASE
    listener = Listener(listener_binary, domain)
    try:
        run = run_fencekit(cell(tmp_path, {"domain_id": domain}, 6.0, WALK_IN))
        _, err = run.communicate(timeout=90)
        assert run.returncode == 0, err
        listener.wait_for(
            lambda lines: any(
                line.get("topic") == topic("reason") and line.get("value") == "fencekit: run ended"
                for line in lines
            ),
            "last word",
        )
    finally:
        listener.close()

    # every sample decoded as its ROS 2 type, on rmw's DDS names
    for name, ros_type in TOPICS.items():
        samples = listener.samples(name)
        assert samples, f"nothing heard on {topic(name)}"
        assert {s["type"] for s in samples} == {ros_type}
        assert {s["encapsulation"] for s in samples} == {CDR_LE}
    assert dds_type("std_msgs/msg/String") == "std_msgs::msg::dds_::String_"

    modes = listener.values("mode")
    heard = changes(modes)
    assert heard[-3:] == ["normal", "slow", "stop"] or heard[-2:] == ["slow", "stop"], heard
    assert "slow" in heard and modes[-1] == "stop"
    # the override follows the mode: 100 at normal, 100 x d_normal / d_slow at slow, 0 at stop
    overrides = listener.values("speed_ovr")
    assert set(overrides) <= {100, 50, 0} and {50, 0} <= set(overrides), set(overrides)
    assert overrides[-1] == 0
    assert listener.values("speed_ovr_float64") == [float(v) for v in overrides]
    reasons = set(listener.values("reason"))
    assert any("critical" in r for r in reasons), reasons
    # the heartbeat carries the mode: a ROS 2 Header stamped with the wall clock
    beats = listener.values("heartbeat")
    assert {b["frame_id"] for b in beats} <= {"normal", "slow", "stop"}
    assert beats[-1]["frame_id"] == "stop"
    assert all(b["sec"] > 1.7e9 and 0 <= b["nanosec"] < 1_000_000_000 for b in beats)
    # every mode the graph heard is one fencekit decided (or stop, before its first frame)
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    decided = {e["mode"] for e in events if "mode" in e}
    assert set(modes) <= decided | {"stop"}


def listener_rule(beats: list[dict[str, Any]], now: float, timeout: float) -> str:
    """docs/ROS.md's rule for whoever listens: the last heartbeat's mode if it arrived within
    `timeout`, else stop."""
    arrived = [b for b in beats if b["t"] <= now]
    if not arrived or now - arrived[-1]["t"] > timeout:
        return "stop"
    return arrived[-1]["value"]["frame_id"]


def test_the_heartbeat_ends_within_its_period_when_fencekit_is_killed(tmp_path, listener_binary):
    domain = DOMAIN_BASE + 1
    period = 0.1
    listener = Listener(listener_binary, domain)
    try:
        config = cell(tmp_path, {"domain_id": domain, "heartbeat_hz": 1 / period}, 60.0, [])
        run = run_fencekit(config)
        try:
            listener.wait_for(
                lambda lines: sum(line.get("topic") == topic("heartbeat") for line in lines) >= 10,
                "heartbeats",
            )
            t_kill = time.monotonic()
            run.send_signal(signal.SIGKILL)
            run.wait(10)
            t_dead = time.monotonic()
        finally:
            if run.poll() is None:
                run.kill()
            run.communicate()
        time.sleep(3 * period + MARGIN_S)
    finally:
        listener.close()
    beats = listener.samples("heartbeat")
    assert beats[-1]["value"]["frame_id"] == "normal"  # nobody in the cell: it was moving
    # alive just before the kill, silent after it; the listener's rule then says stop
    assert listener_rule(beats, t_kill, period + MARGIN_S) == "normal"
    assert beats[-1]["t"] <= t_dead + MARGIN_S, (beats[-1]["t"], t_kill, t_dead)
    assert listener_rule(beats, t_dead + period + MARGIN_S, period + MARGIN_S) == "stop"


# -- nothing leaves the machine --------------------------------------------------------------

SNIFFER = textwrap.dedent(
    """
    import json, socket, struct, sys
    sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(0x0003))
    sock.bind((sys.argv[1], 0))
    sock.settimeout(0.1)
    out = {}
    print("ready", flush=True)
    import select
    while not select.select([sys.stdin], [], [], 0)[0]:
        try:
            data, addr = sock.recvfrom(65535)
        except TimeoutError:
            continue
        if addr[2] != socket.PACKET_OUTGOING or data[12:14] != b"\\x08\\x00" or data[23] != 17:
            continue  # only IPv4 UDP that this namespace sends (ARP, ICMP are the kernel's)
        ihl = (data[14] & 15) * 4
        dst = socket.inet_ntoa(data[30:34]), struct.unpack("!H", data[14 + ihl + 2:14 + ihl + 4])[0]
        key = "%s:%d" % dst
        out[key] = out.get(key, 0) + 1
    print(json.dumps(out), flush=True)
    """
)
"""Counts the IPv4 UDP packets sent out of one interface, by destination, until stdin closes."""


class Namespaces:
    """Two network namespaces joined by a veth pair: `a` (192.0.2.1 on vA) is fencekit's
    machine, `b` (192.0.2.2 on vB) another machine on its network. Nothing outside them."""

    def __init__(self, tag: str):
        self.a, self.b = f"fkros2a{tag}", f"fkros2b{tag}"

    def make(self) -> None:
        for ns in (self.a, self.b):
            self.ip("netns", "add", ns)
        self.ip("link", "add", "vA", "netns", self.a, "type", "veth", "peer", "vB", "netns", self.b)
        for ns, dev, addr in ((self.a, "vA", "192.0.2.1"), (self.b, "vB", "192.0.2.2")):
            for key in ("all", "default"):
                self.ip("netns", "exec", ns, "sysctl", "-qw", f"net.ipv6.conf.{key}.disable_ipv6=1")
            self.ip("-n", ns, "link", "set", "lo", "up")
            self.ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            self.ip("-n", ns, "link", "set", dev, "up")
            self.ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", dev)

    @staticmethod
    def ip(*args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)

    def close(self) -> None:
        for ns in (self.a, self.b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


@pytest.fixture
def namespaces():
    if shutil.which("ip") is None or os.geteuid() != 0:
        pytest.skip("needs root and iproute2 to make network namespaces")
    spaces = Namespaces(str(os.getpid() % 100000))
    try:
        spaces.make()
    except subprocess.CalledProcessError as exc:
        spaces.close()
        pytest.skip(f"cannot make network namespaces here: {exc.stderr.strip()}")
    try:
        yield spaces
    finally:
        spaces.close()


def sniff(netns: str, dev: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        ["ip", "netns", "exec", netns, sys.executable, "-c", SNIFFER, dev],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


def sent(sniffer: subprocess.Popen) -> dict[str, int]:
    out, err = sniffer.communicate("", timeout=30)
    assert sniffer.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def graph_run(tmp_path: Path, spaces: Namespaces, binary: Path, ros2: dict[str, Any]):
    """fencekit in `a` for 2 s (nobody in the cell), heard by a loopback listener in `a` and by a
    listener in `b` that points discovery at `a`; what `a` sent out of vA, counted."""
    domain = ros2["domain_id"]
    sniffer = sniff(spaces.a, "vA")
    local = Listener(binary, domain, netns=spaces.a)
    remote = Listener(binary, domain, "192.0.2.2", "192.0.2.1", netns=spaces.b)
    try:
        run = run_fencekit(cell(tmp_path, ros2, 2.0, WALK_IN), netns=spaces.a)
        _, err = run.communicate(timeout=90)
        assert run.returncode == 0, err
        time.sleep(0.5)  # what a reliable writer resends comes within this
    finally:
        local.close()
        remote.close()
    return local, remote, sent(sniffer)


def test_by_default_nothing_leaves_the_machine_even_when_another_host_probes_it(
    tmp_path, namespaces, listener_binary
):
    local, remote, out = graph_run(tmp_path, namespaces, listener_binary, {"domain_id": 7})
    assert "normal" in local.values("mode")  # it did publish, on loopback
    assert remote.values("mode") == []
    assert out == {}, f"fencekit sent UDP out of its network interface: {out}"


def test_a_named_interface_joins_the_graph_through_it(tmp_path, namespaces, listener_binary):
    """The control for the test above: the sniffer does see what goes out, and an interface
    named in the config is how another machine's node hears fencekit."""
    ros2 = {"domain_id": 7, "interface": "vA"}
    _, remote, out = graph_run(tmp_path, namespaces, listener_binary, ros2)
    assert "normal" in remote.values("mode")
    assert sum(out.values()) > 0
    assert (
        "239.255.0.1:9150" in out
    )  # SPDP multicast for domain 7 (7400 + 250 x 7), as ROS 2 nodes announce


# -- the rules, as invariants ----------------------------------------------------------------

speeds = st.floats(min_value=0.0, max_value=1.0) | st.sampled_from([math.nan, math.inf, -1.0, 2.0])


@given(st.sampled_from(list(Mode)), speeds)
@example(Mode.STOP, 1.0)
@example(Mode.NORMAL, 1e-12)
@example(Mode.SLOW, 1.0)
def test_the_override_is_zero_exactly_at_stop_and_never_above_the_mode_allows(mode, speed):
    override = speed_override(mode, speed, MOTION)
    assert 0 <= override <= 100
    if mode == Mode.STOP or not (0.0 < speed <= 1.0):
        assert override == 0
    else:
        cap = 1.0 if mode == Mode.NORMAL else MOTION.d_normal / MOTION.d_slow
        assert override <= 100 * speed * cap + 1e-6
        assert override >= speed_override(Mode.SLOW, speed, MOTION)


def result_of(mode: Mode, speed: float, command: Mode | None, faults: list[str]) -> FrameResult:
    frame = Frame(pixels=np.zeros((2, 2, 3), np.uint8), index=0, t_capture=0.0)
    cmd = None
    if command is not None:
        duration = None if command == Mode.STOP else 5.0
        cmd = Command(command, duration, "the command's reason", 0, 0.0)
    return FrameResult(
        frame,
        0.0,
        [],
        [],
        Decision(mode, "the decision's reason", speed),
        cmd,
        RobotState(t=0.0),
        faults,
    )


@given(
    mode=st.sampled_from(list(Mode)),
    speed=speeds,
    command=st.none() | st.sampled_from(list(Mode)),
    faults=st.lists(st.sampled_from(["source: stall", "detector: nan"]), max_size=2),
    age=st.floats(min_value=0.0, max_value=5.0) | st.just(math.nan),
)
@example(mode=Mode.NORMAL, speed=1.0, command=None, faults=[], age=0.5)  # at the bound: fresh
@example(mode=Mode.NORMAL, speed=1.0, command=None, faults=[], age=0.5000001)
@example(mode=Mode.NORMAL, speed=1.0, command=Mode.STOP, faults=[], age=0.0)
@example(mode=Mode.NORMAL, speed=1.0, command=None, faults=["source: stall"], age=0.0)
def test_what_the_graph_hears_is_never_less_strict_than_the_run(mode, speed, command, faults, age):
    config = Ros2Config()
    state = wire_state(result_of(mode, speed, command, faults), age, config, MOTION)
    strictest = max(mode, command if command is not None else mode)
    assert state.mode >= strictest
    assert (state.speed_override == 0) or state.mode < Mode.STOP
    if faults or not age <= config.stale_after_s:
        assert state.mode == Mode.STOP and state.speed_override == 0
    if not age <= config.stale_after_s:
        assert "no decision for" in state.reason
    assert wire_state(None, 0.0, config, MOTION).reason == NO_DECISION


# -- the config ------------------------------------------------------------------------------

SCENE = {"plugin": "scenario", "duration": 1.0, "people": []}


@pytest.mark.parametrize(
    ("ros2", "line"),
    [
        ({"domain_id": 233}, "telemetry.ros2.domain_id: "),
        ({"namespace": "fencekit"}, "telemetry.ros2.namespace: "),
        ({"namespace": "/cell/4x/"}, "telemetry.ros2.namespace: "),
        ({"interface": 'eth0"/><x'}, "telemetry.ros2.interface: "),
        ({"heartbeat_hz": 0}, "telemetry.ros2.heartbeat_hz: "),
        ({"stale_after_s": "soon"}, "telemetry.ros2.stale_after_s: "),
        ({"topics": ["mode"]}, "telemetry.ros2.topics: "),
    ],
)
def test_a_bad_ros2_setting_is_one_line_naming_its_yaml_path(registry, ros2, line):
    with pytest.raises(ConfigError) as caught:
        parse_config({"source": SCENE, "telemetry": {"ros2": ros2}}, registry)
    assert len(caught.value.errors) == 1 and caught.value.errors[0].startswith(line), caught.value


def test_the_defaults_are_loopback_domain_zero_and_the_ros2_names(registry):
    config = parse_config({"source": SCENE, "telemetry": {"ros2": {}}}, registry).telemetry.ros2
    assert config is not None and config.interface is None and config.domain_id == 0
    assert dds_topic(config.topic("speed_ovr")) == "rt/fencekit/speed_ovr"
    assert Ros2Config(namespace="/").topic("mode") == "/mode"
    assert parse_config({"source": SCENE}, registry).telemetry.ros2 is None


def test_an_interface_this_machine_lacks_is_one_line_before_the_run(tmp_path):
    config = cell(tmp_path, {"interface": "fk-no-such-if"}, 1.0, [])
    run = subprocess.run(
        [sys.executable, "-c", RUN, "run", str(config)], capture_output=True, text=True, timeout=90
    )
    assert run.returncode != 0
    lines = [line for line in run.stderr.splitlines() if "telemetry.ros2" in line]
    assert lines and "telemetry.ros2.interface: no interface 'fk-no-such-if'" in lines[0]
    assert not (tmp_path / "events.jsonl").exists()


# -- the publisher on its own: a stalled loop, a failure -------------------------------------


def publisher_run(registry, domain: int, held: list[str]):
    from fencekit.integrations.ros2 import Ros2Publisher
    from fencekit.observers import RunContext

    ros2 = {"domain_id": domain, "stale_after_s": 0.3}
    config = parse_config({"source": SCENE, "telemetry": {"ros2": ros2}}, registry)
    assert config.telemetry.ros2 is not None
    publisher = Ros2Publisher(config.telemetry.ros2)
    return publisher, RunContext(config, None, None, held.append)  # type: ignore[arg-type]


def beat_says(mode: str, reason: str):
    """A heartbeat with `mode` has been heard, and a reason containing `reason`."""

    def check(lines: list[dict[str, Any]]) -> bool:
        heard = [x for x in lines if "value" in x]
        beats = [x["value"] for x in heard if x["topic"] == topic("heartbeat")]
        reasons = [x["value"] for x in heard if x["topic"] == topic("reason")]
        return any(b["frame_id"] == mode for b in beats) and any(reason in r for r in reasons)

    return check


def test_a_stalled_loop_turns_the_heartbeat_to_stop_and_the_end_is_stop(registry, listener_binary):
    domain = DOMAIN_BASE + 2
    listener = Listener(listener_binary, domain)
    held: list[str] = []
    publisher, run = publisher_run(registry, domain, held)
    try:
        publisher.start(run)
        listener.wait_for(
            lambda lines: (
                {x["topic"] for x in lines if x.get("matched")} == set(map(topic, TOPICS))
            ),
            "every topic matched",
        )
        normal = beat_says("normal", "the decision's reason")
        end = time.monotonic() + 30
        while not normal(list(listener.lines)):  # a loop deciding at 20 fps ...
            assert time.monotonic() < end, "no normal heartbeat while decisions came"
            publisher.observe(result_of(Mode.NORMAL, 1.0, None, []))
            time.sleep(0.05)
        # ... that then stalls
        listener.wait_for(beat_says("stop", "fencekit: no decision for"), "stale stop")
    finally:
        publisher.close()
        listener.wait_for(beat_says("stop", "fencekit: run ended"), "last word", timeout=10)
        listener.close()
    modes = changes(listener.values("mode"))
    assert modes[-2:] == ["normal", "stop"], modes
    assert listener.values("speed_ovr")[-1] == 0
    assert held == [] and publisher.failed is None


def test_a_publisher_that_cannot_join_its_domain_holds_the_cell_in_stop(registry):
    from cyclonedds.domain import Domain

    domain = DOMAIN_BASE + 3
    taken = Domain(domain, "")  # a domain this process already made cannot be made again
    held: list[str] = []
    publisher, run = publisher_run(registry, domain, held)
    with pytest.raises(Exception, match="DDS"):
        publisher.start(run)
    assert len(held) == 1 and held[0].startswith(f"ros2: could not join DDS domain {domain}")
    assert publisher.failed is not None
    del taken


# -- a ROS 2 camera topic as a source --------------------------------------------------------


def test_a_ros2_image_topic_from_another_dds_is_a_live_source_stamped_by_header_stamp(
    camera_binary,
):
    from fencekit_plugins.sources.ros2_image import Ros2ImageSettings, Ros2ImageSource

    domain = DOMAIN_BASE + 4
    camera = subprocess.Popen(
        [str(camera_binary), str(domain), "rt/cell/camera/image_raw", "64", "48", "20", "60"],
        stdout=subprocess.PIPE,
        text=True,
    )
    settings = Ros2ImageSettings(topic="/cell/camera/image_raw", domain_id=domain, timeout_s=20)
    source = Ros2ImageSource(settings)
    try:
        source.open()
        frames = [source.read() for _ in range(8)]
        # then the camera sends its last frame and leaves: a fault once the timeout passes
        source.settings = settings.model_copy(update={"timeout_s": 1.0})
        with pytest.raises(StageFault, match=r"/cell/camera/image_raw .*no image for 1 s"):
            while True:
                source.read()
    finally:
        source.close()
        out, _ = camera.communicate(timeout=30)
    sent = {line["n"]: line for line in map(json.loads, out.splitlines())}
    assert source.live and [f.index for f in frames] == list(range(8))
    for frame in frames:
        n = int(frame.pixels[0, 0, 0])  # the camera's frame number, painted in every pixel
        assert frame.pixels.shape == (48, 64, 3) and frame.pixels.dtype == np.uint8
        assert (frame.pixels == [n, 255 - n, 7]).all()  # bgr8 rows padded by the driver: cut
        # header.stamp (the camera's wall clock) mapped onto this process's monotonic clock
        # lands on the camera's monotonic reading at stamping, up to the two clock reads
        assert abs(frame.t_capture - sent[n]["t"]) < 0.005, (frame.t_capture, sent[n])
    assert [f.t_capture for f in frames] == sorted(f.t_capture for f in frames)


def test_a_ros2_image_topic_nobody_publishes_is_a_fault_after_its_timeout():
    from fencekit_plugins.sources.ros2_image import Ros2ImageSettings, Ros2ImageSource

    settings = Ros2ImageSettings(topic="/nobody/image", domain_id=DOMAIN_BASE + 5, timeout_s=0.2)
    source = Ros2ImageSource(settings)
    source.open()
    try:
        with pytest.raises(StageFault, match=r"/nobody/image .*no image for 0.2 s"):
            source.read()
    finally:
        source.close()


@given(
    encoding=st.sampled_from(["bgr8", "rgb8", "bgra8", "rgba8", "mono8"]),
    height=st.integers(1, 5),
    width=st.integers(1, 5),
    pad=st.integers(0, 3),
    big=st.booleans(),
    seed=st.integers(0, 2**31),
)
def test_an_image_sample_parses_and_converts_as_its_encoding_says(
    encoding, height, width, pad, big, seed
):
    """The raw-CDR reader against CDR written here with struct, in either byte order."""
    from fencekit_plugins.sources.ros2_image import ENCODINGS, parse_image, to_bgr

    channels = ENCODINGS[encoding]
    step = width * channels + pad
    pixels = np.random.default_rng(seed).integers(0, 256, (height, width, channels), np.uint8)
    data = np.zeros((height, step), np.uint8)
    data[:, : width * channels] = pixels.reshape(height, -1)
    order = ">" if big else "<"

    def cdr_string(text: str, at: int) -> bytes:
        raw = text.encode() + b"\0"
        return b"\0" * (-at % 4) + struct.pack(order + "I", len(raw)) + raw

    body = struct.pack(order + "iI", 1_766_491_200, 125)
    body += cdr_string("camera", len(body))
    body += b"\0" * (-len(body) % 4) + struct.pack(order + "II", height, width)
    body += cdr_string(encoding, len(body))
    body += b"\x01" if big else b"\x00"
    body += b"\0" * (-len(body) % 4) + struct.pack(order + "II", step, data.size) + data.tobytes()
    header = b"\x00\x00" if big else b"\x00\x01"
    stamp, h, w, enc, st_, raw = parse_image(header + b"\0\0" + body)
    assert (stamp, h, w, enc, st_) == (1_766_491_200 * 10**9 + 125, height, width, encoding, step)
    bgr = to_bgr(h, w, enc, st_, raw, "here")
    expected = {
        "bgr8": pixels,
        "rgb8": pixels[..., ::-1],
        "bgra8": pixels[..., :3],
        "rgba8": pixels[..., 2::-1],
        "mono8": np.repeat(pixels, 3, axis=2),
    }[encoding]
    assert bgr.shape == (height, width, 3) and (bgr == expected).all()


def test_an_unknown_encoding_is_named():
    from fencekit_plugins.sources.ros2_image import to_bgr

    with pytest.raises(ValueError, match=r"here: image encoding '32FC1'; known: bgr8"):
        to_bgr(1, 1, "32FC1", 4, memoryview(b"\0" * 4), "here")


def test_fencekit_runs_on_a_ros2_camera_topic(tmp_path, camera_binary, models):
    domain = DOMAIN_BASE + 6
    camera = subprocess.Popen(
        [str(camera_binary), str(domain), "rt/camera/image_raw", "64", "48", "20", "400"],
        stdout=subprocess.PIPE,
        text=True,
    )
    config = {
        # discovery on a loaded machine can take longer than the 1 s default wait for an image;
        # a first read that times out is a fault (and a STOP hold), not what this test is about
        "source": {
            "plugin": "ros2-image",
            "topic": "/camera/image_raw",
            "domain_id": domain,
            "timeout_s": 10.0,
        },
        "detector": {"plugin": "yolov8-onnx", "model": str(models(()))},  # sees nobody
        "zoner": {"plugin": "vertical-three"},
        "robot": {"plugin": "sim"},
        "safety": {"watchdog_s": 2.0},
        "telemetry": {"summary": False, "events": str(tmp_path / "events.jsonl")},
    }
    path = tmp_path / "camera.yaml"
    path.write_text(yaml.safe_dump(config))
    try:
        run = subprocess.run(
            [sys.executable, "-c", RUN, "run", str(path), "--max-frames", "10"],
            capture_output=True,
            text=True,
            timeout=90,
        )
    finally:
        camera.kill()
        camera.communicate()
    assert run.returncode == 0, run.stderr
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    frames = [e for e in events if "frame" in e and "mode" in e]
    indices = [e["frame"] for e in frames]
    assert len(frames) >= 10 and indices == sorted(set(indices)), indices
    assert frames[-1]["mode"] == "normal", frames[-1]  # frames arrived, on time, and decided
