"""fencekit on the ROS 2 graph without rclpy: the fence's decision as ROS 2 topics.

rclpy is not on PyPI, so this speaks the wire a ROS 2 node speaks by default itself: DDS
(RTPS over UDP) through the `cyclonedds` binding (`pip install 'fencekit[ros2]'`), with
rmw's naming (topic `/fencekit/mode` is DDS topic `rt/fencekit/mode`, `std_msgs/msg/String`
is DDS type `std_msgs::msg::dds_::String_`) and plain CDR, so `ros2 topic echo` and any
node's subscription decode the messages as the standard types, no custom package needed.

What goes on the graph (docs/ROS.md, "On the ROS 2 graph"): the mode, the reason, a 0-100
speed override (as the SSM nodes publish theirs) and a heartbeat at a fixed rate that
carries the mode. A listener that hears no heartbeat for its timeout must stop the arm:
killing fencekit, unplugging it or a hung control loop all end in silence or in `stop`.

The publisher is a frame observer: it is handed each result behind a bounded queue and
publishes from threads of its own, so it can never slow or stop a decision. It only reads;
it has no subscription, and it can make the cell stricter (`RunContext.hold_stop`, when it
fails), never release it. By default it is confined to loopback: nothing leaves the machine
unless `interface` names one.
"""

from __future__ import annotations

import logging
import math
import re
import socket
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

from fencekit.errors import ConfigError
from fencekit.observers import QueuedObserver, RunContext
from fencekit.types import Mode

if TYPE_CHECKING:
    from fencekit.config import MotionConfig
    from fencekit.results import FrameResult

log = logging.getLogger("fencekit.integrations.ros2")

MAX_DOMAIN_ID = 232
"""The largest ROS_DOMAIN_ID the RTPS port rule leaves room for (7400 + 250 * id + ...)."""

TOPICS: dict[str, str] = {
    "mode": "std_msgs/msg/String",
    "reason": "std_msgs/msg/String",
    "speed_ovr": "std_msgs/msg/Int16",
    "speed_ovr_float64": "std_msgs/msg/Float64",
    "heartbeat": "std_msgs/msg/Header",
}
"""Each topic under the namespace, and its ROS 2 type."""

_NAME_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_INTERFACE = re.compile(r"[A-Za-z0-9_.:-]{1,64}")


def ros_name(name: str) -> str:
    """`name` if it is an absolute ROS 2 name (`/a/b_c`), else a ValueError saying so."""
    tokens = name.split("/")
    if len(tokens) < 2 or tokens[0] != "" or not all(_NAME_TOKEN.fullmatch(t) for t in tokens[1:]):
        raise ValueError(
            "must be an absolute ROS 2 name such as /fencekit or /cell4/fence "
            f"(tokens of letters, digits and _, not starting with a digit), got {name!r}"
        )
    return name


def interface_name(interface: str) -> str:
    """`interface` if it can be an interface name or IPv4 address (and is safe to put in
    Cyclone's XML), else a ValueError."""
    if not _INTERFACE.fullmatch(interface):
        raise ValueError(f"must be an interface name or IPv4 address, got {interface!r}")
    return interface


class Ros2Config(BaseModel):
    """`telemetry.ros2`: publish the decision on a ROS 2 graph (DDS, the default ROS 2 wire)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    domain_id: int = Field(
        0, ge=0, le=MAX_DOMAIN_ID, description="the graph's ROS_DOMAIN_ID (0 is ROS 2's default)"
    )
    namespace: str = Field(
        "/fencekit",
        description="absolute ROS 2 namespace of the topics: <namespace>/mode, /reason, "
        "/speed_ovr, /speed_ovr_float64, /heartbeat",
    )
    interface: str | None = Field(
        None,
        description="null = loopback only, nothing leaves this machine; a network interface "
        "name or its IPv4 address = join the cell's graph through it (multicast discovery, "
        "as ROS 2 nodes do by default)",
    )
    heartbeat_hz: float = Field(
        10.0,
        ge=1.0,
        le=100.0,
        allow_inf_nan=False,
        description="rate of the heartbeat and of the repeated mode, reason and override",
    )
    stale_after_s: float = Field(
        0.5,
        gt=0,
        le=10.0,
        allow_inf_nan=False,
        description="with no new decision for this long (a stalled loop) everything "
        "published says stop",
    )
    hold_stop_on_failure: bool = Field(
        True,
        description="hold the cell in STOP if the publisher fails (the graph's listeners "
        "stop anyway when the heartbeat ends)",
    )

    @field_validator("namespace")
    @classmethod
    def _ros_namespace(cls, namespace: str) -> str:
        return namespace if namespace == "/" else ros_name(namespace)

    @field_validator("interface")
    @classmethod
    def _interface_name(cls, interface: str | None) -> str | None:
        return None if interface is None else interface_name(interface)

    def topic(self, name: str) -> str:
        """The ROS 2 name of one of TOPICS, e.g. `/fencekit/mode`."""
        return f"{self.namespace.rstrip('/')}/{name}"

    @property
    def heartbeat_period_s(self) -> float:
        return 1.0 / self.heartbeat_hz


def dds_topic(ros_name: str) -> str:
    """rmw's DDS topic name for a ROS 2 topic: `/a/b` -> `rt/a/b`."""
    return "rt" + ros_name


def dds_type(ros_type: str) -> str:
    """rmw's DDS type name for a ROS 2 message type: `std_msgs/msg/String` ->
    `std_msgs::msg::dds_::String_`."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def dds_config(config: Ros2Config) -> str:
    """The Cyclone DDS configuration for `config`.

    Loopback (the default): the one interface is 127.0.0.1, no multicast, and discovery by
    unicast to 127.0.0.1's participant ports (ParticipantIndex auto, so others find this
    participant at a known port too). Cyclone still binds its receiving sockets to 0.0.0.0;
    what it sends goes to loopback only (tests/integrations/test_ros2_graph.py checks what leaves).
    A named interface: that interface with Cyclone's defaults (multicast SPDP, as ROS 2).
    """
    if config.interface is None:
        return (
            '<CycloneDDS><Domain id="any"><General><Interfaces>'
            '<NetworkInterface address="127.0.0.1"/></Interfaces>'
            "<AllowMulticast>false</AllowMulticast></General>"
            "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
            "<MaxAutoParticipantIndex>32</MaxAutoParticipantIndex>"
            '<Peers><Peer address="127.0.0.1"/></Peers></Discovery>'
            "</Domain></CycloneDDS>"
        )
    attribute = "address" if re.fullmatch(r"[0-9.]+", config.interface) else "name"
    return (
        '<CycloneDDS><Domain id="any"><General><Interfaces>'
        f'<NetworkInterface {attribute}="{config.interface}"/></Interfaces>'
        "</General></Domain></CycloneDDS>"
    )


@dataclass(frozen=True, slots=True)
class WireState:
    """What the graph is told at one moment: every topic is derived from this one value."""

    mode: Mode
    reason: str
    speed_override: int
    """0-100: the share of full speed the arm may use (0 exactly when mode is STOP)."""

    @property
    def mode_text(self) -> str:
        return str(self.mode)


NO_DECISION = "fencekit: no decision yet"


def speed_override(mode: Mode, speed: float, motion: MotionConfig) -> int:
    """The 0-100 override a driver applies, from the mode and the decision's speed.

    STOP is 0. NORMAL is 100 x speed; SLOW is also scaled by d_normal / d_slow, the ratio
    of the two moves' durations (at most 1), so a driver scaling its own speed by the
    override moves about as fast as fencekit's own commands would. Rounded down, so
    rounding never makes it faster; a speed that is not a finite number in (0, 1] is 0.
    """
    if mode >= Mode.STOP or not math.isfinite(speed) or not 0.0 < speed <= 1.0:
        return 0
    scale = speed
    if mode == Mode.SLOW:
        scale *= min(1.0, motion.d_normal / motion.d_slow)
    return max(0, min(100, math.floor(100.0 * scale + 1e-9)))


def wire_state(
    result: FrameResult | None, age_s: float, config: Ros2Config, motion: MotionConfig
) -> WireState:
    """What to publish, given the newest result and how long ago it was handed over.

    The stricter of the decision and the command sent wins, and a frame with faults is STOP;
    no result yet, or one older than `stale_after_s`, is STOP: a stale last mode is never
    repeated as if it were current.
    """
    if result is None:
        return WireState(Mode.STOP, NO_DECISION, 0)
    if not age_s <= config.stale_after_s:  # also NaN
        return WireState(Mode.STOP, f"fencekit: no decision for {age_s:.2f} s", 0)
    mode, reason = result.decision.mode, result.decision.reason
    command = result.command
    if command is not None and command.mode > mode:
        mode, reason = command.mode, command.reason
    if result.faults and mode < Mode.STOP:
        mode, reason = Mode.STOP, "; ".join(result.faults)
    return WireState(mode, reason, speed_override(mode, result.decision.speed, motion))


class _Wire:
    """The DDS side: one participant, one writer per topic (built only when a run starts)."""

    def __init__(self, config: Ros2Config):
        from cyclonedds.core import Policy, Qos
        from cyclonedds.domain import Domain, DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.topic import Topic
        from cyclonedds.util import duration

        from fencekit.integrations import _ros2_messages as msgs

        self.messages = msgs
        # The Domain must outlive the participant: a Domain object that is garbage collected
        # is deleted, and a participant then made joins a default-configured domain.
        self.domain: Any = Domain(config.domain_id, dds_config(config))
        self.participant: Any = DomainParticipant(
            config.domain_id, qos=Qos(Policy.Userdata(b"enclave=/;"))
        )
        period = config.heartbeat_period_s
        qos = Qos(
            Policy.Reliability.Reliable(duration(milliseconds=100)),
            Policy.History.KeepLast(1),
            Policy.Durability.Volatile,
            Policy.Deadline(duration(seconds=2.0 * period)),
            Policy.Lifespan(duration(seconds=max(config.stale_after_s, 2.0 * period))),
            # XCDR1 (plain CDR), what rmw writes and every ROS 2 distribution reads
            Policy.DataRepresentation(use_cdrv0_representation=True),
        )
        types: dict[str, Any] = {
            "std_msgs/msg/String": msgs.String,
            "std_msgs/msg/Int16": msgs.Int16,
            "std_msgs/msg/Float64": msgs.Float64,
            "std_msgs/msg/Header": msgs.Header,
        }
        self.writers: dict[str, Any] = {}
        for name, ros_type in TOPICS.items():
            topic: Any = Topic(self.participant, dds_topic(config.topic(name)), types[ros_type])
            self.writers[name] = DataWriter(self.participant, topic, qos)
        self.lock = threading.Lock()

    def publish(self, state: WireState, heartbeat: bool) -> None:
        m = self.messages
        with self.lock:
            if not self.writers:  # closed
                return
            self.writers["mode"].write(m.String(data=state.mode_text))
            self.writers["reason"].write(m.String(data=state.reason))
            self.writers["speed_ovr"].write(m.Int16(data=state.speed_override))
            self.writers["speed_ovr_float64"].write(m.Float64(data=float(state.speed_override)))
            if heartbeat:
                now = time.time_ns()
                stamp = m.Time(sec=now // 1_000_000_000, nanosec=now % 1_000_000_000)
                self.writers["heartbeat"].write(m.Header(stamp=stamp, frame_id=state.mode_text))

    def close(self) -> None:
        with self.lock:
            self.writers.clear()
            self.participant = None
            self.domain = None


class Ros2Publisher(QueuedObserver):
    """Publishes each frame's decision on the ROS 2 graph, and a heartbeat at a fixed rate.

    A new result is published at once (with a heartbeat) when it changes what the graph is
    told; every heartbeat tick republishes the current state with the heartbeat, so a
    listener that joins late, or missed a sample, is current within one period. When the
    run ends the last word is `stop` ("fencekit: run ended"), then the heartbeat stops.
    """

    name = "ros2"

    def __init__(self, config: Ros2Config, capacity: int = 64):
        super().__init__(capacity)
        try:
            import cyclonedds  # noqa: F401
        except ImportError:
            raise ConfigError(
                ["telemetry.ros2: needs the cyclonedds package (pip install 'fencekit[ros2]')"]
            ) from None
        if config.interface is not None and not re.fullmatch(r"[0-9.]+", config.interface):
            names = [name for _, name in socket.if_nameindex()]
            if config.interface not in names:
                raise ConfigError(
                    [
                        f"telemetry.ros2.interface: no interface {config.interface!r} on this "
                        f"machine (it has {', '.join(names)})"
                    ]
                )
        self.config = config
        self.wire: _Wire | None = None
        self.motion: MotionConfig | None = None
        self.published = 0
        """States published (heartbeats included)."""
        self._newest: tuple[FrameResult, float] | None = None
        """The newest result and when the control loop handed it over (time.monotonic)."""
        self._last_sent: WireState | None = None
        self._stop = threading.Event()
        self._beat: threading.Thread | None = None

    def begin(self, run: RunContext) -> None:
        self.motion = run.config.motion
        try:
            self.wire = _Wire(self.config)
        except Exception as exc:
            self._fail(f"could not join DDS domain {self.config.domain_id}: {exc}")
            raise
        self._publish(WireState(Mode.STOP, NO_DECISION, 0), heartbeat=True)
        self._beat = threading.Thread(target=self._heartbeat, name="fencekit-ros2-heartbeat")
        self._beat.daemon = True
        self._beat.start()
        where = self.config.interface or "loopback only"
        log.info(
            "ros2: publishing %s/{%s} on ROS 2 domain %d (%s), heartbeat %g Hz",
            self.config.namespace.rstrip("/"),
            ",".join(TOPICS),
            self.config.domain_id,
            where,
            self.config.heartbeat_hz,
        )

    def observe(self, result: FrameResult) -> None:
        """On the control thread: note the newest result (one assignment), then queue it.

        What is published always comes from the newest result, never from one still waiting
        in the queue, so a backlog cannot make the graph hear an older (less strict) state
        after a newer one, and staleness counts from when the loop decided, not from when
        this observer's thread got to it.
        """
        self._newest = (result, time.monotonic())
        super().observe(result)

    def handle(self, result: FrameResult) -> None:
        state = self._current()  # the newest, which may be later than `result`
        if state != self._last_sent:
            self._publish(state, heartbeat=True)  # the heartbeat's mode is never behind

    def finish(self) -> None:
        self._stop.set()
        if self._beat is not None:
            self._beat.join(2.0)
        if self.wire is not None:
            try:
                self._publish(WireState(Mode.STOP, "fencekit: run ended", 0), heartbeat=True)
            finally:
                self.wire.close()
                self.wire = None

    def _current(self) -> WireState:
        newest, motion = self._newest, self.motion
        if newest is None or motion is None:
            return WireState(Mode.STOP, NO_DECISION, 0)
        result, at = newest
        return wire_state(result, time.monotonic() - at, self.config, motion)

    def _heartbeat(self) -> None:
        period = self.config.heartbeat_period_s
        due = time.monotonic()
        while not self._stop.is_set():
            due += period
            delay = due - time.monotonic()
            if delay < -period:  # fell behind (a suspended machine): beat now, then on time
                due = time.monotonic()
            elif self._stop.wait(max(0.0, delay)):
                break
            try:
                self._publish(self._current(), heartbeat=True)
            except Exception:  # `_publish` has logged it and held the cell: the beat ends
                return

    def _publish(self, state: WireState, heartbeat: bool) -> None:
        wire = self.wire
        if wire is None:
            return
        try:
            wire.publish(state, heartbeat)
        except Exception as exc:
            self._fail(f"publishing failed: {type(exc).__name__}: {exc}")
            raise
        self._last_sent = state
        self.published += 1

    def _fail(self, why: str) -> None:
        """Logged once; the cell held in STOP when so configured (never released)."""
        if self.failed is None:
            self.failed = why
            log.error("ros2: %s; the heartbeat ends, listeners on the graph stop", why)
        self._stop.set()
        if self.config.hold_stop_on_failure and self.run is not None:
            self.run.hold_stop(f"ros2: {why}")
