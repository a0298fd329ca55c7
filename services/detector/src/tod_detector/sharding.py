"""Partitioned detectors (pure): which detector of a shard group owns which vehicle, and the alerts a new owner
inherits.

**Ownership** is rendezvous (highest-random-weight) hashing: every live member ``m`` of the group scores
``weight(m, vehicle) = blake2b-64(m, vehicle)`` and the highest score owns the vehicle (ties, which need a
64-bit collision, go to the greater member id). So every process that sees the same members computes the same
owner without talking to the others (blake2b, never Python's salted ``hash()``), the load splits evenly in
expectation (each member is the maximum of K i.i.d. scores with probability 1/K), and a join or a leave moves
only the vehicles that must move: a new member takes ~1/(K+1) of the fleet, all of it from the others, and a
member that leaves hands exactly its own vehicles over, spread over the survivors; nobody else changes owner.

**Membership** (:class:`Membership`) is a value: the group's members as this detector sees them (from Zenoh
liveliness tokens, :mod:`tod_detector.shard_member`), always including itself.

**Inheritance** (:class:`Inheritance`): vehicles change owner with their firing alerts in the shared store.
The new owner's core starts without the old owner's state, so an episode alert (residual, command mismatch,
auth failure, configuration, off-route, stale telemetry: the kinds the core resolves itself when the episode
ends, whose fingerprints carry per-process episode numbers) would come back under a new fingerprint: a
duplicate, and the old one firing for ever. The new owner therefore loads the vehicle's firing alerts of
those kinds when it adopts the vehicle (a load failing on an unreachable store is retried at the shard ticks,
one failed try per tick, the vehicles adopted meanwhile queued behind it); the first alert its core raises of
the same vehicle and kind is
stored under the inherited fingerprint (the store merges it into the inherited alert: same id, start and
lifecycle, one more occurrence), and so is the rest of that episode, its resolution included. An inherited
alert its new owner does not see again within ``grace_s`` is resolved by it (the evidence says so): the
anomaly is no longer observed. The other kinds (a wrong maneuver, a time window or a turn signature at one
intersection, a stream gap in one minute) have fingerprints of the mission and place, the same in every
process: the store merges them by fingerprint already, and nobody resolves them automatically.

**Silent adoptions** (:class:`AdoptionWatch`): the new owner's core creates a vehicle's state on its first
message, and the stale-telemetry timer of the old owner died with it, so a vehicle that stops talking when its
shard dies would never be alerted stale. Every adopted vehicle is therefore watched from its adoption: if no
telemetry of it reached the new owner ``stale_after_s`` after the adoption (the conservative start: nobody alive
knows when the dead shard last heard it), the new owner raises the core's ``integrity.stream_gap`` stale alert
(:meth:`tod_detector.core.DetectorCore.adopted_silent`, resolved by its next telemetry). Parity with an unsharded
detector, which alerts only a vehicle it has heard (a mission alone never raises a stale alert): the alert is
raised only when something says the vehicle was talking, its liveliness token (declared by the vehicle itself;
up at the adoption, or gone at most ``stale_after_s`` before it: a van that drops its token as its shard dies
is adopted all the same) or a firing alert of it in the shared store (its previous owner heard it); a vehicle
known from its mission only is counted (``tod_detector_shard_adopted_checks_total{outcome="unvouched"}``), not
alerted. A check waits while the shard's inbox still holds a sample received within the window (its own
backlog is no silence of the vehicle's)."""

from __future__ import annotations

import hashlib
import re
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import datetime

from tod_detector.model import Alert, AlertKind, AlertStatus, NewAlert

#: A shard group's and a member's name (a key chunk of the liveliness token).
NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
#: Liveliness tokens of the members of group ``G``: ``tod/detector/shard/G/<member>``.
TOKEN_PREFIX = "tod/detector/shard"
_PERSON = b"tod-shard-v1"

#: Kinds whose firing alerts the core resolves itself when the episode ends, with per-process episode numbers
#: in their fingerprints: inherited by a vehicle's new owner (see the module doc).
EPISODE_KINDS = frozenset({
    AlertKind.PHYSICS_RESIDUAL, AlertKind.INTEGRITY_COMMAND_MISMATCH, AlertKind.INTEGRITY_AUTH_FAILURE,
    AlertKind.INTEGRITY_CONFIG_CHANGE, AlertKind.INTEGRITY_UNKNOWN_CONFIG, AlertKind.ROUTE_OFF_ROUTE,
    AlertKind.INTEGRITY_STREAM_GAP,
})


def valid_name(name: str) -> bool:
    return NAME_RE.fullmatch(name) is not None


def token_key(group: str, member: str) -> str:
    """``tod/detector/shard/<group>/<member>``; ValueError for a name outside ``[A-Za-z0-9_-]{1,64}``."""
    for what, name in (("group", group), ("member", member)):
        if not valid_name(name):
            raise ValueError(f"invalid shard {what} {name[:80]!r}: must match [A-Za-z0-9_-]{{1,64}}")
    return f"{TOKEN_PREFIX}/{group}/{member}"


def group_pattern(group: str) -> str:
    return f"{TOKEN_PREFIX}/{group}/*"


def parse_token_key(group: str, key: str) -> str | None:
    """The member of a token key of ``group``, or None (another group, a bad name)."""
    prefix = f"{TOKEN_PREFIX}/{group}/"
    if not key.startswith(prefix):
        return None
    member = key[len(prefix):]
    return member if valid_name(member) else None


def weight(member: str, vehicle_id: str) -> int:
    """The rendezvous score of ``member`` for ``vehicle_id``: 64 bits of keyed blake2b (stable across processes,
    machines and Python versions)."""
    h = hashlib.blake2b(digest_size=8, person=_PERSON)
    h.update(member.encode())
    h.update(b"\x1f")
    h.update(vehicle_id.encode())
    return int.from_bytes(h.digest(), "big")


def owner(vehicle_id: str, members: Iterable[str]) -> str | None:
    """The member that owns ``vehicle_id`` (highest weight, then greatest id); None without members."""
    best: str | None = None
    best_w = -1
    for m in members:
        w = weight(m, vehicle_id)
        if w > best_w or (w == best_w and best is not None and m > best):
            best, best_w = m, w
    return best


@dataclass(frozen=True)
class Membership:
    """The members of a shard group as one of them (``me``) sees them; ``me`` is always a member."""

    me: str
    others: frozenset[str] = frozenset()

    @property
    def members(self) -> frozenset[str]:
        return self.others | {self.me}

    def add(self, member: str) -> Membership:
        if member == self.me or member in self.others:
            return self
        return Membership(self.me, self.others | {member})

    def remove(self, member: str) -> Membership:
        if member not in self.others:
            return self  # never removes me: this process is alive whatever the tokens say
        return Membership(self.me, self.others - {member})

    def owner(self, vehicle_id: str) -> str:
        o = owner(vehicle_id, sorted(self.members))
        assert o is not None  # members is never empty
        return o

    def mine(self, vehicle_id: str) -> bool:
        return self.owner(vehicle_id) == self.me


class OwnershipCache:
    """``Membership.mine`` memoized per vehicle (one dict lookup per message); cleared when the membership
    changes, and when it holds ``max_entries`` ids (hostile ids cannot grow it)."""

    def __init__(self, membership: Membership, max_entries: int = 65_536) -> None:
        self.membership = membership
        self._max = max_entries
        self._mine: dict[str, bool] = {}

    def mine(self, vehicle_id: str) -> bool:
        v = self._mine.get(vehicle_id)
        if v is None:
            if len(self._mine) >= self._max:
                self._mine.clear()
            v = self._mine[vehicle_id] = self.membership.mine(vehicle_id)
        return v

    def update(self, membership: Membership) -> bool:
        """Switch to ``membership``; True if it differs from the current one."""
        if membership == self.membership:
            return False
        self.membership = membership
        self._mine.clear()
        return True


def inheritable(alert: Alert) -> bool:
    """A firing alert its vehicle's new owner continues (see the module doc); a stream gap only when it is the
    stale-telemetry one (the per-minute gap alerts are never resolved by the core)."""
    if alert.status is not AlertStatus.FIRING or alert.kind not in EPISODE_KINDS:
        return False
    return alert.kind is not AlertKind.INTEGRITY_STREAM_GAP or "stale_after_s" in alert.evidence


@dataclass
class _Inherited:
    alert: Alert
    deadline: float  # monotonic: resolved by the new owner unless confirmed before
    confirmed: bool = False


@dataclass
class _Vehicle:
    inherited: list[_Inherited] = field(default_factory=list)  # oldest first
    alias: dict[str, str] = field(default_factory=dict)  # core fingerprint -> inherited fingerprint


class Inheritance:
    """The firing episode alerts of adopted vehicles, and the fingerprints the core's alerts are stored under
    (module doc). Pure state: the shell loads the alerts and stores what :meth:`route` and :meth:`expired`
    return. Bounded: at most ``max_vehicles`` vehicles (the oldest adoption is forgotten first) and
    ``per_vehicle`` alerts each."""

    def __init__(self, me: str, grace_s: float, max_vehicles: int = 10_000, per_vehicle: int = 16) -> None:
        self.me = me
        self.grace_s = grace_s
        self._max = max_vehicles
        self._per_vehicle = per_vehicle
        self._vehicles: OrderedDict[str, _Vehicle] = OrderedDict()
        self.continued = 0  # inherited alerts the new owner's core raised again (merged, not duplicated)
        self.resolved = 0  # inherited alerts resolved after the grace period

    def __len__(self) -> int:
        return len(self._vehicles)

    def adopt(self, vehicle_id: str, alerts: Iterable[Alert], now_mono: float) -> int:
        """Remember ``vehicle_id``'s inheritable alerts (the others are ignored); returns how many."""
        keep = sorted((a for a in alerts if a.vehicle_id == vehicle_id and inheritable(a)),
                      key=lambda a: a.updated_at)[-self._per_vehicle:]
        if not keep:
            return 0
        v = self._vehicles.setdefault(vehicle_id, _Vehicle())
        self._vehicles.move_to_end(vehicle_id)
        known = {i.alert.fingerprint for i in v.inherited}
        v.inherited += [_Inherited(a, now_mono + self.grace_s) for a in keep if a.fingerprint not in known]
        while len(self._vehicles) > self._max:
            self._vehicles.popitem(last=False)
        return len(keep)

    def release(self, vehicle_id: str) -> None:
        """The vehicle moved to another owner: what it inherited is that owner's now."""
        self._vehicles.pop(vehicle_id, None)

    def route(self, alert: NewAlert) -> NewAlert:
        """``alert`` as it must be stored: under the inherited fingerprint when it continues an inherited alert of
        its vehicle and kind, else unchanged."""
        v = self._vehicles.get(alert.vehicle_id)
        if v is None:
            return alert
        target = v.alias.get(alert.fingerprint)
        if target is None:
            match = next((i for i in reversed(v.inherited) if i.alert.kind is alert.kind and not i.confirmed
                          and i.alert.fingerprint != alert.fingerprint), None)
            if match is None:
                if any(i.alert.fingerprint == alert.fingerprint for i in v.inherited):
                    self._close(v, alert.fingerprint, alert.status)  # the same fingerprint: merged by the store
                    if not v.inherited and not v.alias:
                        self._vehicles.pop(alert.vehicle_id, None)
                return alert
            match.confirmed = True
            self.continued += 1
            target = v.alias[alert.fingerprint] = match.alert.fingerprint
        if alert.status is AlertStatus.RESOLVED:
            v.alias.pop(alert.fingerprint, None)
            self._close(v, target, alert.status)
        if not v.inherited and not v.alias:
            self._vehicles.pop(alert.vehicle_id, None)
        return alert.model_copy(update={"fingerprint": target})

    @staticmethod
    def _close(v: _Vehicle, fp: str, status: AlertStatus) -> None:
        if status is AlertStatus.RESOLVED:
            v.inherited = [i for i in v.inherited if i.alert.fingerprint != fp]
        else:
            for i in v.inherited:
                if i.alert.fingerprint == fp:
                    i.confirmed = True

    def expired(self, now_mono: float, now_wall: datetime) -> list[NewAlert]:
        """The resolutions of the inherited alerts not confirmed within the grace period (forgotten here)."""
        out: list[NewAlert] = []
        for vid in list(self._vehicles):
            v = self._vehicles[vid]
            keep = []
            for i in v.inherited:
                if i.confirmed or now_mono < i.deadline:
                    keep.append(i)
                    continue
                out.append(self.resolution(i.alert, now_wall))
            v.inherited = keep
            if not v.inherited and not v.alias:
                del self._vehicles[vid]
        self.resolved += len(out)
        return out

    def resolution(self, a: Alert, now_wall: datetime) -> NewAlert:
        fields = {k: getattr(a, k) for k in NewAlert.model_fields}
        return NewAlert(**{
            **fields, "status": AlertStatus.RESOLVED, "ends_at": max(now_wall, a.starts_at),
            "ends_at_sim": a.ends_at_sim if a.ends_at_sim is not None else a.starts_at_sim,
            "evidence": {**a.evidence, "resolved_by": "shard takeover", "shard": self.me,
                         "grace_s": self.grace_s},
            "summary": f"{a.summary} (resolved: not observed by {self.me} within {self.grace_s:g} s of taking "
                       "the vehicle over)",
        })


@dataclass(frozen=True)
class Adoption:
    vehicle_id: str
    wall_ns: int  # the adoption's wall time (the stale alert's start)
    token: bool  # the vehicle's liveliness token was up at the adoption


class AdoptionWatch:
    """Adopted vehicles waiting for their check, ``window_s`` after their adoption (module doc: silent
    adoptions). Pure state, in deadline order (one window, a monotonic clock: arming order), so :meth:`due`
    visits only the due entries; at most ``max_entries`` (the oldest is dropped first, counted in ``dropped``)."""

    def __init__(self, window_s: float, max_entries: int) -> None:
        self.window_s = window_s
        self._max = max_entries
        self._due: OrderedDict[str, tuple[float, Adoption]] = OrderedDict()
        self.dropped = 0

    def __len__(self) -> int:
        return len(self._due)

    def __contains__(self, vid: object) -> bool:
        return vid in self._due

    def arm(self, vehicle_id: str, now_mono: float, wall_ns: int, token: bool) -> None:
        """Watch ``vehicle_id`` from now (adopted again: from now, its earlier adoption's check void)."""
        self._due.pop(vehicle_id, None)
        self._due[vehicle_id] = (now_mono + self.window_s, Adoption(vehicle_id, wall_ns, token))
        while len(self._due) > self._max:
            self._due.popitem(last=False)
            self.dropped += 1

    def release(self, vehicle_id: str) -> None:
        """The vehicle moved to another owner before its check: that owner watches it."""
        self._due.pop(vehicle_id, None)

    def due(self, now_mono: float, queued_since_ns: int | None = None) -> list[Adoption]:
        """The adoptions whose window ended by ``now_mono`` (forgotten here), oldest first. ``queued_since_ns``:
        the receive time of the oldest sample still queued for the shard's worker; an adoption whose window ended
        after it waits (a sample received in time may be the vehicle's: the shard's own backlog is no silence)."""
        out: list[Adoption] = []
        window_ns = int(self.window_s * 1e9)
        while self._due:
            vid, (deadline, adoption) = next(iter(self._due.items()))
            if deadline > now_mono or (queued_since_ns is not None
                                       and queued_since_ns <= adoption.wall_ns + window_ns):
                break
            del self._due[vid]
            out.append(adoption)
        return out
