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
    # Intra-op threads of torch; 0 keeps torch's default (one per core). One by default: beside other
    # work on the machine, more threads wait for each other (service/README.md, "Threads").
    torch_threads: int = Field(1, ge=0, le=256)
    # Where the network runs: cpu, or cuda / cuda:N (the neighbour search then runs dense on the GPU;
    # the post-processing stays on the CPU). A cuda device torch cannot see stops startup.
    device: str = Field("cpu", pattern=r"^(cpu|cuda(:[0-9]+)?)$")

    # Request limits. The body limit is checked against Content-Length before reading, and
    # again while streaming; the point limit while parsing, before the points are built.
    max_points: int = Field(200_000, ge=1)
    max_body_bytes: int = Field(32 * 1024 * 1024, ge=1024)
    max_batch_clouds: int = Field(16, ge=1, le=1024)
    # The collision check's work per request (a batch's clouds share it equally): points × grasps
    # tested. A cloud whose top_k alone would need more than its share is refused (422); otherwise
    # the search for free grasps stops when the share is spent.
    max_collision_tests: int = Field(10_000_000, ge=1)

    # Slow clients: a body must arrive whole within body_timeout_s once the service starts
    # reading it (else 408), and at most max_body_readers requests read or parse a body at once
    # (more get 503 with Retry-After). Only a complete, parsed body is admitted for inference.
    body_timeout_s: float = Field(10.0, gt=0)
    max_body_readers: int = Field(32, ge=1, le=10_000)

    # Concurrency: at most max_concurrent inferences run at once (each in a worker thread);
    # up to queue_size more wait; beyond that the service answers 503 with Retry-After.
    max_concurrent: int = Field(1, ge=1, le=64)
    queue_size: int = Field(8, ge=0, le=10_000)
    retry_after_s: int = Field(1, ge=1)

    # Bearer tokens, comma-separated. When set, /detect, /detect/batch and /metrics need
    # `Authorization: Bearer <one of them>`; the health probes and the model metadata stay open.
    api_keys: str = ""

    # Loopback by default: exposing the service is a deliberate choice (the container sets 0.0.0.0).
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"
    # On SIGTERM uvicorn stops accepting connections and waits this long for in-flight requests;
    # those still running then are answered 503 with Retry-After.
    shutdown_timeout_s: float = Field(30.0, ge=0)

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower(cls, value):
        return value.lower() if isinstance(value, str) else value

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(k.strip() for k in self.api_keys.split(",") if k.strip())
