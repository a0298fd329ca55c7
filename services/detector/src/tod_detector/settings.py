"""detector settings: flags and ``TOD_DETECTOR_*`` environment variables."""

from __future__ import annotations

import re

from pydantic import Field, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from tod_common.secoc import AuthSettings
from tod_common.settings import ServiceSettings
from tod_detector.gcpolicy import FULL_PERIOD_S
from tod_detector.inflight import YIELD_SHARE


class DetectorSettings(ServiceSettings, AuthSettings):
    model_config = SettingsConfigDict(env_prefix="TOD_DETECTOR_")

    api_host: str = "127.0.0.1"
    api_port: int = Field(default=8080, ge=0, le=65535)
    db: str = Field(default="detector-alerts.sqlite", min_length=1,
                    description="the alert store: a SQLite file, or a postgresql:// URL (libpq; PG* env vars apply)")
    alert_max_age_days: float = Field(default=30.0, ge=0.0, le=36_500.0,
                                      description="alerts not updated for this many days are deleted (0 = no limit)")
    alert_max_rows: int = Field(default=1_000_000, ge=0,
                                description="above this many alerts the oldest inserted are deleted (0 = no limit)")
    max_vehicles: int = Field(default=1000, ge=1)
    idle_ttl_s: float = Field(default=300.0, gt=0.0, description="wall seconds before an idle vehicle is forgotten")
    stale_after_sim_s: float = Field(default=2.0, gt=0.0, description="sim seconds without telemetry = stale")
    queue_size: int = Field(default=50_000, ge=100)
    ingest_yield_share: float = Field(default=YIELD_SHARE, ge=0.0, le=1.0, description=(
        "share of its wall time the ingest worker may spend waiting for REST requests in flight, so they get "
        "the GIL without a forced switch (0 = never wait)"))
    gc_full_period_s: float = Field(default=FULL_PERIOD_S, ge=0.0, le=3600.0, description=(
        "the cyclic garbage collector's full passes (they stop every thread) run by the ingest worker this "
        "often, when no REST request is in flight, instead of CPython's own (0 = CPython's own)"))
    mission_parse_share: float = Field(default=0.05, gt=0.0, le=1.0,
                                       description="share of one core the mission worker may spend parsing")
    public_url: str | None = Field(default=None, description="the detector's URL as receivers reach it (the "
                                   "webhook's generatorURL); default http://<api_host>:<api_port>")
    webhook_urls: list[str] = Field(default_factory=list, description="Alertmanager-compatible receivers (base "
                                    "URL; /api/v2/alerts is appended); env: a JSON list")
    webhook_queue_size: int = Field(default=1000, ge=1, le=1_000_000)
    webhook_max_attempts: int = Field(default=6, ge=1, le=100)
    webhook_backoff_s: float = Field(default=0.5, gt=0.0, le=60.0, description="first retry delay (doubles)")
    webhook_backoff_max_s: float = Field(default=30.0, gt=0.0, le=3600.0)
    webhook_timeout_s: float = Field(default=5.0, gt=0.0, le=120.0)
    webhook_resend_s: float = Field(default=60.0, gt=0.0, le=3600.0, description="re-send firing alerts this often")
    sse_max_clients: int = Field(default=64, ge=1, le=10_000, description="event-stream clients per stream")
    shard_group: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_-]{1,64}$", description=(
        "partitioned detectors: join the shard group NAME (the detectors of a group share the fleet by "
        "rendezvous hashing of the vehicle id over the live members and one alert store); default: off, this "
        "detector handles every vehicle"))
    shard_member: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_-]{1,64}$", description=(
        "this detector's member id in its shard group (stable across restarts gives it the same vehicles "
        "back); default: <host>-<pid>"))
    shard_lease_s: float = Field(default=1.0, ge=0.2, le=10.0, description=(
        "Zenoh lease of a shard's session: a shard that hangs or loses its link leaves the group after this "
        "long (a killed one at once)"))
    shard_adopt_grace_s: float = Field(default=30.0, gt=0.0, le=3600.0, description=(
        "an adopted vehicle's firing alert that its new shard does not see again within this many seconds is "
        "resolved by it"))
    sse_send_timeout_s: float = Field(default=10.0, gt=0.0, le=600.0,
                                      description="a stream client that takes longer to accept one event is cut off")

    @model_validator(mode="after")
    def _shard_member_needs_a_group(self) -> DetectorSettings:
        if self.shard_member is not None and self.shard_group is None:
            raise ValueError("shard_member is set without shard_group: name the group (--shard-group NAME) too")
        return self

    @field_validator("db")
    @classmethod
    def _store_url(cls, v: str) -> str:
        """A plain path is SQLite, ``postgresql://`` / ``postgres://`` PostgreSQL; any other URL scheme is refused."""
        m = _SCHEME.match(v)
        if m is not None and m.group(1) not in ("postgresql", "postgres"):
            raise ValueError(f"unsupported alert store URL scheme {m.group(1)!r}: a SQLite path or postgresql://...")
        return v

    @field_validator("webhook_urls", "public_url")
    @classmethod
    def _http_urls(cls, v: list[str] | str | None) -> list[str] | str | None:
        for url in [v] if isinstance(v, str) else (v or []):
            if not re.match(r"^https?://[^/\s]+", url):
                raise ValueError(f"{url[:80]!r} is not an http:// or https:// URL")
        return v


_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")
