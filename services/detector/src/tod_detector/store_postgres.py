"""PostgreSQL alert repository (psycopg 3): :class:`~tod_detector.repository.AlertRepository` beside SQLite.

Same semantics as :mod:`tod_detector.store_sqlite` (the repository contract suite runs against both):
deduplication by fingerprint, ``alr-`` + ULID ids assigned at insert and persisted, newest-first
order by a ``BIGINT`` identity row id (``seq``, never reused) with the same opaque cursors, times
as integer ns clamped to the store's range, the full alert as JSON text next to the indexed
columns, and the same retention (age by ``updated_at``, rows by insertion order, amortized
bounded passes, the same metrics).

- **Connection**: a libpq URL (``postgresql://user@host:5432/db``; every libpq parameter and the
  ``PG*`` environment variables apply, e.g. ``PGPASSWORD`` / ``PGPASSFILE`` instead of a password
  in the URL, ``?options=-csearch_path%3Dtod`` for a schema). Two connections: one for writes,
  one for reads (REST never waits behind the ingest worker's transaction). Each is guarded by a lock.
- **Start**: a malformed URL, an unreachable server, a failed login or a schema newer than this
  code raise :class:`StoreStartError` (the CLI prints it and exits 2; the password never appears).
  The schema (``schema_version`` + ``alerts`` + indexes) is created in the first schema of the
  ``search_path`` inside a transaction serialized by an advisory lock, so any number of detectors
  may start at once.
- **Several writers** (partitioned detectors on one database): an upsert locks the fingerprint's
  row (``SELECT ... FOR UPDATE``; a concurrent first insert is caught by ``ON CONFLICT``), so
  deduplication holds across processes; a retention pass takes a per-table advisory lock (one
  pruner at a time) and recounts the rows; a pass that finds the lock taken is retried at the next
  upsert (the other pass may have counted before this process's last inserts committed). Every
  write takes the change counter's row lock (below), so a detector frozen inside a write (a paused
  VM, a partition mid-commit) would stop every other one's writes: its sessions set
  ``idle_in_transaction_session_timeout`` (``idle_in_transaction_timeout_s``, default 10 s, unless
  the URL's ``options`` set one), so the server ends such a transaction and the others wait at
  most that long (the frozen one reconnects on its next write).
- **Lost connection**: an operation whose connection broke (server restart, failover, idle
  connection cut) reconnects once at once and retries; reconnects are counted in
  ``tod_detector_alerts_store_reconnects_total{outcome="ok"|"failed"}``. A write whose commit
  acknowledgement was lost may thus be applied twice (at-least-once: one extra occurrence).
- **Server down when an alert must be stored**: the alert is kept in a bounded in-memory spool
  (``spool_max``, default 10,000; ``tod_detector_alerts_spooled_total``, pending in
  ``tod_detector_alerts_spool_pending``) and ``upsert`` raises :class:`AlertSpooled`, so the
  caller does not publish an alert that is not persisted yet. While alerts are spooled every
  new upsert joins the spool behind them (order of merges kept, the ingest worker never blocks
  on a dead server); a background thread reconnects every ``retry_interval_s`` and stores the
  spool in order (``tod_detector_alerts_spool_stored_total``). Spooled alerts reach the store
  (and REST) late and are not published on Zenoh afterwards. Nothing is dropped silently: a full
  spool refuses the new alert, a spooled alert that turns out invalid (fingerprint of another
  vehicle) is discarded, and alerts still spooled at ``close`` are lost with the process; each is
  counted in ``tod_detector_alerts_spool_dropped_total{reason="full"|"invalid"|"shutdown"}``
  and logged.
- Lifecycle, silences and the change sequence as in :mod:`tod_detector.store_sqlite` (schema v2
  migrates a v1 database in place): the one-row ``alert_changes`` counter is taken with
  ``UPDATE ... RETURNING`` inside each write's transaction, so its row lock orders the numbers in
  commit order across every detector writing to the database (a stream reader never sees a
  later number commit before an earlier one). Listeners are called after each commit of this
  process (spooled alerts included, when they are stored).
- Errors other than a lost connection (statement timeout, read-only standby, permissions)
  propagate to the caller as with SQLite; a failed retention pass is counted and retried.
"""

from __future__ import annotations

import functools
import logging
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from datetime import datetime
from typing import Any, NoReturn, TypeVar

import psycopg
from prometheus_client import CollectorRegistry, Counter, Gauge
from psycopg import conninfo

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
    Page,
    SilenceLimit,
    bound_ns,
    clamp_time,
)
from tod_detector.silencing import Silence, SilenceSpec, expired, new_silence, with_status
from tod_detector.store_sqlite import (
    _MAX_SEQ,
    Notifier,
    RetentionSchedule,
    SqliteAlertRepository,
    UlidGenerator,
    _now,
    _StoreMetrics,
    decode_cursor,
    encode_cursor,
    fresh_data,
    merged_data,
    rewrites,
    silence_candidates,
    to_ns,
    worst_by_vehicle,
)

SCHEMA_VERSION = 2
URL_SCHEMES = ("postgresql://", "postgres://")

_SCHEMA_V1 = (
    """CREATE TABLE alerts (
        seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
        id TEXT NOT NULL UNIQUE,
        fingerprint BYTEA NOT NULL UNIQUE,
        vehicle_id TEXT NOT NULL,
        kind TEXT NOT NULL,
        severity TEXT NOT NULL,
        status TEXT NOT NULL,
        starts_at_ns BIGINT NOT NULL,
        updated_at_ns BIGINT NOT NULL,
        body TEXT NOT NULL
    )""",
    "CREATE INDEX alerts_vehicle_seq ON alerts (vehicle_id, seq)",
    "CREATE INDEX alerts_kind_seq ON alerts (kind, seq)",
    "CREATE INDEX alerts_severity_seq ON alerts (severity, seq)",
    "CREATE INDEX alerts_status_seq ON alerts (status, seq)",
    "CREATE INDEX alerts_starts_at ON alerts (starts_at_ns)",
    "CREATE INDEX alerts_updated_at ON alerts (updated_at_ns)",
)
_SCHEMA_V2 = (
    "ALTER TABLE alerts ADD COLUMN lifecycle TEXT NOT NULL DEFAULT 'open'",
    "ALTER TABLE alerts ADD COLUMN change_seq BIGINT NOT NULL DEFAULT 0",
    "UPDATE alerts SET change_seq = seq",
    "CREATE INDEX alerts_change_seq ON alerts (change_seq)",
    "CREATE INDEX alerts_lifecycle_seq ON alerts (lifecycle, seq)",
    "CREATE TABLE alert_changes (id INTEGER PRIMARY KEY CHECK (id = 1), seq BIGINT NOT NULL)",
    "INSERT INTO alert_changes (id, seq) SELECT 1, coalesce(max(seq), 0) FROM alerts",
    """CREATE TABLE silences (
        seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
        id TEXT NOT NULL UNIQUE,
        ends_at_ns BIGINT NOT NULL,
        body TEXT NOT NULL
    )""",
    "CREATE INDEX silences_ends_at ON silences (ends_at_ns)",
)
_LOCK_SETUP = 0x746F6401  # advisory lock keys ("tod" + n)
_LOCK_PRUNE = 0x746F6402
_LOCK_SILENCES = 0x746F6403
#: every write transaction takes the change counter's row first, so writers queue in one order (no deadlock)
_LOCK_CHANGES = "SELECT seq FROM alert_changes WHERE id = 1 FOR UPDATE"
_PASSWORD = re.compile(r"(://[^:/@\s]*:)[^@\s]*@")
_log = logging.getLogger(__name__)
T = TypeVar("T")


class StoreStartError(RuntimeError):
    """The store cannot be opened (bad URL, unreachable server, login refused, newer schema)."""


class StoreUnavailable(RuntimeError):
    """The server cannot be reached now (the operation was not applied)."""


class AlertSpooled(StoreUnavailable):
    """The server is down: the alert is spooled in memory and stored when it is back (not persisted yet)."""


class _Missing(Exception):
    """Internal: the alert to update does not exist (its transaction is rolled back)."""


class _Down(Exception):
    """Internal: the connection is lost and a reconnect failed."""


def is_postgres_url(db: str) -> bool:
    return db.startswith(URL_SCHEMES)


def redact(text: str) -> str:
    """``text`` with any URL password replaced by ``***``."""
    return _PASSWORD.sub(r"\1***@", text)


def describe(url: str) -> str:
    """``postgresql://user@host:port/db`` of ``url`` without its password (for logs and errors)."""
    try:
        p = conninfo.conninfo_to_dict(url)
    except psycopg.Error:
        return "postgresql://<malformed URL>"
    user = f"{p['user']}@" if p.get("user") else ""
    port = f":{p['port']}" if p.get("port") else ""
    return f"postgresql://{user}{p.get('host', '')}{port}/{p.get('dbname', '')}"


def _columns(a: Alert) -> tuple[str, str, str, str, int, int, str]:
    return (a.vehicle_id, a.kind.value, a.severity.value, a.status.value, to_ns(a.starts_at), to_ns(a.updated_at),
            a.lifecycle.state.value)


def _lost(exc: psycopg.Error, conn: psycopg.Connection[Any] | None) -> bool:
    """Whether ``exc`` means the connection is gone (as opposed to an error of the statement)."""
    return conn is None or conn.broken or conn.closed or isinstance(exc, psycopg.InterfaceError)


class _PgMetrics:
    def __init__(self, registry: CollectorRegistry, pending: Callable[[], float], up: Callable[[], float]) -> None:
        self.reconnects = Counter(
            "tod_detector_alerts_store_reconnects",
            "Reconnects of the alert store after a lost connection, by outcome",
            ["outcome"],
            registry=registry,
        )
        for outcome in ("ok", "failed"):
            self.reconnects.labels(outcome)
        self.spooled = Counter(
            "tod_detector_alerts_spooled",
            "Alerts kept in memory because the database was unreachable",
            registry=registry,
        )
        self.spool_stored = Counter(
            "tod_detector_alerts_spool_stored",
            "Spooled alerts stored once the database was back",
            registry=registry,
        )
        self.spool_dropped = Counter(
            "tod_detector_alerts_spool_dropped",
            "Alerts that could not be spooled or stored later, by reason (full, invalid, shutdown)",
            ["reason"],
            registry=registry,
        )
        for reason in ("full", "invalid", "shutdown"):
            self.spool_dropped.labels(reason)
        self.pending = Gauge("tod_detector_alerts_spool_pending", "Alerts spooled, not stored yet", registry=registry)
        self.pending.set_function(pending)
        self.up = Gauge("tod_detector_alerts_store_up", "1 while the store's write connection is up", registry=registry)
        self.up.set_function(up)


class PostgresAlertRepository(RetentionSchedule, Notifier):
    """:class:`~tod_detector.repository.AlertRepository` on a PostgreSQL database (see the module doc).

    Retention arguments as :class:`~tod_detector.store_sqlite.SqliteAlertRepository`.
    """

    def __init__(
        self,
        url: str,
        *,
        clock: Callable[[], datetime] = _now,
        max_age_s: float = 0.0,
        max_rows: int = 0,
        prune_every: int = 1000,
        prune_interval_s: float = 60.0,
        prune_batch: int = 10_000,
        registry: CollectorRegistry | None = None,
        monotonic: Callable[[], float] = time.monotonic,
        connect_timeout_s: float = 2.0,
        idle_in_transaction_timeout_s: float = 10.0,
        retry_interval_s: float = 1.0,
        spool_max: int = 10_000,
    ) -> None:
        if not (math.isfinite(max_age_s) and max_age_s >= 0.0):
            raise ValueError("max_age_s must be a finite number >= 0 (0 = no age limit)")
        if max_rows < 0 or prune_every < 1 or prune_batch < 1 or spool_max < 0:
            raise ValueError("max_rows and spool_max must be >= 0; prune_every and prune_batch >= 1")
        for name, value in (("prune_interval_s", prune_interval_s), ("connect_timeout_s", connect_timeout_s),
                            ("idle_in_transaction_timeout_s", idle_in_transaction_timeout_s),
                            ("retry_interval_s", retry_interval_s)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a finite number > 0")
        self.where = describe(url)
        try:
            params = conninfo.conninfo_to_dict(url)
        except psycopg.Error as exc:
            raise StoreStartError(f"invalid PostgreSQL URL: {redact(str(exc))}") from None
        params.setdefault("connect_timeout", max(1, math.ceil(connect_timeout_s)))
        params.setdefault("application_name", "tod-detector")
        for key, value in (("keepalives", 1), ("keepalives_idle", 30), ("keepalives_interval", 10),
                           ("keepalives_count", 3)):
            params.setdefault(key, value)
        self._params: dict[str, Any] = params
        self._idle_tx_ms = str(max(1, round(idle_in_transaction_timeout_s * 1000)))
        self._clock = clock
        self._mono = monotonic
        self._ids = UlidGenerator()
        self._listeners = []
        self._wlock = threading.Lock()
        self._rlock = threading.Lock()
        self._closed = False
        self._max_age_ns = round(max_age_s * 1e9)
        self._max_rows = max_rows
        self._prune_every = prune_every
        self._prune_interval_s = prune_interval_s
        self._prune_batch = prune_batch
        self._retry_s = retry_interval_s
        self._inserts_since_prune = 0
        self._last_prune = monotonic()
        self._backlog = False
        self._pruned = {"age": 0, "rows": 0}
        self._reconnects = {"ok": 0, "failed": 0}
        self._spool: deque[NewAlert] = deque()
        self._spool_max = spool_max
        self._spool_stats = {"spooled": 0, "stored": 0, "full": 0, "invalid": 0, "shutdown": 0}
        self._flusher: threading.Thread | None = None
        self._wake = threading.Event()
        self._throttle = Throttle(60.0)
        self._rows = 0
        self._metrics: _StoreMetrics | None = None
        self._pg: _PgMetrics | None = None
        self._w: psycopg.Connection[Any] | None = None
        self._r: psycopg.Connection[Any] | None = None
        try:
            self._w = self._connect()
            self._setup()
            self._r = self._connect()
            self._rows = self._count(self._w)
            if registry is not None:
                self._metrics = _StoreMetrics(registry, lambda: float(self._rows))
                self._pg = _PgMetrics(registry, lambda: float(len(self._spool)), self._up)
            self.prune()
        except psycopg.Error as exc:
            self._close_conns()
            raise StoreStartError(f"{self.where}: {redact(str(exc)).strip()}") from None
        except BaseException:
            self._close_conns()
            raise

    # -- connections ---------------------------------------------------------------------------

    def _up(self) -> float:
        conn = self._w
        return float(conn is not None and not conn.closed and not conn.broken)

    def _connect(self) -> psycopg.Connection[Any]:
        conn = psycopg.connect(autocommit=True, **self._params)
        try:  # the server ends this session if it ever idles inside a transaction (unless the URL set a limit)
            conn.execute("SELECT set_config('idle_in_transaction_session_timeout', %s, false)"
                         " WHERE current_setting('idle_in_transaction_session_timeout') = '0'", (self._idle_tx_ms,))
        except BaseException:
            conn.close()
            raise
        return conn

    def _reconnect_counted(self) -> psycopg.Connection[Any]:
        try:
            conn = self._connect()
        except psycopg.Error as exc:
            self._count_reconnect("failed")
            self._warn("reconnect", "alert store %s unreachable: %s", self.where, redact(str(exc)).strip())
            raise _Down() from exc
        self._count_reconnect("ok")
        _log.info("alert store %s: reconnected", self.where)
        return conn

    def _count_reconnect(self, outcome: str) -> None:
        self._reconnects[outcome] += 1
        if self._pg is not None:
            self._pg.reconnects.labels(outcome).inc()

    def _warn(self, cause: str, msg: str, *args: object) -> None:
        log_now, held = self._throttle.admit(cause)
        if log_now:
            more = f" (+{held} more since last report)" if held else ""
            _log.warning(msg + "%s", *args, more)

    def _on_writer(self, fn: Callable[[psycopg.Connection[Any]], T]) -> T:
        """``fn`` on the write connection (lock held); a lost connection is replaced once and ``fn`` retried.

        ``_Down`` when the connection is lost and the server cannot be reached.
        """
        for attempt in (0, 1):
            conn = self._w
            if conn is None or conn.closed or conn.broken:
                self._drop_writer()
                conn = self._w = self._reconnect_counted()
            try:
                return fn(conn)
            except psycopg.Error as exc:
                if not _lost(exc, conn):
                    raise
                self._drop_writer()
                if attempt == 1:
                    raise _Down() from exc
        raise AssertionError("unreachable")  # pragma: no cover

    def _on_reader(self, fn: Callable[[psycopg.Connection[Any]], T]) -> T:
        with self._rlock:
            if self._closed:
                raise StoreUnavailable("alert store closed")
            for attempt in (0, 1):
                conn = self._r
                try:
                    if conn is None or conn.closed or conn.broken:
                        self._r = None
                        if conn is not None:
                            conn.close()
                        conn = self._r = self._reconnect_counted()
                    return fn(conn)
                except _Down:
                    raise StoreUnavailable(f"alert store {self.where} unreachable") from None
                except psycopg.Error as exc:
                    if not _lost(exc, conn):
                        raise
                    if attempt == 1:
                        raise StoreUnavailable(f"alert store {self.where} unreachable") from None
            raise AssertionError("unreachable")  # pragma: no cover

    def _drop_writer(self) -> None:
        conn, self._w = self._w, None
        if conn is not None:
            conn.close()

    def _close_conns(self) -> None:
        for conn in (self._w, self._r):
            if conn is not None:
                conn.close()
        self._w = self._r = None

    # -- setup ---------------------------------------------------------------------------------

    def _setup(self) -> None:
        assert self._w is not None
        conn = self._w
        with conn.transaction():
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (_LOCK_SETUP,))
            conn.execute(
                "CREATE TABLE IF NOT EXISTS schema_version ("
                " id INTEGER PRIMARY KEY CHECK (id = 1), version INTEGER NOT NULL)"
            )
            row = conn.execute("SELECT version FROM schema_version WHERE id = 1").fetchone()
            version = 0 if row is None else int(row[0])
            if version > SCHEMA_VERSION:
                raise StoreStartError(
                    f"{self.where}: alert schema v{version} is newer than this code's v{SCHEMA_VERSION}")
            if version == 0:
                for stmt in _SCHEMA_V1:
                    conn.execute(stmt)
                conn.execute("INSERT INTO schema_version (id, version) VALUES (1, 1)")
                version = 1
            if version < 2:
                for stmt in _SCHEMA_V2:
                    conn.execute(stmt)
                conn.execute("UPDATE schema_version SET version = 2 WHERE id = 1")
            # future migrations: `if version < 3: ...; UPDATE schema_version SET version = 3`

    def schema_version(self) -> int:
        row = self._on_reader(lambda c: c.execute("SELECT version FROM schema_version WHERE id = 1").fetchone())
        assert row is not None
        return int(row[0])

    @staticmethod
    def _count(conn: psycopg.Connection[Any]) -> int:
        row = conn.execute("SELECT count(*) FROM alerts").fetchone()
        assert row is not None
        return int(row[0])

    # -- AlertRepository -----------------------------------------------------------------------

    def upsert(self, alert: NewAlert) -> tuple[Alert, bool]:
        """Insert, or merge into the alert with the same fingerprint; returns (stored, created).

        Merge rules, clamping and ``ValueError`` as :meth:`SqliteAlertRepository.upsert`.
        :class:`AlertSpooled` when the server is down (the alert is stored later), :class:`StoreUnavailable`
        when it is down and the spool is full (the alert is refused and counted).
        """
        with self._wlock:
            if self._closed:
                raise StoreUnavailable("alert store closed")
            if self._spool:  # an outage is being caught up: keep the order, never block on a dead server
                self._spool_put(alert)
            try:
                stored, created, change = self._on_writer(lambda c: self._upsert_txn(c, alert))
            except _Down:
                self._spool_put(alert)
            if created:
                self._rows += 1
                self._inserts_since_prune += 1
            if self._prune_due():
                self._prune_pass()
        self._notify([Change(change, stored, "created" if created else "updated")])
        return stored, created

    @staticmethod
    def _next_change(conn: psycopg.Connection[Any]) -> int:
        row = conn.execute("UPDATE alert_changes SET seq = seq + 1 WHERE id = 1 RETURNING seq").fetchone()
        assert row is not None
        return int(row[0])

    @staticmethod
    def _active_silences(conn: psycopg.Connection[Any], now: datetime) -> list[Silence]:
        rows = conn.execute("SELECT body FROM silences WHERE ends_at_ns > %s ORDER BY seq", (to_ns(now),)).fetchall()
        return [Silence.model_validate_json(b) for (b,) in rows]

    @staticmethod
    def _write(conn: psycopg.Connection[Any], seq: int, stored: Alert, body: str, change: int) -> None:
        conn.execute(
            "UPDATE alerts SET vehicle_id = %s, kind = %s, severity = %s, status = %s, starts_at_ns = %s,"
            " updated_at_ns = %s, lifecycle = %s, body = %s, change_seq = %s WHERE seq = %s",
            (*_columns(stored), body, change, seq),
        )

    def _upsert_txn(self, conn: psycopg.Connection[Any], alert: NewAlert) -> tuple[Alert, bool, int]:
        now = clamp_time(self._clock())
        key = alert.fingerprint.encode()
        with conn.transaction():
            change = self._next_change(conn)  # first: the counter's row lock orders every writer (no deadlock)
            select = "SELECT seq, body FROM alerts WHERE fingerprint = %s FOR UPDATE"
            row = conn.execute(select, (key,)).fetchone()
            silences = self._active_silences(conn, now)
            if row is None:
                data = fresh_data(alert, "alr-" + self._ids.next(now), now, silences)
                stored, body = SqliteAlertRepository._normalized(data)
                inserted = conn.execute(
                    "INSERT INTO alerts (id, fingerprint, vehicle_id, kind, severity, status,"
                    " starts_at_ns, updated_at_ns, lifecycle, body, change_seq)"
                    " VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s)"
                    " ON CONFLICT (fingerprint) DO NOTHING RETURNING seq",
                    (stored.id, key, *_columns(stored), body, change),
                ).fetchone()
                if inserted is not None:
                    return stored, True, change
                row = conn.execute(select, (key,)).fetchone()  # another writer inserted it meanwhile
                assert row is not None
            seq, old_body = int(row[0]), str(row[1])
            old = Alert.model_validate_json(old_body)
            stored, body = SqliteAlertRepository._normalized(merged_data(old, alert, now, silences))
            self._write(conn, seq, stored, body, change)
            return stored, False, change

    def update(self, alert_id: str, change: Callable[[Alert], Alert], action: str) -> Alert | None:
        """As :meth:`SqliteAlertRepository.update` (the row is locked ``FOR UPDATE``)."""
        if "\x00" in alert_id:
            return None

        def txn(conn: psycopg.Connection[Any]) -> tuple[Alert, int] | None:
            with conn.transaction():
                seq = self._next_change(conn)  # first (see _upsert_txn); rolled back when nothing is written
                row = conn.execute("SELECT seq, body FROM alerts WHERE id = %s FOR UPDATE", (alert_id,)).fetchone()
                if row is None:
                    raise _Missing()
                stored, body = SqliteAlertRepository._normalized(
                    change(Alert.model_validate_json(row[1])).model_dump())
                self._write(conn, int(row[0]), stored, body, seq)
                return stored, seq

        try:
            done = self._write_op(txn)
        except _Missing:
            return None
        if done is None:
            return None
        self._notify([Change(done[1], done[0], action)])
        return done[0]

    def _write_op(self, fn: Callable[[psycopg.Connection[Any]], T]) -> T:
        """``fn`` on the write connection for an operator's write (StoreUnavailable when the server is down)."""
        with self._wlock:
            if self._closed:
                raise StoreUnavailable("alert store closed")
            try:
                return self._on_writer(fn)
            except _Down:
                raise StoreUnavailable(f"alert store {self.where} unreachable") from None

    def changes(self, after: int, limit: int = 500) -> list[Change]:
        sql = "SELECT change_seq, body FROM alerts WHERE change_seq > %s ORDER BY change_seq LIMIT %s"
        args = (max(min(after, _MAX_SEQ), -1), max(1, min(limit, MAX_PAGE)))
        rows = self._on_reader(lambda c: c.execute(sql, args).fetchall())
        return [Change(int(seq), Alert.model_validate_json(body)) for seq, body in rows]

    def last_change(self) -> int:
        row = self._on_reader(lambda c: c.execute("SELECT seq FROM alert_changes WHERE id = 1").fetchone())
        assert row is not None
        return int(row[0])

    def firing_by_vehicle(self) -> dict[str, tuple[int, Severity]]:
        sql = "SELECT vehicle_id, severity, count(*) FROM alerts WHERE status = %s GROUP BY vehicle_id, severity"
        rows = self._on_reader(lambda c: c.execute(sql, (AlertStatus.FIRING.value,)).fetchall())
        return worst_by_vehicle([(str(v), str(s), int(n)) for v, s, n in rows])

    # -- silences ------------------------------------------------------------------------------

    def silences(self) -> list[Silence]:
        now = clamp_time(self._clock())
        rows = self._on_reader(lambda c: c.execute("SELECT body FROM silences ORDER BY seq DESC LIMIT %s",
                                                   (MAX_SILENCES,)).fetchall())
        return [with_status(Silence.model_validate_json(b), now) for (b,) in rows]

    def get_silence(self, silence_id: str) -> Silence | None:
        if "\x00" in silence_id:
            return None
        now = clamp_time(self._clock())
        row = self._on_reader(lambda c: c.execute("SELECT body FROM silences WHERE id = %s",
                                                  (silence_id,)).fetchone())
        return None if row is None else with_status(Silence.model_validate_json(row[0]), now)

    def add_silence(self, spec: SilenceSpec, created_by: str) -> Silence:
        now = clamp_time(self._clock())

        def txn(conn: psycopg.Connection[Any]) -> tuple[Silence, list[Change]]:
            changed: list[Change] = []
            with conn.transaction():
                conn.execute(_LOCK_CHANGES)
                conn.execute("SELECT pg_advisory_xact_lock(%s)", (_LOCK_SILENCES,))
                conn.execute("DELETE FROM silences WHERE ends_at_ns < %s", (to_ns(now - SILENCE_KEEP_EXPIRED),))
                count = conn.execute("SELECT count(*) FROM silences").fetchone()
                if count is not None and int(count[0]) >= MAX_SILENCES:
                    raise SilenceLimit(f"at most {MAX_SILENCES} silences are kept; expire some first")
                silence = new_silence(spec, "sil-" + self._ids.next(now), created_by, now)
                conn.execute("INSERT INTO silences (id, ends_at_ns, body) VALUES (%s, %s, %s)",
                             (silence.id, to_ns(silence.endsAt), silence.model_dump_json()))
                active = self._active_silences(conn, now)
                where = ["status != %s", "lifecycle != %s"]
                args: list[Any] = [AlertStatus.RESOLVED.value, LifecycleState.RESOLVED.value]
                for column, value in silence_candidates(silence):
                    if "\x00" in value:
                        return silence, changed
                    where.append(f"{column} = %s")
                    args.append(value)
                sql = f"SELECT seq, body FROM alerts WHERE {' AND '.join(where)} ORDER BY seq DESC LIMIT %s"
                rows = conn.execute(sql, (*args, SILENCE_APPLY_MAX)).fetchall()
                for seq, stored, text in rewrites(rows, lambda a: lifecycle.silence_applied(a, silence, active, now)):
                    change = self._next_change(conn)
                    self._write(conn, seq, stored, text, change)
                    changed.append(Change(change, stored, "silenced"))
            return silence, changed

        silence, changed = self._write_op(txn)
        self._notify(changed)
        return silence

    def expire_silence(self, silence_id: str, actor: str) -> Silence | None:
        if "\x00" in silence_id:
            return None
        now = clamp_time(self._clock())

        def txn(conn: psycopg.Connection[Any]) -> tuple[Silence, list[Change]] | None:
            changed: list[Change] = []
            with conn.transaction():
                conn.execute(_LOCK_CHANGES)
                row = conn.execute("SELECT body FROM silences WHERE id = %s FOR UPDATE", (silence_id,)).fetchone()
                if row is None:
                    return None
                silence = expired(Silence.model_validate_json(row[0]), now)
                conn.execute("UPDATE silences SET ends_at_ns = %s, body = %s WHERE id = %s",
                             (to_ns(silence.endsAt), silence.model_dump_json(), silence_id))
                rows = conn.execute("SELECT seq, body FROM alerts WHERE strpos(body, %s) > 0 FOR UPDATE",
                                    (f'"{silence_id}"',)).fetchall()
                for seq, stored, text in rewrites(rows, lambda a: lifecycle.unsilenced(a, silence, actor, now)):
                    change = self._next_change(conn)
                    self._write(conn, seq, stored, text, change)
                    changed.append(Change(change, stored, "unsilenced"))
            return silence, changed

        done = self._write_op(txn)
        if done is None:
            return None
        self._notify(done[1])
        return done[0]

    def get(self, alert_id: str) -> Alert | None:
        if "\x00" in alert_id:  # no id holds one (PostgreSQL text cannot)
            return None
        row = self._on_reader(lambda c: c.execute("SELECT body FROM alerts WHERE id = %s", (alert_id,)).fetchone())
        return None if row is None else Alert.model_validate_json(row[0])

    def query(self, q: AlertQuery, *, cursor: str | None = None, limit: int = 100) -> Page:
        """Newest first (insertion order); ``ValueError`` for a malformed cursor or a limit not in 1..1000."""
        if isinstance(limit, bool) or not isinstance(limit, int) or not 1 <= limit <= MAX_PAGE:
            raise ValueError(f"limit must be an integer in 1..{MAX_PAGE}")
        where: list[str] = []
        args: list[Any] = []
        if cursor is not None:
            where.append("seq < %s")
            args.append(decode_cursor(cursor))
        for column, value in (
            ("vehicle_id", q.vehicle_id),
            ("kind", None if q.kind is None else q.kind.value),
            ("severity", None if q.severity is None else q.severity.value),
            ("status", None if q.status is None else q.status.value),
            ("lifecycle", None if q.lifecycle is None else q.lifecycle.value),
        ):
            if value is not None:
                if "\x00" in value:  # matches no stored value (and PostgreSQL text cannot hold it)
                    return Page(items=[], next_cursor=None)
                where.append(f"{column} = %s")
                args.append(value)
        if q.since is not None:
            where.append("starts_at_ns >= %s")
            args.append(bound_ns(q.since))
        if q.until is not None:
            where.append("starts_at_ns < %s")
            args.append(bound_ns(q.until))
        sql = "SELECT seq, body FROM alerts"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY seq DESC LIMIT %s"
        args.append(limit + 1)
        rows = self._on_reader(lambda c: c.execute(sql, args).fetchall())
        items = [Alert.model_validate_json(body) for _seq, body in rows[:limit]]
        next_cursor = encode_cursor(int(rows[limit - 1][0])) if len(rows) > limit else None
        return Page(items=items, next_cursor=next_cursor)

    # -- the spool (server down) ---------------------------------------------------------------

    def _spool_put(self, alert: NewAlert) -> NoReturn:
        """Keep ``alert`` for later (lock held); always raises (the alert is not persisted yet)."""
        if len(self._spool) >= self._spool_max:
            self._spool_stats["full"] += 1
            if self._pg is not None:
                self._pg.spool_dropped.labels("full").inc()
            _log.error("alert store %s down and spool full (%d): %s alert of %s NOT stored", self.where,
                       len(self._spool), alert.kind, alert.vehicle_id)
            raise StoreUnavailable(f"alert store {self.where} unreachable and spool full: alert refused")
        self._spool.append(alert)
        self._spool_stats["spooled"] += 1
        if self._pg is not None:
            self._pg.spooled.inc()
        self._warn("spool", "alert store %s unreachable: alerts spooled in memory (%d pending)",
                   self.where, len(self._spool))
        if self._flusher is None or not self._flusher.is_alive():
            self._flusher = threading.Thread(target=self._flush_loop, name="alert-store-spool", daemon=True)
            self._flusher.start()
        raise AlertSpooled(f"alert store {self.where} unreachable: alert spooled ({len(self._spool)} pending)")

    @property
    def spool(self) -> dict[str, int]:
        """Spool counters since open: pending, spooled, stored, and dropped by reason (full, invalid, shutdown)."""
        with self._wlock:
            return {"pending": len(self._spool), **self._spool_stats}

    @property
    def reconnects(self) -> dict[str, int]:
        with self._wlock, self._rlock:
            return dict(self._reconnects)

    def _flush_loop(self) -> None:
        """Reconnect (outside the lock) every ``retry_interval_s`` and store the spool in order."""
        while True:
            self._wake.wait(self._retry_s)
            self._wake.clear()
            with self._wlock:
                if self._closed or not self._spool:
                    return
                need = self._w is None or self._w.closed or self._w.broken
            if need:
                try:
                    conn = self._reconnect_counted()
                except _Down:
                    continue
                with self._wlock:
                    if self._closed:
                        conn.close()
                        return
                    self._drop_writer()
                    self._w = conn
            while True:
                with self._wlock:  # in batches, so REST readiness and upserts interleave
                    if self._closed or not self._drain_locked(100):
                        break

    def _drain_locked(self, batch: int) -> bool:
        """Store up to ``batch`` spooled alerts in order; whether more remain and the server is reachable."""
        stored = 0
        while self._spool and stored < batch:
            alert = self._spool[0]
            try:
                stored_alert, created, change = self._on_writer(functools.partial(self._upsert_txn, alert=alert))
            except _Down:
                return False
            except ValueError as exc:
                self._spool.popleft()
                self._spool_stats["invalid"] += 1
                if self._pg is not None:
                    self._pg.spool_dropped.labels("invalid").inc()
                _log.error("spooled alert of %s discarded: %s", alert.vehicle_id, exc)
                continue
            except psycopg.Error as exc:  # e.g. a statement timeout: retried at the next round
                self._warn("spool-error", "storing spooled alerts failed, retrying: %r", exc)
                return False
            self._spool.popleft()
            stored += 1
            self._spool_stats["stored"] += 1
            self._notify([Change(change, stored_alert, "created" if created else "updated")])
            if self._pg is not None:
                self._pg.spool_stored.inc()
            if created:
                self._rows += 1
                self._inserts_since_prune += 1
        if stored:
            _log.info("alert store %s: stored %d spooled alerts (%d pending)", self.where, stored, len(self._spool))
        if self._prune_due():
            self._prune_pass()
        return bool(self._spool)

    # -- retention -----------------------------------------------------------------------------

    @property
    def rows(self) -> int:
        """Alerts in the store (recounted at each retention pass; between passes, this process's inserts added)."""
        return self._rows

    @property
    def pruned(self) -> dict[str, int]:
        """Rows deleted by this process's retention since open, by reason (``age``, ``rows``)."""
        with self._wlock:
            return dict(self._pruned)

    def _prune_pass(self) -> None:
        """One bounded pass from ``upsert``; a failure is counted and logged, never raised."""
        self._inserts_since_prune = 0
        self._last_prune = self._mono()
        try:
            self._on_writer(self._prune_batch_txn)
        except (psycopg.Error, _Down) as exc:
            self._backlog = False  # retried at the next pass, not on every upsert
            if self._metrics is not None:
                self._metrics.failures.inc()
            self._warn(f"prune-{type(exc).__qualname__}", "alert retention pass failed, retrying later: %r", exc)

    def _prune_batch_txn(self, conn: psycopg.Connection[Any]) -> int:
        """Delete at most ``prune_batch`` rows (aged first, then the oldest over the row limit); rows deleted."""
        budget = self._prune_batch
        by_age = by_rows = 0
        with conn.transaction():
            row = conn.execute("SELECT pg_try_advisory_xact_lock(%s, 'alerts'::regclass::oid::int)",
                               (_LOCK_PRUNE,)).fetchone()
            if row is None or not row[0]:  # another detector is pruning this table now: its count may predate
                self._backlog = True  # this process's last inserts, so the pass is retried at the next upsert
                return 0
            if self._max_age_ns > 0:
                cutoff = max(to_ns(self._clock()) - self._max_age_ns, STORE_MIN_NS - 1)
                by_age = conn.execute(
                    "DELETE FROM alerts WHERE seq IN"
                    " (SELECT seq FROM alerts WHERE updated_at_ns < %s ORDER BY updated_at_ns LIMIT %s)",
                    (cutoff, budget),
                ).rowcount
            rows = self._count(conn)
            excess = min(rows - self._max_rows, budget - by_age) if self._max_rows > 0 else 0
            if excess > 0:
                by_rows = conn.execute(
                    "DELETE FROM alerts WHERE seq IN (SELECT seq FROM alerts ORDER BY seq LIMIT %s)", (excess,)
                ).rowcount
        self._rows = rows - by_rows
        self._pruned["age"] += by_age
        self._pruned["rows"] += by_rows
        if self._metrics is not None:
            self._metrics.pruned.labels("age").inc(by_age)
            self._metrics.pruned.labels("rows").inc(by_rows)
        self._backlog = by_age + by_rows >= budget
        return by_age + by_rows

    def prune(self) -> int:
        """Enforce the retention policy completely now, batch by batch; rows deleted. Storage errors propagate."""
        total = 0
        if not self._limited():
            return 0
        while True:
            with self._wlock:
                if self._closed:
                    return total
                assert self._w is not None
                deleted = self._prune_batch_txn(self._w)
                self._inserts_since_prune = 0
                self._last_prune = self._mono()
            total += deleted
            if deleted < self._prune_batch:
                return total

    # -- lifecycle -----------------------------------------------------------------------------

    def writable(self) -> bool:
        """Whether a write would succeed now (touch a row, roll back); False while alerts are spooled."""
        with self._wlock:
            if self._closed or self._spool:
                return False

            def probe(conn: psycopg.Connection[Any]) -> None:
                with conn.transaction(force_rollback=True):
                    conn.execute("UPDATE schema_version SET version = version WHERE id = 1")

            try:
                self._on_writer(probe)
            except (psycopg.Error, _Down):
                return False
            return True

    def close(self) -> None:
        """Store what is spooled if the server is reachable (else count and log it as lost), then disconnect."""
        with self._wlock:
            if self._closed:
                return
            if self._spool:
                while self._drain_locked(1000):
                    pass
            lost = len(self._spool)
            if lost:
                self._spool_stats["shutdown"] += lost
                if self._pg is not None:
                    self._pg.spool_dropped.labels("shutdown").inc(lost)
                _log.error("alert store %s unreachable at shutdown: %d spooled alerts NOT stored", self.where, lost)
                self._spool.clear()
            with self._rlock:
                self._closed = True
                self._close_conns()
        self._wake.set()
