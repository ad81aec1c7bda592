"""The cell as a PLC sees it: an OPC UA server with one `Cell` object.

A PLC or a SCADA reads the cell's state the way it reads any machine's: variables under
`Objects/Cell` (namespace `namespace`, string node ids `Cell.<Name>`):

- `Mode` (Int32: 0 normal, 1 slow, 2 stop), `Reason` (String), `SpeedOverride` (Double: the
  fraction of NORMAL speed the decision allows, 0 in STOP), `Heartbeat` (UInt32, +1 per frame:
  a PLC watchdog sees the cell is alive), `Faults` (String array: the active fault causes);
- `Zones/<zone>` (Int32, `Cell.Zones.<zone>`): the people in each zone;
- one method, `RequestStop()`: holds the arm in STOP for the rest of the run
  (`RunContext.hold_stop`). Nothing else is writable: no node, no method releases the arm.

Each value's SourceTimestamp is when fencekit published it. The server runs on asyncua's own
event loop in a thread of its own; results reach it through a QueuedObserver (a bounded queue,
dropped and counted past it), so the control loop pays one `put_nowait` per frame.

The endpoint is on loopback by default. Other hosts need `allow_remote: true`, a signing and
encrypting security policy with the server's certificate and key, and a user (the web view's
rule: explicit opt-in and a credential). With a user set, anonymous sessions are refused.

asyncua is imported only when a run starts the server (the `opcua` extra).
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import threading
import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from datetime import UTC
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, cast

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    ValidationInfo,
    field_validator,
    model_validator,
)

from fencekit.integrations import zone_names
from fencekit.observers import QueuedObserver
from fencekit.types import Mode

if TYPE_CHECKING:
    from fencekit.observers import RunContext
    from fencekit.results import FrameResult

log = logging.getLogger("fencekit.opcua")

START_WAIT_S = 15.0
"""How long start waits for the server to listen (asyncua builds its address space first)."""
WRITE_WAIT_S = 1.0
"""How long the observer's thread waits for one frame's values to be written."""
STOP_WAIT_S = 1.5
"""How long closing waits for the server to stop."""

SecurityPolicy = Literal[
    "None",
    "Basic256Sha256_Sign",
    "Basic256Sha256_SignAndEncrypt",
    "Aes128Sha256RsaOaep_Sign",
    "Aes128Sha256RsaOaep_SignAndEncrypt",
    "Aes256Sha256RsaPss_Sign",
    "Aes256Sha256RsaPss_SignAndEncrypt",
]
VARIABLES = ("Mode", "Reason", "SpeedOverride", "Heartbeat", "Faults")


class _Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class OpcUaConfig(_Settings):
    """The OPC UA endpoint: loopback and anonymous unless serving other machines is asked for."""

    allow_remote: bool = Field(
        False,
        description="serve other machines (a non-loopback host); needs an encrypting "
        "security_policy, certificate, private_key, username and password",
    )
    host: str = Field("127.0.0.1", min_length=1, description="address to listen on")
    port: int = Field(4840, ge=1, le=65535)
    namespace: str = Field("urn:fencekit:cell", min_length=1, description="namespace URI")
    security_policy: SecurityPolicy = Field(
        "None", description="the one policy the endpoint offers; None = no security (loopback)"
    )
    certificate: str | None = Field(None, description="the server's certificate (DER or PEM)")
    private_key: str | None = Field(None, description="its private key (PEM)")
    username: str | None = Field(
        None, min_length=1, description="the one user; set, anonymous is refused"
    )
    password: SecretStr | None = Field(None, description="the user's password; shown masked")

    @field_validator("host")
    @classmethod
    def _loopback_unless_allowed(cls, host: str, info: ValidationInfo) -> str:
        if not _is_loopback(host) and not info.data.get("allow_remote"):
            raise ValueError(
                f"{host!r} is not a loopback address; to serve other machines set "
                "telemetry.opcua.allow_remote: true, a security_policy and a user"
            )
        return host

    @field_validator("certificate", "private_key")
    @classmethod
    def _a_file(cls, path: str | None) -> str | None:
        if path is not None and not Path(path).is_file():
            raise ValueError(f"no such file {path!r}")
        return path

    @field_validator("password")
    @classmethod
    def _long_enough(cls, password: SecretStr | None) -> SecretStr | None:
        if password is not None and len(password.get_secret_value()) < 8:
            raise ValueError("must be at least 8 characters (the password itself is not shown)")
        return password

    @model_validator(mode="after")
    def _secure_for_remote(self) -> OpcUaConfig:
        if (self.username is None) != (self.password is None):
            raise ValueError("username and password go together")
        if self.security_policy != "None" and (
            self.certificate is None or self.private_key is None
        ):
            raise ValueError(
                f"security_policy {self.security_policy} needs certificate and private_key"
            )
        if self.allow_remote or not _is_loopback(self.host):
            if not self.security_policy.endswith("SignAndEncrypt"):
                raise ValueError(
                    "serving other machines needs a security_policy that signs and encrypts "
                    "(e.g. Basic256Sha256_SignAndEncrypt)"
                )
            if self.username is None:
                raise ValueError("serving other machines needs a username and password")
        return self

    @property
    def endpoint(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"opc.tcp://{host}:{self.port}/"


def _is_loopback(host: str) -> bool:
    from fencekit.config import WebConfig

    return WebConfig.is_loopback(host)


class OpcUaCell(QueuedObserver):
    """Serves the `Cell` object; each result is written on asyncua's loop (its own thread)."""

    name = "opcua"

    def __init__(self, settings: OpcUaConfig, capacity: int = 64):
        super().__init__(capacity=capacity)
        self.settings = settings
        self.late = 0
        """Frames whose values the server took longer than WRITE_WAIT_S to write."""
        self.stop_requests = 0
        self.node_ids: dict[str, Any] = {}
        """Name -> NodeId of every variable (`Zones/<zone>` for a zone), once started."""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: Any = None
        self._ready: Future[None] = Future()
        self._abandoned = threading.Event()
        self._stopped: asyncio.Event | None = None
        self._server_thread: threading.Thread | None = None
        self._written: dict[str, Any] = {}
        self._heartbeat = 0
        self._namespace = 0

    def begin(self, run: RunContext) -> None:
        """Start the server on its own thread and wait (bounded) until it listens."""
        zones = zone_names(run, log)
        quiet = logging.getLogger("asyncua")
        if quiet.level == logging.NOTSET:  # it logs every node it builds at INFO
            quiet.setLevel(logging.WARNING)
        self._server_thread = threading.Thread(
            target=asyncio.run, args=(self._run_server(zones),), name="fencekit-opcua-server"
        )
        self._server_thread.daemon = True
        self._server_thread.start()
        try:
            self._ready.result(timeout=START_WAIT_S)
        except FutureTimeout:
            self._abandoned.set()  # it stops as soon as it has started, if it ever does
            why = f"the OPC UA server did not start within {START_WAIT_S:g} s"
            raise RuntimeError(why) from None
        log.info("opcua: serving the cell at %s", self.settings.endpoint)

    @property
    def endpoint(self) -> str:
        return self.settings.endpoint

    async def _run_server(self, zones: list[str]) -> None:
        try:
            try:
                from asyncua import Server, ua
            except ImportError:
                why = "telemetry.opcua needs asyncua: pip install 'fencekit[opcua]'"
                raise RuntimeError(why) from None

            s = self.settings
            server = Server(user_manager=cast(Any, _OneUser(s.username, s.password)))
            await server.init()
            server.set_endpoint(s.endpoint)
            server.set_server_name("fencekit cell")
            server.set_security_policy([getattr(ua.SecurityPolicyType, _policy_name(s))])
            server.set_identity_tokens(
                [ua.AnonymousIdentityToken] if s.username is None else [ua.UserNameIdentityToken]
            )
            if s.certificate is not None and s.private_key is not None:
                await server.load_certificate(s.certificate)
                await server.load_private_key(s.private_key)
            idx = await server.register_namespace(s.namespace)
            self._namespace = idx
            await self._build(server, idx, zones)
            await server.start()
        except BaseException as exc:
            self._ready.set_exception(exc)
            return
        if self._abandoned.is_set():
            await server.stop()
            return
        self._loop = asyncio.get_running_loop()
        self._server = server
        self._stopped = asyncio.Event()
        self._ready.set_result(None)
        try:
            await self._stopped.wait()
        finally:
            await server.stop()

    async def _build(self, server: Any, idx: int, zones: list[str]) -> None:
        from asyncua import ua

        def node_id(name: str) -> str:
            return f"ns={idx};s=Cell.{name}"

        cell = await server.nodes.objects.add_object(
            f"ns={idx};s=Cell", ua.QualifiedName("Cell", idx)
        )
        initial: dict[str, tuple[Any, Any]] = {
            "Mode": (int(Mode.STOP), ua.VariantType.Int32),
            "Reason": ("starting: no frame decided yet", ua.VariantType.String),
            "SpeedOverride": (0.0, ua.VariantType.Double),
            "Heartbeat": (0, ua.VariantType.UInt32),
            "Faults": ([], ua.VariantType.String),
        }
        for name, (value, kind) in initial.items():
            variable = await cell.add_variable(
                node_id(name), ua.QualifiedName(name, idx), ua.Variant(value, kind)
            )
            self.node_ids[name] = variable.nodeid
        folder = await cell.add_folder(node_id("Zones"), ua.QualifiedName("Zones", idx))
        for zone in zones:
            await self._add_zone(folder, idx, zone)
        self._zones_folder = folder
        await cell.add_method(
            node_id("RequestStop"), ua.QualifiedName("RequestStop", idx), self._request_stop, [], []
        )

    async def _add_zone(self, folder: Any, idx: int, zone: str) -> None:
        from asyncua import ua

        variable = await folder.add_variable(
            f"ns={idx};s=Cell.Zones.{zone}",
            ua.QualifiedName(zone, idx),
            ua.Variant(0, ua.VariantType.Int32),
        )
        self.node_ids[f"Zones/{zone}"] = variable.nodeid

    def _request_stop(self, parent: Any) -> list[Any]:
        """The one method: stricter only (runs on asyncua's executor; hold_stop never blocks)."""
        self.stop_requests += 1
        if self.run is not None:
            self.run.hold_stop("opcua: RequestStop called")
        return []

    # the observer's thread

    def handle(self, result: FrameResult) -> None:
        loop = self._loop
        if loop is None:
            return
        self._heartbeat = (self._heartbeat + 1) % 2**32
        values = self._values(result)
        changed = {k: v for k, v in values.items() if self._written.get(k) != v}
        changed["Heartbeat"] = self._heartbeat
        future = asyncio.run_coroutine_threadsafe(self._write(changed, time.time()), loop)
        try:
            future.result(timeout=WRITE_WAIT_S)
        except FutureTimeout:
            self.late += 1
            return
        self._written.update(changed)

    def _values(self, result: FrameResult) -> dict[str, Any]:
        decision = result.decision
        motion = self.run.config.motion if self.run is not None else None
        if decision.mode == Mode.STOP:
            speed = 0.0
        elif decision.mode == Mode.SLOW and motion is not None:
            speed = decision.speed * motion.d_normal / motion.d_slow
        else:
            speed = decision.speed
        people: dict[str, set[int]] = {}
        for hit in result.hits:
            people.setdefault(hit.zone, set()).add(id(hit.detection))
        values: dict[str, Any] = {
            "Mode": int(decision.mode),
            "Reason": decision.reason,
            "SpeedOverride": speed,
            "Faults": list(result.faults),
        }
        for key in self.node_ids:
            if key.startswith("Zones/"):
                values[key] = 0
        for zone, who in people.items():
            values[f"Zones/{zone}"] = len(who)
        return values

    async def _write(self, values: dict[str, Any], stamp: float) -> None:
        from asyncua import ua

        kinds = {
            "Mode": ua.VariantType.Int32,
            "Reason": ua.VariantType.String,
            "SpeedOverride": ua.VariantType.Double,
            "Heartbeat": ua.VariantType.UInt32,
            "Faults": ua.VariantType.String,
        }
        when = ua.DateTime.fromtimestamp(stamp, UTC)
        for key, value in values.items():
            if key not in self.node_ids:
                await self._add_zone(
                    self._zones_folder, self._namespace, key.removeprefix("Zones/")
                )
            kind = kinds.get(key, ua.VariantType.Int32)
            data = ua.DataValue(ua.Variant(value, kind), SourceTimestamp=when, ServerTimestamp=when)
            await self._server.write_attribute_value(self.node_ids[key], data)

    def finish(self) -> None:
        """The run is over: Mode reads STOP, then the server stops (bounded)."""
        loop, stopped = self._loop, self._stopped
        if loop is None or stopped is None:
            return
        final = {"Mode": int(Mode.STOP), "Reason": "run ended", "SpeedOverride": 0.0}
        try:
            asyncio.run_coroutine_threadsafe(self._write(final, time.time()), loop).result(
                WRITE_WAIT_S
            )
        except Exception as exc:
            log.warning("opcua: the final STOP could not be written: %s", exc)
        loop.call_soon_threadsafe(stopped.set)
        if self._server_thread is not None:
            self._server_thread.join(STOP_WAIT_S)
        self._loop = None
        if self.late:
            log.warning("opcua: %d frames took over %g s to write", self.late, WRITE_WAIT_S)


class _OneUser:
    """asyncua's user manager: the configured user (or anyone, when none is), never an admin,
    so no session can add or delete nodes."""

    def __init__(self, username: str | None, password: SecretStr | None):
        self.username = username
        self.password = password

    def get_user(
        self,
        iserver: Any,
        username: str | None = None,
        password: str | None = None,
        certificate: Any = None,
    ) -> Any:
        from asyncua.crypto.permission_rules import User, UserRole

        if self.username is None:
            return User(role=UserRole.User)
        if username is None or password is None or self.password is None:
            return None
        ok_user = hmac.compare_digest(username.encode(), self.username.encode())
        ok_password = hmac.compare_digest(
            password.encode(), self.password.get_secret_value().encode()
        )
        if ok_user and ok_password:
            return User(role=UserRole.User, name=username)
        log.warning("opcua: refused a session for user %r (wrong name or password)", username[:40])
        return None


def _policy_name(settings: OpcUaConfig) -> str:
    return "NoSecurity" if settings.security_policy == "None" else settings.security_policy
