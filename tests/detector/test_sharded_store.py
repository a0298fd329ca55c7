"""One alert store written by several detector processes at once (partitioned detectors sharing a store).

Real processes, each its own connection, on both stores (``alert_store_url``): one SQLite file in WAL mode (POSIX
locks) and one schema of a real PostgreSQL server (row locks, advisory locks). One row per fingerprint with every
occurrence counted, unique ids, a change sequence without holes or repeats in commit order, no write failing on
a lock, and the row limit holding across the writers.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
from datetime import UTC, datetime
from typing import Any

import psycopg
from pg_server import open_alert_store
from prometheus_client import CollectorRegistry

from tod_detector import store_postgres
from tod_detector.model import AlertKind, AlertStatus, NewAlert, Severity
from tod_detector.repository import AlertQuery
from tod_detector.store_postgres import PostgresAlertRepository

WRITER = textwrap.dedent("""
    import sys
    from datetime import UTC, datetime
    from tod_detector.model import AlertKind, AlertStatus, NewAlert, Severity
    from tod_detector.store_postgres import PostgresAlertRepository, is_postgres_url
    from tod_detector.store_sqlite import SqliteAlertRepository

    db, w, n, max_rows = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    store = PostgresAlertRepository if is_postgres_url(db) else SqliteAlertRepository
    repo = store(db, max_rows=max_rows, prune_every=10)
    print("ready", flush=True)
    sys.stdin.readline()
    for i in range(n):
        fp = f"shared-{i % 25}" if i % 2 == 0 else f"own-{w}-{i}"
        repo.upsert(NewAlert(fingerprint=fp, vehicle_id=f"fv{i % 25:05d}", kind=AlertKind.PHYSICS_RESIDUAL,
                             severity=Severity.CRITICAL, status=AlertStatus.FIRING, starts_at_sim=float(i),
                             starts_at=datetime.now(UTC), summary=f"writer {w} write {i}"))
    repo.close()
    print("done", flush=True)
""")


def run_writers(db: str, writers: int, n: int, max_rows: int = 0) -> None:
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, db, str(w), str(n), str(max_rows)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for w in range(writers)]
    for p in procs:
        assert p.stdout is not None and p.stdout.readline().strip() == "ready", p.stderr
    for p in procs:  # all at once
        assert p.stdin is not None
        p.stdin.write("go\n")
        p.stdin.flush()
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0 and out.strip() == "done", err[-3000:]


def test_writer_processes_deduplicate_number_and_identify_together(alert_store_url: str) -> None:
    open_alert_store(alert_store_url).close()  # the schema exists before the race (the detector's own open does it)
    writers, n = 3, 300
    run_writers(alert_store_url, writers, n)
    repo = open_alert_store(alert_store_url)
    try:
        alerts = []
        cursor = None
        while True:
            page = repo.query(AlertQuery(), cursor=cursor, limit=1000)
            alerts += page.items
            if (cursor := page.next_cursor) is None:
                break
        by_fp = {a.fingerprint: a for a in alerts}
        assert len(by_fp) == len(alerts)  # one row per fingerprint
        shared = [a for a in alerts if a.fingerprint.startswith("shared-")]
        own = [a for a in alerts if a.fingerprint.startswith("own-")]
        assert len(shared) == 25 and len(own) == writers * n // 2
        assert sum(a.occurrences for a in shared) == writers * n // 2  # every merge counted, none lost
        assert all(a.occurrences == 1 for a in own)
        assert len({a.id for a in alerts}) == len(alerts)
        assert repo.last_change() == writers * n  # one change per write, across the processes
        changes = repo.changes(0, limit=1000)
        seqs = [c.seq for c in changes]
        assert seqs == sorted(set(seqs))  # in commit order, never repeated
    finally:
        repo.close()


def test_the_row_limit_holds_across_writer_processes(alert_store_url: str) -> None:
    open_alert_store(alert_store_url).close()
    run_writers(alert_store_url, 2, 400, max_rows=50)
    repo = open_alert_store(alert_store_url, max_rows=0)
    try:
        rows = len(repo.query(AlertQuery(), limit=1000).items)
    finally:
        repo.close()
    # each writer prunes to the limit every 10 inserts, counting the other's rows too: at most the limit plus
    # what one pass interval of both writers adds (without the recount each kept ~50 of its own: ~100)
    assert 50 <= rows <= 50 + 2 * 10, rows


def test_a_retention_pass_skipped_while_another_detector_prunes_is_retried(postgres_server: Any) -> None:
    """On PostgreSQL one detector prunes at a time (an advisory lock); a writer whose pass finds it taken skips it.
    The other pass may have counted the rows before this writer's last inserts committed, so the skipped pass is
    retried at this writer's next upsert: the table exceeds the row limit by at most ``prune_every`` rows between
    passes, as on SQLite (where a pass waits for the write lock), not by two intervals."""
    schema = postgres_server.new_schema()
    url = postgres_server.url(schema=schema, app=schema)
    repo = PostgresAlertRepository(url, max_rows=5, prune_every=10)
    other = psycopg.connect(url)  # another detector, its retention pass under way (the lock, its count done)
    try:
        def write(i: int) -> None:
            repo.upsert(NewAlert(fingerprint=f"fp-{i}", vehicle_id="fv00001", kind=AlertKind.PHYSICS_RESIDUAL,
                                 severity=Severity.CRITICAL, status=AlertStatus.FIRING, starts_at_sim=float(i),
                                 starts_at=datetime.now(UTC), summary=f"write {i}"))

        def rows() -> int:
            return len(repo.query(AlertQuery(), limit=1000).items)

        with other.transaction():
            other.execute("SELECT pg_advisory_xact_lock(%s, 'alerts'::regclass::oid::int)",
                          (store_postgres._LOCK_PRUNE,))
            for i in range(10):
                write(i)  # the 10th insert's pass finds the lock taken: skipped
            assert rows() == 10 and repo.pruned == {"age": 0, "rows": 0}
        # the other pass ended without these rows; this writer's next inserts prune
        for i in range(10, 19):
            write(i)
            assert rows() <= 5 + 10, (i, rows())
        assert repo.pruned["rows"] >= 5
    finally:
        other.close()
        repo.close()


def test_a_detector_frozen_inside_a_write_holds_the_others_up_only_briefly(postgres_server: Any) -> None:
    """On PostgreSQL every write takes the one-row change counter's row lock (commit order across detectors), so a
    detector frozen inside a write transaction (a paused VM, a partition mid-commit: the server cannot tell) would
    stop every other shard's writes until it resumed. The store's sessions end a transaction left idle for
    ``idle_in_transaction_timeout_s``: the others' writes wait that long, and the frozen one's next write reconnects
    (counted) and is stored."""
    schema = postgres_server.new_schema()
    url = postgres_server.url(schema=schema, app=schema)
    registry = CollectorRegistry()
    frozen = PostgresAlertRepository(url, idle_in_transaction_timeout_s=1.0, registry=registry)
    other = PostgresAlertRepository(url, idle_in_transaction_timeout_s=1.0)

    def alert(i: int) -> NewAlert:
        return NewAlert(fingerprint=f"fp-{i}", vehicle_id=f"fv0000{i}", kind=AlertKind.PHYSICS_RESIDUAL,
                        severity=Severity.CRITICAL, status=AlertStatus.FIRING, starts_at_sim=float(i),
                        starts_at=datetime.now(UTC), summary=f"write {i}")

    stored = threading.Event()
    writer = threading.Thread(target=lambda: (other.upsert(alert(1)), stored.set()), daemon=True)
    try:
        frozen.upsert(alert(0))
        conn = frozen._w
        assert conn is not None
        conn.execute("BEGIN")  # frozen inside a write, just after taking the change counter's lock
        conn.execute(store_postgres._LOCK_CHANGES)
        writer.start()
        assert stored.wait(60), "the other detector's write is held up by the frozen one"
        frozen.upsert(alert(2))  # resumed: its session was ended by the server; reconnected and stored
        assert registry.get_sample_value("tod_detector_alerts_store_reconnects_total", {"outcome": "ok"}) == 1
        assert sorted(a.fingerprint for a in other.query(AlertQuery()).items) == ["fp-0", "fp-1", "fp-2"]
        assert other.last_change() == 3
        def limit(repo: PostgresAlertRepository) -> Any:
            return repo._on_reader(lambda c: c.execute("SHOW idle_in_transaction_session_timeout").fetchone())

        assert limit(other) == ("1s",)
        operators = "options=-cidle_in_transaction_session_timeout%3D5min%20"
        own = PostgresAlertRepository(url.replace("options=", operators))
        try:
            assert limit(own) == ("5min",)  # a limit the URL sets is the operator's: kept
        finally:
            own.close()
    finally:
        frozen.close()
        writer.join(timeout=60)
        other.close()
