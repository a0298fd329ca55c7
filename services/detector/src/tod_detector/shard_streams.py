"""A shard's per-vehicle subscribers (imperative shell; sharded mode only, :mod:`tod_detector.sharding`).

An unsharded detector subscribes to the whole fleet's streams with wildcards (``tod/*/telemetry``,
``tod/*/cmd/operator``, ``tod/*/context``). A shard of a group would then pay Zenoh's callback and its inbox for
every message of the fleet and drop the other shards' after the key parse, so K shards could not carry more than
one process's transport ceiling. A shard therefore subscribes to the streams of the vehicles it owns only: one
subscriber per stream and vehicle (``tod/<v>/telemetry``, ``tod/<v>/cmd/operator``, ``tod/<v>/context``),
declared when it comes to own a vehicle it knows of and undeclared when it releases it (a membership change) or
the vehicle is gone (evicted by the core without a live token, or its token went while it had no state).

**Discovery** uses what stays wildcard and is low-rate: the vehicles' liveliness tokens ``tod/*/alive`` (declared
by vehicle-sim and the fleet generator for every vehicle they drive; ``history=True`` reports those already
there) and their missions ``tod/*/mission`` (puts; the replies of the queries the detector asks). Every shard
records every vehicle it hears of, the others' included (:class:`KnownVehicles`, bounded), so on a leave a
survivor subscribes to the vehicles it adopts at once, before it asks their missions. A vehicle with neither a
token nor a mission is not driven by any operator station of ours: no shard subscribes to it (an unsharded
detector still sees its streams).

Threads: Zenoh callbacks only append a discovery to a bounded list under a lock (:meth:`ShardStreams.discovered`);
every declare and undeclare runs on the ingest worker (the caller of :meth:`subscribe`, :meth:`unsubscribe`,
:meth:`drain`), never inside a Zenoh callback. At most ``max_vehicles`` vehicles are subscribed; one more is
refused and counted (``tod_detector_shard_vehicle_subscriptions_total{event="refused"}``).
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import zenoh
from prometheus_client import CollectorRegistry, Counter, Gauge

from tod_proto import keys

log = logging.getLogger("tod.detector")

#: Discoveries (vehicle ids from mission samples) waiting for the ingest worker; beyond, they are dropped and
#: counted (the vehicle's token, or its next mission, reports it again).
MAX_PENDING = 4096


class KnownVehicles:
    """Every vehicle this shard heard of (its own and the others'), with whether its liveliness token is up;
    least recently heard of first, at most ``max_entries`` (the oldest forgotten first). Pure state."""

    def __init__(self, max_entries: int) -> None:
        self._max = max_entries
        self._alive: OrderedDict[str, bool] = OrderedDict()

    def __len__(self) -> int:
        return len(self._alive)

    def __contains__(self, vid: object) -> bool:
        return vid in self._alive

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._alive))

    def heard(self, vid: str, alive: bool | None = None) -> None:
        """``vid`` was heard of; ``alive``: its token appeared (True) or went (False), None: unchanged (a
        mission, a release)."""
        was = self._alive.pop(vid, False)
        self._alive[vid] = was if alive is None else alive
        while len(self._alive) > self._max:
            self._alive.popitem(last=False)

    def alive(self, vid: str) -> bool:
        return self._alive.get(vid, False)

    def forget(self, vid: str) -> None:
        self._alive.pop(vid, None)


class ShardStreams:
    def __init__(self, session: zenoh.Session, callbacks: Mapping[str, Callable[[Any], None]], max_vehicles: int,
                 registry: CollectorRegistry, on_error: Callable[[str, BaseException], None],
                 linger_s: float = 300.0) -> None:
        """``callbacks``: the subscriber callback of each stream (the inbox's), shared by every vehicle's
        subscriber of that stream. ``on_error(where, exc)``: a declare (``shard``) or undeclare (``undeclare``)
        that failed (counted, never raised).
        ``linger_s``: a subscribed vehicle is checked this long after its subscription, then again every
        ``linger_s`` while it stays (:meth:`due`: the shell undeclares one without a token and without state)."""
        self.session = session
        self.callbacks = dict(callbacks)
        self.max_vehicles = max_vehicles
        self.linger_s = linger_s
        self._checks: deque[tuple[float, str]] = deque()  # (monotonic, vehicle), deadline order
        self._deadline: dict[str, float] = {}  # subscribed vehicle -> its check's deadline (one valid entry each)
        self.known = KnownVehicles(4 * max(max_vehicles, 256))
        self._subs: dict[str, list[Any]] = {}  # vehicle -> its subscribers (one per stream)
        self._pending: list[str] = []  # discoveries from Zenoh callbacks
        self._lock = threading.Lock()
        self._on_error = on_error
        self.dropped = 0  # discoveries dropped (MAX_PENDING)
        self.subscribed = Gauge("tod_detector_shard_subscribed_vehicles",
                                "Vehicles whose streams this shard subscribes to (per-vehicle subscribers)",
                                registry=registry)
        self.events = Counter("tod_detector_shard_vehicle_subscriptions_total",
                              "Per-vehicle subscriptions of this shard: declared (it owns a vehicle it knows of), "
                              "undeclared (released, or gone), refused (max_vehicles subscribed already)",
                              ["event"], registry=registry)
        self.known_gauge = Gauge("tod_detector_shard_known_vehicles",
                                 "Vehicles this shard heard of by their token or mission, any shard's (bounded)",
                                 registry=registry)
        for event in ("declared", "undeclared", "refused"):
            self.events.labels(event=event)

    def __contains__(self, vid: object) -> bool:
        return vid in self._subs

    def __len__(self) -> int:
        return len(self._subs)

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._subs))

    # -- Zenoh callback threads: append only ----------------------------------------------------------
    def discovered(self, vid: str) -> None:
        with self._lock:
            if len(self._pending) >= MAX_PENDING:
                self.dropped += 1
                return
            self._pending.append(vid)

    # -- the ingest worker ----------------------------------------------------------------------------
    def drain(self) -> list[str]:
        """The vehicles discovered by Zenoh callbacks since the last call (recorded as known), in order."""
        with self._lock:
            if not self._pending:
                return []
            pending, self._pending = self._pending, []
        for vid in pending:
            self.known.heard(vid)
        self.known_gauge.set(len(self.known))
        return pending

    def subscribe(self, vid: str, now_mono: float) -> bool:
        """Declare ``vid``'s subscribers unless they are; False if refused (``max_vehicles`` subscribed) or the
        declaration failed (reported to ``on_error``; a later discovery or membership change tries again)."""
        if vid in self._subs:
            return True
        if len(self._subs) >= self.max_vehicles:
            self.events.labels(event="refused").inc()
            return False
        subs: list[Any] = []
        try:
            for stream, cb in self.callbacks.items():
                subs.append(self.session.declare_subscriber(keys.vehicle_key(vid, stream), cb))
        except Exception as exc:  # a closing session: counted, the others' subscriptions go on
            self._undeclare(subs)
            self._on_error("shard", exc)
            return False
        self._subs[vid] = subs
        self._check(vid, now_mono + self.linger_s)
        self.events.labels(event="declared").inc()
        self.subscribed.set(len(self._subs))
        return True

    def due(self, now_mono: float, keep: Callable[[str], bool]) -> list[str]:
        """The subscribed vehicles whose check is due and that ``keep`` says not to keep (undeclared here); those
        kept are checked again ``linger_s`` later. Bounded work: only due checks are visited."""
        gone: list[str] = []
        checks = self._checks
        while checks and checks[0][0] <= now_mono:
            t, vid = checks.popleft()
            if self._deadline.get(vid) != t:  # unsubscribed, or subscribed again since (a later entry)
                continue
            if keep(vid):
                self._check(vid, now_mono + self.linger_s)
            elif self.unsubscribe(vid):
                self.known.forget(vid)
                gone.append(vid)
        return gone

    def _check(self, vid: str, deadline: float) -> None:
        self._deadline[vid] = deadline
        self._checks.append((deadline, vid))
        if len(self._checks) > 2 * self.max_vehicles + 64:  # stale entries of churned subscriptions: compact
            self._checks = deque(sorted((t, v) for v, t in self._deadline.items()))

    def unsubscribe(self, vid: str) -> bool:
        """Undeclare ``vid``'s subscribers; False if it had none. A sample already queued is still in the inbox:
        the shard's ownership filter drops it."""
        subs = self._subs.pop(vid, None)
        if subs is None:
            return False
        self._deadline.pop(vid, None)
        self._undeclare(subs)
        self.events.labels(event="undeclared").inc()
        self.subscribed.set(len(self._subs))
        return True

    def _undeclare(self, subs: list[Any]) -> None:
        for s in subs:
            try:
                s.undeclare()
            except Exception as exc:  # a closing session
                self._on_error("undeclare", exc)

    def close(self) -> None:
        for vid in list(self._subs):
            self.unsubscribe(vid)
