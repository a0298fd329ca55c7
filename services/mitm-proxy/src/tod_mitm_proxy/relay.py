"""Relay logic (no Zenoh, no clock): attack bookkeeping and per-message decisions.

:class:`AttackController` owns the armed/active/finished attacks and the
per-vehicle stealth state; it is thread-safe (one lock) because the command
worker, the telemetry worker, the Zenoh control worker and the REST API all
use it.

:class:`Relay` turns one received sample (key + bytes) into what must be
published (key + bytes) or nothing (rejected and counted). When no attack is
armed for the vehicle the original bytes are forwarded unchanged; a message is
re-encoded only when it is modified.

Per-vehicle state is bounded and never locks a vehicle out: a vehicle is recorded
only after one of its payloads decoded and validated (garbage never takes a slot),
in an :class:`IdleLru` (last-seen time, least recently seen evicted first when the
table is full, idle ones evicted after ``idle_s``). Eviction only forgets the
relay's bookkeeping (and an idle stealth rewriter); live attacks belong to the
controller and are kept, so an evicted vehicle that comes back is attacked as armed.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from prometheus_client import CollectorRegistry, Counter, Gauge

from tod_common.badinput import ErrorLog, RejectCounter
from tod_mitm_proxy.attacks import AttackEngine, AttackSpec, AttackState
from tod_mitm_proxy.stealth import Rewrite, StealthRewriter
from tod_proto import codec, keys, tod_pb2

#: Rejection reasons of the relay on top of :data:`tod_proto.codec.REASONS` (bounded label set).
RELAY_REASONS = ("overflow",)
#: Why a vehicle left the relay's table (label values of ``tod_mitm_vehicles_evicted_total``).
EVICTION_REASONS = ("idle", "capacity")
#: A vehicle not heard from for this long (monotonic wall seconds) is forgotten.
DEFAULT_IDLE_S = 60.0

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


@dataclass(slots=True)
class _Entry(Generic[V]):
    value: V
    last_seen: float


@dataclass(frozen=True, slots=True)
class Evicted(Generic[K, V]):
    key: K
    value: V
    reason: str  # one of EVICTION_REASONS


class IdleLru(Generic[K, V]):
    """Bounded per-key state with a last-seen time (not thread-safe: callers hold their lock).

    :meth:`touch` returns the key's value (made on first sight) and what it evicted:
    entries idle for ``idle_s`` or more (reason ``idle``), then, when the table is
    full, the least recently seen (reason ``capacity``), so a new key is always
    admitted: the cap bounds memory, it never locks a newcomer out.
    """

    def __init__(self, max_items: int, idle_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if max_items < 1 or not idle_s > 0.0:
            raise ValueError("max_items must be >= 1 and idle_s > 0")
        self.max_items = max_items
        self.idle_s = idle_s
        self._clock = clock
        self._d: OrderedDict[K, _Entry[V]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._d)

    def __contains__(self, key: object) -> bool:
        return key in self._d

    def get(self, key: K) -> V | None:
        e = self._d.get(key)
        return None if e is None else e.value

    def last_seen(self, key: K) -> float | None:
        e = self._d.get(key)
        return None if e is None else e.last_seen

    def keys(self) -> list[K]:
        """Least recently seen first."""
        return list(self._d)

    def touch(self, key: K, make: Callable[[], V]) -> tuple[V, list[Evicted[K, V]]]:
        now = self._clock()
        evicted = self._expire(now)
        e = self._d.get(key)
        if e is not None:
            e.last_seen = now
            self._d.move_to_end(key)
            return e.value, evicted
        while len(self._d) >= self.max_items:
            k, old = self._d.popitem(last=False)
            evicted.append(Evicted(k, old.value, "capacity"))
        value = make()
        self._d[key] = _Entry(value, now)
        return value, evicted

    def expire(self) -> list[Evicted[K, V]]:
        """Evict the entries idle for ``idle_s`` or more (cheap: stops at the first fresh one)."""
        return self._expire(self._clock())

    def clear(self) -> list[V]:
        """Remove everything; returns the values (e.g. to release them)."""
        values = [e.value for e in self._d.values()]
        self._d.clear()
        return values

    def pop(self, key: K) -> V | None:
        e = self._d.pop(key, None)
        return None if e is None else e.value

    def _expire(self, now: float) -> list[Evicted[K, V]]:
        out: list[Evicted[K, V]] = []
        while self._d:
            k, e = next(iter(self._d.items()))
            if now - e.last_seen < self.idle_s:
                break
            del self._d[k]
            out.append(Evicted(k, e.value, "idle"))
        return out


class AttackConflict(Exception):
    """The attack cannot be started (duplicate id, too many live attacks)."""


@dataclass(frozen=True, slots=True)
class AttackView:
    """A snapshot of one attack, as reported by the APIs."""

    spec: AttackSpec
    state: AttackState
    t_start: float | None
    t_end: float | None
    modified: int

    @property
    def id(self) -> str:
        assert self.spec.id is not None
        return self.spec.id

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "vehicle_id": self.spec.vehicle_id,
            "profile": self.spec.profile,
            "state": self.state.value,
            "t_start": self.t_start,
            "t_end": self.t_end,
            "stealth": self.spec.stealth,
            "modified": self.modified,
            "spec": self.spec.model_dump(mode="json"),
        }


@dataclass(frozen=True, slots=True)
class StatusView:
    forwarded: int
    modified: int
    telemetry_rewritten: int
    attacks: list[AttackView]

    def to_json(self) -> dict[str, Any]:
        return {
            "forwarded": self.forwarded,
            "modified": self.modified,
            "telemetry_rewritten": self.telemetry_rewritten,
            "active": sum(1 for a in self.attacks if a.state is AttackState.ACTIVE),
            "attacks": [a.to_json() for a in self.attacks],
        }


@dataclass(frozen=True, slots=True)
class CommandResult:
    """What happened to one command."""

    alpha_deg: float
    alpha_hat_deg: float
    #: Inside the window of at least one attack (ground truth "attacked").
    modified: bool
    #: Ids of the attacks whose window contained this command.
    attack_ids: tuple[str, ...] = ()
    #: Ids of attacks that triggered / finished on this command (state transitions, for logs).
    started: tuple[str, ...] = ()
    finished: tuple[str, ...] = ()


def _view(e: AttackEngine) -> AttackView:
    return AttackView(e.spec, e.state, e.t_start, e.t_end, e.samples_modified)


class AttackController:
    """Live and finished attacks plus the counters of the relay (thread-safe)."""

    def __init__(self, max_live: int = 64, max_history: int = 256) -> None:
        if max_live < 1 or max_history < 0:
            raise ValueError("max_live must be >= 1 and max_history >= 0")
        self._lock = threading.Lock()
        self._max_live = max_live
        self._max_history = max_history
        self._next_id = 1
        self._live: dict[str, AttackEngine] = {}
        self._by_vehicle: dict[str, list[AttackEngine]] = {}
        self._history: OrderedDict[str, AttackEngine] = OrderedDict()
        self._stealth: dict[str, StealthRewriter] = {}
        self.forwarded = 0
        self.modified = 0
        self.telemetry_rewritten = 0

    # -- control ------------------------------------------------------------

    def start(self, spec: AttackSpec) -> AttackView:
        """Arm an attack; assigns ``atk-<n>`` when ``spec.id`` is None."""
        with self._lock:
            if len(self._live) >= self._max_live:
                raise AttackConflict(f"too many live attacks (max {self._max_live}); stop some first")
            if spec.id is None:
                while f"atk-{self._next_id}" in self._live or f"atk-{self._next_id}" in self._history:
                    self._next_id += 1
                spec = spec.with_id(f"atk-{self._next_id}")
                self._next_id += 1
            elif spec.id in self._live or spec.id in self._history:
                raise AttackConflict(f"attack id {spec.id!r} already exists")
            engine = AttackEngine(spec)
            assert spec.id is not None
            self._live[spec.id] = engine
            self._by_vehicle.setdefault(spec.vehicle_id, []).append(engine)
            return _view(engine)

    def stop(self, attack_id: str) -> AttackView | None:
        """Stop one attack (a finished one is returned as is); None when unknown."""
        with self._lock:
            e = self._live.get(attack_id)
            if e is None:
                h = self._history.get(attack_id)
                return _view(h) if h is not None else None
            e.stop()
            self._retire(e)
            return _view(e)

    def stop_all(self) -> list[AttackView]:
        with self._lock:
            engines = list(self._live.values())
            for e in engines:
                e.stop()
                self._retire(e)
            return [_view(e) for e in engines]

    def get(self, attack_id: str) -> AttackView | None:
        with self._lock:
            e = self._live.get(attack_id) or self._history.get(attack_id)
            return _view(e) if e is not None else None

    def list(self) -> list[AttackView]:
        """Finished attacks (oldest first), then live ones in start order."""
        with self._lock:
            return [_view(e) for e in (*self._history.values(), *self._live.values())]

    def status(self) -> StatusView:
        with self._lock:
            attacks = [_view(e) for e in (*self._history.values(), *self._live.values())]
            return StatusView(self.forwarded, self.modified, self.telemetry_rewritten, attacks)

    def active_count(self) -> int:
        with self._lock:
            return sum(1 for e in self._live.values() if e.state is AttackState.ACTIVE)

    def armed_count(self) -> int:
        with self._lock:
            return sum(1 for e in self._live.values() if e.state is AttackState.ARMED)

    def has_live(self, vehicle_id: str) -> bool:
        return vehicle_id in self._by_vehicle  # a dict lookup is atomic; a stale answer is harmless

    def has_stealth_state(self, vehicle_id: str) -> bool:
        return vehicle_id in self._stealth

    def stealth_vehicles(self) -> int:
        return len(self._stealth)

    def forget_vehicle(self, vehicle_id: str) -> None:
        """The relay forgot an idle vehicle: drop its stealth state unless a live stealth attack needs it.

        Live attacks (armed or active) are kept whatever happens to the vehicle.
        """
        with self._lock:
            if vehicle_id in self._stealth and not any(e.spec.stealth for e in self._by_vehicle.get(vehicle_id, ())):
                del self._stealth[vehicle_id]

    # -- data path ------------------------------------------------------------

    def on_command(self, vehicle_id: str, seq: int, t_sim: float, alpha_deg: float) -> CommandResult:
        """Run one operator command through the vehicle's attacks (in start order)."""
        with self._lock:
            engines = self._by_vehicle.get(vehicle_id)
            if not engines:
                self.forwarded += 1
                return CommandResult(alpha_deg, alpha_deg, False)
            alpha = alpha_deg
            ids: list[str] = []
            started: list[str] = []
            finished: list[str] = []
            stealth = False
            for e in list(engines):
                was = e.state
                r = e.apply(t_sim, alpha)
                aid = e.spec.id or ""
                if was is AttackState.ARMED and e.state is not AttackState.ARMED:
                    started.append(aid)
                if r.active:
                    ids.append(aid)
                    stealth = stealth or e.spec.stealth
                    alpha = r.alpha_hat_deg
                if e.finished:
                    finished.append(aid)
                    self._retire(e)
            modified = bool(ids)
            if modified:
                self.modified += 1
                if stealth:
                    rw = self._stealth.get(vehicle_id)
                    if rw is None:
                        rw = self._stealth[vehicle_id] = StealthRewriter()
                    rw.record(seq, alpha_deg, alpha)
            else:
                self.forwarded += 1
            return CommandResult(alpha_deg, alpha, modified, tuple(ids), tuple(started), tuple(finished))

    def on_telemetry(
        self, vehicle_id: str, t_sim: float, echo_seq: int, echo_sw_deg: float, feedback_sw_deg: float
    ) -> Rewrite | None:
        """Stealth rewriting of one telemetry sample; None when the vehicle has no stealth state."""
        with self._lock:
            rw = self._stealth.get(vehicle_id)
            if rw is None:
                return None
            out = rw.rewrite(t_sim, echo_seq, echo_sw_deg, feedback_sw_deg)
            if out.changed:
                self.telemetry_rewritten += 1
            elif rw.idle and not any(e.spec.stealth for e in self._by_vehicle.get(vehicle_id, ())):
                del self._stealth[vehicle_id]
            return out

    def _retire(self, e: AttackEngine) -> None:
        """Move a finished engine from the live set to the bounded history (lock held)."""
        aid = e.spec.id or ""
        self._live.pop(aid, None)
        lst = self._by_vehicle.get(e.spec.vehicle_id)
        if lst is not None:
            if e in lst:
                lst.remove(e)
            if not lst:
                del self._by_vehicle[e.spec.vehicle_id]
        self._history[aid] = e
        while len(self._history) > self._max_history:
            self._history.popitem(last=False)


@dataclass(frozen=True, slots=True)
class Outgoing:
    """A sample to publish."""

    key: str
    payload: bytes
    modified: bool


class RelayMetrics:
    """The relay's Prometheus series (bounded labels; never a vehicle id)."""

    def __init__(self, registry: CollectorRegistry, controller: AttackController, logger: logging.Logger) -> None:
        self.commands = Counter(
            "tod_mitm_commands", "Operator commands relayed, by result", ["result"], registry=registry
        )
        self.telemetry = Counter(
            "tod_mitm_telemetry", "Telemetry samples relayed, by result", ["result"], registry=registry
        )
        for r in ("forwarded", "modified"):
            self.commands.labels(result=r)
        for r in ("forwarded", "rewritten"):
            self.telemetry.labels(result=r)
        self.attack_active = Gauge("tod_mitm_attack_active", "Attacks currently inside their window", registry=registry)
        self.attack_active.set_function(lambda: float(controller.active_count()))
        self.attack_armed = Gauge(
            "tod_mitm_attack_armed", "Attacks armed, waiting for their trigger", registry=registry
        )
        self.attack_armed.set_function(lambda: float(controller.armed_count()))
        self.rejected = RejectCounter(registry, "tod_mitm_rejected_messages", logger)
        self.errors = ErrorLog(registry, "tod_mitm_internal_errors", logger)
        self.evictions = Counter(
            "tod_mitm_vehicles_evicted", "Vehicles forgotten by the relay, by reason", ["reason"], registry=registry
        )
        for r in EVICTION_REASONS:
            self.evictions.labels(reason=r)
        self.vehicles = Gauge("tod_mitm_vehicles", "Vehicles in the relay's table (heard from recently)",
                              registry=registry)


class Relay:
    """Per-sample relay decisions for both directions (vehicle bookkeeping bounded, see the module doc)."""

    def __init__(
        self,
        controller: AttackController,
        metrics: RelayMetrics,
        logger: logging.Logger,
        max_vehicles: int = 1024,
        idle_s: float = DEFAULT_IDLE_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.controller = controller
        self.metrics = metrics
        self._log = logger
        self._vehicles: IdleLru[str, None] = IdleLru(max_vehicles, idle_s, clock)
        self._vlock = threading.Lock()
        metrics.vehicles.set_function(lambda: float(len(self._vehicles)))

    def _parse(self, key: str, stream: str) -> str | None:
        vid = keys.parse_vehicle_key(key, stream)
        if vid is None:
            self.metrics.rejected.reject("bad_vehicle_id", "key is not tod/<vehicle>/" + stream)
        return vid

    def _seen(self, vid: str) -> None:
        """Record a vehicle whose payload decoded and validated (evicting idle / least recent ones)."""
        with self._vlock:
            _, evicted = self._vehicles.touch(vid, lambda: None)
        self._forget(evicted)

    def _forget(self, evicted: list[Evicted[str, None]]) -> None:
        for ev in evicted:
            self.metrics.evictions.labels(reason=ev.reason).inc()
            self.controller.forget_vehicle(ev.key)

    def known(self, vehicle_id: str) -> bool:
        """Whether the vehicle is in the relay's table (heard from recently)."""
        return vehicle_id in self._vehicles

    def vehicle_count(self) -> int:
        return len(self._vehicles)

    def sweep(self) -> int:
        """Forget idle vehicles when no traffic arrives (the shell calls it periodically)."""
        with self._vlock:
            evicted = self._vehicles.expire()
        self._forget(evicted)
        return len(evicted)

    def on_command(self, key: str, payload: bytes) -> Outgoing | None:
        """``tod/<v>/cmd/operator`` -> ``tod/<v>/cmd/vehicle``; None when rejected."""
        vid = self._parse(key, keys.CMD_OPERATOR)
        if vid is None:
            return None
        try:
            cmd = codec.decode(tod_pb2.ControlCommand, payload, key_vehicle=vid)
        except codec.BadMessage as exc:
            self.metrics.rejected.reject(exc.reason, exc.detail)
            return None
        self._seen(vid)
        out_key = keys.vehicle_key(vid, keys.CMD_VEHICLE)
        res = self.controller.on_command(vid, cmd.header.seq, cmd.header.t_sim, cmd.steering_wheel_deg)
        log_info = self._log.isEnabledFor(logging.INFO)
        if log_info and (res.started or res.finished):
            for event, ids in (("attack_started", res.started), ("attack_finished", res.finished)):
                for aid in ids:
                    self._log.info(
                        json.dumps({"event": event, "attack_id": aid, "vehicle_id": vid, "t_sim": cmd.header.t_sim})
                    )
        if not res.modified:
            self.metrics.commands.labels(result="forwarded").inc()
            return Outgoing(out_key, payload, False)
        cmd.steering_wheel_deg = res.alpha_hat_deg
        self.metrics.commands.labels(result="modified").inc()
        if log_info:
            self._log.info(
                json.dumps(
                    {
                        "event": "command_modified",
                        "attack_id": ",".join(res.attack_ids),
                        "vehicle_id": vid,
                        "seq": cmd.header.seq,
                        "t_sim": cmd.header.t_sim,
                        "alpha_deg": res.alpha_deg,
                        "alpha_hat_deg": res.alpha_hat_deg,
                    }
                )
            )
        return Outgoing(out_key, cmd.SerializeToString(), True)

    def on_telemetry(self, key: str, payload: bytes) -> Outgoing | None:
        """``tod/<v>/telemetry/raw`` -> ``tod/<v>/telemetry``; None when rejected."""
        vid = self._parse(key, keys.TELEMETRY_RAW)
        if vid is None:
            return None
        try:
            tel = codec.decode(tod_pb2.Telemetry, payload, key_vehicle=vid)
        except codec.BadMessage as exc:
            self.metrics.rejected.reject(exc.reason, exc.detail)
            return None
        self._seen(vid)
        out_key = keys.vehicle_key(vid, keys.TELEMETRY)
        rw = None
        if self.controller.has_stealth_state(vid):
            rw = self.controller.on_telemetry(
                vid, tel.header.t_sim, tel.echo.seq, tel.echo.steering_wheel_deg, tel.steering_wheel_deg
            )
        if rw is None or not rw.changed:
            self.metrics.telemetry.labels(result="forwarded").inc()
            return Outgoing(out_key, payload, False)
        tel.echo.steering_wheel_deg = rw.echo_sw_deg
        tel.steering_wheel_deg = rw.feedback_sw_deg
        self.metrics.telemetry.labels(result="rewritten").inc()
        return Outgoing(out_key, tel.SerializeToString(), True)

    def reject_overflow(self, stream: str) -> None:
        """Called by the Zenoh shell when its inbox is full (must not block)."""
        self.metrics.rejected.reject("overflow", stream)
