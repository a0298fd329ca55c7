"""tod_detector.sharding: rendezvous ownership (balance, minimal movement, determinism) and alert inheritance."""

from __future__ import annotations

import subprocess
import sys
from datetime import UTC, datetime, timedelta

from hypothesis import given, settings
from hypothesis import strategies as st

from tod_detector.model import Alert, AlertKind, AlertStatus, NewAlert, Severity
from tod_detector.sharding import (
    Adoption,
    AdoptionWatch,
    Inheritance,
    Membership,
    OwnershipCache,
    group_pattern,
    owner,
    parse_token_key,
    token_key,
    weight,
)

names = st.from_regex(r"[A-Za-z0-9_-]{1,16}", fullmatch=True)
member_sets = st.sets(names, min_size=1, max_size=8)
FLEET = [f"fv{i:05d}" for i in range(2000)]


@given(member_sets, names)
def test_the_owner_is_a_member_and_independent_of_the_order(members: set[str], vid: str) -> None:
    o = owner(vid, members)
    assert o in members
    assert owner(vid, sorted(members, reverse=True)) == o == owner(vid, sorted(members))


@settings(max_examples=30, deadline=None)
@given(member_sets, names)
def test_a_join_moves_vehicles_only_to_the_new_member(members: set[str], new: str) -> None:
    if new in members:
        return
    before = {v: owner(v, members) for v in FLEET}
    after = {v: owner(v, members | {new}) for v in FLEET}
    moved = [v for v in FLEET if before[v] != after[v]]
    assert all(after[v] == new for v in moved)
    assert all(after[v] == new for v in FLEET if after[v] != before[v])
    assert moved == [v for v in FLEET if after[v] == new]  # the new member takes only what moved


@settings(max_examples=30, deadline=None)
@given(st.sets(names, min_size=2, max_size=8), st.data())
def test_a_leave_moves_exactly_the_leavers_vehicles(members: set[str], data: st.DataObject) -> None:
    gone = data.draw(st.sampled_from(sorted(members)))
    rest = members - {gone}
    before = {v: owner(v, members) for v in FLEET}
    after = {v: owner(v, rest) for v in FLEET}
    for v in FLEET:
        if before[v] == gone:
            assert after[v] in rest
        else:
            assert after[v] == before[v]  # nobody else's vehicle moves


@settings(max_examples=10, deadline=None)
@given(st.integers(min_value=2, max_value=6), st.integers(min_value=0, max_value=10_000))
def test_the_fleet_splits_evenly(k: int, salt: int) -> None:
    members = [f"shard-{salt}-{j}" for j in range(k)]
    counts = dict.fromkeys(members, 0)
    for v in FLEET:
        counts[owner(v, members) or ""] += 1
    expected = len(FLEET) / k
    sd = (len(FLEET) * (1 / k) * (1 - 1 / k)) ** 0.5
    for m, c in counts.items():  # binomial: 5 standard deviations (fails ~1e-6 of the draws)
        assert abs(c - expected) <= 5 * sd, (m, c, expected)


def test_the_hash_is_the_same_in_another_process() -> None:
    """blake2b, never Python's salted hash(): a fresh interpreter (its own PYTHONHASHSEED) agrees."""
    code = ("from tod_detector.sharding import owner, weight; "
            "print(weight('a', 'fv00001'), *[owner(f'fv{i:05d}', ['a', 'b', 'c']) for i in range(50)])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONHASHSEED": "12345", **__import__("os").environ}).stdout.split()
    assert int(out[0]) == weight("a", "fv00001")
    assert out[1:] == [owner(f"fv{i:05d}", ["a", "b", "c"]) for i in range(50)]
    assert 0 <= weight("a", "fv00001") < 1 << 64


@given(member_sets, names, names)
def test_membership_add_remove_and_me(members: set[str], me: str, vid: str) -> None:
    m = Membership(me)
    for x in members:
        m = m.add(x)
    assert m.members == members | {me}
    assert m.remove(me) == m  # never removes itself
    assert m.owner(vid) == owner(vid, members | {me})
    assert m.mine(vid) == (m.owner(vid) == me)
    for x in members - {me}:
        m = m.remove(x)
    assert m == Membership(me)
    assert m.mine(vid)  # alone it owns everything


def test_the_cache_follows_the_membership() -> None:
    m = Membership("a").add("b")
    cache = OwnershipCache(m, max_entries=8)
    assert [cache.mine(v) for v in FLEET[:100]] == [m.mine(v) for v in FLEET[:100]]  # past the bound too
    assert not cache.update(m)
    alone = m.remove("b")
    assert cache.update(alone)
    assert all(cache.mine(v) for v in FLEET[:100])


def test_token_keys() -> None:
    key = token_key("site1", "det-a")
    assert key == "tod/detector/shard/site1/det-a"
    assert parse_token_key("site1", key) == "det-a"
    assert parse_token_key("site2", key) is None
    assert parse_token_key("site1", "tod/detector/shard/site1/a/b") is None
    assert group_pattern("site1") == "tod/detector/shard/site1/*"
    for bad in ("", "a/b", "*", "x" * 65):
        try:
            token_key("g", bad)
        except ValueError:
            continue
        raise AssertionError(bad)


T0 = datetime(2026, 12, 24, 9, 0, tzinfo=UTC)


def stored(fp: str, kind: AlertKind, status: AlertStatus = AlertStatus.FIRING, vid: str = "fv00001",
           **evidence: object) -> Alert:
    return Alert(id=f"alr-{fp}", fingerprint=fp, vehicle_id=vid, kind=kind, severity=Severity.CRITICAL,
                 status=status, starts_at_sim=10.0, starts_at=T0, updated_at=T0 + timedelta(seconds=len(fp)),
                 evidence=dict(evidence), summary=f"{vid}: {kind}")


def new(fp: str, kind: AlertKind, status: AlertStatus = AlertStatus.FIRING, vid: str = "fv00001") -> NewAlert:
    return NewAlert(fingerprint=fp, vehicle_id=vid, kind=kind, severity=Severity.CRITICAL, status=status,
                    starts_at_sim=20.0, starts_at=T0 + timedelta(seconds=20), summary="again")


def test_an_inherited_episode_is_continued_under_its_fingerprint_until_it_resolves() -> None:
    inh = Inheritance("b", grace_s=30.0)
    n = inh.adopt("fv00001", [stored("old-res", AlertKind.PHYSICS_RESIDUAL),
                              stored("old-turn", AlertKind.PHYSICS_TURN_SIGNATURE),  # not an episode kind
                              stored("old-gap", AlertKind.INTEGRITY_STREAM_GAP),  # a per-minute gap
                              stored("old-done", AlertKind.PHYSICS_RESIDUAL, AlertStatus.RESOLVED),
                              stored("other", AlertKind.PHYSICS_RESIDUAL, vid="fv00002")], now_mono=0.0)
    assert n == 1
    assert inh.route(new("x", AlertKind.INTEGRITY_COMMAND_MISMATCH)).fingerprint == "x"  # another kind
    assert inh.route(new("new-res", AlertKind.PHYSICS_RESIDUAL)).fingerprint == "old-res"
    assert inh.route(new("new-res", AlertKind.PHYSICS_RESIDUAL)).fingerprint == "old-res"  # the same episode
    assert inh.expired(1000.0, T0) == []  # confirmed: never resolved by the grace period
    done = inh.route(new("new-res", AlertKind.PHYSICS_RESIDUAL, AlertStatus.RESOLVED))
    assert done.fingerprint == "old-res" and done.status is AlertStatus.RESOLVED
    assert inh.route(new("next-res", AlertKind.PHYSICS_RESIDUAL)).fingerprint == "next-res"  # a new episode
    assert inh.continued == 1 and inh.resolved == 0 and len(inh) == 0


def test_an_inherited_alert_not_seen_again_is_resolved_after_the_grace_period() -> None:
    inh = Inheritance("b", grace_s=30.0)
    inh.adopt("fv00001", [stored("stale", AlertKind.INTEGRITY_STREAM_GAP, stale_after_s=2.0),
                          stored("mm", AlertKind.INTEGRITY_COMMAND_MISMATCH)], now_mono=100.0)
    assert inh.expired(129.0, T0) == []
    out = inh.expired(130.0, T0 + timedelta(minutes=5))
    assert sorted(a.fingerprint for a in out) == ["mm", "stale"]
    for a in out:
        assert a.status is AlertStatus.RESOLVED and a.ends_at == T0 + timedelta(minutes=5)
        assert a.evidence["resolved_by"] == "shard takeover" and a.evidence["shard"] == "b"
    assert inh.resolved == 2 and len(inh) == 0
    assert inh.expired(1000.0, T0) == []


def test_released_vehicles_and_the_bound() -> None:
    inh = Inheritance("b", grace_s=30.0, max_vehicles=2)
    for i in range(3):
        inh.adopt(f"fv{i:05d}", [stored(f"r{i}", AlertKind.PHYSICS_RESIDUAL, vid=f"fv{i:05d}")], 0.0)
    assert len(inh) == 2  # the oldest adoption forgotten
    inh.release("fv00002")
    assert inh.route(new("n", AlertKind.PHYSICS_RESIDUAL, vid="fv00002")).fingerprint == "n"
    assert inh.route(new("n", AlertKind.PHYSICS_RESIDUAL, vid="fv00001")).fingerprint == "r1"
    assert inh.route(new("n", AlertKind.PHYSICS_RESIDUAL, vid="fv00000")).fingerprint == "n"


def test_the_same_fingerprint_raised_again_is_left_to_the_store() -> None:
    inh = Inheritance("b", grace_s=30.0)
    inh.adopt("fv00001", [stored("same", AlertKind.ROUTE_OFF_ROUTE)], 0.0)
    assert inh.route(new("same", AlertKind.ROUTE_OFF_ROUTE)).fingerprint == "same"
    assert inh.expired(100.0, T0) == []  # confirmed by the same fingerprint
    assert inh.route(new("same", AlertKind.ROUTE_OFF_ROUTE, AlertStatus.RESOLVED)).fingerprint == "same"
    assert len(inh) == 0


def test_the_adoption_watch_returns_due_adoptions_in_order_once_and_is_bounded() -> None:
    w = AdoptionWatch(window_s=2.0, max_entries=3)
    w.arm("a", 0.0, 10, token=True)
    w.arm("b", 0.5, 11, token=False)
    w.arm("c", 1.0, 12, token=True)
    assert w.due(1.9) == []
    w.arm("a", 1.5, 13, token=False)  # adopted again: its check counts from now
    assert w.due(2.6) == [Adoption("b", 11, False)]
    w.release("c")  # moved on before its check
    assert w.due(3.4) == [] and w.due(3.5) == [Adoption("a", 13, False)] and w.due(100.0) == []
    w.arm("x", 3.6, 1_000_000_000, token=True)  # window ends at wall 3e9 ns
    assert w.due(10.0, queued_since_ns=3_000_000_000) == []  # a sample received within it is still queued
    assert w.due(10.0, queued_since_ns=3_000_000_001) == [Adoption("x", 1_000_000_000, True)]
    for i, v in enumerate("defg"):
        w.arm(v, 4.0 + i, i, token=True)
    assert len(w) == 3 and "d" not in w and w.dropped == 1  # bounded: the oldest dropped, counted
    assert [x.vehicle_id for x in w.due(100.0)] == ["e", "f", "g"]
