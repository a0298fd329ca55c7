"""The alert store on real SQLite files: retention by age and by rows, cursors across pruning, clamped times.

Includes the regression of issue 11: telemetry with ``t_wall_ns`` = INT64_MAX made the
alert insert overflow SQLite's integer (the alert was lost; the stale sweep's insert
later killed the process).
"""

from __future__ import annotations

import sqlite3
import threading
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from tod_detector import events
from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.model import Alert, AlertKind, AlertStatus, NewAlert, Severity, fingerprint
from tod_detector.repository import STORE_MAX, STORE_MIN, AlertQuery, bound_ns, clamp_time, exact_ns
from tod_detector.store_sqlite import SqliteAlertRepository, UlidGenerator
from tod_proto import codec, tod_pb2

T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)
DAY = 86400.0
INT64_MAX = 2**63 - 1


class Clocks:
    """The store's wall clock and its monotonic clock, moved by the test."""

    def __init__(self) -> None:
        self.now = T0
        self.mono = 1000.0
        self._lock = threading.Lock()

    def wall(self) -> datetime:
        with self._lock:
            return self.now

    def monotonic(self) -> float:
        with self._lock:
            return self.mono

    def advance(self, seconds: float) -> None:
        with self._lock:
            self.now += timedelta(seconds=seconds)
            self.mono += seconds


def alert(n: int, **kw: Any) -> NewAlert:
    fields: dict[str, Any] = {
        "fingerprint": fingerprint("van-1", "gap", n),
        "vehicle_id": "van-1",
        "kind": AlertKind.INTEGRITY_STREAM_GAP,
        "severity": Severity.INFO,
        "status": AlertStatus.FIRING,
        "starts_at_sim": float(n),
        "starts_at": T0 + timedelta(seconds=n),
        "summary": f"gap #{n}",
    }
    fields.update(kw)
    return NewAlert(**fields)


def everything(repo: SqliteAlertRepository, limit: int = 1000) -> list[Alert]:
    out: list[Alert] = []
    cursor: str | None = None
    while True:
        page = repo.query(AlertQuery(), cursor=cursor, limit=limit)
        out += page.items
        if page.next_cursor is None:
            return out
        cursor = page.next_cursor


def raw_count(path: Path) -> int:
    with sqlite3.connect(path) as conn:
        n = int(conn.execute("SELECT count(*) FROM alerts").fetchone()[0])
    conn.close()
    return n


def metric(registry: CollectorRegistry, name: str, **labels: str) -> float:
    value = registry.get_sample_value(name, labels)
    assert value is not None, name
    return value


@pytest.fixture
def clocks() -> Clocks:
    return Clocks()


@pytest.fixture
def path(tmp_path: Path) -> Path:
    return tmp_path / "alerts.db"


def open_store(path: Path, clocks: Clocks, **kw: Any) -> SqliteAlertRepository:
    return SqliteAlertRepository(path, clock=clocks.wall, monotonic=clocks.monotonic, **kw)


@pytest.fixture
def registry() -> CollectorRegistry:
    return CollectorRegistry()


# -- retention by age -------------------------------------------------------------------------------


def test_age_limit_deletes_alerts_not_updated_for_longer_and_keeps_live_ones(
    path: Path, clocks: Clocks, registry: CollectorRegistry
) -> None:
    repo = open_store(path, clocks, max_age_s=30 * DAY, prune_every=5, registry=registry)
    try:
        old = [repo.upsert(alert(n))[0] for n in range(10)]
        clocks.advance(20 * DAY)
        kept_alive, _ = repo.upsert(alert(3, summary="still happening"))  # updated: younger than the limit
        clocks.advance(11 * DAY)  # the others were last updated 31 days ago, alert 3 11 days ago
        fresh = [repo.upsert(alert(100 + n))[0] for n in range(5)]  # the 5th insert triggers a pass
        ids = {a.id for a in everything(repo)}
        assert ids == {kept_alive.id} | {a.id for a in fresh}
        assert kept_alive.id == old[3].id and kept_alive.status is AlertStatus.FIRING
        assert repo.pruned == {"age": 9, "rows": 0}
        assert repo.rows == raw_count(path) == 6
        assert metric(registry, "tod_detector_alerts_pruned_total", reason="age") == 9
        assert metric(registry, "tod_detector_alerts_pruned_total", reason="rows") == 0
        assert metric(registry, "tod_detector_alerts_stored") == 6
        # a pruned fingerprint seen again is a new alert
        again, created = repo.upsert(alert(0))
        assert created and again.id != old[0].id and again.occurrences == 1
    finally:
        repo.close()


def test_age_is_the_stores_clock_never_the_senders_timestamp(path: Path, clocks: Clocks) -> None:
    """A hostile starts_at (1970 or 2200) neither ages an alert out at once nor keeps it forever."""
    repo = open_store(path, clocks, max_age_s=DAY, prune_every=1)
    try:
        a, _ = repo.upsert(alert(1, starts_at=datetime(1970, 1, 1, tzinfo=UTC)))
        b, _ = repo.upsert(alert(2, starts_at=datetime(9999, 1, 1, tzinfo=UTC)))
        assert {x.id for x in everything(repo)} == {a.id, b.id}
        clocks.advance(DAY + 1)
        repo.upsert(alert(3))
        assert [x.summary for x in everything(repo)] == ["gap #3"]
    finally:
        repo.close()


def test_a_pass_runs_every_interval_even_without_inserts(path: Path, clocks: Clocks) -> None:
    repo = open_store(path, clocks, max_age_s=DAY, prune_every=1_000_000, prune_interval_s=60.0)
    try:
        for n in range(3):
            repo.upsert(alert(n))
        clocks.now += timedelta(days=2)  # the rows are old, but the pass interval (monotonic) has not elapsed
        repo.upsert(alert(0, summary="merge"))
        assert repo.rows == 3
        clocks.mono += 60.0
        merged, created = repo.upsert(alert(0, summary="merge again"))  # a merge, no insert: the timer prunes
        assert not created
        assert [x.id for x in everything(repo)] == [merged.id] and repo.pruned["age"] == 2
    finally:
        repo.close()


# -- retention by rows ------------------------------------------------------------------------------


def test_row_limit_drops_the_oldest_by_insertion_order(
    path: Path, clocks: Clocks, registry: CollectorRegistry
) -> None:
    repo = open_store(path, clocks, max_rows=50, prune_every=10, registry=registry)
    try:
        first, _ = repo.upsert(alert(0))
        inserted = [first] + [repo.upsert(alert(n))[0] for n in range(1, 200)]
        for n in range(1, 200):
            assert repo.rows <= 50 + 10  # never more than prune_every above the limit
            if n % 37 == 0:
                repo.upsert(alert(199, summary=f"merge {n}"))  # merges add no row
        stored = everything(repo)
        assert len(stored) == repo.rows == raw_count(path) and 50 <= len(stored) <= 60
        assert [a.id for a in stored] == [a.id for a in inserted[::-1][: len(stored)]]  # the newest inserted
        assert repo.pruned["rows"] == metric(registry, "tod_detector_alerts_pruned_total", reason="rows") >= 140
        assert metric(registry, "tod_detector_alerts_stored") == repo.rows
    finally:
        repo.close()


def test_the_row_limit_goes_by_insertion_order_not_activity(path: Path, clocks: Clocks) -> None:
    repo = open_store(path, clocks, max_rows=5, prune_every=1)
    try:
        first, _ = repo.upsert(alert(0))
        for n in range(1, 5):
            repo.upsert(alert(n))
        clocks.advance(1.0)
        updated, created = repo.upsert(alert(0, summary="still firing"))  # the newest activity, the oldest row
        assert not created and updated.id == first.id
        repo.upsert(alert(5))
        assert repo.get(first.id) is None and [a.summary for a in everything(repo)] == [
            "gap #5", "gap #4", "gap #3", "gap #2", "gap #1"]
    finally:
        repo.close()


def pages(repo: SqliteAlertRepository, cursor: str | None) -> list[str]:
    out: list[str] = []
    while cursor is not None:
        page = repo.query(AlertQuery(), cursor=cursor, limit=10)
        out += [a.id for a in page.items]
        cursor = page.next_cursor
    return out


def test_cursors_stay_valid_when_the_row_they_name_is_aged_out(path: Path, clocks: Clocks) -> None:
    repo = open_store(path, clocks, max_age_s=DAY, prune_every=1)
    try:
        ids = [repo.upsert(alert(n))[0].id for n in range(100)]  # row ids 1..100
        page = repo.query(AlertQuery(), limit=10)
        assert [a.id for a in page.items] == ids[:89:-1] and page.next_cursor is not None  # cursor: row 91
        clocks.advance(DAY / 2)
        for n in range(80):
            repo.upsert(alert(n, summary="seen again"))  # rows 1..80 stay young
        clocks.advance(0.6 * DAY)
        repo.upsert(alert(1000))  # the pass ages out rows 81..100, the cursor's row among them
        assert repo.pruned["age"] == 20 and repo.get(ids[90]) is None
        rest = pages(repo, page.next_cursor)
        assert rest == ids[79::-1]  # rows 80..1: nothing twice, nothing that remains skipped
    finally:
        repo.close()


def test_cursors_stay_valid_across_the_row_limit(path: Path, clocks: Clocks) -> None:
    repo = open_store(path, clocks, max_rows=100, prune_every=1)
    try:
        ids = [repo.upsert(alert(n))[0].id for n in range(100)]
        page = repo.query(AlertQuery(), limit=10)  # rows 100..91, cursor: row 91
        for n in range(100, 140):
            repo.upsert(alert(n))  # rows 1..40 dropped
        assert pages(repo, page.next_cursor) == ids[89:39:-1]  # rows 90..41
        for n in range(140, 300):
            repo.upsert(alert(n))  # everything the cursor could reach is gone: an empty page, not an error
        assert pages(repo, page.next_cursor) == []
        assert repo.rows == raw_count(path) == 100
    finally:
        repo.close()


def test_opening_with_lower_limits_prunes_completely_in_batches(path: Path, clocks: Clocks) -> None:
    repo = open_store(path, clocks)
    for n in range(500):
        repo.upsert(alert(n))
    repo.close()
    clocks.advance(2 * DAY)
    repo = open_store(path, clocks)  # no limits: nothing deleted
    assert repo.rows == 500
    repo.upsert(alert(1000))  # one recent alert
    repo.close()
    registry = CollectorRegistry()
    repo = open_store(path, clocks, max_age_s=DAY, max_rows=10, prune_batch=64, registry=registry)
    try:
        assert repo.rows == raw_count(path) == 1 and repo.pruned == {"age": 500, "rows": 0}
        assert everything(repo)[0].summary == "gap #1000"
        assert metric(registry, "tod_detector_alerts_pruned_total", reason="age") == 500
    finally:
        repo.close()


def test_a_failed_pass_never_fails_the_upsert_and_is_retried(
    path: Path, clocks: Clocks, registry: CollectorRegistry
) -> None:
    repo = open_store(path, clocks, max_rows=5, prune_every=5, prune_interval_s=60.0, registry=registry)
    guard = sqlite3.connect(path)
    guard.execute("CREATE TRIGGER keep BEFORE DELETE ON alerts BEGIN SELECT RAISE(ABORT, 'archive only'); END")
    guard.commit()
    try:
        stored = [repo.upsert(alert(n))[0] for n in range(12)]  # the pass at the 10th insert fails
        assert [a.id for a in everything(repo)] == [a.id for a in stored[::-1]]
        assert metric(registry, "tod_detector_alerts_prune_failures_total") == 1
        assert repo.pruned == {"age": 0, "rows": 0} and repo.rows == 12
        guard.execute("DROP TRIGGER keep")
        guard.commit()
        for n in range(12, 15):
            repo.upsert(alert(n))  # the 15th insert: the next pass succeeds
        assert repo.rows == raw_count(path) == 5 and repo.pruned["rows"] == 10
        assert repo.writable()
    finally:
        guard.close()
        repo.close()


def test_retention_passes_use_indexes(path: Path, clocks: Clocks) -> None:
    repo = open_store(path, clocks, max_age_s=DAY)
    repo.close()
    with sqlite3.connect(path) as conn:
        plan = " ".join(
            str(row[3])
            for row in conn.execute(
                "EXPLAIN QUERY PLAN DELETE FROM alerts WHERE seq IN"
                " (SELECT seq FROM alerts WHERE updated_at_ns < ? ORDER BY updated_at_ns LIMIT ?)",
                (0, 10),
            )
        )
    conn.close()
    assert "alerts_updated_at" in plan and "SCAN alerts" not in plan, plan


def test_bad_limits_are_refused(path: Path) -> None:
    for kw in ({"max_age_s": -1.0}, {"max_age_s": float("nan")}, {"max_age_s": float("inf")}, {"max_rows": -1},
               {"prune_every": 0}, {"prune_batch": 0}, {"prune_interval_s": 0.0}):
        with pytest.raises(ValueError):
            SqliteAlertRepository(path, **kw)


# -- the store's time range -------------------------------------------------------------------------

PLUS14 = timezone(timedelta(hours=14))
MINUS2359 = timezone(-timedelta(hours=23, minutes=59))
EXTREMES = [
    (datetime.min, STORE_MIN),
    (datetime.min.replace(tzinfo=PLUS14), STORE_MIN),  # astimezone(UTC) of this raises OverflowError
    (datetime.max, STORE_MAX),
    (datetime.max.replace(tzinfo=MINUS2359), STORE_MAX),
    (datetime(1969, 12, 31, 23, 59, 59, 999999, tzinfo=UTC), STORE_MIN),
    (datetime(2200, 1, 1, 0, 0, 0, 1, tzinfo=UTC), STORE_MAX),
    (datetime(2262, 4, 11, 23, 47, 16, 854775, tzinfo=UTC), STORE_MAX),  # INT64_MAX ns
    (datetime(2026, 5, 1, 14, 0, tzinfo=timezone(timedelta(hours=2))), T0),  # inside: the same instant, in UTC
    (datetime(2026, 5, 1, 12, 0), T0),  # naive = UTC
]


@pytest.mark.parametrize(("given", "stored"), EXTREMES)
def test_extreme_times_round_trip_clamped(path: Path, clocks: Clocks, given: datetime, stored: datetime) -> None:
    assert clamp_time(given) == stored and clamp_time(given).tzinfo is not None
    repo = open_store(path, clocks)
    try:
        a, _ = repo.upsert(alert(1, starts_at=given, ends_at=given, status=AlertStatus.RESOLVED, ends_at_sim=2.0))
        assert a.starts_at == a.ends_at == stored and a.starts_at.utcoffset() == timedelta(0)
        assert repo.get(a.id) == a and everything(repo) == [a]
        # the bound equal to the stored time selects it; any bound the model allows is answered
        assert repo.query(AlertQuery(since=stored, until=stored + timedelta(microseconds=1))).items == [a]
        assert repo.query(AlertQuery(since=datetime.min, until=datetime.max)).items == [a]
        assert repo.query(AlertQuery(since=datetime.max.replace(tzinfo=UTC))).items == []
        assert repo.query(AlertQuery(until=datetime.min.replace(tzinfo=PLUS14))).items == []
        merged, _ = repo.upsert(alert(1, ends_at=given, ends_at_sim=3.0))
        assert merged.ends_at == stored and merged.id == a.id
    finally:
        repo.close()
    reopened = open_store(path, clocks)
    try:
        assert reopened.get(a.id) == merged
    finally:
        reopened.close()


def test_range_helpers_are_exact_and_never_raise() -> None:
    assert exact_ns(T0) == 1_777_636_800 * 10**9
    assert exact_ns(datetime.min.replace(tzinfo=PLUS14)) < exact_ns(datetime.min) < 0
    assert exact_ns(datetime.max.replace(tzinfo=MINUS2359)) > 2**63  # beyond int64, computed exactly
    assert bound_ns(datetime.min) == -1 and bound_ns(datetime.max) == exact_ns(STORE_MAX) + 1 < INT64_MAX
    assert bound_ns(T0) == exact_ns(T0)


def test_the_store_clock_outside_the_range_never_fails_an_upsert(path: Path) -> None:
    for now in (datetime.min, datetime.max.replace(tzinfo=UTC), datetime(1900, 1, 1, tzinfo=UTC)):
        repo = SqliteAlertRepository(path, clock=lambda now=now: now)
        try:
            a, _ = repo.upsert(alert(int(now.year)))
            assert STORE_MIN <= a.updated_at <= STORE_MAX and repo.get(a.id) == a
        finally:
            repo.close()


def test_ulids_never_raise_and_stay_ordered() -> None:
    ids = UlidGenerator()
    out = [ids.next(t) for t in (datetime.min, datetime.min, STORE_MIN, T0, datetime.max, datetime.max, T0)]
    assert out == sorted(out) and len(set(out)) == len(out)  # a clock stepping back keeps the order


def test_non_finite_sim_times_are_stored_readable(path: Path, clocks: Clocks) -> None:
    repo = open_store(path, clocks)
    try:
        a, _ = repo.upsert(alert(1, starts_at_sim=float("inf"), ends_at_sim=float("nan"),
                                 evidence={"residual": float("nan"), "peak": float("-inf")}))
        assert a.starts_at_sim == 1.7976931348623157e308 and a.ends_at_sim is None
        assert a.evidence == {"residual": None, "peak": None}  # as JSON carries them: what every read returns
        assert repo.get(a.id) == a and everything(repo) == [a]
        b, _ = repo.upsert(alert(2, starts_at_sim=float("nan"), ends_at_sim=float("-inf")))
        assert b.starts_at_sim == 0.0 and b.ends_at_sim == -1.7976931348623157e308 and repo.get(b.id) == b
    finally:
        repo.close()


class Opaque:
    def __str__(self) -> str:
        return "opaque"


def test_evidence_json_cannot_carry_never_loses_the_alert(path: Path, clocks: Clocks) -> None:
    repo = open_store(path, clocks)
    try:
        a, _ = repo.upsert(alert(1, evidence={"n": np.int64(3), "x": np.float32(0.5), "w": np.array([1.0, np.nan]),
                                              "tags": {"a"}, "obj": Opaque()}))
        assert a.evidence == {"n": 3, "x": 0.5, "w": [1.0, None], "tags": ["a"], "obj": "opaque"}
        assert repo.get(a.id) == a
        b, _ = repo.upsert(alert(2, evidence={"raw": b"\xff\xfe"}))  # not UTF-8: cannot be JSON at all
        assert b.evidence == {"unserializable_evidence": "{'raw': b'\\xff\\xfe'}"} and repo.get(b.id) == b
        assert b.summary == "gap #2" and repo.rows == 2
    finally:
        repo.close()


def test_a_v1_store_is_migrated_and_its_unreadable_rows_repaired(path: Path, clocks: Clocks) -> None:
    """v1 wrote a non-finite starts_at_sim as JSON null, which then failed every read of that page."""
    good = alert(1)
    body = Alert(**good.model_dump(), id="alr-01J00000000000000000000000", updated_at=T0).model_dump_json()
    bad = body.replace('"starts_at_sim":1.0', '"starts_at_sim":null')
    assert bad != body
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE schema_version (id INTEGER PRIMARY KEY CHECK (id = 1), version INTEGER NOT NULL)")
        conn.execute("INSERT INTO schema_version VALUES (1, 1)")
        conn.execute(
            "CREATE TABLE alerts (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL UNIQUE,"
            " fingerprint TEXT NOT NULL UNIQUE, vehicle_id TEXT NOT NULL, kind TEXT NOT NULL, severity TEXT NOT NULL,"
            " status TEXT NOT NULL, starts_at_ns INTEGER NOT NULL, updated_at_ns INTEGER NOT NULL, body TEXT NOT NULL)"
        )
        conn.execute(
            "INSERT INTO alerts (id, fingerprint, vehicle_id, kind, severity, status, starts_at_ns, updated_at_ns,"
            " body) VALUES (?, ?, 'van-1', 'integrity.stream_gap', 'info', 'firing', ?, ?, ?)",
            ("alr-01J00000000000000000000000", good.fingerprint, exact_ns(T0), exact_ns(T0), bad),
        )
    conn.close()
    repo = open_store(path, clocks, max_rows=10)
    try:
        assert repo.schema_version() == 3 and repo.rows == 1
        [a] = everything(repo)
        assert a.starts_at_sim == 0.0 and a.summary == "gap #1"
    finally:
        repo.close()


# -- issue 11 regression ----------------------------------------------------------------------------


def test_int64_max_wall_time_is_stored_and_the_stale_sweep_does_not_fail(path: Path, clocks: Clocks) -> None:
    """The core's alerts from telemetry stamped t_wall_ns = INT64_MAX (or 0) are all stored, sweep included.

    The messages bypass codec.decode on purpose (it now bounds t_wall_ns): the store must not rely on it.
    """
    core = DetectorCore(CoreConfig(stale_after_s=1.0, stale_min_samples=3))
    repo = open_store(path, clocks, max_age_s=30 * DAY, max_rows=1000)
    stored: list[Alert] = []
    try:
        for vid, wall in (("van-max", INT64_MAX), ("van-zero", 0)):
            for seq in (1, 2, 3, 4, 9):  # a gap before seq 9
                t = tod_pb2.Telemetry(header=codec.header(vid, seq, 0.1 * seq, wall), health=tod_pb2.HEALTH_STATUS_OK,
                                      latitude_deg=48.137, longitude_deg=11.575, velocity_mps=5.0)
                stored += [repo.upsert(a)[0] for a in core.on_telemetry(vid, events.telemetry(t), 0.0)]
        stale, _evicted = core.sweep(10.0)  # both vehicles went stale
        assert {a.vehicle_id for a in stale} == {"van-max", "van-zero"}
        stored += [repo.upsert(a)[0] for a in stale]
        by_vehicle = {a.vehicle_id for a in stored}
        assert by_vehicle == {"van-max", "van-zero"} and len(stored) >= 4
        for a in stored:
            assert STORE_MIN <= a.starts_at <= STORE_MAX and repo.get(a.id) == a
        assert max(a.starts_at for a in stored if a.vehicle_id == "van-max") > datetime(2199, 1, 1, tzinfo=UTC)
        assert repo.query(AlertQuery(vehicle_id="van-max", since=datetime(9999, 12, 31, 23, 59, 59, tzinfo=UTC))
                          ).items == []
        assert len(repo.query(AlertQuery(since=datetime(1, 1, 1, tzinfo=UTC))).items) == repo.rows
    finally:
        repo.close()

