"""Service settings: one object, read from the environment (prefix ``HOPPER_``) or the CLI."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["ServiceSettings", "get_settings"]


class ServiceSettings(BaseSettings):
    """Settings of one service process.

    Every field can be set as an environment variable ``HOPPER_<NAME>`` (e.g.
    ``HOPPER_LIBRARY=out/library/default.h5``).
    """

    model_config = SettingsConfigDict(env_prefix="HOPPER_", frozen=True)

    library: Path | None = Field(None, description="path of the stance library (HDF5)")
    max_batch: int = Field(1000, ge=1, le=100_000, description="points per batch request")
    max_samples: int = Field(1001, ge=2, le=10_001, description="samples or times per point")
    max_body_bytes: int = Field(
        2_000_000, ge=1024, description="largest request body accepted, bytes"
    )
    online_time_limit: float = Field(
        0.5, gt=0, le=60, description="wall-clock cap of one opt-in online solve, s"
    )
    online_concurrency: int = Field(
        1, ge=1, le=64, description="online solves running at once (off the event loop)"
    )
    min_converged: float = Field(
        0.9, ge=0, le=1, description="fraction of converged entries a library needs to serve"
    )
    max_concurrency: int = Field(
        128,
        ge=1,
        le=100_000,
        description="requests handled at once per worker; past it, 503 overloaded at once",
    )
    retry_after: int = Field(1, ge=0, le=3600, description="Retry-After of a 503 overloaded, s")
    drain_timeout: float = Field(
        10.0, gt=0, le=600, description="on SIGTERM, longest wait for in-flight requests, s"
    )
    admin_token: SecretStr | None = Field(
        None,
        min_length=16,
        description="bearer token of POST /admin/reload; unset, the endpoint does not exist",
    )
    control_dir: Path | None = Field(
        None,
        description="directory of the reload pointer file the workers watch (set by "
        "hopper-serve); unset, reloads reach this process only",
    )
    reload_poll: float = Field(
        0.25, gt=0, le=60, description="how often a worker looks at the reload pointer, s"
    )
    access_log: bool = Field(
        False,
        description="one JSON line per request on stderr (stderr must be read: lines "
        "are dropped, not waited for, when it falls behind)",
    )
    fast_path: bool = Field(
        True,
        description="answer valid POST /v1/stance library queries past FastAPI's routing "
        "(server.fastpath); off, every request goes through the route (for comparison)",
    )
    otel: bool = Field(
        False,
        description="FastAPI's native OpenTelemetry instrumentation (FastAPI versions "
        "that have it): on, requests are traced and measured through the globally "
        "configured OpenTelemetry providers; off (default), FastAPI skips its check of "
        "those providers on every request (the service's own metrics are at /metrics)",
    )


@lru_cache
def get_settings() -> ServiceSettings:
    """The settings of this process, read once from the environment."""
    return ServiceSettings()
