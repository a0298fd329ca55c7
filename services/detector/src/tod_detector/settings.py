"""detector settings: flags and ``TOD_DETECTOR_*`` environment variables."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from tod_common.settings import ServiceSettings


class DetectorSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="TOD_DETECTOR_")

    api_host: str = "127.0.0.1"
    api_port: int = Field(default=8080, ge=0, le=65535)
    db: Path = Field(default=Path("detector-alerts.sqlite"), description="SQLite file of the alert store")
    max_vehicles: int = Field(default=1000, ge=1)
    idle_ttl_s: float = Field(default=300.0, gt=0.0, description="wall seconds before an idle vehicle is forgotten")
    stale_after_sim_s: float = Field(default=2.0, gt=0.0, description="sim seconds without telemetry = stale")
    queue_size: int = Field(default=50_000, ge=100)
