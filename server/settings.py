"""Service settings: one object, read from the environment (prefix ``HOPPER_``) or the CLI."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field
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


@lru_cache
def get_settings() -> ServiceSettings:
    """The settings of this process, read once from the environment."""
    return ServiceSettings()
