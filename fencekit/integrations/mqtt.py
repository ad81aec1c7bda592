"""The cell's mode, events and zone occupancy on MQTT, with Frigate's habits.

Integrators who run Frigate know its topics: a `topic_prefix` and a `client_id` per
installation, `<prefix>/available` reading `online` while connected, `offline` (the broker's
last will, when the process dies or the link drops) and `stopped` after a clean exit. fencekit
publishes the same way, each cell under its own prefix:

- `<prefix>/available`: `online` / `offline` / `stopped`, retained;
- `<prefix>/mode`: the current mode, reason, d* and frame time as JSON, retained, so a
  dashboard that connects late reads the state at once;
- `<prefix>/events`: one JSON message per mode change and per change of the active faults
  (before and after, the frame's capture time), and one per inbound command;
- `<prefix>/zones/<zone>`: how many people are in each zone, retained, on change.

Every message is QoS 1. Publishing runs on the observer's own thread behind a bounded queue
(fencekit.observers.QueuedObserver) and paho's own network thread, so a slow or absent broker
costs the control loop one `put_nowait` per frame; paho holds at most `queue` messages while
the broker is away (the rest are dropped and counted) and reconnects with back-off.

Inbound commands (off unless `commands: true` or a `command_topic` is set) may only make the
cell stricter: `stop` holds the arm in STOP for the rest of the run (`RunContext.hold_stop`);
anything else, a "release" first of all, is refused, logged and answered on `events`.

paho-mqtt is imported only when a run starts the observer (the `mqtt` extra).
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator, model_validator

from fencekit.fault_records import cause_key
from fencekit.integrations import zone_names
from fencekit.observers import QueuedObserver
from fencekit.types import Mode

if TYPE_CHECKING:
    import paho.mqtt.client as paho

    from fencekit.observers import RunContext
    from fencekit.results import FrameResult

log = logging.getLogger("fencekit.mqtt")

QOS = 1
STOP_WORDS = ("stop",)
"""The only commands accepted: each makes the cell stricter."""
FINISH_WAIT_S = 1.0
"""How long a clean exit waits for `stopped` to reach the broker (within CLOSE_WAIT_S)."""
_TOPIC_LEVELS = re.compile(r"[^#+/\x00]+(/[^#+/\x00]+)*")


class _Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MqttTlsConfig(_Settings):
    """TLS to the broker: the CA that signed its certificate, and a client certificate when
    the broker asks for one."""

    ca_certs: str | None = Field(
        None, description="PEM file of the CA(s) to trust; null = the system's"
    )
    certfile: str | None = Field(None, description="client certificate (PEM), with keyfile")
    keyfile: str | None = Field(None, description="the client certificate's private key (PEM)")

    @field_validator("ca_certs", "certfile", "keyfile")
    @classmethod
    def _a_file(cls, path: str | None) -> str | None:
        if path is not None and not Path(path).is_file():
            raise ValueError(f"no such file {path!r}")
        return path

    @model_validator(mode="after")
    def _pair(self) -> MqttTlsConfig:
        if (self.certfile is None) != (self.keyfile is None):
            raise ValueError("certfile and keyfile go together")
        return self


class MqttConfig(_Settings):
    """Where and how the cell publishes; see fencekit.integrations.mqtt and docs/FLEET.md."""

    host: str = Field("127.0.0.1", min_length=1, description="the broker's address")
    port: int = Field(1883, ge=1, le=65535)
    topic_prefix: str = Field(
        "fencekit", description="every topic starts with it; one per cell (e.g. plant/cell4)"
    )
    client_id: str | None = Field(
        None,
        max_length=128,
        description="unique per cell at the broker; null = 'fencekit-' + the prefix, '/' as '-'",
    )
    keepalive_s: int = Field(
        10,
        ge=1,
        le=3600,
        description="MQTT keep-alive: the broker publishes the last will (`offline`) at most "
        "1.5 x this after the link goes silent",
    )
    username: str | None = Field(None, min_length=1)
    password: SecretStr | None = Field(None, description="needs username; shown masked")
    tls: MqttTlsConfig | None = Field(None, description="null = plain TCP; {} = TLS, system CAs")
    queue: int = Field(
        1000,
        ge=10,
        le=1_000_000,
        description="results waiting for the publisher, and messages held while the broker is "
        "away; beyond that they are dropped and counted",
    )
    reconnect_min_s: int = Field(1, ge=1, le=60, description="first reconnect delay")
    reconnect_max_s: int = Field(30, ge=1, le=3600, description="the back-off's ceiling")
    mode_refresh_s: float = Field(
        1.0,
        ge=0,
        le=3600,
        allow_inf_nan=False,
        description="republish the retained mode this often while it holds (frame time, d*); "
        "0 = on change only",
    )
    commands: bool = Field(
        False, description="accept stop commands on <prefix>/set (only ever stricter)"
    )
    command_topic: str | None = Field(
        None, description="accept stop commands here instead of <prefix>/set (turns them on)"
    )

    @field_validator("topic_prefix", "command_topic")
    @classmethod
    def _topic(cls, topic: str | None) -> str | None:
        if topic is not None and (not _TOPIC_LEVELS.fullmatch(topic) or topic.startswith("$")):
            raise ValueError(
                f"{topic!r} is not a topic to publish under: levels separated by '/', none "
                "empty, no '+', '#' or a leading '$'"
            )
        return topic

    @model_validator(mode="after")
    def _consistent(self) -> MqttConfig:
        if self.password is not None and self.username is None:
            raise ValueError("a password needs a username")
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError(
                f"reconnect_min_s ({self.reconnect_min_s}) must be <= reconnect_max_s "
                f"({self.reconnect_max_s})"
            )
        return self

    @property
    def client_name(self) -> str:
        return self.client_id or "fencekit-" + self.topic_prefix.replace("/", "-")

    @property
    def command_subscription(self) -> str | None:
        """The topic stop commands are read from, or None when commands are off."""
        if self.command_topic is not None:
            return self.command_topic
        return f"{self.topic_prefix}/set" if self.commands else None


class MqttEvents(QueuedObserver):
    """Publishes each frame's result as the topics above; on its own thread (QueuedObserver)."""

    name = "mqtt"

    def __init__(self, settings: MqttConfig):
        super().__init__(capacity=settings.queue)
        self.settings = settings
        prefix = settings.topic_prefix
        self.topics = {
            "available": f"{prefix}/available",
            "mode": f"{prefix}/mode",
            "events": f"{prefix}/events",
            "zones": f"{prefix}/zones",
        }
        self.client: paho.Client | None = None
        self.connected = threading.Event()
        self.not_queued = 0
        """Messages paho refused because `queue` were already waiting for the broker."""
        self.commands_refused = 0
        self._republish = False
        self._mode: tuple[Mode, str, float | None] | None = None
        self._mode_payload: str | None = None
        self._mode_sent_at = 0.0
        self._faults: dict[str, str] = {}
        self._zones: dict[str, int] = {}
        self._d: float | None = None
        self._lock = threading.Lock()
        self._backlog: deque[str] = deque(maxlen=settings.queue)

    def begin(self, run: RunContext) -> None:
        """Connect in paho's thread (this returns at once, broker or not)."""
        try:
            import paho.mqtt.client as paho
        except ImportError:
            raise RuntimeError(
                "telemetry.mqtt needs paho-mqtt: pip install 'fencekit[mqtt]'"
            ) from None

        s = self.settings
        client = paho.Client(
            paho.CallbackAPIVersion.VERSION2, client_id=s.client_name, clean_session=True
        )
        client.enable_logger(logging.getLogger("fencekit.mqtt.paho"))
        client.suppress_exceptions = True  # a callback that raises is logged; the link goes on
        client.will_set(self.topics["available"], "offline", qos=QOS, retain=True)
        if s.username is not None:
            secret = s.password.get_secret_value() if s.password is not None else None
            client.username_pw_set(s.username, secret)
        if s.tls is not None:
            client.tls_set(ca_certs=s.tls.ca_certs, certfile=s.tls.certfile, keyfile=s.tls.keyfile)
        client.max_queued_messages_set(s.queue)
        client.reconnect_delay_set(s.reconnect_min_s, s.reconnect_max_s)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        self._zones = dict.fromkeys(zone_names(run, log), -1)  # -1: not yet published
        client.connect_async(s.host, s.port, keepalive=s.keepalive_s)
        client.loop_start()
        self.client = client

    # paho's network thread

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason: Any, props: Any) -> None:
        if reason.is_failure:
            log.warning("mqtt: %s:%d refused the connection: %s", *self._where(), reason)
            return
        log.info("mqtt: connected to %s:%d", *self._where())
        client.publish(self.topics["available"], "online", qos=QOS, retain=True)
        topic = self.settings.command_subscription
        if topic is not None:
            client.subscribe(topic, qos=QOS)
        self._republish = True  # the publisher's thread sends the current state next frame
        self.connected.set()

    def _on_disconnect(
        self, client: Any, userdata: Any, flags: Any, reason: Any, props: Any
    ) -> None:
        self.connected.clear()
        if reason.is_failure:
            log.warning("mqtt: lost %s:%d (%s); reconnecting with back-off", *self._where(), reason)

    def _on_message(self, client: Any, userdata: Any, message: Any) -> None:
        """A command: accepted only when it makes the cell stricter."""
        text = bytes(message.payload[:200]).decode("utf-8", "replace").strip()
        word = _command_word(text)
        shown = json.dumps(text[:60])
        run = self.run
        if word in STOP_WORDS and run is not None:
            run.hold_stop(f"mqtt: stop command from {message.topic}")
            self._event({"type": "command", "command": word, "accepted": True})
            return
        self.commands_refused += 1
        why = "only a stop is accepted: nothing on MQTT can release or move the arm"
        log.warning("mqtt: refused command %s on %s: %s", shown, message.topic, why)
        self._event({"type": "command", "command": text[:60], "accepted": False, "why": why})

    # the publisher's thread

    def handle(self, result: FrameResult) -> None:
        now = time.time()
        decision = result.decision
        if result.command is not None:
            self._d = result.command.duration
        d = None if decision.mode == Mode.STOP else self._d
        stamp = {
            "frame": result.frame.index,
            "t_capture": round(result.frame.t_capture, 6),
            "time": round(now, 6),
        }
        state = (decision.mode, cause_key(decision.reason), d)  # not every count-down tick
        republish = self._republish and self.connected.is_set()
        if republish:
            self._republish = False
            with self._lock:
                self._flush()
        if self._mode is None or self._mode[0] != decision.mode:
            before = None if self._mode is None else str(self._mode[0])
            self._event(
                {"type": "mode", "before": before, "after": str(decision.mode)}
                | {"reason": decision.reason, **stamp}
            )
        refresh = self.settings.mode_refresh_s
        if (
            state != self._mode
            or republish
            or (refresh > 0 and now - self._mode_sent_at >= refresh)
        ):
            self._mode = state
            self._mode_sent_at = now
            self._mode_payload = json.dumps(
                {"mode": str(decision.mode), "reason": decision.reason, "speed": decision.speed}
                | {"d": d, **stamp}
            )
            self._publish(self.topics["mode"], self._mode_payload, retain=True)
        self._fault_event(result.faults, stamp)
        self._occupancy(result, republish)

    def _fault_event(self, faults: list[str], stamp: dict[str, Any]) -> None:
        now = {cause_key(f): f for f in faults}
        if now.keys() == self._faults.keys():
            return
        before, self._faults = self._faults, now
        self._event(
            {"type": "fault", "before": list(before.values()), "after": list(now.values())}
            | {"new": [f for k, f in now.items() if k not in before]}
            | {"cleared": [f for k, f in before.items() if k not in now]}
            | stamp
        )

    def _occupancy(self, result: FrameResult, republish: bool) -> None:
        people: dict[str, set[int]] = {zone: set() for zone in self._zones}
        for hit in result.hits:
            people.setdefault(hit.zone, set()).add(id(hit.detection))
        for zone, who in people.items():
            if republish or self._zones.get(zone) != len(who):
                self._zones[zone] = len(who)
                topic = f"{self.topics['zones']}/{_topic_level(zone)}"
                self._publish(topic, str(len(who)), retain=True)

    def _event(self, body: dict[str, Any]) -> None:
        """Events keep their order: while the broker is away they wait here (the newest
        `queue` of them), and go first once it is back."""
        payload = json.dumps(body)
        with self._lock:
            if not self.connected.is_set():
                if len(self._backlog) == self._backlog.maxlen:
                    self.not_queued += 1
                self._backlog.append(payload)
                return
            self._flush()
            self._publish(self.topics["events"], payload, retain=False)

    def _flush(self) -> None:
        while self._backlog:
            self._publish(self.topics["events"], self._backlog.popleft(), retain=False)

    def _publish(self, topic: str, payload: str, retain: bool) -> None:
        """Hand a message to paho, only while connected: paho sends what it was given while
        disconnected after what it is given once connected, out of order. The retained
        topics need no backlog: the current state is published again on reconnecting."""
        client = self.client
        if client is None or not self.connected.is_set():
            return
        import paho.mqtt.client as paho

        info = client.publish(topic, payload, qos=QOS, retain=retain)
        if info.rc == paho.MQTT_ERR_QUEUE_SIZE:
            self.not_queued += 1

    def finish(self) -> None:
        """A clean exit: the retained mode reads STOP (the run's final command) and `stopped`
        reaches the broker if it can, then disconnect."""
        client = self.client
        if client is None:
            return
        try:
            if not self.connected.is_set():  # a short run can end before the first connect
                self.connected.wait(FINISH_WAIT_S)
            if self.connected.is_set():
                with self._lock:
                    self._flush()
                if self._republish:  # connected after the last frame: the zones not yet sent
                    for zone, people in self._zones.items():
                        topic = f"{self.topics['zones']}/{_topic_level(zone)}"
                        self._publish(topic, str(max(people, 0)), retain=True)
                final = {"mode": "stop", "reason": "run ended", "speed": 0.0, "d": None}
                stamp = {"frame": None, "t_capture": None, "time": round(time.time(), 6)}
                client.publish(self.topics["mode"], json.dumps(final | stamp), qos=QOS, retain=True)
                info = client.publish(self.topics["available"], "stopped", qos=QOS, retain=True)
                info.wait_for_publish(FINISH_WAIT_S)
            client.disconnect()
        finally:
            client.loop_stop()
            self.client = None
        if self.not_queued:
            log.warning(
                "mqtt: %d messages dropped while %s:%d was away (queue %d)",
                self.not_queued,
                *self._where(),
                self.settings.queue,
            )

    def _where(self) -> tuple[str, int]:
        return self.settings.host, self.settings.port


def _topic_level(name: str) -> str:
    """A zone name as one topic level: '/', '+', '#' and NUL become '_'."""
    return re.sub(r"[/+#\x00]", "_", name) or "_"


def _command_word(text: str) -> str:
    """`stop`, `STOP` or `{"command": "stop"}` all read as `stop`."""
    if text.startswith("{"):
        try:
            body = json.loads(text)
        except ValueError:
            return text.lower()
        if isinstance(body, dict) and isinstance(body.get("command"), str):
            return str(body["command"]).strip().lower()
    return text.lower()
