"""Service configuration, read from environment variables with the prefix GDN_.

Example: GDN_PORT=8080 GDN_TORCH_THREADS=2 GDN_CHECKPOINT=/models/gdn python -m service
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="GDN_", extra="ignore")

    # None: the checkpoint shipped with the package (model/checkpoints/default).
    checkpoint: Path | None = None
    # Detector runs on the CPU only (model.detector has no device option); any other value is refused.
    device: Literal["cpu"] = "cpu"
    # Intra-op threads of torch; 0 keeps torch's default (one per core).
    torch_threads: int = Field(0, ge=0, le=256)

    # Request limits. The body limit is checked against Content-Length before reading, and
    # again while streaming, so a huge body is refused without being held in memory.
    max_points: int = Field(200_000, ge=1)
    max_body_bytes: int = Field(32 * 1024 * 1024, ge=1024)
    max_batch_clouds: int = Field(16, ge=1, le=1024)

    # Concurrency: at most max_concurrent inferences run at once (each in a worker thread);
    # up to queue_size more wait; beyond that the service answers 503 with Retry-After.
    max_concurrent: int = Field(1, ge=1, le=64)
    queue_size: int = Field(8, ge=0, le=10_000)
    retry_after_s: int = Field(1, ge=1)

    host: str = "0.0.0.0"
    port: int = Field(8000, ge=0, le=65535)
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower(cls, value):
        return value.lower() if isinstance(value, str) else value
    # On SIGTERM uvicorn stops accepting connections and waits this long for in-flight requests.
    shutdown_timeout_s: float = Field(30.0, ge=0)
