"""SQLite alert repository: the embedded default behind :class:`~tod_detector.repository.AlertRepository`.

- One connection (WAL, ``synchronous=NORMAL``) guarded by a lock, so the ingest
  worker can write while uvicorn's threads read.
- Deduplication by fingerprint: an ``upsert`` of a known fingerprint merges into
  the stored alert (same id, same start) and increments ``occurrences``.
- Ids are ``alr-`` + a 26-character ULID (48-bit ms timestamp + 80 random bits,
  Crockford base32, monotonic within a process), assigned at insert and persisted.
- Order is insertion order, newest first (``seq``, an AUTOINCREMENT row id,
  descending). A cursor is the opaque ``base64url("v1.<seq>")`` of the last row
  of a page; the next page is ``seq < that``, so rows inserted meanwhile never
  shift a page (no duplicates, no skipped rows).
- Times are stored as integer ns since the epoch, UTC (naive datetimes are taken
  as UTC), which orders ``since``/``until`` correctly; the full alert is kept as
  JSON next to the indexed columns.
- Nothing is bounded silently: SQLite errors (read-only file, lock timeout, disk
  full) propagate to the caller; :meth:`SqliteAlertRepository.writable` probes
  writability without changing anything.
"""

from __future__ import annotations

import base64
import binascii
import re
import secrets
import sqlite3
import threading
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from tod_detector.model import Alert, NewAlert
from tod_detector.repository import MAX_PAGE, AlertQuery, Page

SCHEMA_VERSION = 1

_SCHEMA_V1 = (
    """CREATE TABLE alerts (
        seq INTEGER PRIMARY KEY AUTOINCREMENT,
        id TEXT NOT NULL UNIQUE,
        fingerprint TEXT NOT NULL UNIQUE,
        vehicle_id TEXT NOT NULL,
        kind TEXT NOT NULL,
        severity TEXT NOT NULL,
        status TEXT NOT NULL,
        starts_at_ns INTEGER NOT NULL,
        updated_at_ns INTEGER NOT NULL,
        body TEXT NOT NULL
    )""",
    "CREATE INDEX alerts_vehicle_seq ON alerts (vehicle_id, seq)",
    "CREATE INDEX alerts_kind_seq ON alerts (kind, seq)",
    "CREATE INDEX alerts_severity_seq ON alerts (severity, seq)",
    "CREATE INDEX alerts_status_seq ON alerts (status, seq)",
    "CREATE INDEX alerts_starts_at ON alerts (starts_at_ns)",
)

_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)
_CROCKFORD = "0123456789ABCDEFGHJKMNPQRSTVWXYZ"
_CURSOR_TEXT = re.compile(r"^[A-Za-z0-9_-]{1,40}$")
_CURSOR_BODY = re.compile(r"^v1\.([1-9][0-9]{0,18})$")
_MAX_SEQ = 2**63 - 1


def utc(dt: datetime) -> datetime:
    """``dt`` as an aware UTC datetime (a naive one is taken to be UTC already)."""
    return dt.replace(tzinfo=UTC) if dt.tzinfo is None else dt.astimezone(UTC)


def to_ns(dt: datetime) -> int:
    """Integer ns since the epoch (exact: no float rounding)."""
    return ((utc(dt) - _EPOCH) // timedelta(microseconds=1)) * 1000


def encode_cursor(seq: int) -> str:
    return base64.urlsafe_b64encode(f"v1.{seq}".encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> int:
    """The row id a cursor points after; ``ValueError`` if it is not one this store issued."""
    if not _CURSOR_TEXT.match(cursor):
        raise ValueError("malformed cursor")
    try:
        text = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode("ascii")
    except (binascii.Error, UnicodeDecodeError, ValueError):
        raise ValueError("malformed cursor") from None
    m = _CURSOR_BODY.match(text)
    if m is None or int(m.group(1)) > _MAX_SEQ:
        raise ValueError("malformed cursor")
    return int(m.group(1))


class UlidGenerator:
    """Monotonic ULIDs: 48-bit ms timestamp + 80 random bits, 26 Crockford base32 characters."""

    def __init__(self) -> None:
        self._last_ms = -1
        self._last_rand = 0

    def next(self, now: datetime) -> str:
        ms = to_ns(now) // 1_000_000
        if ms <= self._last_ms:  # same ms (or the clock stepped back): keep order by incrementing
            ms, rand = self._last_ms, self._last_rand + 1
            if rand >= 1 << 80:
                ms, rand = ms + 1, secrets.randbits(79)
        else:
            rand = secrets.randbits(79)  # top bit clear leaves room to increment within the ms
        if not 0 <= ms < 1 << 48:
            raise ValueError(f"timestamp out of ULID range: {now!r}")
        self._last_ms, self._last_rand = ms, rand
        value = (ms << 80) | rand
        return "".join(_CROCKFORD[(value >> (5 * i)) & 31] for i in range(25, -1, -1))


def _now() -> datetime:
    return datetime.now(UTC)


class SqliteAlertRepository:
    """:class:`~tod_detector.repository.AlertRepository` on one SQLite file (see the module doc)."""

    def __init__(
        self,
        path: Path | str,
        *,
        busy_timeout_s: float = 5.0,
        clock: Callable[[], datetime] = _now,
    ) -> None:
        self.path = str(path)
        self._clock = clock
        self._ids = UlidGenerator()
        self._lock = threading.Lock()
        self._closed = False
        self._conn = sqlite3.connect(self.path, timeout=busy_timeout_s, isolation_level=None, check_same_thread=False)
        try:
            self._setup()
        except BaseException:
            self._conn.close()
            raise

    # -- setup ---------------------------------------------------------------------------------

    def _setup(self) -> None:
        conn = self._conn
        mode = str(conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]).lower()
        if mode != "wal" and not (mode == "memory" and self.path == ":memory:"):
            raise RuntimeError(f"{self.path}: cannot enable WAL journal mode (got {mode!r})")
        conn.execute("PRAGMA synchronous=NORMAL")
        with self._transaction():
            conn.execute(
                "CREATE TABLE IF NOT EXISTS schema_version ("
                " id INTEGER PRIMARY KEY CHECK (id = 1), version INTEGER NOT NULL)"
            )
            row = conn.execute("SELECT version FROM schema_version WHERE id = 1").fetchone()
            version = 0 if row is None else int(row[0])
            if version > SCHEMA_VERSION:
                raise RuntimeError(f"{self.path}: alert schema v{version} is newer than this code's v{SCHEMA_VERSION}")
            if version == 0:
                for stmt in _SCHEMA_V1:
                    conn.execute(stmt)
                conn.execute("INSERT INTO schema_version (id, version) VALUES (1, ?)", (SCHEMA_VERSION,))
            # future migrations: `if version < 2: ...; UPDATE schema_version SET version = 2`

    def _transaction(self) -> _Txn:
        return _Txn(self._conn)

    def schema_version(self) -> int:
        with self._lock:
            return int(self._conn.execute("SELECT version FROM schema_version WHERE id = 1").fetchone()[0])

    # -- AlertRepository -----------------------------------------------------------------------

    def upsert(self, alert: NewAlert) -> tuple[Alert, bool]:
        """Insert, or merge into the alert with the same fingerprint; returns (stored, created).

        A merge keeps id, vehicle, kind, starts_at(_sim) and the first location /
        intersection / expected (filling them if they were unknown), takes the new
        severity, status, ends_at(_sim), observed, evidence, summary and
        suppressed_reason, stamps ``updated_at`` and increments ``occurrences``.
        A fingerprint reused for another vehicle or kind is a caller bug: ``ValueError``.
        """
        with self._lock, self._transaction():
            conn = self._conn
            now = utc(self._clock())
            row = conn.execute("SELECT seq, body FROM alerts WHERE fingerprint = ?", (alert.fingerprint,)).fetchone()
            if row is None:
                data = alert.model_dump()
                data.update(
                    id="alr-" + self._ids.next(now),
                    updated_at=now,
                    occurrences=1,
                    starts_at=utc(alert.starts_at),
                    ends_at=None if alert.ends_at is None else utc(alert.ends_at),
                )
                stored = Alert.model_validate(data)
                conn.execute(
                    "INSERT INTO alerts (id, fingerprint, vehicle_id, kind, severity, status,"
                    " starts_at_ns, updated_at_ns, body) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (stored.id, stored.fingerprint, *self._columns(stored), stored.model_dump_json()),
                )
                return stored, True
            seq, body = int(row[0]), str(row[1])
            old = Alert.model_validate_json(body)
            if (old.vehicle_id, old.kind) != (alert.vehicle_id, alert.kind):
                raise ValueError(
                    f"fingerprint {alert.fingerprint} belongs to {old.vehicle_id}/{old.kind.value}, "
                    f"not {alert.vehicle_id}/{alert.kind.value}"
                )
            data = old.model_dump()
            data.update(
                severity=alert.severity,
                status=alert.status,
                ends_at_sim=alert.ends_at_sim,
                ends_at=None if alert.ends_at is None else utc(alert.ends_at),
                location=old.location if old.location is not None else alert.location,
                intersection_id=old.intersection_id if old.intersection_id is not None else alert.intersection_id,
                expected=old.expected if old.expected is not None else alert.expected,
                observed=alert.observed,
                evidence=alert.evidence,
                summary=alert.summary,
                suppressed_reason=alert.suppressed_reason,
                updated_at=now,
                occurrences=old.occurrences + 1,
            )
            stored = Alert.model_validate(data)
            conn.execute(
                "UPDATE alerts SET vehicle_id = ?, kind = ?, severity = ?, status = ?, starts_at_ns = ?,"
                " updated_at_ns = ?, body = ? WHERE seq = ?",
                (*self._columns(stored), stored.model_dump_json(), seq),
            )
            return stored, False

    @staticmethod
    def _columns(a: Alert) -> tuple[str, str, str, str, int, int]:
        return (
            a.vehicle_id,
            a.kind.value,
            a.severity.value,
            a.status.value,
            to_ns(a.starts_at),
            to_ns(a.updated_at),
        )

    def get(self, alert_id: str) -> Alert | None:
        with self._lock:
            row = self._conn.execute("SELECT body FROM alerts WHERE id = ?", (alert_id,)).fetchone()
        return None if row is None else Alert.model_validate_json(row[0])

    def query(self, q: AlertQuery, *, cursor: str | None = None, limit: int = 100) -> Page:
        """Newest first (insertion order); ``ValueError`` for a malformed cursor or a limit not in 1..1000."""
        if isinstance(limit, bool) or not isinstance(limit, int) or not 1 <= limit <= MAX_PAGE:
            raise ValueError(f"limit must be an integer in 1..{MAX_PAGE}")
        where: list[str] = []
        args: list[Any] = []
        if cursor is not None:
            where.append("seq < ?")
            args.append(decode_cursor(cursor))
        for column, value in (
            ("vehicle_id", q.vehicle_id),
            ("kind", None if q.kind is None else q.kind.value),
            ("severity", None if q.severity is None else q.severity.value),
            ("status", None if q.status is None else q.status.value),
        ):
            if value is not None:
                where.append(f"{column} = ?")
                args.append(value)
        if q.since is not None:
            where.append("starts_at_ns >= ?")
            args.append(to_ns(q.since))
        if q.until is not None:
            where.append("starts_at_ns < ?")
            args.append(to_ns(q.until))
        sql = "SELECT seq, body FROM alerts"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY seq DESC LIMIT ?"
        args.append(limit + 1)
        with self._lock:
            rows = self._conn.execute(sql, args).fetchall()
        items = [Alert.model_validate_json(body) for _seq, body in rows[:limit]]
        next_cursor = encode_cursor(int(rows[limit - 1][0])) if len(rows) > limit else None
        return Page(items=items, next_cursor=next_cursor)

    def writable(self) -> bool:
        """Whether a write would succeed now: take the write lock, touch a row, roll back."""
        with self._lock:
            if self._closed:
                return False
            try:
                self._conn.execute("BEGIN IMMEDIATE")
                try:
                    self._conn.execute("UPDATE schema_version SET version = version WHERE id = 1")
                finally:
                    if self._conn.in_transaction:
                        self._conn.execute("ROLLBACK")
            except sqlite3.Error:
                return False
            return True

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._conn.close()


class _Txn:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (or ``ROLLBACK`` on any exception)."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self._conn = conn

    def __enter__(self) -> None:
        self._conn.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        if exc_type is None:
            try:
                self._conn.execute("COMMIT")
                return
            except BaseException:
                if self._conn.in_transaction:
                    self._conn.execute("ROLLBACK")
                raise
        if self._conn.in_transaction:
            self._conn.execute("ROLLBACK")
