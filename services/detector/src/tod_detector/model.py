"""The alert vocabulary and objects (pure; shared by the core, storage, REST and Zenoh).

Alerts follow Alertmanager's shape: a stable ``fingerprint`` identifies "the same
problem" (so repeated observations update one alert instead of creating new
ones), ``status`` is firing, suppressed (kept for audit with the reason) or
resolved, and ``starts_at``/``ends_at`` bound it in both simulation and wall time.
"""

from __future__ import annotations

import hashlib
from datetime import datetime
from enum import StrEnum
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class AlertKind(StrEnum):
    ROUTE_WRONG_MANEUVER = "route.wrong_maneuver"
    ROUTE_OFF_ROUTE = "route.off_route"
    ROUTE_TIME_WINDOW = "route.time_window"
    INTEGRITY_COMMAND_MISMATCH = "integrity.command_mismatch"
    INTEGRITY_STREAM_GAP = "integrity.stream_gap"
    INTEGRITY_AUTH_FAILURE = "integrity.auth_failure"
    INTEGRITY_UNKNOWN_CONFIG = "integrity.unknown_config"
    INTEGRITY_CONFIG_CHANGE = "integrity.config_change"
    PHYSICS_TURN_SIGNATURE = "physics.turn_signature"
    PHYSICS_RESIDUAL = "physics.residual"


class AlertStatus(StrEnum):
    FIRING = "firing"
    SUPPRESSED = "suppressed"
    RESOLVED = "resolved"


class Severity(StrEnum):
    INFO = "info"
    WARNING = "warning"
    CRITICAL = "critical"


class Location(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    lat: float = Field(ge=-90.0, le=90.0)
    lon: float = Field(ge=-180.0, le=180.0)


class NewAlert(BaseModel):
    """What the detection core raises; storage assigns the id (or merges by fingerprint)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    fingerprint: str = Field(min_length=1, max_length=128)
    vehicle_id: str = Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")
    kind: AlertKind
    severity: Severity
    status: AlertStatus
    starts_at_sim: float
    ends_at_sim: float | None = None
    starts_at: datetime
    ends_at: datetime | None = None
    location: Location | None = None
    intersection_id: str | None = None
    expected: str | None = None
    observed: str | None = None
    evidence: dict[str, Any] = Field(default_factory=dict)
    summary: str
    suppressed_reason: str | None = None


class LifecycleState(StrEnum):
    """The operator's view of an alert (independent of the detector's ``status``)."""

    OPEN = "open"
    ACKNOWLEDGED = "acknowledged"
    RESOLVED = "resolved"


class AuditAction(StrEnum):
    ACK = "ack"
    RESOLVE = "resolve"
    COMMENT = "comment"
    SILENCED = "silenced"  # a silence began to match (actor: its creator)
    UNSILENCED = "unsilenced"  # a silence that matched was expired (actor: who expired it)
    REOPENED = "reopened"  # the detector raised a resolved alert again (actor: detector)


class AuditEntry(BaseModel):
    """Who did what to an alert, and when (stored with the alert, never rewritten)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    at: datetime
    actor: str = Field(description="The principal of the bearer token (or `detector`)")
    action: AuditAction
    text: str | None = None


class Lifecycle(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    state: LifecycleState = LifecycleState.OPEN
    silenced_by: list[str] = Field(default_factory=list, description="Ids of the silences matching the alert")
    audit: list[AuditEntry] = Field(default_factory=list, description="Oldest first")


class Alert(NewAlert):
    """A stored alert."""

    id: str
    updated_at: datetime
    occurrences: int = 1
    lifecycle: Lifecycle = Field(default_factory=Lifecycle)


def fingerprint(*parts: object) -> str:
    """A stable, bounded identifier of 'the same problem' (vehicle, kind, place, ...)."""
    text = "\x1f".join(str(p) for p in parts)
    return hashlib.sha256(text.encode()).hexdigest()[:32]
