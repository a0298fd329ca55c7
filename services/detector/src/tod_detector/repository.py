"""The alert repository interface (SQLite is the embedded default; PostgreSQL later)."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Protocol

from tod_detector.model import Alert, AlertKind, AlertStatus, NewAlert, Severity

MAX_PAGE = 1000


@dataclass(frozen=True)
class AlertQuery:
    vehicle_id: str | None = None
    kind: AlertKind | None = None
    severity: Severity | None = None
    status: AlertStatus | None = None
    since: datetime | None = None  # starts_at >= since
    until: datetime | None = None  # starts_at < until


@dataclass(frozen=True)
class Page:
    items: list[Alert]
    next_cursor: str | None


class AlertRepository(Protocol):
    def upsert(self, alert: NewAlert) -> tuple[Alert, bool]:
        """Store a new alert, or merge into the one with the same fingerprint; (stored, created)."""
        ...

    def get(self, alert_id: str) -> Alert | None: ...

    def query(self, q: AlertQuery, *, cursor: str | None = None, limit: int = 100) -> Page:
        """Newest first; ``cursor`` from a previous page (stable under concurrent inserts)."""
        ...

    def writable(self) -> bool: ...

    def close(self) -> None: ...
