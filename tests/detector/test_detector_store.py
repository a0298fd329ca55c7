"""SqliteAlertRepository against real SQLite files: dedupe, filters, pagination, concurrency, restart."""

from __future__ import annotations

import base64
import re
import sqlite3
import threading
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst

from tod_detector.model import Alert, AlertKind, AlertStatus, Location, NewAlert, Severity, fingerprint
from tod_detector.repository import CURSOR_PATTERN, AlertQuery
from tod_detector.store_sqlite import SqliteAlertRepository, decode_cursor, encode_cursor

T0 = datetime(2026, 5, 1, 12, 0, 0, tzinfo=UTC)
ID_RE = re.compile(r"^alr-[0-9A-HJKMNP-TV-Z]{26}$")


class StepClock:
    """A wall clock advancing 1 ms per reading (deterministic updated_at)."""

    def __init__(self, start: datetime = T0) -> None:
        self.now = start
        self._lock = threading.Lock()

    def __call__(self) -> datetime:
        with self._lock:
            self.now += timedelta(milliseconds=1)
            return self.now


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


@pytest.fixture
def repo(tmp_path: Path) -> Iterator[SqliteAlertRepository]:
    r = SqliteAlertRepository(tmp_path / "alerts.db", clock=StepClock())
    try:
        yield r
    finally:
        r.close()


def all_alerts(repo: SqliteAlertRepository, q: AlertQuery | None = None, limit: int = 1000) -> list[Alert]:
    out: list[Alert] = []
    cursor: str | None = None
    while True:
        page = repo.query(q or AlertQuery(), cursor=cursor, limit=limit)
        out.extend(page.items)
        if page.next_cursor is None:
            return out
        cursor = page.next_cursor


def test_insert_assigns_id_and_get_round_trips(repo: SqliteAlertRepository) -> None:
    a, created = repo.upsert(new_alert(1))
    assert created and ID_RE.match(a.id) and a.occurrences == 1
    assert a.updated_at == T0 + timedelta(milliseconds=1)
    assert a.location == Location(lat=48.1, lon=11.5) and a.evidence == {"heading_change_deg": -88.5, "n": 1}
    assert repo.get(a.id) == a
    assert repo.get("alr-00000000000000000000000000") is None


def test_upsert_merges_by_fingerprint(repo: SqliteAlertRepository) -> None:
    first, _ = repo.upsert(new_alert(1, intersection_id=None, location=None))
    second, created = repo.upsert(
        new_alert(
            1,
            severity=Severity.WARNING,
            status=AlertStatus.RESOLVED,
            starts_at=T0 + timedelta(hours=1),  # a later observation: the alert still started at T0
            starts_at_sim=99.0,
            ends_at=T0 + timedelta(seconds=30),
            ends_at_sim=30.0,
            observed="st",
            evidence={"heading_change_deg": 2.0},
            summary="resolved",
            suppressed_reason="closure at i1",
            intersection_id="i1",
        )
    )
    assert not created
    assert second.id == first.id and second.occurrences == 2
    assert second.starts_at == first.starts_at and second.starts_at_sim == 1.0
    assert second.updated_at > first.updated_at
    assert (second.severity, second.status, second.observed, second.summary) == (
        Severity.WARNING,
        AlertStatus.RESOLVED,
        "st",
        "resolved",
    )
    assert second.ends_at == T0 + timedelta(seconds=30) and second.ends_at_sim == 30.0
    assert second.evidence == {"heading_change_deg": 2.0} and second.suppressed_reason == "closure at i1"
    assert second.intersection_id == "i1" and second.location is not None  # unknowns filled in
    third, _ = repo.upsert(new_alert(1, intersection_id="elsewhere"))
    assert third.intersection_id == "i1" and third.occurrences == 3  # known identity is kept
    assert [a.id for a in all_alerts(repo)] == [first.id]
    assert repo.get(first.id) == third


def test_fingerprint_reused_for_another_vehicle_or_kind_is_refused(repo: SqliteAlertRepository) -> None:
    a, _ = repo.upsert(new_alert(1))
    with pytest.raises(ValueError, match="belongs to van-1"):
        repo.upsert(new_alert(1, vehicle_id="van-2"))
    with pytest.raises(ValueError, match="belongs to van-1"):
        repo.upsert(new_alert(1, kind=AlertKind.ROUTE_OFF_ROUTE))
    assert repo.get(a.id) == a  # rolled back, unchanged
    assert repo.writable()  # no transaction left open


def test_ids_are_unique_and_time_ordered_within_one_millisecond(tmp_path: Path) -> None:
    fixed = T0
    repo = SqliteAlertRepository(tmp_path / "a.db", clock=lambda: fixed)
    try:
        ids = [repo.upsert(new_alert(n))[0].id for n in range(300)]
    finally:
        repo.close()
    assert len(set(ids)) == 300 and ids == sorted(ids)
    assert all(ID_RE.match(i) for i in ids)


def test_filters(repo: SqliteAlertRepository) -> None:
    specs = [
        ("van-1", AlertKind.ROUTE_WRONG_MANEUVER, Severity.CRITICAL, AlertStatus.FIRING),
        ("van-1", AlertKind.ROUTE_OFF_ROUTE, Severity.WARNING, AlertStatus.SUPPRESSED),
        ("van-2", AlertKind.ROUTE_WRONG_MANEUVER, Severity.WARNING, AlertStatus.RESOLVED),
        ("van-2", AlertKind.INTEGRITY_STREAM_GAP, Severity.INFO, AlertStatus.FIRING),
        ("van-3", AlertKind.ROUTE_TIME_WINDOW, Severity.CRITICAL, AlertStatus.FIRING),
    ]
    ids = []
    for n, (v, k, s, st) in enumerate(specs):
        a, _ = repo.upsert(new_alert(n, fingerprint=fingerprint(v, k, n), vehicle_id=v, kind=k, severity=s, status=st))
        ids.append(a.id)

    def found(**kw: Any) -> list[str]:
        return [a.id for a in all_alerts(repo, AlertQuery(**kw))]

    assert found() == ids[::-1]
    assert found(vehicle_id="van-2") == [ids[3], ids[2]]
    assert found(vehicle_id="van-9") == []
    assert found(kind=AlertKind.ROUTE_WRONG_MANEUVER) == [ids[2], ids[0]]
    assert found(severity=Severity.CRITICAL) == [ids[4], ids[0]]
    assert found(status=AlertStatus.FIRING) == [ids[4], ids[3], ids[0]]
    assert found(vehicle_id="van-1", status=AlertStatus.SUPPRESSED) == [ids[1]]
    # since inclusive, until exclusive, on starts_at (T0 + n s); any offset, naive means UTC
    assert found(since=T0 + timedelta(seconds=1), until=T0 + timedelta(seconds=3)) == [ids[2], ids[1]]
    cest = timezone(timedelta(hours=2))
    assert found(since=(T0 + timedelta(seconds=3)).astimezone(cest)) == [ids[4], ids[3]]
    assert found(until=(T0 + timedelta(seconds=1)).replace(tzinfo=None)) == [ids[0]]
    assert found(since=T0 + timedelta(microseconds=1), until=T0 + timedelta(seconds=1)) == []


def test_naive_datetimes_are_stored_as_utc(repo: SqliteAlertRepository) -> None:
    a, _ = repo.upsert(new_alert(1, starts_at=datetime(2026, 5, 1, 12, 0, 1)))
    assert a.starts_at == T0 + timedelta(seconds=1) and a.starts_at.tzinfo is not None


def test_pagination_newest_first(repo: SqliteAlertRepository) -> None:
    ids = [repo.upsert(new_alert(n))[0].id for n in range(25)]
    pages = []
    cursor: str | None = None
    while True:
        page = repo.query(AlertQuery(), cursor=cursor, limit=10)
        pages.append([a.id for a in page.items])
        if page.next_cursor is None:
            break
        cursor = page.next_cursor
    assert [len(p) for p in pages] == [10, 10, 5]
    assert [i for p in pages for i in p] == ids[::-1]
    # a page that ends exactly at the last row has no next cursor
    assert repo.query(AlertQuery(), limit=25).next_cursor is None
    assert repo.query(AlertQuery(), limit=24).next_cursor is not None
    # paging a filtered query
    odd = [repo.upsert(new_alert(n, vehicle_id="van-2", fingerprint=f"v2-{n}"))[0].id for n in range(7)]
    assert [a.id for a in all_alerts(repo, AlertQuery(vehicle_id="van-2"), limit=3)] == odd[::-1]


def test_cursor_format() -> None:
    assert decode_cursor(encode_cursor(42)) == 42
    assert re.match(r"^[A-Za-z0-9_-]+$", encode_cursor(2**63 - 1))
    assert decode_cursor(encode_cursor(2**63 - 1)) == 2**63 - 1


def test_cursor_pattern_matches_exactly_the_cursors_of_up_to_18_digit_row_ids() -> None:
    """The OpenAPI document states CURSOR_PATTERN: every cursor issued matches, every match decodes."""
    pattern = re.compile(CURSOR_PATTERN)
    for digits in range(1, 19):
        for seq in {10 ** (digits - 1), 10**digits - 1, 10 ** (digits - 1) + 7 * digits, 4 * 10 ** (digits - 1)}:
            assert pattern.fullmatch(encode_cursor(seq)), seq
    assert pattern.fullmatch(_b64("v1.007")) and decode_cursor(_b64("v1.007")) == 7  # leading zeros: same row
    for bad in (encode_cursor(10**18), _b64("v1."), _b64("v2.5"), _b64("v1.5 "), "djEu", "djEuMA="):
        assert not pattern.fullmatch(bad), bad


@settings(max_examples=300, derandomize=True, database=None, deadline=None)
@given(hst.from_regex(CURSOR_PATTERN, fullmatch=True))
def test_every_string_the_cursor_pattern_matches_decodes(cursor: str) -> None:
    assert 0 <= decode_cursor(cursor) < 10**18


def test_a_well_formed_cursor_past_every_row_is_an_empty_page(repo: SqliteAlertRepository) -> None:
    repo.upsert(new_alert(1))
    assert repo.query(AlertQuery(), cursor=_b64("v1.0")).items == []
    assert len(repo.query(AlertQuery(), cursor=_b64("v1.999")).items) == 1


def _b64(text: str) -> str:
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


@pytest.mark.parametrize(
    "cursor",
    [
        "",
        "abc",
        "!!!!",
        "a" * 41,
        _b64("v1.1e3"),
        _b64("v1." + "9" * 20),
        _b64("v1.-3"),
        _b64("v2.5"),
        _b64("v1.5 "),
        _b64(f"v1.{2**63}"),
        base64.urlsafe_b64encode("v1.é".encode()).decode(),
    ],
)
def test_malformed_cursor_raises_value_error(repo: SqliteAlertRepository, cursor: str) -> None:
    with pytest.raises(ValueError, match="cursor"):
        repo.query(AlertQuery(), cursor=cursor)


@pytest.mark.parametrize("limit", [0, -1, 1001, True])
def test_limit_out_of_range_raises_value_error(repo: SqliteAlertRepository, limit: int) -> None:
    with pytest.raises(ValueError, match="limit"):
        repo.query(AlertQuery(), limit=limit)


def test_limit_bounds_are_accepted(repo: SqliteAlertRepository) -> None:
    for n in range(3):
        repo.upsert(new_alert(n))
    assert len(repo.query(AlertQuery(), limit=1).items) == 1
    assert len(repo.query(AlertQuery(), limit=1000).items) == 3


def test_pagination_is_stable_under_concurrent_inserts(repo: SqliteAlertRepository) -> None:
    existing = [repo.upsert(new_alert(n))[0].id for n in range(200)]
    stop = threading.Event()
    written: list[str] = []
    errors: list[BaseException] = []

    def writer() -> None:
        n = 10_000
        try:
            while not stop.is_set():
                written.append(repo.upsert(new_alert(n))[0].id)
                repo.upsert(new_alert(n % 200, summary=f"again {n}"))  # merges move nothing
                n += 1
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    thread = threading.Thread(target=writer, daemon=True)
    thread.start()
    seen: list[str] = []
    cursor: str | None = None
    try:
        while True:
            page = repo.query(AlertQuery(), cursor=cursor, limit=7)
            seen.extend(a.id for a in page.items)
            if page.next_cursor is None:
                break
            cursor = page.next_cursor
            while len(written) < len(seen) // 7:  # make sure inserts really interleave with pages
                if not thread.is_alive():
                    break
                threading.Event().wait(0.001)
    finally:
        stop.set()
        thread.join(10)
    assert not errors
    assert len(written) >= 20
    assert len(seen) == len(set(seen)), "an alert appeared on two pages"
    assert set(existing) <= set(seen), "an alert that existed at the first page was skipped"
    assert seen[-200:] == existing[::-1]  # and in newest-first order


def test_concurrent_writers_and_readers_are_serialized(repo: SqliteAlertRepository) -> None:
    errors: list[BaseException] = []

    def work(w: int) -> None:
        try:
            for n in range(50):
                repo.upsert(new_alert(n, vehicle_id=f"van-{w}", fingerprint=f"{w}-{n % 25}"))
                repo.query(AlertQuery(vehicle_id=f"van-{w}"), limit=5)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(w,)) for w in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors
    stored = all_alerts(repo)
    assert len(stored) == 6 * 25 and all(a.occurrences == 2 for a in stored)


def test_alerts_and_ids_survive_a_restart(tmp_path: Path) -> None:
    path = tmp_path / "alerts.db"
    clock = StepClock()
    repo = SqliteAlertRepository(path, clock=clock)
    for n in range(30):
        repo.upsert(new_alert(n, status=AlertStatus.SUPPRESSED if n % 3 else AlertStatus.FIRING))
    repo.upsert(new_alert(4, summary="seen twice"))
    before = all_alerts(repo, limit=8)
    repo.close()
    assert not repo.writable()

    reopened = SqliteAlertRepository(str(path), clock=clock)
    try:
        assert reopened.schema_version() == 3
        after = all_alerts(reopened, limit=8)
        assert after == before  # ids, order and every field
        assert reopened.get(before[0].id) == before[0]
        merged, created = reopened.upsert(new_alert(5, summary="after restart"))
        assert not created and merged.id == next(a.id for a in before if a.starts_at_sim == 5.0)
        newest, created = reopened.upsert(new_alert(100))
        assert created and newest.id not in {a.id for a in before}
        assert reopened.query(AlertQuery(), limit=1).items[0].id == newest.id
    finally:
        reopened.close()
    with sqlite3.connect(path) as raw:
        assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert {r[0] for r in raw.execute("SELECT name FROM sqlite_master WHERE type = 'index'")} >= {
            "alerts_vehicle_seq",
            "alerts_kind_seq",
            "alerts_severity_seq",
            "alerts_status_seq",
            "alerts_starts_at",
            "alerts_updated_at",
        }
    raw.close()


def test_not_writable_is_reported_and_writes_raise(tmp_path: Path) -> None:
    path = tmp_path / "alerts.db"
    repo = SqliteAlertRepository(path, busy_timeout_s=0.05)
    other = sqlite3.connect(path, isolation_level=None)
    try:
        assert repo.writable()
        other.execute("BEGIN IMMEDIATE")  # another process holds the write lock
        assert not repo.writable()
        with pytest.raises(sqlite3.OperationalError, match="locked"):
            repo.upsert(new_alert(1))
        assert repo.query(AlertQuery()).items == []  # reads still work
        other.execute("ROLLBACK")
        assert repo.writable()
        assert repo.upsert(new_alert(1))[1]
    finally:
        other.close()
        repo.close()
    assert not repo.writable()
    with pytest.raises(sqlite3.ProgrammingError):
        repo.upsert(new_alert(2))


def test_unusable_files_raise_at_open(tmp_path: Path) -> None:
    with pytest.raises(sqlite3.OperationalError):
        SqliteAlertRepository(tmp_path / "missing" / "alerts.db")
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"not a database, just bytes" * 100)
    with pytest.raises(sqlite3.DatabaseError):
        SqliteAlertRepository(junk)
    newer = tmp_path / "newer.db"
    SqliteAlertRepository(newer).close()
    with sqlite3.connect(newer) as raw:
        raw.execute("UPDATE schema_version SET version = 99")
    raw.close()
    with pytest.raises(RuntimeError, match="newer"):
        SqliteAlertRepository(newer)
