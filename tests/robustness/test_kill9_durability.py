"""Alerts a detector process stored survive SIGKILL (mid-write) and a restart on the same SQLite file.

A real ``python -m tod_detector`` raises stream-gap alerts from telemetry with
seq gaps; it is killed with SIGKILL while more alerts are being written; the
file passes ``PRAGMA integrity_check``, and a new process on the same ``--db``
serves every alert the first one had listed over REST (same ids, same content)
and keeps storing new ones.
"""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from tod_common.zenoh_io import declare_publisher, make_config
from tod_detector.bench_missions import telemetry_message
from tod_proto import keys

pytestmark = pytest.mark.e2e


def _gaps(session: Any, vid: str, rounds: int) -> None:
    """Telemetry of ``vid`` with a seq gap (and a new minute, so a new alert) per round."""
    pub = declare_publisher(session, keys.vehicle_key(vid, keys.TELEMETRY))
    try:
        for r in range(rounds):
            for k in range(2):  # seq 10r, 10r + 1 (gap of 8 before the next round)
                pub.put(telemetry_message(vid, 10 * r + k, 70.0 * r + 0.1 * k, 1.0 * r))
    finally:
        pub.undeclare()


def test_alerts_survive_kill9(zenoh_endpoint: str, detectors: Callable[..., Any], tmp_path: Path,
                              wait_for: Callable[..., float]) -> None:
    db = tmp_path / "durable.sqlite"
    first = detectors(zenoh_endpoint, db=db)
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as s:
        for v in range(3):
            _gaps(s, f"dur-{v}", 4)  # 3 gap alerts each
        wait_for("9 gap alerts stored", lambda: len(first.alerts(kind="integrity.stream_gap")) >= 9, 20)
        before = {a["id"]: a for a in first.alerts()}
        assert len(before) >= 9

        # more alerts keep being written while the process is killed
        stop = threading.Event()

        def flood() -> None:
            n = 0
            while not stop.is_set() and n < 200:
                _gaps(s, f"flood-{n}", 3)
                n += 1

        t = threading.Thread(target=flood, daemon=True)
        t.start()
        wait_for("alerts written during the flood", lambda: len(first.alerts()) > len(before) + 5, 20)
        first.kill9()
        stop.set()
        t.join(10)

    con = sqlite3.connect(db)
    try:
        assert con.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        stored = con.execute("SELECT count(*) FROM alerts").fetchone()[0]
    finally:
        con.close()
    assert stored >= len(before)
    print(f"\n{len(before)} alerts listed before SIGKILL, {stored} in the file after it")

    second = detectors(zenoh_endpoint, db=db)
    after = {a["id"]: a for a in second.alerts()}
    assert set(before) <= set(after)
    assert all(after[i] == a for i, a in before.items())
    assert len(after) == stored  # what the file holds is what the API serves
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as s:
        _gaps(s, "after-restart", 2)
        wait_for("the restarted detector stores new alerts",
                 lambda: len(second.alerts(vehicle_id="after-restart")) == 1, 20)
