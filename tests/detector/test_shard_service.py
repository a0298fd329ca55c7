"""The detector service as one shard of a group, over a real Zenoh router and a real alert store.

The tests of a takeover's alerts run on both stores (``alert_store_url``): one SQLite file (WAL) and one
PostgreSQL schema, every shard of a test with its own connection to it.

Members are real liveliness tokens (another session declares the second member's); samples are handed to the
ingest path the worker uses (``handle``), the shard's joins and leaves applied by ``shard_tick`` as the worker
loop does. Default off: a service without a shard handles every vehicle as before.
"""

from __future__ import annotations

import os
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
import zenoh
from helpers import wait_until
from pg_server import open_alert_store
from prometheus_client import CollectorRegistry

from tod_common.zenoh_io import Received, make_config
from tod_detector.__main__ import parse_settings, shard_member_id, zenoh_config
from tod_detector.bench_missions import command_message, telemetry_message
from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.model import AlertKind, AlertStatus, NewAlert, Severity
from tod_detector.repository import AlertQuery, AlertRepository
from tod_detector.service import STREAMS, DetectorService
from tod_detector.shard_member import ShardMember
from tod_detector.shard_streams import KnownVehicles, ShardStreams
from tod_detector.sharding import owner, token_key
from tod_proto import keys

FLEET = [f"fv{i:05d}" for i in range(12)]


def service(session: Any, db: str, shard: bool = True, grace_s: float = 30.0, member_id: str = "a",
            stale_after_s: float = 0.05) -> tuple[DetectorService, AlertRepository, CollectorRegistry]:
    """A service (shard ``member_id`` of group ``g``) on its own connection to the store ``db`` (as ``--db``)."""
    reg = CollectorRegistry()
    repo = open_alert_store(db)
    core = DetectorCore(CoreConfig(max_vehicles=64, stale_after_s=stale_after_s, stale_min_samples=3))
    member = ShardMember(session, "g", member_id, reg) if shard else None
    svc = DetectorService(session, core, repo, reg, shard=member, adopt_grace_s=grace_s)
    svc.declare()
    return svc, repo, reg


def feed(svc: DetectorService, vids: list[str], seq: int) -> list[Any]:
    out = []
    for v in vids:
        out += svc.handle(Received(keys.TELEMETRY, keys.vehicle_key(v, keys.TELEMETRY),
                                   telemetry_message(v, seq, 0.1 * seq, float(seq)), time.time_ns()))
        out += svc.handle(Received(keys.CMD_OPERATOR, keys.vehicle_key(v, keys.CMD_OPERATOR),
                                   command_message(v, seq, 0.1 * seq), time.time_ns()))
    return out


def value(reg: CollectorRegistry, name: str, **labels: str) -> float:
    return reg.get_sample_value(name, labels) or 0.0


def test_a_join_releases_without_alerts_and_a_leave_adopts(zenoh_endpoint: str, zenoh_client: Any,
                                                           alert_store_url: str) -> None:
    svc, repo, reg = service(zenoh_client, alert_store_url)
    other = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    try:
        assert svc.readiness()["shard"] is True
        for seq in range(1, 6):
            assert feed(svc, FLEET, seq) == []
        assert set(svc.core.tracks) == set(FLEET)  # alone: every vehicle
        token = other.liveliness().declare_token(token_key("g", "b"))
        assert wait_until(lambda: (svc.shard_tick(), svc.shard is not None and len(svc.shard.membership.members)
                                   == 2)[1], 15)
        b_own = {v for v in FLEET if owner(v, ["a", "b"]) == "b"}
        assert b_own and b_own != set(FLEET)
        assert set(svc.core.tracks) == set(FLEET) - b_own  # released at once, no alert
        assert value(reg, "tod_detector_shard_vehicles_total", event="released") == len(b_own)
        time.sleep(0.1)  # past stale_after_s: the kept vehicles go stale, the released ones never do here
        raised = svc.sweep() + feed(svc, FLEET, 6)
        assert {a.vehicle_id for a in raised} == set(FLEET) - b_own  # stale, then resolved by the new sample
        assert set(svc.core.tracks) == set(FLEET) - b_own
        assert value(reg, "tod_detector_shard_skipped_messages_total") == 2 * len(b_own)
        assert value(reg, "tod_detector_messages_total", stream=keys.TELEMETRY, result="rejected") == 0
        token.undeclare()
        assert wait_until(lambda: (svc.shard_tick(), svc.shard is not None and len(svc.shard.membership.members)
                                   == 1)[1], 15)
        assert value(reg, "tod_detector_shard_vehicles_total", event="adopted") == len(b_own)
        assert feed(svc, FLEET, 7) == []  # adopted: handled again, from a fresh state without alerts
        assert set(svc.core.tracks) == set(FLEET)
        assert not [a for a in repo.query(AlertQuery()).items if a.vehicle_id in b_own]
    finally:
        other.close()
        repo.close()


def stored_firing(repo: AlertRepository, vid: str, fp: str, kind: AlertKind) -> str:
    alert, _ = repo.upsert(NewAlert(fingerprint=fp, vehicle_id=vid, kind=kind, severity=Severity.CRITICAL,
                                    status=AlertStatus.FIRING, starts_at_sim=1.0, starts_at=datetime.now(UTC),
                                    summary=f"{vid}: stored by a shard that died"))
    return alert.id


def new_owner_episode(vid: str) -> NewAlert:
    """The new owner's core raising a residual episode of ``vid`` (under its own fingerprint)."""
    return NewAlert(fingerprint="new-owner-episode", vehicle_id=vid, kind=AlertKind.PHYSICS_RESIDUAL,
                    severity=Severity.CRITICAL, status=AlertStatus.FIRING, starts_at_sim=2.0,
                    starts_at=datetime.now(UTC), summary=f"{vid}: residual")


def test_an_adopted_vehicles_firing_alerts_are_continued_or_resolved_never_duplicated(
        zenoh_client: Any, alert_store_url: str) -> None:
    svc, repo, reg = service(zenoh_client, alert_store_url, grace_s=0.3)
    try:
        vid, quiet = FLEET[0], FLEET[1]
        continued = stored_firing(repo, vid, "dead-shard-episode", AlertKind.PHYSICS_RESIDUAL)
        resolved = stored_firing(repo, quiet, "dead-shard-mismatch", AlertKind.INTEGRITY_COMMAND_MISMATCH)
        kept = stored_firing(repo, quiet, "dead-shard-turn", AlertKind.PHYSICS_TURN_SIGNATURE)
        feed(svc, [vid, quiet], 1)  # adopted: their firing alerts loaded
        assert value(reg, "tod_detector_shard_inherited_alerts_total", outcome="loaded") == 2
        # the new owner's core raises the same episode kind for vid: stored into the inherited alert
        again = new_owner_episode(vid)
        (a,) = svc.raise_alerts([again])
        assert a.id == continued and a.occurrences == 2
        (r,) = svc.raise_alerts([again.model_copy(update={"status": AlertStatus.RESOLVED})])
        assert r.id == continued and r.status is AlertStatus.RESOLVED
        time.sleep(0.35)
        svc._next_shard_check = 0.0
        (done,) = svc.shard_tick()  # the other one was not seen again within the grace period
        assert done.id == resolved and done.status is AlertStatus.RESOLVED
        assert done.evidence["resolved_by"] == "shard takeover"
        assert value(reg, "tod_detector_shard_inherited_alerts_total", outcome="continued") == 1
        assert value(reg, "tod_detector_shard_inherited_alerts_total", outcome="resolved") == 1
        alerts = repo.query(AlertQuery()).items
        assert sorted(x.id for x in alerts) == sorted([continued, resolved, kept])  # no duplicate
        assert next(x for x in alerts if x.id == kept).status is AlertStatus.FIRING  # not an episode kind
    finally:
        repo.close()


def test_firing_alerts_of_a_vehicle_adopted_while_postgres_is_unreachable_are_inherited_once_it_is_back(
        zenoh_client: Any, postgres_server: Any) -> None:
    """A PostgreSQL store can be unreachable when a vehicle is adopted (a failover during a takeover): the failed
    load of its firing alerts is counted and retried at the shard ticks, once per tick, until the store answers;
    then the dead shard's alert is continued under its id by the new owner's episode of that kind, as when the
    store was up (not left firing by a dead shard beside a duplicate)."""
    db = postgres_server.new_database()
    svc, repo, reg = service(zenoh_client, postgres_server.url(db, app=db), grace_s=0.3)
    admin = postgres_server.admin()
    try:
        vid = FLEET[0]
        continued = stored_firing(repo, vid, "dead-shard-episode", AlertKind.PHYSICS_RESIDUAL)
        admin.execute(f"ALTER DATABASE {db} ALLOW_CONNECTIONS false")
        admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (db,))
        feed(svc, [vid, FLEET[1]], 1)  # adopted while the store is down: their firing alerts cannot be read
        assert value(reg, "tod_detector_internal_errors_total", where="store") == 1  # one try for both, counted
        svc._next_shard_check = 0.0
        assert svc.shard_tick() == []  # still down: tried again (once), nothing loaded, nothing resolved
        assert value(reg, "tod_detector_internal_errors_total", where="store") == 2
        assert value(reg, "tod_detector_shard_inherited_alerts_total", outcome="loaded") == 0
        admin.execute(f"ALTER DATABASE {db} ALLOW_CONNECTIONS true")
        feed(svc, [vid, FLEET[1]], 2)
        svc._next_shard_check = 0.0
        svc.shard_tick()  # back: loaded now
        assert value(reg, "tod_detector_shard_inherited_alerts_total", outcome="loaded") == 1
        again = new_owner_episode(vid)
        (a,) = svc.raise_alerts([again])
        assert a.id == continued and a.occurrences == 2
        assert [x.id for x in repo.query(AlertQuery(vehicle_id=vid)).items] == [continued]  # no duplicate
        assert value(reg, "tod_detector_internal_errors_total", where="store") == 2
    finally:
        admin.execute(f"ALTER DATABASE {db} ALLOW_CONNECTIONS true")
        admin.close()
        repo.close()


def test_without_a_shard_every_vehicle_is_handled(zenoh_client: Any, tmp_path: Path) -> None:
    svc, repo, reg = service(zenoh_client, str(tmp_path / "a.sqlite"), shard=False)
    try:
        feed(svc, FLEET, 1)
        assert set(svc.core.tracks) == set(FLEET)
        assert "shard" not in svc.readiness()
        assert reg.get_sample_value("tod_detector_shard_skipped_messages_total") is None
    finally:
        repo.close()


def test_the_shard_settings() -> None:

    s = parse_settings(["--shard-group", "site1", "--shard-member", "det-a", "--shard-lease-s", "2"])
    assert (s.shard_group, shard_member_id(s)) == ("site1", "det-a")
    assert zenoh_config(s).get_json("transport/link/tx/lease") == "2000"
    assert parse_settings([]).shard_group is None  # off by default
    assert shard_member_id(parse_settings(["--shard-group", "g"])).endswith(f"-{os.getpid()}")
    for bad in (["--shard-member", "x"], ["--shard-group", "a/b"], ["--shard-group", "g", "--shard-lease-s", "0"]):
        with pytest.raises(SystemExit) as exc:
            parse_settings(bad)
        assert exc.value.code == 2, bad


def pump(svc: DetectorService) -> None:
    """One turn of the ingest worker's loop (the inbox's batch, then the shard's tick)."""
    items = svc.inbox.get_batch(256, timeout=0.05)
    if items:
        svc.handle_batch(items)
    svc.shard_tick()


def test_a_shard_subscribes_only_to_the_vehicles_it_owns(zenoh_endpoint: str, zenoh_client: Any,
                                                         tmp_path: Path) -> None:
    """Sharded, the streams are subscribed per owned vehicle (discovered by its token or mission): the other
    member's vehicles' messages never reach this shard; on the other's leave its vehicles are subscribed in the
    same tick; a vehicle whose token goes while it has no state is unsubscribed."""
    svc, repo, reg = service(zenoh_client, str(tmp_path / "a.sqlite"))
    other = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    assert svc.streams is not None and svc.shard is not None
    streams, shard = svc.streams, svc.shard
    try:
        member_b = other.liveliness().declare_token(token_key("g", "b"))
        assert wait_until(lambda: (pump(svc), len(shard.membership.members) == 2)[1], 15)
        a_own = {v for v in FLEET if owner(v, ["a", "b"]) == "a"}
        b_own = set(FLEET) - a_own
        assert a_own and b_own
        tokens = {v: other.liveliness().declare_token(keys.alive_key(v)) for v in FLEET[:-1]}
        last = FLEET[-1]  # no token: discovered by its mission put
        other.put(keys.vehicle_key(last, keys.MISSION), b"not a mission")
        assert wait_until(lambda: (pump(svc), set(streams) == a_own)[1], 15), (sorted(streams), sorted(a_own))
        assert value(reg, "tod_detector_shard_subscribed_vehicles") == len(a_own)
        assert value(reg, "tod_detector_shard_vehicle_subscriptions_total", event="declared") == len(a_own)
        assert len(streams.known) == len(FLEET)  # the other's vehicles too: adopted at once on a leave

        pubs = {v: other.declare_publisher(keys.vehicle_key(v, keys.TELEMETRY)) for v in FLEET}
        seq = 0

        def send() -> None:
            nonlocal seq
            seq += 1
            for v, p in pubs.items():
                p.put(telemetry_message(v, seq, 0.1 * seq, float(seq)))

        assert wait_until(lambda: (send(), pump(svc), set(svc.core.tracks) == a_own)[2], 15), (
            set(svc.core.tracks) ^ a_own, value(reg, "tod_detector_shard_skipped_messages_total"))
        def accepted() -> float:
            return value(reg, "tod_detector_messages_total", stream=keys.TELEMETRY, result="accepted")

        want = accepted() + 5 * len(a_own)
        for _ in range(5):
            send()
        assert wait_until(lambda: (pump(svc), accepted() >= want)[1], 15), (accepted(), want)
        assert set(svc.core.tracks) == a_own
        # the other member's vehicles' samples never reached this shard (the wildcard subscribers received and
        # skipped them: one per vehicle and send; published in one order on one link, they would be here)
        assert value(reg, "tod_detector_shard_skipped_messages_total") == 0

        member_b.undeclare()  # b left: a subscribes to b's vehicles in the tick that applies the leave
        assert wait_until(lambda: (svc.shard_tick(), len(shard.membership.members) == 1)[1], 15)
        assert set(streams) == set(FLEET)
        assert value(reg, "tod_detector_shard_vehicles_total", event="adopted") == len(b_own)
        assert wait_until(lambda: (send(), pump(svc), set(svc.core.tracks) == set(FLEET))[2], 15)
        assert value(reg, "tod_detector_shard_skipped_messages_total") == 0

        # a vehicle whose token goes while it has no state here is unsubscribed and forgotten
        gone = "fv99999"  # online (a token) but silent: no state here
        tokens[gone] = other.liveliness().declare_token(keys.alive_key(gone))
        assert wait_until(lambda: (pump(svc), gone in streams)[1], 15)
        tokens.pop(gone).undeclare()
        assert wait_until(lambda: (pump(svc), gone not in streams)[1], 15)
        assert gone not in streams.known
        assert value(reg, "tod_detector_shard_vehicle_subscriptions_total", event="undeclared") == 1
        for t in tokens.values():
            t.undeclare()
    finally:
        streams.close()
        other.close()
        repo.close()


def test_per_vehicle_subscriptions_are_bounded_and_a_vehicle_gone_is_undeclared(zenoh_client: Any) -> None:
    reg = CollectorRegistry()
    errors: list[str] = []
    streams = ShardStreams(zenoh_client, {s: (lambda _sample: None) for s in STREAMS}, 2, reg,
                           lambda where, exc: errors.append(where), linger_s=10.0)
    try:
        assert streams.subscribe("fv00001", 0.0) and streams.subscribe("fv00002", 1.0)
        assert streams.subscribe("fv00001", 2.0)  # already: nothing declared
        assert not streams.subscribe("fv00003", 2.0)  # max_vehicles subscribed: refused, counted
        assert set(streams) == {"fv00001", "fv00002"}
        assert value(reg, "tod_detector_shard_vehicle_subscriptions_total", event="refused") == 1
        assert value(reg, "tod_detector_shard_vehicle_subscriptions_total", event="declared") == 2
        streams.known.heard("fv00001")
        streams.known.heard("fv00002", alive=True)
        assert streams.due(9.9, lambda v: False) == []  # nothing due yet
        # fv00001's check is due: not kept (no token, no state) -> undeclared and forgotten; fv00002 kept
        assert streams.due(10.5, lambda v: streams.known.alive(v)) == ["fv00001"]
        assert "fv00001" not in streams.known and set(streams) == {"fv00002"}
        assert streams.due(11.0, lambda v: False) == ["fv00002"]  # its first check (subscribed at 1.0)
        assert streams.subscribe("fv00003", 12.0)
        assert streams.unsubscribe("fv00003") and not streams.unsubscribe("fv00003")
        assert streams.due(100.0, lambda v: False) == []  # an unsubscribed vehicle's check is void
        assert value(reg, "tod_detector_shard_subscribed_vehicles") == 0
        assert value(reg, "tod_detector_shard_vehicle_subscriptions_total", event="undeclared") == 3
        assert errors == []
    finally:
        streams.close()


def test_known_vehicles_are_bounded_oldest_forgotten_first() -> None:
    known = KnownVehicles(3)
    for v in ("a", "b", "c"):
        known.heard(v, alive=v == "b")
    known.heard("a")  # heard again: the most recent, its token flag unchanged
    known.heard("d")
    assert list(known) == ["c", "a", "d"] and not known.alive("a")
    known.heard("c", alive=True)
    assert known.alive("c") and list(known) == ["a", "d", "c"]


def test_a_failed_declaration_is_counted_not_raised(zenoh_endpoint: str) -> None:
    session = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    errors: list[str] = []
    streams = ShardStreams(session, {s: (lambda _sample: None) for s in STREAMS}, 4, CollectorRegistry(),
                           lambda where, exc: errors.append(where))
    session.close()  # declaring on a closed session fails
    assert not streams.subscribe("fv00001", 0.0)
    assert errors == ["shard"] and "fv00001" not in streams and len(streams) == 0


def test_a_vehicle_silent_when_its_shard_dies_is_alerted_stale_by_its_adopter(zenoh_endpoint: str,
                                                                              zenoh_client: Any,
                                                                              alert_store_url: str) -> None:
    """Shards ``a`` and ``b`` (each its own Zenoh session) share a store; four vehicles are ``a``'s. When ``a``'s
    session closes (its token goes, as on a kill), ``b`` adopts them and checks each ``stale_after_s`` after the
    adoption: ``silent`` (its token up; it talked to ``a`` until ``a`` died, then stopped) gets the core's stale
    alert, raised by ``b`` once and resolved when it talks again; ``stale`` (silent before, ``a`` stored its stale
    alert) keeps that alert firing under the same id (continued, not resolved after the grace period as "not
    observed"); ``vanished`` drops its token just before ``a`` dies (``b`` forgets it first, having no state of it)
    and is adopted and alerted all the same; ``talker`` keeps talking and gets no stale alert; ``planned`` (a
    mission only, never sent anything) gets none, as an unsharded detector alerts no vehicle it never heard."""
    window = 1.0  # stale_after_s: short, but well above a pump turn
    fleet = [f"fv{i:05d}" for i in range(200)]
    silent, stale, talker, planned, vanished = [v for v in fleet if owner(v, ["a", "b"]) == "a"][:5]
    sess_a = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    sess_b = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    svc_a, repo_a, _reg_a = service(sess_a, alert_store_url, member_id="a", stale_after_s=window)
    svc_b, repo_b, reg_b = service(sess_b, alert_store_url, member_id="b", stale_after_s=window)
    assert svc_a.shard is not None and svc_b.shard is not None and svc_a.streams is not None
    assert svc_b.streams is not None
    shard_a, shard_b, streams_a, streams_b = svc_a.shard, svc_b.shard, svc_a.streams, svc_b.streams
    other = zenoh_client  # the fleet: tokens, a mission put, telemetry
    tokens: list[Any] = []
    try:
        assert wait_until(lambda: (pump(svc_a), pump(svc_b), len(shard_a.membership.members)
                                   == len(shard_b.membership.members) == 2)[2], 15)
        tokens += [other.liveliness().declare_token(keys.alive_key(v)) for v in (silent, stale, talker)]
        vanishing = other.liveliness().declare_token(keys.alive_key(vanished))
        other.put(keys.vehicle_key(planned, keys.MISSION), b"not a mission")  # discovered by its mission only
        mine = {silent, stale, talker, planned, vanished}
        talking = (silent, stale, talker, vanished)
        assert wait_until(lambda: (pump(svc_a), pump(svc_b), set(streams_a) == mine
                                   and all(v in streams_b.known for v in mine))[2], 15)
        assert len(streams_b) == 0
        pubs = {v: other.declare_publisher(keys.vehicle_key(v, keys.TELEMETRY)) for v in talking}
        seq = 0

        def send(*vids: str) -> None:
            nonlocal seq
            seq += 1
            for v in vids:
                pubs[v].put(telemetry_message(v, seq, 0.1 * seq, float(seq)))

        def samples(svc: DetectorService, v: str) -> int:
            tr = svc.core.tracks.get(v)
            return 0 if tr is None else tr.telemetry_samples

        assert wait_until(lambda: (send(*talking), pump(svc_a), min(samples(svc_a, v) for v in talking) >= 5)[2],
                          15)

        def stream_gaps(v: str) -> list[Any]:
            return repo_b.query(AlertQuery(vehicle_id=v, kind=AlertKind.INTEGRITY_STREAM_GAP)).items

        # `stale` stops first: a's own sweep stores its stale alert (the others keep talking to a)
        assert wait_until(lambda: (send(silent, talker, vanished), pump(svc_a), svc_a.sweep(),
                                   stream_gaps(stale) != [])[3], 15)
        (left_by_a,) = stream_gaps(stale)
        assert left_by_a.status is AlertStatus.FIRING and stream_gaps(silent) == stream_gaps(talker) == []

        vanishing.undeclare()  # `vanished` goes dark, token and all: b (no state of it) forgets it
        assert wait_until(lambda: (send(talker), pump(svc_b), vanished not in streams_b.known)[2], 15)
        sess_a.close()  # a dies: its token goes; `silent` stops talking at the same moment
        assert wait_until(lambda: (send(talker), pump(svc_b), svc_b.sweep(),
                                   len(shard_b.membership.members) == 1)[3], 15)
        assert set(streams_b) == mine  # all of a's vehicles adopted and watched
        assert value(reg_b, "tod_detector_shard_vehicles_total", event="adopted") == 5

        def checked() -> float:
            return sum(value(reg_b, "tod_detector_shard_adopted_checks_total", outcome=o)
                       for o in ("heard", "stale", "unvouched"))

        assert wait_until(lambda: (send(talker), pump(svc_b), svc_b.sweep(), checked() == 5)[3], 30)
        (raised,) = stream_gaps(silent)
        assert raised.status is AlertStatus.FIRING and raised.occurrences == 1
        assert raised.evidence["reason"] == "adopted, never heard" and raised.evidence["adopted_by"] == "b"
        assert raised.evidence["vouched_by"] == "token" and raised.evidence["stale_after_s"] == window
        assert raised.summary == f"{silent}: telemetry stale since its adoption by shard b (never heard by it)"
        (continued,) = stream_gaps(stale)  # the dead shard's stale alert: continued by b, one alert
        assert continued.id == left_by_a.id and continued.status is AlertStatus.FIRING
        assert continued.occurrences == 2
        (dark,) = stream_gaps(vanished)
        assert dark.status is AlertStatus.FIRING and dark.evidence["vouched_by"] == "token"
        assert stream_gaps(talker) == []  # the control: it kept talking through the takeover
        assert repo_b.query(AlertQuery(vehicle_id=planned)).items == []  # parity: never heard by anyone
        assert value(reg_b, "tod_detector_shard_adopted_checks_total", outcome="stale") == 3
        assert value(reg_b, "tod_detector_shard_adopted_checks_total", outcome="heard") == 1
        assert value(reg_b, "tod_detector_shard_adopted_checks_total", outcome="unvouched") == 1

        # once: more ticks raise nothing more; then `silent` talks again and b's core resolves the alert
        for _ in range(3):
            send(talker)
            pump(svc_b)
            svc_b._next_shard_check = 0.0
            svc_b.shard_tick()
        assert stream_gaps(silent) == [raised]
        assert wait_until(lambda: (send(silent, talker), pump(svc_b),
                                   stream_gaps(silent)[0].status is AlertStatus.RESOLVED)[2], 15)
        (back,) = stream_gaps(silent)
        assert back.id == raised.id and back.summary.startswith(
            f"{silent}: telemetry was stale from its adoption by shard b (never heard by it) to t_sim=")
        assert stream_gaps(talker) == [] and checked() == 5
        assert value(reg_b, "tod_detector_shard_inherited_alerts_total", outcome="continued") == 1
    finally:
        for t in tokens:
            t.undeclare()
        streams_b.close()
        sess_b.close()
        repo_a.close()
        repo_b.close()
