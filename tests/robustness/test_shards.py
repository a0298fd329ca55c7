"""Partitioned detectors end to end (issue 9 item 4): two real ``python -m tod_detector`` shards on a real router.

A small fleet (:mod:`tod_lab.fleet_gen` processes replaying recorded drives, missions put and queryable)
streams over a Zenoh router process on loopback into two shards of one group sharing one alert store: a SQLite
file (WAL), or a schema of a real PostgreSQL server (``--db postgresql://...``, as a fleet operator at scale runs
them).
Shard ``S`` starts alone and handles the whole fleet; shard ``V`` joins, and the fleet splits as rendezvous
hashing says (S releases V's vehicles without a stale or gap alert); V stores the alert of an attacked
vehicle; V is killed with SIGKILL; S takes over all of V's vehicles (their telemetry reaches S's state again,
their missions are installed), every alert stored before the kill is still in the store, the episode alerts
V left firing are continued or resolved by S (never left firing by a dead shard), and a vehicle of V's
attacked after the kill alerts from S, and every vehicle S adopted is checked ``stale_after_s`` later and found
heard (a silent one would be alerted stale). Waits are bounded generously; the takeover time is the benchmark's
(``tod bench fleet --shards 2``), not asserted here.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
from helpers import wait_until
from pg_server import open_alert_store

from tod_detector.repository import AlertQuery
from tod_detector.sharding import EPISODE_KINDS, owner
from tod_lab import fleet_gen, fleet_wire

N = 8
SECONDS = 50.0
GROUP = "site1"


def pick_members() -> tuple[str, str]:
    """Member ids (survivor, victim) for which the victim owns both attacked vehicles and each owns >= 2."""
    atk = [fleet_gen.vehicle_id(i) for i in fleet_gen.attacked_indices(N, 2)]
    for j in range(1000):
        s, v = f"s{j}", f"v{j}"
        owners = [owner(fleet_gen.vehicle_id(i), [s, v]) for i in range(N)]
        if all(owner(a, [s, v]) == v for a in atk) and 2 <= owners.count(v) <= N - 2:
            return s, v
    raise AssertionError("no member ids found")


class Generator:
    def __init__(self, endpoint: str, recs: Path, first: int, last: int, attack_frac: float, log: Path) -> None:
        self.stats = log.with_suffix(".json")
        self.log = log.open("wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tod_lab.fleet_gen", "--connect", endpoint, "--recordings", str(recs),
             "--vehicles", str(N), "--first", str(first), "--last", str(last), "--seconds", str(SECONDS),
             "--attacked", "2", "--attack-frac", str(attack_frac), "--stats", str(self.stats)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        assert line.strip() == b"ready", (line, log.read_text())

    def go(self, t0: float) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(f"go {t0:.6f}\n".encode())
        self.proc.stdin.flush()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None:
                f.close()
        self.log.close()


def metric(samples: dict[tuple[str, frozenset[tuple[str, str]]], float], name: str, **labels: str) -> float:
    want = set(labels.items())
    return sum(v for (n, lab), v in samples.items() if n == name and want <= lab)


def accepted(samples: dict[tuple[str, frozenset[tuple[str, str]]], float]) -> float:
    return sum(metric(samples, "tod_detector_messages_total", stream=st, result="accepted")
               for st in ("telemetry", "cmd/operator"))


def vehicles(d: Any) -> dict[str, dict[str, Any]]:
    r = d.get("/api/v1/vehicles")
    assert r.status_code == 200, r.text
    return {v["vehicle_id"]: v for v in r.json()["items"]}


def ts(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


@pytest.mark.e2e
def test_two_shards_split_the_fleet_and_the_survivor_takes_over_a_killed_one(
        router: Any, detectors: Callable[..., Any], alert_store_url: str, tmp_path: Path) -> None:
    s_id, v_id = pick_members()
    fleet = [fleet_gen.vehicle_id(i) for i in range(N)]
    early, late = (fleet_gen.vehicle_id(i) for i in fleet_gen.attacked_indices(N, 2))
    v_own = {vid for vid in fleet if owner(vid, [s_id, v_id]) == v_id}
    recs_path = tmp_path / "recordings.pickle"
    fleet_wire.save(fleet_wire.record(2, (("pulse", 90.0, False),), seconds=SECONDS + 40.0), recs_path)
    shard = ("--shard-group", GROUP, "--shard-adopt-grace-s", "5")
    gens: list[Generator] = []

    def detector(member: str) -> Any:
        return detectors(router.endpoint, *shard, "--shard-member", member, db=alert_store_url)

    try:
        s = detector(s_id)
        # the early attack (vehicle `early`) after V joined, the late one (vehicle `late`) after V's kill
        gens.append(Generator(router.endpoint, recs_path, 0, N // 2, 0.35, tmp_path / "gen-0.log"))
        gens.append(Generator(router.endpoint, recs_path, N // 2, N, 0.75, tmp_path / "gen-1.log"))
        t0 = time.time() + 1.0
        for g in gens:
            g.go(t0)
        assert wait_until(lambda: set(vehicles(s)) == set(fleet), 60), vehicles(s)  # alone: the whole fleet

        v = detector(v_id)
        # joined: S releases V's vehicles (dropped, no alert), V handles them and nothing else
        assert wait_until(lambda: set(vehicles(s)) == set(fleet) - v_own and set(vehicles(v)) == v_own, 60), (
            sorted(vehicles(s)), sorted(vehicles(v)), sorted(v_own))
        sm, vm = s.metrics(), v.metrics()
        assert metric(sm, "tod_detector_shard_members") == 2 == metric(vm, "tod_detector_shard_members")
        assert metric(sm, "tod_detector_shard_vehicles_total", event="released") == len(v_own)
        assert s.get("/readyz").json()["shard"] is True
        # each subscribes to its own vehicles' streams only: V never received one of S's vehicles' messages
        # (it knew S before it discovered a vehicle), and once S undeclared V's vehicles' subscribers and handled
        # what was queued before (FIFO: more accepted than a queue of this fleet holds), S receives none of V's
        assert metric(vm, "tod_detector_shard_skipped_messages_total") == 0
        assert metric(sm, "tod_detector_shard_subscribed_vehicles") == N - len(v_own)
        assert metric(vm, "tod_detector_shard_subscribed_vehicles") == len(v_own)
        assert metric(sm, "tod_detector_shard_vehicle_subscriptions_total", event="undeclared") == len(v_own)
        settle = accepted(sm) + 20 * N  # >= 2.5 s of S's own traffic
        assert wait_until(lambda: accepted(s.metrics()) >= settle, 60)
        skipped = metric(s.metrics(), "tod_detector_shard_skipped_messages_total")
        steady = accepted(s.metrics()) + 20 * N
        assert wait_until(lambda: accepted(s.metrics()) >= steady, 60)
        sm, vm = s.metrics(), v.metrics()
        assert metric(sm, "tod_detector_shard_skipped_messages_total") == skipped  # was ~20 per V vehicle and s
        assert metric(vm, "tod_detector_shard_skipped_messages_total") == 0

        # V stores the early attacked vehicle's alerts; then V dies without a word
        assert wait_until(lambda: any(a["vehicle_id"] == early for a in s.alerts()), 60), s.alerts()
        time.sleep(1.0)  # the rest of that episode's updates
        before = {a["id"]: a for a in s.alerts()}
        t_kill = time.time()
        v.kill9()

        # S takes over all of V's vehicles: their telemetry reaches S's state again and their missions install
        last_seen = {vid: vehicles(s).get(vid, {}).get("last_seen_sim") for vid in v_own}

        def took_over() -> bool:
            now = vehicles(s)
            return all(vid in now and now[vid]["mission_id"] is not None
                       and (last_seen[vid] is None or (now[vid]["last_seen_sim"] or 0.0) > last_seen[vid])
                       for vid in v_own)

        assert wait_until(took_over, 60), (sorted(vehicles(s)), sorted(v_own))
        assert set(vehicles(s)) == set(fleet)
        sm = s.metrics()
        assert metric(sm, "tod_detector_shard_members") == 1
        assert metric(sm, "tod_detector_shard_membership_changes_total", event="left") == 1
        assert metric(sm, "tod_detector_shard_subscribed_vehicles") == N  # V's vehicles' streams adopted

        # the late attack on one of V's vehicles alerts from S
        assert wait_until(lambda: any(a["vehicle_id"] == late and ts(a["updated_at"]) > t_kill
                                      for a in s.alerts()), 90), s.alerts()

        # every alert stored before the kill is still there; V's firing episode alerts were continued or
        # resolved by S after the grace period, never left firing by a dead shard
        def settled() -> bool:
            after = {a["id"]: a for a in s.alerts()}
            return all(i in after for i in before) and not [
                a for i, a in after.items() if i in before and a["vehicle_id"] in v_own
                and a["kind"] in EPISODE_KINDS and a["status"] == "firing" and ts(a["updated_at"]) <= t_kill]

        assert wait_until(settled, 60), s.alerts()
        # S checked every adopted vehicle stale_after_s after the takeover: all heard (none silent, none alerted)
        sm = s.metrics()
        assert metric(sm, "tod_detector_shard_adopted_checks_total", outcome="heard") == len(v_own)
        assert metric(sm, "tod_detector_shard_adopted_checks_total", outcome="stale") == 0
        after = {a["id"]: a for a in s.alerts()}
        assert set(before) <= set(after)
        # no duplicate: one alert per fingerprint; no stale or gap alert from the handovers
        fps = [a["fingerprint"] for a in after.values()]
        assert len(fps) == len(set(fps))
        assert not [a for a in after.values() if a["kind"] == "integrity.stream_gap"], after
        assert any(a["vehicle_id"] == early for a in after.values())
        stored = open_alert_store(alert_store_url)  # the store itself, not S's view of it: every alert S serves
        try:
            assert set(after) <= {a.id for a in stored.query(AlertQuery(), limit=1000).items}
        finally:
            stored.close()
    finally:
        for g in gens:
            g.stop()
