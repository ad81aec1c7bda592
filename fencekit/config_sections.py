"""The config file's sections that are not plugins: one pydantic model per section.

`motion`, `telemetry` (with the live view, the metrics port and the integrations), `faults`
(the drills), `safety` (the time limits) and `runtime`. Each model forbids unknown keys, so a
misspelt key is an error naming its YAML path, never a silent default. fencekit/config.py
reads the file and resolves the plugin sections.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import ClassVar, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    ValidationInfo,
    field_validator,
    model_validator,
)

from fencekit.integrations.mcap import McapConfig
from fencekit.integrations.mqtt import MqttConfig
from fencekit.integrations.opcua import OpcUaConfig
from fencekit.integrations.ros2 import Ros2Config


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


MAX_DURATION_S = 1e9
"""The duration solvers' documented domain (plugins/optimizers/closed_form.py)."""


class MotionConfig(Section):
    """Move durations in seconds; [d_min, d_max] is the safety bound on every command."""

    d_normal: float = Field(5.0, gt=0, le=MAX_DURATION_S, allow_inf_nan=False)
    d_slow: float = Field(10.0, gt=0, le=MAX_DURATION_S, allow_inf_nan=False)
    d_min: float = Field(4.0, gt=0, le=MAX_DURATION_S, allow_inf_nan=False)
    d_max: float = Field(11.0, gt=0, le=MAX_DURATION_S, allow_inf_nan=False)
    d_initial: float = Field(
        5.0, gt=0, le=MAX_DURATION_S, allow_inf_nan=False, description="d_prev before any move"
    )
    d_prev_update: Literal["per_move", "per_frame"] = Field(
        "per_move",
        description="per_move: d_prev is the last issued move's d (the paper's code); "
        "per_frame: the last solve's d, every frame",
    )

    @model_validator(mode="after")
    def _bounds(self) -> MotionConfig:
        if self.d_min >= self.d_max:
            raise ValueError(f"d_min ({self.d_min}) must be < d_max ({self.d_max})")
        for name in ("d_normal", "d_slow", "d_initial"):
            value = getattr(self, name)
            if not self.d_min <= value <= self.d_max:
                raise ValueError(f"{name} ({value}) must lie in [d_min, d_max]")
        return self


VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov")
"""Containers `telemetry.video` can write (cv2.VideoWriter with its bundled FFmpeg)."""


class ServedConfig(Section):
    """A read-only server of fencekit's: loopback unless serving other machines is asked for
    (`allow_remote`), and then only with a token of 16 characters or more."""

    SECTION: ClassVar[str] = "telemetry"

    allow_remote: bool = Field(
        False, description="serve other machines (a non-loopback host); needs a token"
    )
    host: str = Field("127.0.0.1", min_length=1, description="address to listen on")
    port: int = Field(0, ge=0, le=65535, description="TCP port; 0 = any free port")
    token: SecretStr | None = Field(
        None,
        validate_default=True,
        description="bearer token every request must carry; required for a non-loopback host",
    )

    @field_validator("host")
    @classmethod
    def _loopback_unless_allowed(cls, host: str, info: ValidationInfo) -> str:
        if not cls.is_loopback(host) and not info.data.get("allow_remote"):
            raise ValueError(
                f"{host!r} is not a loopback address; to serve other machines set "
                f"{cls.SECTION}.allow_remote: true and a {cls.SECTION}.token"
            )
        return host

    @field_validator("token")
    @classmethod
    def _token_for_remote(cls, token: SecretStr | None, info: ValidationInfo) -> SecretStr | None:
        host = info.data.get("host")
        if token is None and host is not None and not cls.is_loopback(host):
            raise ValueError(f"required to serve a non-loopback host ({host!r})")
        if token is not None and len(token.get_secret_value()) < 16:
            raise ValueError("must be at least 16 characters (the token itself is not shown)")
        return token

    @staticmethod
    def is_loopback(host: str) -> bool:
        """localhost, or an IPv4/IPv6 loopback address (no other name is trusted to be one)."""
        if host == "localhost":
            return True
        try:
            return ipaddress.ip_address(host.strip("[]")).is_loopback
        except ValueError:
            return False


class WebConfig(ServedConfig):
    """The live web view: read-only, loopback unless serving other machines is asked for."""

    SECTION: ClassVar[str] = "telemetry.web"

    port: int = Field(8080, ge=0, le=65535, description="TCP port; 0 = any free port")
    token: SecretStr | None = Field(
        None,
        validate_default=True,
        description="bearer token every request must carry (Authorization: Bearer, or "
        "?token= for a browser); required for a non-loopback host",
    )
    fps: float = Field(10.0, gt=0, le=60, description="most frames per second sent to a browser")
    jpeg_quality: int = Field(80, ge=10, le=100)
    max_clients: int = Field(32, ge=1, le=256, description="open streams at once; more get 503")


class MetricsConfig(ServedConfig):
    """The Prometheus port: read-only, loopback unless serving other machines is asked for
    (the web view's rules: `allow_remote` and a token)."""

    SECTION: ClassVar[str] = "telemetry.metrics"

    port: int = Field(9108, ge=0, le=65535, description="TCP port; 0 = any free port")
    token: SecretStr | None = Field(
        None,
        validate_default=True,
        description="bearer token every scrape must carry (Prometheus: "
        "`authorization: {credentials: ...}`); required for a non-loopback host",
    )


class TelemetryConfig(Section):
    events: str | None = Field(
        None, description="JSON-lines event file; '-' for stdout; null for none"
    )
    events_every: Literal["frame", "change"] = "frame"
    summary: bool = True
    audit: str | None = Field(None, description="append-only write-ahead audit log (JSON lines)")
    audit_fsync: bool = Field(True, description="fsync every audit record before acting on it")
    video: str | None = Field(
        None,
        description="write the annotated view to this video file (.mp4, .avi, .mkv, .mov) at "
        "the source's frame rate; frames the view had no time for repeat the last one",
    )
    web: WebConfig | None = Field(
        None,
        description="serve the live view, /status and /metrics over HTTP ({} = the "
        "defaults); null = off",
    )

    cell: str | None = Field(
        None,
        min_length=1,
        max_length=64,
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:-]*$",
        description="the cell's name: the `cell` label on every metric; null = this "
        "machine's host name (one cell per machine)",
    )
    metrics: MetricsConfig | None = Field(
        None,
        description="serve Prometheus /metrics on a port of its own, without the web page "
        "({} = 127.0.0.1:9108); null = off",
    )
    mqtt: MqttConfig | None = Field(
        None,
        description="publish the mode, events and zone occupancy to an MQTT broker "
        "(docs/FLEET.md); null = off",
    )
    opcua: OpcUaConfig | None = Field(
        None,
        description="serve the cell to PLCs as an OPC UA server (docs/FLEET.md); null = off",
    )
    mcap: McapConfig | None = Field(
        None, description="record the run to an MCAP file for Foxglove (fencekit[foxglove])"
    )
    ros2: Ros2Config | None = Field(
        None,
        description="publish the decision on a ROS 2 graph over DDS, loopback unless an "
        "interface is named ({} = the defaults); null = off",
    )

    @field_validator("video")
    @classmethod
    def _video_suffix(cls, video: str | None) -> str | None:
        if video is not None and Path(video).suffix.lower() not in VIDEO_SUFFIXES:
            raise ValueError(f"must end in one of {', '.join(VIDEO_SUFFIXES)}, got {video!r}")
        return video


FAULT_KINDS: dict[str, tuple[str, ...]] = {
    "source": ("eof", "stall", "disconnect", "bad_shape", "bad_dtype", "empty", "stale"),
    "detector": ("raise", "nan", "inf", "wrong_type", "slow"),
    "optimizer": ("raise", "nan", "status"),
    "robot": ("disconnect", "raise", "timeout"),
    "events": ("disk_full",),
}


CAMERA_FAULT_STAGES = ("source", "detector")
"""The stages each camera has its own of; the others (optimizer, robot, events) are shared."""


class FaultSpec(Section):
    """One injected fault (see fencekit.faults)."""

    stage: Literal["source", "detector", "optimizer", "robot", "events"]
    kind: str
    at_frame: int = Field(
        0, ge=0, description="first frame affected (for the source: its read count)"
    )
    frames: int = Field(1, ge=1, description="how many frames are affected")
    seconds: float = Field(0.5, gt=0, le=60, description="duration of a stall / slow call")
    camera: str | None = Field(
        None,
        description="with `cameras:`, the one camera affected (source and detector faults: the "
        "other stages are the cell's); null = every camera",
    )

    @model_validator(mode="after")
    def _known(self) -> FaultSpec:
        kinds = FAULT_KINDS[self.stage]
        if self.kind not in kinds:
            raise ValueError(
                f"kind {self.kind!r} for stage {self.stage}: one of {', '.join(kinds)}"
            )
        return self

    def active(self, frame: int) -> bool:
        return self.at_frame <= frame < self.at_frame + self.frames


class FaultsConfig(Section):
    """Faults to inject, for tests and drills; empty in production."""

    inject: list[FaultSpec] = Field(default_factory=list)


class SafetyConfig(Section):
    watchdog_s: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        description="STOP if no frame completes the pipeline within this; "
        "default 3 frame periods, at most 0.2 s for a live source",
    )
    max_frame_age_s: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        description="a frame older than this at detection, or when its command is sent, "
        "is a fault; default = watchdog_s",
    )
    latency_quantile: float = Field(
        0.5,
        ge=0.5,
        le=1,
        allow_inf_nan=False,
        description="which quantile of the last 31 frames' sensor-to-command latency a "
        "tracker is handed (a kalman tracker's horizon_s: auto adds its stopping time to it): "
        "0.5 the median, 1 the worst of them",
    )


class RuntimeConfig(Section):
    capture_thread: bool | None = Field(
        None,
        description="read and decode frames in their own thread; null (auto) = for live sources "
        "only, which then keep just the latest frame. Replays decode inline: on 2 cores a decode "
        "thread only takes CPU from inference",
    )
    prefetch_frames: int = Field(4, ge=1, le=64, description="replays: frames decoded ahead")


PLAIN_SECTIONS: dict[str, type[Section]] = {
    "motion": MotionConfig,
    "telemetry": TelemetryConfig,
    "safety": SafetyConfig,
    "faults": FaultsConfig,
    "runtime": RuntimeConfig,
}
