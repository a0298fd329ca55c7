"""A detector's membership of a shard group (imperative shell of :mod:`tod_detector.sharding`).

Each member declares the liveliness token ``tod/detector/shard/<group>/<member>`` and watches the group's
tokens: at start a liveliness query collects the members already there (so a new member does not believe it
owns everything for a moment), then a liveliness subscriber (``history=True``) reports every join and leave.
A member whose process dies loses its token when the router closes its transport: at once for a killed
process (the TCP connection closes), within the session's lease (``--shard-lease-s``, the
``transport/link/tx/lease`` of the detector's own session, which the router applies to it) for one that hangs
or whose host or link dies.

Zenoh callbacks only append the event to a list under a lock; the ingest worker applies them
(:meth:`ShardMember.poll`), so ownership changes happen on the thread that owns the vehicles' state.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import zenoh
from prometheus_client import CollectorRegistry, Counter, Gauge

from tod_detector.sharding import Membership, OwnershipCache, group_pattern, parse_token_key, token_key

log = logging.getLogger("tod.detector")

#: The start-up liveliness query waits this long for the members already in the group.
INITIAL_QUERY_S = 2.0


class ShardMember:
    def __init__(self, session: zenoh.Session, group: str, member: str, registry: CollectorRegistry) -> None:
        self.session = session
        self.group = group
        self.me = member
        self.key = token_key(group, member)  # validates both names
        self.cache = OwnershipCache(Membership(member))
        self._events: list[tuple[str, bool]] = []  # (member, joined) from the Zenoh callback
        self._lock = threading.Lock()
        self._decl: list[Any] = []
        self.ready = False
        self.members = Gauge("tod_detector_shard_members", "Live members of this detector's shard group (itself "
                             "included)", registry=registry)
        self.owned = Gauge("tod_detector_shard_owned_vehicles", "Vehicles with live state that this shard owns",
                           registry=registry)
        self.changes = Counter("tod_detector_shard_membership_changes_total",
                               "Members that joined or left the shard group", ["event"], registry=registry)
        self.skipped = Counter("tod_detector_shard_skipped_messages_total",
                               "Messages of vehicles another shard owns (not handled here; not a rejection)",
                               registry=registry)
        self.moved = Counter("tod_detector_shard_vehicles_total",
                             "Vehicles this shard adopted (it owns them now and asks their mission) or released "
                             "(another shard owns them now; their state is dropped without alerts)",
                             ["event"], registry=registry)
        self.inherited = Counter("tod_detector_shard_inherited_alerts_total",
                                 "Firing alerts of adopted vehicles: loaded from the store, continued by this "
                                 "shard's core (merged, never duplicated), or resolved after the grace period",
                                 ["outcome"], registry=registry)
        self.adopted_checks = Counter(
            "tod_detector_shard_adopted_checks_total",
            "Adopted vehicles checked stale_after_s after their adoption: heard (their telemetry arrived), stale "
            "(never heard, vouched by their token or a firing alert: integrity.stream_gap stale raised), unvouched "
            "(never heard and known from a mission only: not alerted, as an unsharded detector alerts no vehicle "
            "it never heard)", ["outcome"], registry=registry)
        for event in ("joined", "left"):
            self.changes.labels(event=event)
        for event in ("adopted", "released"):
            self.moved.labels(event=event)
        for outcome in ("loaded", "continued", "resolved"):
            self.inherited.labels(outcome=outcome)
        for outcome in ("heard", "stale", "unvouched"):
            self.adopted_checks.labels(outcome=outcome)
        self.members.set(1)

    @property
    def membership(self) -> Membership:
        return self.cache.membership

    def mine(self, vehicle_id: str) -> bool:
        return self.cache.mine(vehicle_id)

    def declare(self) -> None:
        lv = self.session.liveliness()
        self._decl.append(lv.declare_token(self.key))
        pattern = group_pattern(self.group)
        found: list[str] = []
        for reply in lv.get(pattern, timeout=INITIAL_QUERY_S):  # blocks until the query ends (members so far)
            if reply.ok is not None and (m := parse_token_key(self.group, str(reply.ok.key_expr))) is not None:
                found.append(m)
        membership = self.cache.membership
        for m in found:
            membership = membership.add(m)
        self.cache.update(membership)
        self.members.set(len(membership.members))
        self._decl.append(lv.declare_subscriber(pattern, self._on_token, history=True))
        self.ready = True
        log.info("shard %s of group %s: members %s", self.me, self.group, sorted(membership.members))

    def _on_token(self, sample: Any) -> None:  # Zenoh callback: append only
        member = parse_token_key(self.group, str(sample.key_expr))
        if member is None or member == self.me:
            return
        with self._lock:
            self._events.append((member, sample.kind != zenoh.SampleKind.DELETE))

    def poll(self) -> tuple[Membership, Membership] | None:
        """Apply the joins and leaves reported since the last call: (before, after) if the membership changed."""
        with self._lock:
            if not self._events:
                return None
            events, self._events = self._events, []
        before = after = self.cache.membership
        for member, joined in events:
            nxt = after.add(member) if joined else after.remove(member)
            if nxt != after:
                self.changes.labels(event="joined" if joined else "left").inc()
                log.warning("shard group %s: member %s %s", self.group, member, "joined" if joined else "left")
            after = nxt
        if not self.cache.update(after):
            return None
        self.members.set(len(after.members))
        return before, after

    def close(self) -> None:
        for d in self._decl:
            try:
                d.undeclare()
            except Exception:  # a closing session
                log.debug("shard token/subscriber undeclare failed", exc_info=True)
        self._decl.clear()
        self.ready = False
