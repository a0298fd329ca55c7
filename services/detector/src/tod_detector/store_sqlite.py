"""SQLite alert repository: the embedded default behind :class:`~tod_detector.repository.AlertRepository`.

- One writer connection (WAL, ``synchronous=NORMAL``) guarded by a lock, and a small pool of
  read-only connections (:data:`READERS`) for the reads (queries, one alert, changes, firing counts,
  silences): in WAL mode a reader sees every committed write and never waits for the writer, so the
  API's reads never queue behind the ingest worker's upserts (issue 9). An in-memory database has
  no second connection: its reads share the writer's under the lock.
- Deduplication by fingerprint: an ``upsert`` of a known fingerprint merges into
  the stored alert (same id, same start) and increments ``occurrences``.
- Ids are ``alr-`` + a 26-character ULID (48-bit ms timestamp + 80 random bits,
  Crockford base32, monotonic within a process), assigned at insert and persisted.
- Order is insertion order, newest first (``seq``, an AUTOINCREMENT row id,
  descending, never reused). A cursor is the opaque ``base64url("v1.<seq>")`` of
  the last row of a page; the next page is ``seq < that``, so rows inserted or
  pruned meanwhile never shift a page (no duplicates, no skipped rows) and a
  cursor stays valid after the row it names was pruned.
- Times are stored as integer ns since the epoch, UTC (naive datetimes are taken
  as UTC), which orders ``since``/``until`` correctly; the full alert is kept as
  JSON next to the indexed columns. Every time is clamped to the store's range
  1970-01-01 .. 2200-01-01 UTC (:mod:`tod_detector.repository`), in the columns
  and in the stored alert alike, so no datetime the model allows makes a write
  fail; non-finite simulation times are stored as the nearest finite value (NaN:
  0.0 for ``starts_at_sim``, no end for ``ends_at_sim``) so every row reads back;
  evidence values JSON cannot carry are converted (``_normalized``), never a reason
  to lose an alert. The alert ``upsert`` returns is exactly what later reads return.
- Retention (off unless configured): an age limit (``max_age_s``: a row whose
  ``updated_at``, the store's own clock, never a sender's timestamp, is older is
  deleted, so an alert still being updated is never aged out) and a row limit
  (``max_rows``: the oldest rows *by insertion order* are deleted, whatever their
  status). Enforced amortized inside ``upsert``: every ``prune_every`` inserts or
  ``prune_interval_s`` seconds, at most ``prune_batch`` rows per pass through the
  ``updated_at`` and row-id indexes (never a table scan; the row count is kept in
  memory, counted once at open), continuing on the next upsert while a backlog
  remains; at open the store is pruned completely. So the table may exceed
  ``max_rows`` by up to ``prune_every`` rows between passes. A fingerprint whose
  alert was pruned starts a new alert (new id). Deleted rows are counted in
  ``tod_detector_alerts_pruned_total{reason="age"|"rows"}`` (and :attr:`pruned`);
  a failed pass (e.g. the file is locked) never fails the upsert that triggered
  it: it is counted in ``tod_detector_alerts_prune_failures_total``, logged once
  per interval, and retried at the next pass.
- The alert lifecycle (:mod:`tod_detector.lifecycle`): ``update`` applies an operator's
  transition atomically; the ``lifecycle`` column holds ``lifecycle.state`` for the filter.
  Silences (:mod:`tod_detector.silencing`) live in their own table; an upsert records the active
  silences matching the alert in ``lifecycle.silenced_by`` (a silenced alert is stored like any).
- Change sequence: every write of an alert (insert, merge, lifecycle change) takes the next
  number of the one-row ``alert_changes`` counter inside its transaction and stores it in the
  row's ``change_seq``, so the sequence is persisted (a restarted detector continues it),
  increasing in commit order and never reused; ``changes(after)`` reads the alerts changed since
  (the SSE stream's ``Last-Event-ID``). Listeners (:meth:`listen`) are called after each commit.
- Schema v3 (lifecycle, change sequence, silences) migrates a v1/v2 file in place: existing
  alerts read back with an open lifecycle and their row id as their change sequence.
- Several writer processes on one file (partitioned detectors on one host, :mod:`tod_detector.sharding`):
  safe. Every write is one ``BEGIN IMMEDIATE`` transaction, which takes the file's write lock *before*
  reading, so the fingerprint lookup and the insert or merge are atomic across processes (one row per
  fingerprint, every occurrence counted, no ``UNIQUE`` failure), the change counter row is incremented
  inside it (numbers unique and in commit order for every process), ids are ULIDs with 79 random bits
  (unique without coordination), and a writer waits up to ``busy_timeout_s`` for the lock. The row count is
  recounted inside each retention pass (another process's inserts are not in this one's count). A killed
  writer's open transaction is rolled back by the next opener (WAL), its committed alerts stay. Listeners
  hear only this process's commits. For several hosts use PostgreSQL.
- Nothing is bounded silently: SQLite errors (read-only file, lock timeout, disk
  full) of a write propagate to the caller; :meth:`SqliteAlertRepository.writable`
  probes writability without changing anything.
"""

from __future__ import annotations

import base64
import binascii
import logging
import math
import re
import secrets
import sqlite3
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge
from pydantic_core import PydanticSerializationError

from tod_common.badinput import Throttle
from tod_detector import lifecycle
from tod_detector.model import Alert, AlertStatus, LifecycleState, NewAlert, Severity
from tod_detector.repository import (
    MAX_PAGE,
    MAX_SILENCES,
    SILENCE_APPLY_MAX,
    SILENCE_KEEP_EXPIRED,
    STORE_MIN_NS,
    AlertQuery,
    Change,
    ChangeListener,
    Page,
    SilenceLimit,
    bound_ns,
    clamp_ns,
    clamp_time,
    exact_ns,
)
from tod_detector.silencing import Silence, SilenceSpec, expired, new_silence, silencing, with_status

SCHEMA_VERSION = 3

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
_SCHEMA_V2 = (
    # retention by age walks this index instead of the table
    "CREATE INDEX IF NOT EXISTS alerts_updated_at ON alerts (updated_at_ns)",
    # v1 stored a non-finite starts_at_sim as JSON null, which no longer reads back as an Alert
    "UPDATE alerts SET body = json_set(body, '$.starts_at_sim', 0.0)"
    " WHERE json_type(body, '$.starts_at_sim') = 'null'",
)

_SCHEMA_V3 = (
    "ALTER TABLE alerts ADD COLUMN lifecycle TEXT NOT NULL DEFAULT 'open'",
    "ALTER TABLE alerts ADD COLUMN change_seq INTEGER NOT NULL DEFAULT 0",
    "UPDATE alerts SET change_seq = seq",
    "CREATE INDEX alerts_change_seq ON alerts (change_seq)",
    "CREATE INDEX alerts_lifecycle_seq ON alerts (lifecycle, seq)",
    "CREATE TABLE alert_changes (id INTEGER PRIMARY KEY CHECK (id = 1), seq INTEGER NOT NULL)",
    "INSERT INTO alert_changes (id, seq) SELECT 1, coalesce(max(seq), 0) FROM alerts",
    """CREATE TABLE silences (
        seq INTEGER PRIMARY KEY AUTOINCREMENT,
        id TEXT NOT NULL UNIQUE,
        ends_at_ns INTEGER NOT NULL,
        body TEXT NOT NULL
    )""",
    "CREATE INDEX silences_ends_at ON silences (ends_at_ns)",
)

_CROCKFORD = "0123456789ABCDEFGHJKMNPQRSTVWXYZ"
_CURSOR_TEXT = re.compile(r"^[A-Za-z0-9_-]{1,40}$")
_CURSOR_BODY = re.compile(r"^v1\.([0-9]{1,19})$")
_MAX_SEQ = 2**63 - 1
_ULID_MAX_MS = (1 << 48) - 1
#: Read-only connections a file store opens at most (each read takes one; more concurrent reads wait).
READERS = 4
_log = logging.getLogger(__name__)


def utc(dt: datetime) -> datetime:
    """``dt`` as an aware UTC datetime inside the store's range (a naive one is taken to be UTC already)."""
    return clamp_time(dt)


def to_ns(dt: datetime) -> int:
    """Integer ns since the epoch, clamped to the store's range (exact: no float rounding)."""
    return clamp_ns(exact_ns(dt))


def finite(x: float) -> float:
    """``x`` held to the finite floats (+-inf to +-max, NaN to 0.0): JSON cannot carry the others."""
    if math.isnan(x):
        return 0.0
    return max(-sys.float_info.max, min(sys.float_info.max, x))


def _jsonable(value: Any) -> Any:
    """JSON-ready stand-in for an evidence value pydantic cannot serialize (numpy: ``tolist``; else ``str``)."""
    tolist = getattr(value, "tolist", None)
    if callable(tolist):
        try:
            return tolist()
        except Exception:  # anything odd falls back to its text
            pass
    return str(value)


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
    """Monotonic ULIDs: 48-bit ms timestamp + 80 random bits, 26 Crockford base32 characters.

    Never raises: the time is clamped to the store's range (whose ms fit 48 bits).
    """

    def __init__(self) -> None:
        self._last_ms = -1
        self._last_rand = 0

    def next(self, now: datetime) -> str:
        ms = to_ns(now) // 1_000_000
        if ms <= self._last_ms:  # same ms (or the clock stepped back): keep order by incrementing
            ms, rand = self._last_ms, self._last_rand + 1
            if rand >= 1 << 80:
                ms, rand = min(ms + 1, _ULID_MAX_MS), secrets.randbits(79)
        else:
            rand = secrets.randbits(79)  # top bit clear leaves room to increment within the ms
        self._last_ms, self._last_rand = ms, rand
        value = (ms << 80) | rand
        return "".join(_CROCKFORD[(value >> (5 * i)) & 31] for i in range(25, -1, -1))


def _now() -> datetime:
    return datetime.now(UTC)


class _StoreMetrics:
    def __init__(self, registry: CollectorRegistry, rows: Callable[[], float]) -> None:
        self.pruned = Counter(
            "tod_detector_alerts_pruned",
            "Alerts deleted by the store's retention policy, by reason (age or rows)",
            ["reason"],
            registry=registry,
        )
        for reason in ("age", "rows"):
            self.pruned.labels(reason)
        self.failures = Counter(
            "tod_detector_alerts_prune_failures",
            "Retention passes that failed (retried at the next pass)",
            registry=registry,
        )
        self.rows = Gauge("tod_detector_alerts_stored", "Alerts in the store (rows)", registry=registry)
        self.rows.set_function(rows)


def fresh_data(alert: NewAlert, alert_id: str, now: datetime, silences: Sequence[Silence] = ()) -> dict[str, Any]:
    """The stored fields of a new alert (times clamped, sim times finite): the repository contract.

    ``silences``: the stored silences (the active ones matching the alert are recorded).
    """
    data = alert.model_dump()
    data.update(
        id=alert_id,
        updated_at=now,
        occurrences=1,
        lifecycle=lifecycle.fresh(silencing(silences, alert, now), now),
        starts_at=clamp_time(alert.starts_at),
        starts_at_sim=finite(alert.starts_at_sim),
        ends_at=None if alert.ends_at is None else clamp_time(alert.ends_at),
        ends_at_sim=_end_sim(alert),
    )
    return data


def merged_data(old: Alert, alert: NewAlert, now: datetime, silences: Sequence[Silence] = ()) -> dict[str, Any]:
    """``alert`` merged into the stored ``old`` one (same fingerprint): the repository contract.

    The lifecycle survives the merge (:func:`tod_detector.lifecycle.merged`).
    """
    if (old.vehicle_id, old.kind) != (alert.vehicle_id, alert.kind):
        raise ValueError(
            f"fingerprint {alert.fingerprint} belongs to {old.vehicle_id}/{old.kind.value}, "
            f"not {alert.vehicle_id}/{alert.kind.value}"
        )
    data = old.model_dump()
    data.update(
        severity=alert.severity,
        status=alert.status,
        ends_at_sim=_end_sim(alert),
        ends_at=None if alert.ends_at is None else clamp_time(alert.ends_at),
        location=old.location if old.location is not None else alert.location,
        intersection_id=old.intersection_id if old.intersection_id is not None else alert.intersection_id,
        expected=old.expected if old.expected is not None else alert.expected,
        observed=alert.observed,
        evidence=alert.evidence,
        summary=alert.summary,
        suppressed_reason=alert.suppressed_reason,
        updated_at=now,
        occurrences=old.occurrences + 1,
        lifecycle=lifecycle.merged(old, alert.status, silencing(silences, alert, now), now),
    )
    return data


_SEVERITY_RANK = {Severity.INFO: 0, Severity.WARNING: 1, Severity.CRITICAL: 2}


def worst_by_vehicle(rows: list[tuple[str, str, int]]) -> dict[str, tuple[int, Severity]]:
    """``(vehicle_id, severity, count)`` rows of firing alerts -> per vehicle (count, worst severity)."""
    out: dict[str, tuple[int, Severity]] = {}
    for vid, sev_text, n in rows:
        sev = Severity(sev_text)
        count, worst = out.get(vid, (0, sev))
        out[vid] = (count + int(n), sev if _SEVERITY_RANK[sev] > _SEVERITY_RANK[worst] else worst)
    return out


def silence_candidates(spec: Silence) -> list[tuple[str, str]]:
    """``(column, value)`` equality filters a silence implies (to narrow the alerts it is applied to)."""
    return [(m.name, m.value) for m in spec.matchers
            if m.isEqual and not m.isRegex and m.name in ("vehicle_id", "kind", "severity")]


def rewrites(rows: list[tuple[int, str]], change: Callable[[Alert], Alert]) -> Iterator[tuple[int, Alert, str]]:
    """``(seq, alert, body)`` as stored, of the ``(seq, body)`` rows that ``change`` alters (it returns the same
    object for the others)."""
    for seq, body in rows:
        old = Alert.model_validate_json(body)
        new = change(old)
        if new is not old:
            stored, text = SqliteAlertRepository._normalized(new.model_dump())
            yield int(seq), stored, text


class Notifier:
    """A store's change listeners (called after each commit, from the writing thread)."""

    _listeners: list[ChangeListener]

    def listen(self, listener: ChangeListener) -> None:
        self._listeners.append(listener)

    def _notify(self, changes: list[Change]) -> None:
        for change in changes:
            for listener in self._listeners:
                try:
                    listener(change)
                except Exception:  # a listener's bug never fails a write
                    _log.exception("alert change listener failed")


def _end_sim(alert: NewAlert) -> float | None:
    x = alert.ends_at_sim
    return None if x is None or math.isnan(x) else finite(x)



class RetentionSchedule:
    """When a store's bounded retention pass is due (shared by the SQLite and the PostgreSQL store)."""

    _max_age_ns: int
    _max_rows: int
    _backlog: bool
    _inserts_since_prune: int
    _prune_every: int
    _last_prune: float
    _prune_interval_s: float
    _mono: Callable[[], float]

    def _limited(self) -> bool:
        return self._max_age_ns > 0 or self._max_rows > 0

    def _prune_due(self) -> bool:
        if not self._limited():
            return False
        return (
            self._backlog
            or self._inserts_since_prune >= self._prune_every
            or self._mono() - self._last_prune >= self._prune_interval_s
        )


class SqliteAlertRepository(RetentionSchedule, Notifier):
    """:class:`~tod_detector.repository.AlertRepository` on one SQLite file (see the module doc).

    Retention: ``max_age_s`` (seconds since ``updated_at``) and ``max_rows``, 0 = no limit (the
    default here; the service's settings choose the deployed defaults).
    """

    def __init__(
        self,
        path: Path | str,
        *,
        busy_timeout_s: float = 5.0,
        clock: Callable[[], datetime] = _now,
        max_age_s: float = 0.0,
        max_rows: int = 0,
        prune_every: int = 1000,
        prune_interval_s: float = 60.0,
        prune_batch: int = 10_000,
        registry: CollectorRegistry | None = None,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(max_age_s) and max_age_s >= 0.0):
            raise ValueError("max_age_s must be a finite number >= 0 (0 = no age limit)")
        if max_rows < 0 or prune_every < 1 or prune_batch < 1:
            raise ValueError("max_rows must be >= 0 (0 = no row limit); prune_every and prune_batch >= 1")
        if not (math.isfinite(prune_interval_s) and prune_interval_s > 0.0):
            raise ValueError("prune_interval_s must be a finite number > 0")
        self.path = str(path)
        self._clock = clock
        self._mono = monotonic
        self._ids = UlidGenerator()
        self._listeners = []
        self._lock = threading.Lock()
        self._closed = False
        self._max_age_ns = round(max_age_s * 1e9)
        self._max_rows = max_rows
        self._prune_every = prune_every
        self._prune_interval_s = prune_interval_s
        self._prune_batch = prune_batch
        self._inserts_since_prune = 0
        self._last_prune = monotonic()
        self._backlog = False
        self._pruned = {"age": 0, "rows": 0}
        self._throttle = Throttle(60.0)
        self._rows = 0
        self._conn = sqlite3.connect(self.path, timeout=busy_timeout_s, isolation_level=None, check_same_thread=False)
        self._readers = None if self.path in ("", ":memory:") else _Readers(self.path, busy_timeout_s)
        try:
            self._setup()
            self._rows = int(self._conn.execute("SELECT count(*) FROM alerts").fetchone()[0])
            self._metrics = None if registry is None else _StoreMetrics(registry, lambda: float(self._rows))
            self.prune()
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
                conn.execute("INSERT INTO schema_version (id, version) VALUES (1, 1)")
                version = 1
            if version < 2:
                for stmt in _SCHEMA_V2:
                    conn.execute(stmt)
                conn.execute("UPDATE schema_version SET version = 2 WHERE id = 1")
            if version < 3:
                for stmt in _SCHEMA_V3:
                    conn.execute(stmt)
                conn.execute("UPDATE schema_version SET version = 3 WHERE id = 1")
            # future migrations: `if version < 4: ...; UPDATE schema_version SET version = 4`

    def _transaction(self) -> _Txn:
        return _Txn(self._conn)

    @contextmanager
    def _reading(self) -> Iterator[sqlite3.Connection]:
        """A connection for one read: a pooled read-only one (never waits for the writer), or the writer's
        under the lock for an in-memory database."""
        if self._readers is None:
            with self._lock:
                yield self._conn
        else:
            with self._readers.conn() as conn:
                yield conn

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
        Times are clamped to the store's range and sim times held finite (module doc);
        the alert returned is exactly what a later read returns.
        A fingerprint reused for another vehicle or kind is a caller bug: ``ValueError``.
        """
        with self._lock:
            with self._transaction():
                stored, created, change = self._upsert_locked(alert)
            if created:
                self._rows += 1
                self._inserts_since_prune += 1
            if self._prune_due():
                self._prune_pass()
        self._notify([Change(change, stored, "created" if created else "updated")])
        return stored, created

    def _next_change(self) -> int:
        row = self._conn.execute("UPDATE alert_changes SET seq = seq + 1 WHERE id = 1 RETURNING seq").fetchone()
        return int(row[0])

    def _active_silences(self, now: datetime) -> list[Silence]:
        rows = self._conn.execute("SELECT body FROM silences WHERE ends_at_ns > ? ORDER BY seq", (to_ns(now),))
        return [Silence.model_validate_json(b) for (b,) in rows.fetchall()]

    def _upsert_locked(self, alert: NewAlert) -> tuple[Alert, bool, int]:
        conn = self._conn
        now = clamp_time(self._clock())
        row = conn.execute("SELECT seq, body FROM alerts WHERE fingerprint = ?", (alert.fingerprint,)).fetchone()
        silences = self._active_silences(now)
        change = self._next_change()
        if row is None:
            stored, body = self._normalized(fresh_data(alert, "alr-" + self._ids.next(now), now, silences))
            conn.execute(
                "INSERT INTO alerts (id, fingerprint, vehicle_id, kind, severity, status,"
                " starts_at_ns, updated_at_ns, lifecycle, body, change_seq) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (stored.id, stored.fingerprint, *self._columns(stored), body, change),
            )
            return stored, True, change
        seq, old_body = int(row[0]), str(row[1])
        data = merged_data(Alert.model_validate_json(old_body), alert, now, silences)
        stored, body = self._normalized(data)
        self._write_locked(seq, stored, body, change)
        return stored, False, change

    def _write_locked(self, seq: int, stored: Alert, body: str, change: int) -> None:
        self._conn.execute(
            "UPDATE alerts SET vehicle_id = ?, kind = ?, severity = ?, status = ?, starts_at_ns = ?,"
            " updated_at_ns = ?, lifecycle = ?, body = ?, change_seq = ? WHERE seq = ?",
            (*self._columns(stored), body, change, seq),
        )

    def update(self, alert_id: str, change: Callable[[Alert], Alert], action: str) -> Alert | None:
        """Apply ``change`` to the stored alert in one transaction (``updated_at`` is not touched: it is the
        detector's, and retention ages by it); ``None`` if there is no such alert."""
        with self._lock, self._transaction():
            row = self._conn.execute("SELECT seq, body FROM alerts WHERE id = ?", (alert_id,)).fetchone()
            if row is None:
                return None
            stored, body = self._normalized(change(Alert.model_validate_json(row[1])).model_dump())
            seq = self._next_change()
            self._write_locked(int(row[0]), stored, body, seq)
        self._notify([Change(seq, stored, action)])
        return stored

    def changes(self, after: int, limit: int = 500) -> list[Change]:
        with self._reading() as conn:
            rows = conn.execute(
                "SELECT change_seq, body FROM alerts WHERE change_seq > ? ORDER BY change_seq LIMIT ?",
                (max(min(after, _MAX_SEQ), -1), max(1, min(limit, MAX_PAGE))),
            ).fetchall()
        return [Change(int(seq), Alert.model_validate_json(body)) for seq, body in rows]

    def last_change(self) -> int:
        with self._reading() as conn:
            return int(conn.execute("SELECT seq FROM alert_changes WHERE id = 1").fetchone()[0])

    def firing_by_vehicle(self) -> dict[str, tuple[int, Severity]]:
        with self._reading() as conn:
            rows = conn.execute(
                "SELECT vehicle_id, severity, count(*) FROM alerts WHERE status = ? GROUP BY vehicle_id, severity",
                (AlertStatus.FIRING.value,),
            ).fetchall()
        return worst_by_vehicle(rows)

    # -- silences ------------------------------------------------------------------------------

    def silences(self) -> list[Silence]:
        now = clamp_time(self._clock())
        with self._reading() as conn:
            rows = conn.execute("SELECT body FROM silences ORDER BY seq DESC LIMIT ?", (MAX_SILENCES,))
            return [with_status(Silence.model_validate_json(b), now) for (b,) in rows.fetchall()]

    def get_silence(self, silence_id: str) -> Silence | None:
        now = clamp_time(self._clock())
        with self._reading() as conn:
            row = conn.execute("SELECT body FROM silences WHERE id = ?", (silence_id,)).fetchone()
        return None if row is None else with_status(Silence.model_validate_json(row[0]), now)

    def add_silence(self, spec: SilenceSpec, created_by: str) -> Silence:
        now = clamp_time(self._clock())
        changed: list[Change] = []
        with self._lock, self._transaction():
            conn = self._conn
            conn.execute("DELETE FROM silences WHERE ends_at_ns < ?", (to_ns(now - SILENCE_KEEP_EXPIRED),))
            if int(conn.execute("SELECT count(*) FROM silences").fetchone()[0]) >= MAX_SILENCES:
                raise SilenceLimit(f"at most {MAX_SILENCES} silences are kept; expire some first")
            silence = new_silence(spec, "sil-" + self._ids.next(now), created_by, now)
            conn.execute("INSERT INTO silences (id, ends_at_ns, body) VALUES (?, ?, ?)",
                         (silence.id, to_ns(silence.endsAt), silence.model_dump_json()))
            active = self._active_silences(now)
            where = ["status != ?", "lifecycle != ?"]
            args: list[Any] = [AlertStatus.RESOLVED.value, LifecycleState.RESOLVED.value]
            for column, value in silence_candidates(silence):
                where.append(f"{column} = ?")
                args.append(value)
            rows = conn.execute(f"SELECT seq, body FROM alerts WHERE {' AND '.join(where)}"
                                " ORDER BY seq DESC LIMIT ?", (*args, SILENCE_APPLY_MAX)).fetchall()
            for seq, stored, text in rewrites(rows, lambda a: lifecycle.silence_applied(a, silence, active, now)):
                change = self._next_change()
                self._write_locked(seq, stored, text, change)
                changed.append(Change(change, stored, "silenced"))
        self._notify(changed)
        return silence

    def expire_silence(self, silence_id: str, actor: str) -> Silence | None:
        now = clamp_time(self._clock())
        changed: list[Change] = []
        with self._lock, self._transaction():
            conn = self._conn
            row = conn.execute("SELECT body FROM silences WHERE id = ?", (silence_id,)).fetchone()
            if row is None:
                return None
            silence = expired(Silence.model_validate_json(row[0]), now)
            conn.execute("UPDATE silences SET ends_at_ns = ?, body = ? WHERE id = ?",
                         (to_ns(silence.endsAt), silence.model_dump_json(), silence_id))
            rows = conn.execute("SELECT seq, body FROM alerts WHERE instr(body, ?) > 0",
                                (f'"{silence_id}"',)).fetchall()
            for seq, stored, text in rewrites(rows, lambda a: lifecycle.unsilenced(a, silence, actor, now)):
                change = self._next_change()
                self._write_locked(seq, stored, text, change)
                changed.append(Change(change, stored, "unsilenced"))
        self._notify(changed)
        return silence

    @staticmethod
    def _normalized(data: dict[str, Any]) -> tuple[Alert, str]:
        """The alert as it reads back from its JSON (e.g. NaN evidence becomes null), and that JSON.

        Evidence JSON cannot carry is converted (numpy scalars and arrays to numbers and lists, other
        objects to their ``str``); evidence that still does not serialize (e.g. non-UTF-8 bytes) is
        replaced by a marker with its truncated ``repr``, so the alert itself is never lost. A row
        that would not read back is refused here, before it is written.
        """
        alert = Alert.model_validate(data)
        try:
            body = alert.model_dump_json(fallback=_jsonable)
        except PydanticSerializationError:
            evidence = {"unserializable_evidence": repr(alert.evidence)[:1000]}
            body = alert.model_copy(update={"evidence": evidence}).model_dump_json()
        return Alert.model_validate_json(body), body

    @staticmethod
    def _columns(a: Alert) -> tuple[str, str, str, str, int, int, str]:
        return (
            a.vehicle_id,
            a.kind.value,
            a.severity.value,
            a.status.value,
            to_ns(a.starts_at),
            to_ns(a.updated_at),
            a.lifecycle.state.value,
        )

    def get(self, alert_id: str) -> Alert | None:
        with self._reading() as conn:
            row = conn.execute("SELECT body FROM alerts WHERE id = ?", (alert_id,)).fetchone()
        return None if row is None else Alert.model_validate_json(row[0])

    def query(self, q: AlertQuery, *, cursor: str | None = None, limit: int = 100) -> Page:
        """Newest first (insertion order); ``ValueError`` for a malformed cursor or a limit not in 1..1000.

        ``since``/``until`` may be any datetime: they compare exactly with the stored (clamped) times.
        """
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
            ("lifecycle", None if q.lifecycle is None else q.lifecycle.value),
        ):
            if value is not None:
                where.append(f"{column} = ?")
                args.append(value)
        if q.since is not None:
            where.append("starts_at_ns >= ?")
            args.append(bound_ns(q.since))
        if q.until is not None:
            where.append("starts_at_ns < ?")
            args.append(bound_ns(q.until))
        sql = "SELECT seq, body FROM alerts"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY seq DESC LIMIT ?"
        args.append(limit + 1)
        with self._reading() as conn:
            rows = conn.execute(sql, args).fetchall()
        items = [Alert.model_validate_json(body) for _seq, body in rows[:limit]]
        next_cursor = encode_cursor(int(rows[limit - 1][0])) if len(rows) > limit else None
        return Page(items=items, next_cursor=next_cursor)

    # -- retention -----------------------------------------------------------------------------

    @property
    def rows(self) -> int:
        """Alerts in the store (kept in memory, exact for this process's writes)."""
        return self._rows

    @property
    def pruned(self) -> dict[str, int]:
        """Rows deleted by retention since open, by reason (``age``, ``rows``)."""
        with self._lock:
            return dict(self._pruned)

    def _prune_pass(self) -> None:
        """One bounded pass from ``upsert``; a failure is counted and logged, never raised."""
        self._inserts_since_prune = 0
        self._last_prune = self._mono()
        try:
            self._prune_batch_locked()
        except sqlite3.Error as exc:
            self._backlog = False  # retried at the next pass, not on every upsert
            if self._metrics is not None:
                self._metrics.failures.inc()
            log_now, held = self._throttle.admit(type(exc).__qualname__)
            if log_now:
                more = f" (+{held} more since last report)" if held else ""
                _log.warning("alert retention pass failed, retrying later: %r%s", exc, more)

    def _prune_batch_locked(self) -> int:
        """Delete at most ``prune_batch`` rows (aged first, then the oldest over the row limit); rows deleted."""
        budget = self._prune_batch
        by_age = by_rows = 0
        with self._transaction():
            if self._max_age_ns > 0:
                cutoff = max(to_ns(self._clock()) - self._max_age_ns, STORE_MIN_NS - 1)
                by_age = self._conn.execute(
                    "DELETE FROM alerts WHERE seq IN"
                    " (SELECT seq FROM alerts WHERE updated_at_ns < ? ORDER BY updated_at_ns LIMIT ?)",
                    (cutoff, budget),
                ).rowcount
            if self._max_rows > 0:  # recounted: other processes (partitioned detectors) write the file too
                self._rows = int(self._conn.execute("SELECT count(*) FROM alerts").fetchone()[0]) + by_age
            excess = min(self._rows - by_age - self._max_rows, budget - by_age) if self._max_rows > 0 else 0
            if excess > 0:
                by_rows = self._conn.execute(
                    "DELETE FROM alerts WHERE seq IN (SELECT seq FROM alerts ORDER BY seq LIMIT ?)", (excess,)
                ).rowcount
        self._rows -= by_age + by_rows
        self._pruned["age"] += by_age
        self._pruned["rows"] += by_rows
        if self._metrics is not None:
            self._metrics.pruned.labels("age").inc(by_age)
            self._metrics.pruned.labels("rows").inc(by_rows)
        self._backlog = by_age + by_rows >= budget
        return by_age + by_rows

    def prune(self) -> int:
        """Enforce the retention policy completely now, batch by batch (readers interleave); rows deleted.

        Runs at open; ``upsert`` runs bounded passes by itself. Storage errors propagate.
        """
        total = 0
        if not self._limited():
            return 0
        while True:
            with self._lock:
                if self._closed:
                    return total
                deleted = self._prune_batch_locked()
                self._inserts_since_prune = 0
                self._last_prune = self._mono()
            total += deleted
            if deleted < self._prune_batch:
                return total

    # -- lifecycle -----------------------------------------------------------------------------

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
                if self._readers is not None:
                    self._readers.close()
                self._conn.close()


class _Readers:
    """At most ``size`` read-only connections to one database file, opened on demand and reused."""

    def __init__(self, path: str, timeout_s: float, size: int = READERS) -> None:
        self._path = path
        self._timeout_s = timeout_s
        self._size = size
        self._free: list[sqlite3.Connection] = []
        self._opened = 0
        self._closed = False
        self._cond = threading.Condition()

    @contextmanager
    def conn(self) -> Iterator[sqlite3.Connection]:
        c: sqlite3.Connection | None = None
        with self._cond:
            while True:
                if self._closed:
                    raise sqlite3.ProgrammingError("Cannot operate on a closed database.")
                if self._free:
                    c = self._free.pop()
                    break
                if self._opened < self._size:
                    self._opened += 1
                    break
                self._cond.wait()
        if c is None:
            try:
                c = sqlite3.connect(self._path, timeout=self._timeout_s, isolation_level=None,
                                    check_same_thread=False)
                c.execute("PRAGMA query_only=ON")
            except BaseException:
                with self._cond:
                    self._opened -= 1
                    self._cond.notify()
                raise
        try:
            yield c
        finally:
            with self._cond:
                if self._closed:
                    c.close()
                else:
                    self._free.append(c)
                self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            for c in self._free:
                c.close()
            self._free.clear()
            self._cond.notify_all()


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
