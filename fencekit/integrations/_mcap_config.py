"""`telemetry.mcap`: what a config may ask of a run's MCAP recording.

Checked when the config is loaded, before any run: a path ending in .mcap, a live server on
loopback only (foxglove-sdk's WebSocket server has no authentication), at least one of them.
Importable from fencekit.integrations.mcap, where the recorder that reads these settings is.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class LiveConfig(BaseModel):
    """`telemetry.mcap.live`: the same channels, live, through foxglove-sdk's WebSocket server.

    Loopback only: that server has no authentication (no token can be asked of a client), so
    serving other machines is refused rather than left open; tunnel to it instead."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    host: str = Field("127.0.0.1", min_length=1, description="a loopback address to listen on")
    port: int = Field(8765, ge=0, le=65535, description="TCP port; 0 = any free port")

    @field_validator("host")
    @classmethod
    def _loopback_only(cls, host: str) -> str:
        from fencekit.config import WebConfig

        if not WebConfig.is_loopback(host):
            raise ValueError(
                f"{host!r} is not a loopback address; foxglove-sdk's WebSocket server has no "
                "authentication, so it serves this machine only (from another, tunnel to it: "
                "ssh -L 8765:127.0.0.1:8765 THIS-HOST)"
            )
        return host


class McapConfig(BaseModel):
    """`telemetry.mcap`: a path (`run.mcap`), or a mapping with the options below."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    path: str | None = Field(
        None, description="the .mcap file to write (replaced if it exists); null = no file"
    )
    live: LiveConfig | None = Field(
        None,
        description="also serve the channels live to Foxglove over WebSocket, on loopback "
        "({} = the defaults: 127.0.0.1:8765); null = off",
    )
    jpeg_quality: int = Field(80, ge=10, le=100, description="JPEG quality of the images")
    queue: int = Field(
        32,
        ge=1,
        le=1024,
        description="frames waiting for the recorder before further ones are dropped (each "
        "holds its image: 32 frames of 1280x720 are about 90 MB)",
    )
    compression: Literal["zstd", "lz4", "none"] = Field(
        "zstd", description="compression of the file's chunks"
    )
    flush_s: float = Field(
        1.0,
        gt=0,
        le=3600,
        description="seconds of the run's time between flushes to the file (a crash loses at "
        "most this much; a write error is seen within it)",
    )

    @model_validator(mode="before")
    @classmethod
    def _path_alone(cls, data: Any) -> Any:
        return {"path": data} if isinstance(data, str) else data

    @field_validator("path")
    @classmethod
    def _mcap_suffix(cls, path: str | None) -> str | None:
        if path is not None and Path(path).suffix.lower() != ".mcap":
            raise ValueError(f"must end in .mcap, got {path!r}")
        return path

    @model_validator(mode="after")
    def _somewhere(self) -> McapConfig:
        if self.path is None and self.live is None:
            raise ValueError("set path (a file), live (the WebSocket server) or both")
        return self
