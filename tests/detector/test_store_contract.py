"""The AlertRepository contract, run against both stores: a real SQLite file and a real PostgreSQL server.

Dedup by fingerprint, ids that survive a restart, newest-first cursors stable while alerts arrive
and old ones are pruned, exact since/until on clamped times, retention by age and rows with the same
metrics, and several writers on one database. Then what only PostgreSQL has: start-up errors (exit 2
from the CLI), reconnects after a lost connection and the spool while the server is down.
(The SQLite-only parts stay in test_detector_store.py and tests/robustness/test_store_retention.py.)
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import threading
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
import psycopg
import pytest
import zenoh
from helpers import wait_until
from prometheus_client import CollectorRegistry

from tod_common.zenoh_io import free_port, make_config
from tod_detector import lifecycle, store_postgres, store_sqlite
from tod_detector.__main__ import open_store
from tod_detector.model import (
    Alert,
    AlertKind,
    AlertStatus,
    AuditAction,
    LifecycleState,
    Location,
    NewAlert,
    Severity,
    fingerprint,
)
from tod_detector.repository import STORE_MAX, STORE_MIN, AlertQuery, Change
from tod_detector.settings import DetectorSettings
from tod_detector.silencing import SilenceSpec, SilenceState
from tod_detector.store_postgres import (
    AlertSpooled,
    PostgresAlertRepository,
    StoreStartError,
    StoreUnavailable,
    describe,
)
from tod_detector.store_sqlite import SqliteAlertRepository, encode_cursor
from tod_proto import codec, keys, tod_pb2

if TYPE_CHECKING:
    from pg_server import PostgresServer

T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)
DAY = 86400.0
Store = Any  # SqliteAlertRepository | PostgresAlertRepository (the same methods)


class Clocks:
    """The store's wall clock (1 ms per reading unless frozen) and its monotonic clock, moved by the test."""

    def __init__(self, step_ms: int = 1) -> None:
        self.now = T0
        self.mono = 1000.0
        self.step = timedelta(milliseconds=step_ms)
        self._lock = threading.Lock()

    def wall(self) -> datetime:
        with self._lock:
            self.now += self.step
            return self.now

    def monotonic(self) -> float:
        with self._lock:
            return self.mono

    def advance(self, seconds: float) -> None:
        with self._lock:
            self.now += timedelta(seconds=seconds)
            self.mono += seconds


class Backend:
    """One store location (a SQLite file, or a PostgreSQL schema) that tests open, close and reopen."""

    name = ""
    schema_version = 0

    def __init__(self) -> None:
        self.opened: list[Store] = []

    def open(self, clocks: Clocks | None = None, **kw: Any) -> Store:
        if clocks is not None:
            kw.setdefault("clock", clocks.wall)
            kw.setdefault("monotonic", clocks.monotonic)
        store = self._open(**kw)
        self.opened.append(store)
        return store

    def _open(self, **kw: Any) -> Store:
        raise NotImplementedError

    def raw_count(self) -> int:
        raise NotImplementedError

    def block_deletes(self) -> None:
        raise NotImplementedError

    def unblock_deletes(self) -> None:
        raise NotImplementedError

    def close_all(self) -> None:
        for store in self.opened:
            store.close()


class SqliteBackend(Backend):
    name = "sqlite"
    schema_version = 3

    def __init__(self, path: Path) -> None:
        super().__init__()
        self.path = path

    def _open(self, **kw: Any) -> Store:
        return SqliteAlertRepository(self.path, **kw)

    def _raw(self, sql: str) -> list[Any]:
        conn = sqlite3.connect(self.path)
        try:
            rows = conn.execute(sql).fetchall()
            conn.commit()
            return rows
        finally:
            conn.close()

    def raw_count(self) -> int:
        return int(self._raw("SELECT count(*) FROM alerts")[0][0])

    def write_previous_schema(self, bodies: list[tuple[str, str, str]]) -> None:
        """A file as the detector before the lifecycle wrote it (schema v2): ``(id, fingerprint, body)`` rows."""
        conn = sqlite3.connect(self.path)
        try:
            conn.execute("CREATE TABLE schema_version (id INTEGER PRIMARY KEY CHECK (id = 1),"
                         " version INTEGER NOT NULL)")
            conn.execute("INSERT INTO schema_version VALUES (1, 2)")
            for stmt in (*store_sqlite._SCHEMA_V1, store_sqlite._SCHEMA_V2[0]):
                conn.execute(stmt)
            for alert_id, fp, body in bodies:
                conn.execute("INSERT INTO alerts (id, fingerprint, vehicle_id, kind, severity, status, starts_at_ns,"
                             " updated_at_ns, body) VALUES (?, ?, 'van-1', 'route.wrong_maneuver', 'critical',"
                             " 'firing', 0, 0, ?)", (alert_id, fp, body))
            conn.commit()
        finally:
            conn.close()

    def block_deletes(self) -> None:
        self._raw("CREATE TRIGGER keep BEFORE DELETE ON alerts BEGIN SELECT RAISE(ABORT, 'archive only'); END")

    def unblock_deletes(self) -> None:
        self._raw("DROP TRIGGER keep")


class PostgresBackend(Backend):
    name = "postgres"
    schema_version = 2

    def __init__(self, server: PostgresServer) -> None:
        super().__init__()
        self.server = server
        self.schema = server.new_schema()
        self.url = server.url(schema=self.schema, app=self.schema)

    def _open(self, **kw: Any) -> Store:
        kw.setdefault("retry_interval_s", 0.05)
        return PostgresAlertRepository(self.url, **kw)

    def _raw(self, sql: str) -> list[Any]:
        with psycopg.connect(self.url, autocommit=True) as conn:
            cur = conn.execute(sql)  # type: ignore[call-overload]  # test SQL
            return cur.fetchall() if cur.description else []

    def raw_count(self) -> int:
        return int(self._raw("SELECT count(*) FROM alerts")[0][0])

    def write_previous_schema(self, bodies: list[tuple[str, str, str]]) -> None:
        """A schema as the detector before the lifecycle wrote it (v1): ``(id, fingerprint, body)`` rows."""
        with psycopg.connect(self.url, autocommit=True) as conn:
            conn.execute("CREATE TABLE schema_version (id INTEGER PRIMARY KEY CHECK (id = 1),"
                         " version INTEGER NOT NULL)")
            conn.execute("INSERT INTO schema_version VALUES (1, 1)")
            for stmt in store_postgres._SCHEMA_V1:
                conn.execute(stmt)  # type: ignore[call-overload]  # the module's own SQL
            for alert_id, fp, body in bodies:
                conn.execute("INSERT INTO alerts (id, fingerprint, vehicle_id, kind, severity, status, starts_at_ns,"
                             " updated_at_ns, body) VALUES (%s, %s, 'van-1', 'route.wrong_maneuver', 'critical',"
                             " 'firing', 0, 0, %s)", (alert_id, fp.encode(), body))

    def block_deletes(self) -> None:
        self._raw("CREATE FUNCTION keep() RETURNS trigger LANGUAGE plpgsql AS"
                  " $$ BEGIN RAISE EXCEPTION 'archive only'; END $$")
        self._raw("CREATE TRIGGER keep BEFORE DELETE ON alerts FOR EACH ROW EXECUTE FUNCTION keep()")

    def unblock_deletes(self) -> None:
        self._raw("DROP TRIGGER keep ON alerts")

    def terminate(self) -> int:
        """Kill the server side of every connection of this backend's stores (a lost connection)."""
        with self.server.admin() as conn:
            rows = conn.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE application_name = %s",
                                (self.schema,)).fetchall()
        return len(rows)


@pytest.fixture(params=["sqlite", "postgres"])
def backend(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Backend]:
    b: Backend
    if request.param == "sqlite":
        b = SqliteBackend(tmp_path / "alerts.db")
    else:
        b = PostgresBackend(request.getfixturevalue("postgres_server"))
    try:
        yield b
    finally:
        b.close_all()


@pytest.fixture
def clocks() -> Clocks:
    return Clocks()


@pytest.fixture
def store(backend: Backend, clocks: Clocks) -> Store:
    return backend.open(clocks)


def new_alert(n: int, **kw: Any) -> NewAlert:
    fields: dict[str, Any] = {
        "fingerprint": fingerprint("van-1", "route.wrong_maneuver", f"i{n}"),
        "vehicle_id": "van-1",
        "kind": AlertKind.ROUTE_WRONG_MANEUVER,
        "severity": Severity.CRITICAL,
        "status": AlertStatus.FIRING,
        "starts_at_sim": float(n),
        "starts_at": T0 + timedelta(seconds=n),
        "location": Location(lat=48.1, lon=11.5),
        "intersection_id": f"i{n}",
        "expected": "lt",
        "observed": "rt",
        "evidence": {"heading_change_deg": -88.5, "n": n},
        "summary": f"van-1 turned right at i{n}, mission says left",
    }
    fields.update(kw)
    return NewAlert(**fields)


def everything(store: Store, q: AlertQuery | None = None, limit: int = 1000) -> list[Alert]:
    out: list[Alert] = []
    cursor: str | None = None
    while True:
        page = store.query(q or AlertQuery(), cursor=cursor, limit=limit)
        out.extend(page.items)
        if page.next_cursor is None:
            return out
        cursor = page.next_cursor


def pages_from(store: Store, cursor: str | None) -> list[str]:
    out: list[str] = []
    while cursor is not None:
        page = store.query(AlertQuery(), cursor=cursor, limit=10)
        out += [a.id for a in page.items]
        cursor = page.next_cursor
    return out


def metric(registry: CollectorRegistry, name: str, **labels: str) -> float:
    value = registry.get_sample_value(name, labels)
    assert value is not None, name
    return value


# -- dedup, ids, filters, pagination ----------------------------------------------------------------


def test_insert_assigns_an_id_and_get_round_trips(store: Store) -> None:
    a, created = store.upsert(new_alert(1))
    assert created and a.id.startswith("alr-") and len(a.id) == 30 and a.occurrences == 1
    assert a.updated_at == T0 + timedelta(milliseconds=1)
    assert a.location == Location(lat=48.1, lon=11.5) and a.evidence == {"heading_change_deg": -88.5, "n": 1}
    assert store.get(a.id) == a
    assert store.get("alr-00000000000000000000000000") is None
    assert store.get("alr-\x00") is None


def test_upsert_merges_by_fingerprint(store: Store) -> None:
    first, _ = store.upsert(new_alert(1, intersection_id=None, location=None))
    second, created = store.upsert(new_alert(
        1, severity=Severity.WARNING, status=AlertStatus.RESOLVED, starts_at=T0 + timedelta(hours=1),
        starts_at_sim=99.0, ends_at=T0 + timedelta(seconds=30), ends_at_sim=30.0, observed="st",
        evidence={"heading_change_deg": 2.0}, summary="resolved", suppressed_reason="closure at i1",
        intersection_id="i1"))
    assert not created and second.id == first.id and second.occurrences == 2
    assert second.starts_at == first.starts_at and second.starts_at_sim == 1.0 and second.updated_at > first.updated_at
    assert (second.severity, second.status, second.observed, second.summary) == (
        Severity.WARNING, AlertStatus.RESOLVED, "st", "resolved")
    assert second.ends_at == T0 + timedelta(seconds=30) and second.ends_at_sim == 30.0
    assert second.evidence == {"heading_change_deg": 2.0} and second.suppressed_reason == "closure at i1"
    assert second.intersection_id == "i1" and second.location is not None  # unknowns filled in
    third, _ = store.upsert(new_alert(1, intersection_id="elsewhere"))
    assert third.intersection_id == "i1" and third.occurrences == 3  # a known identity is kept
    assert [a.id for a in everything(store)] == [first.id] and store.get(first.id) == third


def test_a_fingerprint_reused_for_another_vehicle_or_kind_is_refused(store: Store) -> None:
    a, _ = store.upsert(new_alert(1))
    with pytest.raises(ValueError, match="belongs to van-1"):
        store.upsert(new_alert(1, vehicle_id="van-2"))
    with pytest.raises(ValueError, match="belongs to van-1"):
        store.upsert(new_alert(1, kind=AlertKind.ROUTE_OFF_ROUTE))
    assert store.get(a.id) == a and store.writable()  # rolled back, no transaction left open


def test_any_fingerprint_text_is_stored(store: Store) -> None:
    odd = ["\x00", "a\x00b", "é" * 128, "'; DROP TABLE alerts; --", " "]
    stored = [store.upsert(new_alert(n, fingerprint=fp))[0] for n, fp in enumerate(odd)]
    assert [store.upsert(new_alert(n, fingerprint=fp))[1] for n, fp in enumerate(odd)] == [False] * len(odd)
    assert [a.fingerprint for a in everything(store)] == odd[::-1]
    assert all(store.get(a.id) is not None for a in stored)
    assert everything(store, AlertQuery(vehicle_id="van-1\x00")) == []  # a filter no row can match


def test_ids_are_unique_and_ordered_within_one_millisecond(backend: Backend) -> None:
    store = backend.open(clock=lambda: T0)
    ids = [store.upsert(new_alert(n))[0].id for n in range(300)]
    assert len(set(ids)) == 300 and ids == sorted(ids)


def test_filters(store: Store) -> None:
    specs = [
        ("van-1", AlertKind.ROUTE_WRONG_MANEUVER, Severity.CRITICAL, AlertStatus.FIRING),
        ("van-1", AlertKind.ROUTE_OFF_ROUTE, Severity.WARNING, AlertStatus.SUPPRESSED),
        ("van-2", AlertKind.ROUTE_WRONG_MANEUVER, Severity.WARNING, AlertStatus.RESOLVED),
        ("van-2", AlertKind.INTEGRITY_STREAM_GAP, Severity.INFO, AlertStatus.FIRING),
        ("van-3", AlertKind.ROUTE_TIME_WINDOW, Severity.CRITICAL, AlertStatus.FIRING),
    ]
    ids = [store.upsert(new_alert(n, fingerprint=fingerprint(v, k, n), vehicle_id=v, kind=k, severity=s,
                                  status=st))[0].id for n, (v, k, s, st) in enumerate(specs)]

    def found(**kw: Any) -> list[str]:
        return [a.id for a in everything(store, AlertQuery(**kw))]

    assert found() == ids[::-1]
    assert found(vehicle_id="van-2") == [ids[3], ids[2]] and found(vehicle_id="van-9") == []
    assert found(kind=AlertKind.ROUTE_WRONG_MANEUVER) == [ids[2], ids[0]]
    assert found(severity=Severity.CRITICAL) == [ids[4], ids[0]]
    assert found(status=AlertStatus.FIRING) == [ids[4], ids[3], ids[0]]
    assert found(vehicle_id="van-1", status=AlertStatus.SUPPRESSED) == [ids[1]]
    assert found(since=T0 + timedelta(seconds=1), until=T0 + timedelta(seconds=3)) == [ids[2], ids[1]]
    assert found(since=(T0 + timedelta(seconds=3)).astimezone(timezone(timedelta(hours=2)))) == [ids[4], ids[3]]
    assert found(until=(T0 + timedelta(seconds=1)).replace(tzinfo=None)) == [ids[0]]  # naive = UTC
    assert found(since=T0 + timedelta(microseconds=1), until=T0 + timedelta(seconds=1)) == []


def test_pagination_newest_first_and_bad_cursors_and_limits(store: Store) -> None:
    ids = [store.upsert(new_alert(n))[0].id for n in range(25)]
    sizes, seen, cursor = [], [], None
    while True:
        page = store.query(AlertQuery(), cursor=cursor, limit=10)
        sizes.append(len(page.items))
        seen += [a.id for a in page.items]
        if page.next_cursor is None:
            break
        cursor = page.next_cursor
    assert sizes == [10, 10, 5] and seen == ids[::-1]
    assert store.query(AlertQuery(), limit=25).next_cursor is None
    assert store.query(AlertQuery(), limit=24).next_cursor is not None
    odd = [store.upsert(new_alert(n, vehicle_id="van-2", fingerprint=f"v2-{n}"))[0].id for n in range(7)]
    assert [a.id for a in everything(store, AlertQuery(vehicle_id="van-2"), limit=3)] == odd[::-1]
    assert store.query(AlertQuery(), cursor=encode_cursor(0)).items == []  # well-formed, past every row
    assert len(store.query(AlertQuery(), cursor=encode_cursor(10**17)).items) == 32
    for bad in ("", "abc", "!!!!", "a" * 41, encode_cursor(2**63)[:-1] + "=", "djEuLTM"):
        with pytest.raises(ValueError, match="cursor"):
            store.query(AlertQuery(), cursor=bad)
    for limit in (0, -1, 1001, True):
        with pytest.raises(ValueError, match="limit"):
            store.query(AlertQuery(), limit=limit)
    assert len(store.query(AlertQuery(), limit=1000).items) == 32


def test_pagination_is_stable_under_concurrent_inserts(store: Store) -> None:
    existing = [store.upsert(new_alert(n))[0].id for n in range(200)]
    stop = threading.Event()
    written: list[str] = []
    errors: list[BaseException] = []

    def writer() -> None:
        n = 10_000
        try:
            while not stop.is_set():
                written.append(store.upsert(new_alert(n))[0].id)
                store.upsert(new_alert(n % 200, summary=f"again {n}"))  # merges move nothing
                n += 1
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    thread = threading.Thread(target=writer, daemon=True)
    thread.start()
    seen: list[str] = []
    cursor: str | None = None
    try:
        while True:
            page = store.query(AlertQuery(), cursor=cursor, limit=7)
            seen.extend(a.id for a in page.items)
            if page.next_cursor is None:
                break
            cursor = page.next_cursor
            while len(written) < len(seen) // 7 and thread.is_alive():  # inserts really interleave with pages
                threading.Event().wait(0.001)
    finally:
        stop.set()
        thread.join(10)
    assert not errors and len(written) >= 20
    assert len(seen) == len(set(seen)), "an alert appeared on two pages"
    assert seen[-200:] == existing[::-1], "an alert that existed at the first page was skipped or moved"


def test_two_stores_on_one_database_deduplicate_together(backend: Backend) -> None:
    """Two detectors (shards) writing the same database: one row per fingerprint, every occurrence counted."""
    stores = [backend.open(), backend.open()]
    errors: list[BaseException] = []

    def work(w: int) -> None:
        try:
            for n in range(40):
                stores[w].upsert(new_alert(n % 20, vehicle_id="van-1"))
                stores[w].query(AlertQuery(vehicle_id="van-1"), limit=5)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(w,)) for w in (0, 1, 0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors
    stored = everything(stores[0])
    assert len(stored) == 20 and sorted(a.occurrences for a in stored) == [8] * 20
    assert everything(stores[1]) == stored


def test_alerts_and_ids_survive_a_restart(backend: Backend, clocks: Clocks) -> None:
    store = backend.open(clocks)
    for n in range(30):
        store.upsert(new_alert(n, status=AlertStatus.SUPPRESSED if n % 3 else AlertStatus.FIRING))
    store.upsert(new_alert(4, summary="seen twice"))
    before = everything(store, limit=8)
    store.close()
    assert not store.writable()
    reopened = backend.open(clocks)
    assert reopened.schema_version() == backend.schema_version
    assert everything(reopened, limit=8) == before  # ids, order and every field
    merged, created = reopened.upsert(new_alert(5, summary="after restart"))
    assert not created and merged.id == next(a.id for a in before if a.starts_at_sim == 5.0)
    newest, created = reopened.upsert(new_alert(100))
    assert created and newest.id not in {a.id for a in before}
    assert reopened.query(AlertQuery(), limit=1).items[0].id == newest.id


# -- the alert lifecycle, silences and the change sequence --------------------------------------------


def _spec(*matchers: dict[str, Any], hours: float = 1.0, starts: datetime | None = None,
          comment: str = "maintenance") -> SilenceSpec:
    return SilenceSpec.model_validate({"matchers": list(matchers), "startsAt": starts,
                                       "endsAt": (starts or T0) + timedelta(hours=hours), "comment": comment})


def test_ack_resolve_and_comments_are_audited_and_survive_merges(store: Store, clocks: Clocks) -> None:
    a, _ = store.upsert(new_alert(1))
    assert a.lifecycle.state is LifecycleState.OPEN and a.lifecycle.audit == []
    acked = store.update(a.id, lambda x: lifecycle.acknowledge(x, "alice", clocks.now, "on it"), "ack")
    assert acked is not None and acked.lifecycle.state is LifecycleState.ACKNOWLEDGED
    assert [(e.actor, e.action, e.text) for e in acked.lifecycle.audit] == [("alice", AuditAction.ACK, "on it")]
    assert acked.updated_at == a.updated_at  # the detector's clock, which retention ages by, is not touched
    merged, created = store.upsert(new_alert(1, summary="seen again"))
    assert not created and merged.lifecycle == acked.lifecycle and merged.occurrences == 2  # the ack survives
    commented = store.update(a.id, lambda x: lifecycle.comment(x, "bob", clocks.now, "looks like GPS"), "comment")
    assert commented is not None and commented.lifecycle.state is LifecycleState.ACKNOWLEDGED
    resolved = store.update(a.id, lambda x: lifecycle.resolve(x, "alice", clocks.now), "resolve")
    assert resolved is not None and [e.action for e in resolved.lifecycle.audit] == [
        AuditAction.ACK, AuditAction.COMMENT, AuditAction.RESOLVE]
    assert store.get(a.id) == resolved
    with pytest.raises(lifecycle.LifecycleConflict):
        store.update(a.id, lambda x: lifecycle.acknowledge(x, "bob", clocks.now), "ack")
    assert store.get(a.id) == resolved  # a refused change writes nothing
    assert store.update("alr-00000000000000000000000000", lambda x: x, "ack") is None
    assert store.update("alr-\x00", lambda x: x, "ack") is None
    # still firing: a merge keeps it resolved; once it stopped and fires again it is reopened
    still, _ = store.upsert(new_alert(1))
    assert still.lifecycle.state is LifecycleState.RESOLVED
    store.upsert(new_alert(1, status=AlertStatus.RESOLVED))
    again, _ = store.upsert(new_alert(1))
    assert again.lifecycle.state is LifecycleState.OPEN
    assert (again.lifecycle.audit[-1].actor, again.lifecycle.audit[-1].action) == ("detector", AuditAction.REOPENED)


def test_the_lifecycle_filter(store: Store, clocks: Clocks) -> None:
    ids = [store.upsert(new_alert(n))[0].id for n in range(4)]
    store.update(ids[1], lambda x: lifecycle.acknowledge(x, "alice", clocks.now), "ack")
    store.update(ids[2], lambda x: lifecycle.resolve(x, "alice", clocks.now), "resolve")
    by = {s: [a.id for a in everything(store, AlertQuery(lifecycle=s))] for s in LifecycleState}
    assert by == {LifecycleState.OPEN: [ids[3], ids[0]], LifecycleState.ACKNOWLEDGED: [ids[1]],
                  LifecycleState.RESOLVED: [ids[2]]}
    assert [a.id for a in everything(store, AlertQuery(lifecycle=LifecycleState.OPEN, vehicle_id="van-2"))] == []


def test_the_change_sequence_orders_every_change_and_survives_a_restart(backend: Backend, clocks: Clocks) -> None:
    store = backend.open(clocks)
    seen: list[Change] = []
    store.listen(seen.append)
    assert store.last_change() == 0 and store.changes(0) == []
    a, _ = store.upsert(new_alert(1))
    b, _ = store.upsert(new_alert(2))
    store.upsert(new_alert(1, summary="again"))
    store.update(b.id, lambda x: lifecycle.acknowledge(x, "alice", clocks.now), "ack")
    assert [(c.seq, c.alert.id, c.action) for c in seen] == [
        (1, a.id, "created"), (2, b.id, "created"), (3, a.id, "updated"), (4, b.id, "ack")]
    assert store.last_change() == 4
    # each alert once, with its latest change, in change order
    assert [(c.seq, c.alert) for c in store.changes(0)] == [(3, seen[2].alert), (4, seen[3].alert)]
    assert [c.seq for c in store.changes(3)] == [4] and store.changes(4) == [] and store.changes(10**30) == []
    assert [c.seq for c in store.changes(-5, limit=1)] == [3]
    store.close()
    reopened = backend.open(clocks)
    assert reopened.last_change() == 4 and [c.seq for c in reopened.changes(2)] == [3, 4]
    c, _ = reopened.upsert(new_alert(3))
    assert [(x.seq, x.alert.id) for x in reopened.changes(4)] == [(5, c.id)]  # continued, never reused


def test_a_failing_listener_never_fails_the_write(store: Store) -> None:
    def broken(_change: Change) -> None:
        raise RuntimeError("listener bug")

    store.listen(broken)
    a, created = store.upsert(new_alert(1))
    assert created and store.get(a.id) == a


def test_silences_mark_matching_alerts_and_are_audited(store: Store, clocks: Clocks) -> None:
    clocks.step = timedelta(0)
    gap = store.upsert(new_alert(1, kind=AlertKind.INTEGRITY_STREAM_GAP, severity=Severity.INFO,
                                 fingerprint="gap-1"))[0]
    turn = store.upsert(new_alert(2))[0]
    other = store.upsert(new_alert(3, vehicle_id="van-2", fingerprint="other"))[0]
    done = store.upsert(new_alert(4, status=AlertStatus.RESOLVED))[0]
    seen: list[Change] = []
    store.listen(seen.append)
    s = store.add_silence(_spec({"name": "vehicle_id", "value": "van-1"},
                                {"name": "kind", "value": "integrity\\..*", "isRegex": True, "isEqual": False}),
                          "alice")
    assert s.id.startswith("sil-") and s.createdBy == "alice" and s.status.state is SilenceState.ACTIVE
    assert s.startsAt == clocks.now and store.get_silence(s.id) == s
    silenced = store.get(turn.id)
    assert silenced is not None and silenced.lifecycle.silenced_by == [s.id]
    assert [(e.actor, e.action) for e in silenced.lifecycle.audit] == [("alice", AuditAction.SILENCED)]
    assert [c.alert.id for c in seen] == [turn.id] and seen[0].action == "silenced"
    for unaffected in (gap, other, done):  # another kind, another vehicle, resolved
        assert store.get(unaffected.id) == unaffected
    # a new alert it matches is stored (never dropped) and marked
    fresh, _ = store.upsert(new_alert(5))
    assert fresh.lifecycle.silenced_by == [s.id] and store.get(fresh.id) == fresh
    later = store.add_silence(_spec({"name": "severity", "value": "critical"}), "bob")
    assert store.get(fresh.id).lifecycle.silenced_by == [s.id, later.id]  # type: ignore[union-attr]
    assert [x.id for x in store.silences()] == [later.id, s.id]
    ended = store.expire_silence(s.id, "carol")
    assert ended is not None and ended.status.state is SilenceState.EXPIRED and ended.endsAt == clocks.now
    after = store.get(turn.id)
    assert after is not None and after.lifecycle.silenced_by == [later.id]
    assert (after.lifecycle.audit[-1].actor, after.lifecycle.audit[-1].action) == ("carol", AuditAction.UNSILENCED)
    assert store.upsert(new_alert(6))[0].lifecycle.silenced_by == [later.id]  # the expired one no longer applies
    assert store.expire_silence("sil-00000000000000000000000000", "carol") is None
    assert store.get_silence("sil-00000000000000000000000000") is None and store.get_silence("sil-\x00") is None


def test_silence_windows_and_states(store: Store, clocks: Clocks) -> None:
    clocks.step = timedelta(0)
    pending = store.add_silence(_spec({"name": "kind", "value": "route.wrong_maneuver"},
                                      starts=T0 + timedelta(hours=2)), "alice")
    assert pending.status.state is SilenceState.PENDING
    assert store.upsert(new_alert(1))[0].lifecycle.silenced_by == []  # not started yet
    clocks.advance(2.5 * 3600)
    assert store.get_silence(pending.id).status.state is SilenceState.ACTIVE  # type: ignore[union-attr]
    assert store.upsert(new_alert(2))[0].lifecycle.silenced_by == [pending.id]
    clocks.advance(3600)
    assert [s.status.state for s in store.silences()] == [SilenceState.EXPIRED]
    for bad in (_spec({"name": "kind", "value": "x"}, hours=-1), _spec({"name": "kind", "value": "x"}, hours=400 * 24),
                _spec({"name": "kind", "value": "x"}, starts=T0 - timedelta(days=2))):
        with pytest.raises(ValueError):
            store.add_silence(bad, "alice")


def test_a_store_written_before_the_lifecycle_is_migrated_in_place(backend: Backend, clocks: Clocks) -> None:
    """Rows of the previous schema (no lifecycle in the body, no change sequence) read back open, in order."""
    old = [Alert(**new_alert(n).model_dump(), id=f"alr-01J0000000000000000000000{n}", updated_at=T0) for n in range(3)]
    bodies = []
    for a in old:
        body = a.model_dump(mode="json")
        del body["lifecycle"]  # what the previous code wrote
        bodies.append((a.id, a.fingerprint, json.dumps(body)))
    backend.write_previous_schema(bodies)
    store = backend.open(clocks)
    assert store.schema_version() == backend.schema_version
    assert everything(store) == old[::-1] and all(a.lifecycle.state is LifecycleState.OPEN for a in old)
    assert store.last_change() == 3 and [c.alert.id for c in store.changes(0)] == [a.id for a in old]
    acked = store.update(old[0].id, lambda x: lifecycle.acknowledge(x, "alice", clocks.now), "ack")
    assert acked is not None and [c.seq for c in store.changes(3)] == [4]
    merged, created = store.upsert(new_alert(1))
    assert not created and merged.id == old[1].id and merged.occurrences == 2
    assert [a.id for a in everything(store, AlertQuery(lifecycle=LifecycleState.ACKNOWLEDGED))] == [old[0].id]
    s = store.add_silence(_spec({"name": "vehicle_id", "value": "van-1"}), "alice")
    assert store.get(old[2].id).lifecycle.silenced_by == [s.id]  # type: ignore[union-attr]


def test_firing_counts_and_worst_severity_per_vehicle(store: Store) -> None:
    store.upsert(new_alert(1, severity=Severity.WARNING))
    store.upsert(new_alert(2, severity=Severity.CRITICAL))
    store.upsert(new_alert(3, status=AlertStatus.SUPPRESSED))
    store.upsert(new_alert(4, vehicle_id="van-2", fingerprint="v2", severity=Severity.INFO))
    assert store.firing_by_vehicle() == {"van-1": (2, Severity.CRITICAL), "van-2": (1, Severity.INFO)}


# -- retention --------------------------------------------------------------------------------------


def test_the_age_limit_deletes_alerts_not_updated_for_longer(backend: Backend, clocks: Clocks) -> None:
    registry = CollectorRegistry()
    store = backend.open(clocks, max_age_s=30 * DAY, prune_every=5, registry=registry)
    old = [store.upsert(new_alert(n))[0] for n in range(10)]
    clocks.advance(20 * DAY)
    kept, _ = store.upsert(new_alert(3, summary="still happening"))
    clocks.advance(11 * DAY)
    fresh = [store.upsert(new_alert(100 + n))[0] for n in range(5)]  # the 5th insert triggers a pass
    assert {a.id for a in everything(store)} == {kept.id} | {a.id for a in fresh} and kept.id == old[3].id
    assert store.pruned == {"age": 9, "rows": 0} and store.rows == backend.raw_count() == 6
    assert metric(registry, "tod_detector_alerts_pruned_total", reason="age") == 9
    assert metric(registry, "tod_detector_alerts_pruned_total", reason="rows") == 0
    assert metric(registry, "tod_detector_alerts_stored") == 6
    again, created = store.upsert(new_alert(0))  # a pruned fingerprint seen again is a new alert
    assert created and again.id != old[0].id and again.occurrences == 1


def test_age_is_the_stores_clock_and_passes_run_on_a_timer(backend: Backend, clocks: Clocks) -> None:
    store = backend.open(clocks, max_age_s=DAY, prune_every=1_000_000, prune_interval_s=60.0)
    store.upsert(new_alert(1, starts_at=datetime(1970, 1, 1, tzinfo=UTC)))  # a hostile starts_at ages nothing
    store.upsert(new_alert(2, starts_at=datetime(9999, 1, 1, tzinfo=UTC)))
    store.upsert(new_alert(3))
    clocks.now += timedelta(days=2)  # the rows are old, but the pass interval (monotonic) has not elapsed
    store.upsert(new_alert(3, summary="merge"))
    assert store.rows == 3
    clocks.mono += 60.0
    merged, created = store.upsert(new_alert(3, summary="merge again"))  # a merge, no insert: the timer prunes
    assert not created and [a.id for a in everything(store)] == [merged.id] and store.pruned["age"] == 2


def test_the_row_limit_drops_the_oldest_by_insertion_order(backend: Backend, clocks: Clocks) -> None:
    registry = CollectorRegistry()
    store = backend.open(clocks, max_rows=50, prune_every=10, registry=registry)
    inserted = []
    for n in range(200):
        inserted.append(store.upsert(new_alert(n))[0])
        assert store.rows <= 50 + 10  # never more than prune_every above the limit
        if n % 37 == 0:
            store.upsert(new_alert(max(n - 5, 0), summary=f"merge {n}"))  # merges add no row, keep nothing
    stored = everything(store)
    assert len(stored) == store.rows == backend.raw_count() and 50 <= len(stored) <= 60
    assert [a.id for a in stored] == [a.id for a in inserted[::-1][: len(stored)]]
    assert store.pruned["rows"] == metric(registry, "tod_detector_alerts_pruned_total", reason="rows") >= 140
    assert metric(registry, "tod_detector_alerts_stored") == store.rows


def test_cursors_stay_valid_across_pruning(backend: Backend, clocks: Clocks) -> None:
    store = backend.open(clocks, max_age_s=DAY, prune_every=1)
    ids = [store.upsert(new_alert(n))[0].id for n in range(100)]
    page = store.query(AlertQuery(), limit=10)
    assert [a.id for a in page.items] == ids[:89:-1]
    clocks.advance(DAY / 2)
    for n in range(80):
        store.upsert(new_alert(n, summary="seen again"))  # rows 1..80 stay young
    clocks.advance(0.6 * DAY)
    store.upsert(new_alert(1000))  # the pass ages out rows 81..100, the cursor's row among them
    assert store.pruned["age"] == 20 and store.get(ids[90]) is None
    assert pages_from(store, page.next_cursor) == ids[79::-1]  # nothing twice, nothing that remains skipped
    store.close()
    store = backend.open(clocks, max_rows=30, prune_every=1)  # reopening with a row limit prunes at once
    assert pages_from(store, page.next_cursor) == ids[79:50:-1]  # the 29 newest of them, with alert 1000
    assert store.rows == backend.raw_count() == 30


def test_opening_with_lower_limits_prunes_completely_in_batches(backend: Backend, clocks: Clocks) -> None:
    store = backend.open(clocks)
    for n in range(300):
        store.upsert(new_alert(n))
    store.close()
    clocks.advance(2 * DAY)
    store = backend.open(clocks)
    store.upsert(new_alert(1000))
    store.close()
    registry = CollectorRegistry()
    store = backend.open(clocks, max_age_s=DAY, max_rows=10, prune_batch=64, registry=registry)
    assert store.rows == backend.raw_count() == 1 and store.pruned == {"age": 300, "rows": 0}
    assert everything(store)[0].starts_at_sim == 1000.0
    assert metric(registry, "tod_detector_alerts_pruned_total", reason="age") == 300


def test_a_failed_pass_never_fails_the_upsert_and_is_retried(backend: Backend, clocks: Clocks) -> None:
    registry = CollectorRegistry()
    store = backend.open(clocks, max_rows=5, prune_every=5, prune_interval_s=60.0, registry=registry)
    backend.block_deletes()
    stored = [store.upsert(new_alert(n))[0] for n in range(12)]  # the pass at the 10th insert fails
    assert [a.id for a in everything(store)] == [a.id for a in stored[::-1]]
    assert metric(registry, "tod_detector_alerts_prune_failures_total") == 1
    assert store.pruned == {"age": 0, "rows": 0} and store.rows == 12
    backend.unblock_deletes()
    for n in range(12, 15):
        store.upsert(new_alert(n))  # the 15th insert: the next pass succeeds
    assert store.rows == backend.raw_count() == 5 and store.pruned["rows"] == 10 and store.writable()


def test_bad_limits_are_refused(backend: Backend) -> None:
    for kw in ({"max_age_s": -1.0}, {"max_age_s": float("nan")}, {"max_age_s": float("inf")}, {"max_rows": -1},
               {"prune_every": 0}, {"prune_batch": 0}, {"prune_interval_s": 0.0}):
        with pytest.raises(ValueError):
            backend.open(**kw)


# -- the store's time range and odd values ----------------------------------------------------------

PLUS14 = timezone(timedelta(hours=14))
EXTREMES = [
    (datetime.min, STORE_MIN),
    (datetime.min.replace(tzinfo=PLUS14), STORE_MIN),
    (datetime.max, STORE_MAX),
    (datetime.max.replace(tzinfo=timezone(-timedelta(hours=23, minutes=59))), STORE_MAX),
    (datetime(1969, 12, 31, 23, 59, 59, 999999, tzinfo=UTC), STORE_MIN),
    (datetime(2200, 1, 1, 0, 0, 0, 1, tzinfo=UTC), STORE_MAX),
    (datetime(2026, 5, 1, 14, 0, tzinfo=timezone(timedelta(hours=2))), T0),
    (datetime(2026, 5, 1, 12, 0), T0),
]


def test_extreme_times_round_trip_clamped_and_bounds_are_exact(backend: Backend, clocks: Clocks) -> None:
    store = backend.open(clocks)
    for n, (given, stored) in enumerate(EXTREMES):
        a, _ = store.upsert(new_alert(n, starts_at=given, ends_at=given, status=AlertStatus.RESOLVED, ends_at_sim=2.0))
        assert a.starts_at == a.ends_at == stored and a.starts_at.utcoffset() == timedelta(0), given
        assert store.get(a.id) == a
        exact = store.query(AlertQuery(since=stored, until=stored + timedelta(microseconds=1)), limit=1000).items
        assert a in exact and all(x.starts_at == stored for x in exact)
        merged, _ = store.upsert(new_alert(n, ends_at=given, ends_at_sim=3.0))
        assert merged.ends_at == stored and merged.id == a.id
    assert len(store.query(AlertQuery(since=datetime.min, until=datetime.max)).items) == len(EXTREMES)
    assert store.query(AlertQuery(since=datetime.max.replace(tzinfo=UTC))).items == []
    assert store.query(AlertQuery(until=datetime.min.replace(tzinfo=PLUS14))).items == []


def test_the_store_clock_outside_the_range_never_fails_an_upsert(backend: Backend) -> None:
    for n, now in enumerate((datetime.min, datetime.max.replace(tzinfo=UTC), datetime(1900, 1, 1, tzinfo=UTC))):
        store = backend.open(clock=lambda now=now: now)
        a, _ = store.upsert(new_alert(n))
        assert STORE_MIN <= a.updated_at <= STORE_MAX and store.get(a.id) == a
        store.close()


class Opaque:
    def __str__(self) -> str:
        return "opaque"


def test_non_finite_times_and_odd_evidence_are_stored_readable(store: Store) -> None:
    a, _ = store.upsert(new_alert(1, starts_at_sim=float("inf"), ends_at_sim=float("nan"),
                                  evidence={"residual": float("nan"), "peak": float("-inf"), "nul": "a\x00b"}))
    assert a.starts_at_sim == 1.7976931348623157e308 and a.ends_at_sim is None
    assert a.evidence == {"residual": None, "peak": None, "nul": "a\x00b"} and store.get(a.id) == a
    b, _ = store.upsert(new_alert(2, evidence={"n": np.int64(3), "w": np.array([1.0, np.nan]), "tags": {"a"},
                                               "obj": Opaque()}))
    assert b.evidence == {"n": 3, "w": [1.0, None], "tags": ["a"], "obj": "opaque"} and store.get(b.id) == b
    c, _ = store.upsert(new_alert(3, evidence={"raw": b"\xff\xfe"}, summary="nul \x00 in text"))
    assert c.evidence == {"unserializable_evidence": "{'raw': b'\\xff\\xfe'}"} and store.get(c.id) == c
    assert everything(store) == [c, b, a]


# -- PostgreSQL only: start-up, lost connections, server down ---------------------------------------


def test_bad_urls_and_unreachable_servers_are_start_errors_without_the_password(
        postgres_server: PostgresServer) -> None:
    dead = f"postgresql://tod:s3cret@127.0.0.1:{free_port()}/alerts"
    with pytest.raises(StoreStartError, match=r"127\.0\.0\.1") as err:
        PostgresAlertRepository(dead, connect_timeout_s=2.0)
    assert "s3cret" not in str(err.value)
    for bad in ("postgresql://tod:s3cret@[::1/alerts", "postgresql://tod:s3cret@host/db?bogus=1"):
        with pytest.raises(StoreStartError, match="invalid PostgreSQL URL") as err:
            PostgresAlertRepository(bad)
        assert "s3cret" not in str(err.value)
    with pytest.raises(StoreStartError, match="does not exist"):
        PostgresAlertRepository(postgres_server.url("no_such_db"))
    assert describe(dead).startswith("postgresql://tod@127.0.0.1:") and "s3cret" not in describe(dead)


def test_a_newer_schema_is_refused(postgres_server: PostgresServer) -> None:
    backend = PostgresBackend(postgres_server)
    backend.open().close()
    backend._raw("UPDATE schema_version SET version = 99")
    with pytest.raises(StoreStartError, match="newer"):
        backend.open()
    backend._raw("UPDATE schema_version SET version = 2")
    store = backend.open()
    try:
        assert store.schema_version() == 2  # the refused open changed nothing
    finally:
        store.close()


def test_the_detector_picks_the_store_by_the_url_scheme(postgres_server: PostgresServer, tmp_path: Path) -> None:
    backend = PostgresBackend(postgres_server)
    pg = open_store(DetectorSettings(db=backend.url), CollectorRegistry())
    lite = open_store(DetectorSettings(db=str(tmp_path / "a.sqlite")), CollectorRegistry())
    try:
        assert isinstance(pg, PostgresAlertRepository) and isinstance(lite, SqliteAlertRepository)
        assert pg.writable() and lite.writable()
    finally:
        pg.close()
        lite.close()
    with pytest.raises(ValueError, match="unsupported alert store URL scheme"):
        DetectorSettings(db="mysql://localhost/alerts")


def test_the_cli_exits_2_with_a_clear_error_when_the_server_is_unreachable(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "tod_detector", "--api-port", "0", "--db",
         f"postgresql://tod:s3cret@127.0.0.1:{free_port()}/alerts"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "cannot open the alert store" in proc.stderr and "127.0.0.1" in proc.stderr
    assert "Traceback" not in proc.stderr and "s3cret" not in proc.stderr


def test_a_lost_connection_is_reconnected_counted_and_loses_nothing(postgres_server: PostgresServer) -> None:
    backend = PostgresBackend(postgres_server)
    registry = CollectorRegistry()
    store = backend.open(registry=registry)
    try:
        first, _ = store.upsert(new_alert(1))
        assert store.get(first.id) == first  # both connections open
        assert backend.terminate() == 2  # e.g. a server restart or a failover cut them
        second, created = store.upsert(new_alert(2))
        assert created and store.get(second.id) == second
        assert [a.id for a in everything(store)] == [second.id, first.id]
        assert store.reconnects == {"ok": 2, "failed": 0}
        assert metric(registry, "tod_detector_alerts_store_reconnects_total", outcome="ok") == 2
        assert metric(registry, "tod_detector_alerts_store_up") == 1.0
        assert backend.terminate() == 2
        assert store.writable()
    finally:
        store.close()


def test_while_the_server_is_down_alerts_are_spooled_then_stored_in_order(postgres_server: PostgresServer) -> None:
    """Connections refused (the database closed to connections, every backend cut): nothing is lost."""
    db = postgres_server.new_database()
    url = postgres_server.url(db, app=db)
    registry = CollectorRegistry()
    store = PostgresAlertRepository(url, registry=registry, retry_interval_s=0.05, spool_max=3)
    admin = postgres_server.admin()
    try:
        first, _ = store.upsert(new_alert(1))
        admin.execute(f"ALTER DATABASE {db} ALLOW_CONNECTIONS false")
        admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (db,))
        with pytest.raises(AlertSpooled, match="spooled"):
            store.upsert(new_alert(1, summary="merged while down"))
        with pytest.raises(AlertSpooled):
            store.upsert(new_alert(2))
        with pytest.raises(AlertSpooled):
            store.upsert(new_alert(3))
        with pytest.raises(StoreUnavailable, match="spool full"):
            store.upsert(new_alert(4))  # refused, and counted: never silently
        assert not store.writable()
        with pytest.raises(StoreUnavailable):
            store.query(AlertQuery())
        assert store.spool == {"pending": 3, "spooled": 3, "stored": 0, "full": 1, "invalid": 0, "shutdown": 0}
        assert metric(registry, "tod_detector_alerts_spooled_total") == 3
        assert metric(registry, "tod_detector_alerts_spool_dropped_total", reason="full") == 1
        assert metric(registry, "tod_detector_alerts_spool_pending") == 3
        assert metric(registry, "tod_detector_alerts_store_up") == 0.0
        assert metric(registry, "tod_detector_alerts_store_reconnects_total", outcome="failed") >= 2
        admin.execute(f"ALTER DATABASE {db} ALLOW_CONNECTIONS true")
        assert wait_until(lambda: store.spool["pending"] == 0), store.spool  # the spool thread stores them
        stored = everything(store)
        assert [a.starts_at_sim for a in stored] == [3.0, 2.0, 1.0]
        assert stored[2].id == first.id and stored[2].occurrences == 2 and stored[2].summary == "merged while down"
        assert metric(registry, "tod_detector_alerts_spool_stored_total") == 3 and store.rows == 3
        assert store.writable() and store.upsert(new_alert(5))[1]
    finally:
        store.close()
        admin.execute(f"ALTER DATABASE {db} ALLOW_CONNECTIONS true")
        admin.close()


def test_alerts_still_spooled_at_shutdown_are_counted(postgres_server: PostgresServer) -> None:
    db = postgres_server.new_database()
    registry = CollectorRegistry()
    store = PostgresAlertRepository(postgres_server.url(db), registry=registry, retry_interval_s=30.0)
    admin = postgres_server.admin()
    try:
        admin.execute(f"ALTER DATABASE {db} ALLOW_CONNECTIONS false")
        admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (db,))
        with pytest.raises(AlertSpooled):
            store.upsert(new_alert(1))
        store.close()
        assert metric(registry, "tod_detector_alerts_spool_dropped_total", reason="shutdown") == 1
        assert store.spool["shutdown"] == 1 and not store.writable()
    finally:
        store.close()
        admin.execute(f"ALTER DATABASE {db} ALLOW_CONNECTIONS true")
        admin.close()


def _telemetry(vid: str, seq: int) -> bytes:
    return tod_pb2.Telemetry(header=codec.header(vid, seq, 0.1 * seq), health=tod_pb2.HEALTH_STATUS_OK,
                             latitude_deg=48.137, longitude_deg=11.575, velocity_mps=5.0).SerializeToString()


@pytest.mark.e2e
def test_the_detector_process_stores_alerts_in_postgres_across_a_lost_connection(
        postgres_server: PostgresServer, zenoh_endpoint: str, tmp_path: Path) -> None:
    """python -m tod_detector --db postgresql://...: a stream gap over Zenoh is stored, served over REST, and a
    second one after every connection was cut too (reconnect counted)."""
    backend = PostgresBackend(postgres_server)
    port = free_port()
    with (tmp_path / "detector.log").open("wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "tod_detector", "--connect", zenoh_endpoint, "--api-port",
                                 str(port), "--db", backend.url], stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path)
    url = f"http://127.0.0.1:{port}"

    def ready() -> bool:
        assert proc.poll() is None, (tmp_path / "detector.log").read_text()
        try:
            return httpx.get(f"{url}/readyz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    def gaps(vid: str) -> list[dict[str, Any]]:
        r = httpx.get(f"{url}/api/v1/alerts", params={"vehicle_id": vid, "kind": "integrity.stream_gap"})
        assert r.status_code == 200, r.text
        return list(r.json()["items"])

    try:
        assert wait_until(ready), "detector did not become ready"
        with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as s:
            for vid in ("van-a", "van-b"):
                if vid == "van-b":
                    assert backend.terminate() == 2  # the detector's write and read connections
                for seq in (1, 2, 3, 4, 9):  # a gap before seq 9
                    s.put(keys.vehicle_key(vid, keys.TELEMETRY), _telemetry(vid, seq))
                assert wait_until(lambda vid=vid: bool(gaps(vid))), (tmp_path / "detector.log").read_text()
        store = backend.open()
        for vid in ("van-a", "van-b"):
            [alert] = gaps(vid)
            assert store.get(alert["id"]) is not None and store.get(alert["id"]).vehicle_id == vid
        text = httpx.get(f"{url}/metrics").text
        assert 'tod_detector_alerts_store_reconnects_total{outcome="ok"} 2.0' in text
        assert "tod_detector_alerts_store_up 1.0" in text and "tod_detector_alerts_spooled_total 0.0" in text
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        backend.close_all()
