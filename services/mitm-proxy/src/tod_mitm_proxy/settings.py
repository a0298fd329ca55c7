"""mitm-proxy settings: flags and ``TOD_MITM_*`` environment variables."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from tod_common.secoc import AuthSettings
from tod_common.settings import ServiceSettings


class MitmSettings(ServiceSettings, AuthSettings):
    model_config = SettingsConfigDict(env_prefix="TOD_MITM_")

    api_host: str = Field(default="127.0.0.1", description="bind address of the REST API")
    api_port: int = Field(default=8082, ge=0, le=65535, description="REST API port (0 picks a free port)")
    max_vehicles: int = Field(
        default=1024,
        ge=1,
        description="per-vehicle state kept (table and publishers); beyond it the least recently seen vehicle "
        "is forgotten, never a new one refused",
    )
    vehicle_idle_s: float = Field(
        default=60.0, gt=0.0, allow_inf_nan=False, description="a vehicle not heard from for this long is forgotten"
    )
    max_live_attacks: int = Field(default=64, ge=1)
    max_attack_history: int = Field(default=256, ge=0)
    inbox_size: int = Field(default=10_000, ge=16, description="per-direction queue between Zenoh and the workers")
    insider: bool = Field(
        default=False,
        description="an attacker holding the symmetric keys (--keys-file / TOD_KEYS_FILE): re-sign the commands and "
        "telemetry it modifies, so that only physics and context reveal the attack (never the Ed25519 keys)",
    )
    attacks_file: Path | None = Field(
        default=None,
        description="AttackSpec to arm at start-up: a JSON list (snake_case or proto JSON mapping), "
        '{"attacks": [...]}, or a binary tod.v1.AttackList',
    )
