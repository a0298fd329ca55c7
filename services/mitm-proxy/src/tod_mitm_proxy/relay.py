"""Relay logic (no Zenoh, no clock): attack bookkeeping and per-message decisions.

:class:`AttackController` owns the armed/active/finished attacks and the
per-vehicle stealth state; it is thread-safe (one lock) because the command
worker, the telemetry worker, the Zenoh control worker and the REST API all
use it.

:class:`Relay` turns one received sample (key + bytes) into what must be
published (key + bytes) or nothing (rejected and counted). When no attack is
armed for the vehicle the original bytes are forwarded unchanged; a message is
re-encoded only when it is modified.

The adaptive profiles (:mod:`tod_mitm_proxy.adaptive`) also act on telemetry:
the controller records a vehicle's raw telemetry while a ``replay`` attack on it
is armed, and keeps one spoof per triggered adaptive attack until its end; the
relay applies them to the telemetry it forwards. A ``context_forge`` makes the
relay return an *extra* message to publish (:attr:`Outgoing.extra`, key +
payload): the functional core only says what to publish, the shell publishes it.

Message authentication (:mod:`tod_common.secoc`): the relay holds no keys by default and
forwards what it does not change byte for byte, so the authenticator the operator or the
vehicle made still verifies downstream (the tag binds the vehicle and the stream family,
not the literal key of the hop); whatever it rewrites keeps the original authenticator
and fails verification. With an ``insider`` keyring (an attacker who extracted the
symmetric keys of a vehicle or of the operator's link) it re-signs every command and
telemetry sample it modifies under the key id and epoch they carried, so that only
physics and context can reveal the attack. It never holds the Ed25519 signing keys: its
forged context events carry no authenticator.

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
from tod_common.keyring import Keyring
from tod_common.secoc import resign
from tod_mitm_proxy.adaptive import (
    SPOOF_GRACE_S,
    ReplayRecorder,
    TelemetryPlan,
    TelemetrySpoof,
    apply_spoofs,
    forged_event,
    plan_spoofs,
    start_spoof,
)
from tod_mitm_proxy.attacks import SPOOF_PROFILES, AttackEngine, AttackSpec, AttackState
from tod_mitm_proxy.stealth import Rewrite, StealthRewriter
from tod_proto import codec, keys, tod_pb2

#: Rejection reasons of the relay on top of :data:`tod_proto.codec.REASONS` (bounded label set).
RELAY_REASONS = ("overflow",)
#: Why a vehicle left the relay's table (label values of ``tod_mitm_vehicles_evicted_total``).
EVICTION_REASONS = ("idle", "capacity")
#: A vehicle not heard from for this long (monotonic wall seconds) is forgotten.
DEFAULT_IDLE_S = 60.0
#: Labels of ``tod_mitm_spoofed_messages_total{kind}``: telemetry samples rewritten by each adaptive
#: spoof, and forged context events.
SPOOF_KINDS = ("health", "config", "replay", "context")

#: A vehicle's spoofs (an alias: AttackController has a method called ``list``).
Spoofs = list[TelemetrySpoof]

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
    #: Adaptive profiles: telemetry samples this attack's spoof rewrote, and messages it forged.
    spoofed: int = 0
    forged: int = 0

    @property
    def id(self) -> str:
        assert self.spec.id is not None
        return self.spec.id

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "vehicle_id": self.spec.vehicle_id,
            "profile": self.spec.profile,
            "channel": self.spec.channel,
            "state": self.state.value,
            "t_start": self.t_start,
            "t_end": self.t_end,
            "stealth": self.spec.stealth,
            "modified": self.modified,
            "spoofed": self.spoofed,
            "forged": self.forged,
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
    #: The pedals as sent and as delivered (they differ only under a pedal-channel attack).
    accel_pct: float = 0.0
    accel_hat_pct: float = 0.0
    brake_pct: float = 0.0
    brake_hat_pct: float = 0.0


@dataclass(frozen=True, slots=True)
class TelemetryResult:
    """What the attacks do to one telemetry sample (:meth:`AttackController.on_telemetry_sample`)."""

    #: The stealth rewriting of the echo and feedback (None: the vehicle has no stealth state).
    rewrite: Rewrite | None
    #: The adaptive spoofs (None: none active).
    plan: TelemetryPlan | None


def _view(e: AttackEngine) -> AttackView:
    return AttackView(e.spec, e.state, e.t_start, e.t_end, e.samples_modified, e.telemetry_spoofed, e.forged)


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
        #: Armed replay attacks' recordings, by vehicle; triggered adaptive attacks' spoofs, by vehicle.
        self._recorders: dict[str, dict[str, ReplayRecorder]] = {}
        self._spoofs: dict[str, Spoofs] = {}
        #: Context events forged so far per vehicle (the header seq of the next one); bounded like _spoofs.
        self._forged_seq: dict[str, int] = {}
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
            if spec.profile == "replay":
                self._recorders.setdefault(spec.vehicle_id, {})[spec.id] = ReplayRecorder(
                    spec.duration_s + spec.hold_s)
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
            self._drop_spoof(e)
            return _view(e)

    def stop_all(self) -> list[AttackView]:
        with self._lock:
            engines = list(self._live.values())
            for e in engines:
                e.stop()
                self._retire(e)
                self._drop_spoof(e)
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

    def has_telemetry_state(self, vehicle_id: str) -> bool:
        """Whether the vehicle's telemetry must go through :meth:`on_telemetry_sample` (stealth state,
        an armed replay recording or an adaptive spoof); dict lookups, a stale answer is harmless."""
        return vehicle_id in self._stealth or vehicle_id in self._spoofs or vehicle_id in self._recorders

    def spoofing_vehicles(self) -> int:
        return len(self._spoofs)

    def stealth_vehicles(self) -> int:
        return len(self._stealth)

    def forget_vehicle(self, vehicle_id: str) -> None:
        """The relay forgot an idle vehicle: drop its stealth state unless a live stealth attack needs it,
        and the spoofs of its finished attacks (their hold).

        Live attacks (armed or active, with their replay recording and spoof) are kept whatever happens
        to the vehicle.
        """
        with self._lock:
            if vehicle_id in self._stealth and not any(e.spec.stealth for e in self._by_vehicle.get(vehicle_id, ())):
                del self._stealth[vehicle_id]
            spoofs = self._spoofs.get(vehicle_id)
            if spoofs is not None:  # a live attack's spoof is kept, like the attack
                spoofs[:] = [s for s in spoofs if not s.engine.finished]
                if not spoofs:
                    del self._spoofs[vehicle_id]
            if vehicle_id not in self._spoofs:
                self._forged_seq.pop(vehicle_id, None)

    # -- data path ------------------------------------------------------------

    def on_command(self, vehicle_id: str, seq: int, t_sim: float, alpha_deg: float,
                   accel_pct: float = 0.0, brake_pct: float = 0.0) -> CommandResult:
        """Run one operator command through the vehicle's attacks (in start order)."""
        with self._lock:
            spoofs = self._spoofs.get(vehicle_id)
            if spoofs is not None:
                self._expire_spoofs(vehicle_id, spoofs, t_sim - SPOOF_GRACE_S)
            engines = self._by_vehicle.get(vehicle_id)
            if not engines:
                self.forwarded += 1
                return CommandResult(alpha_deg, alpha_deg, False, accel_pct=accel_pct, accel_hat_pct=accel_pct,
                                     brake_pct=brake_pct, brake_hat_pct=brake_pct)
            alpha, acc, brk = alpha_deg, accel_pct, brake_pct
            ids: list[str] = []
            started: list[str] = []
            finished: list[str] = []
            hide_sw = hide_acc = hide_brk = False
            for e in list(engines):
                was = e.state
                r = e.apply_command(t_sim, alpha, acc, brk)
                aid = e.spec.id or ""
                if was is AttackState.ARMED and e.state is not AttackState.ARMED:
                    started.append(aid)
                    if e.spec.profile in SPOOF_PROFILES and e.state is AttackState.ACTIVE:
                        self._start_spoof(e)
                if r.active:
                    ids.append(aid)
                    if e.spec.stealth:
                        ch = e.spec.channel
                        hide_sw = hide_sw or ch == "steering"
                        hide_acc = hide_acc or ch == "accelerator"
                        hide_brk = hide_brk or ch == "brake"
                    alpha, acc, brk = r.steering_wheel_deg, r.accelerator_pct, r.brake_pct
                if e.finished:
                    finished.append(aid)
                    self._retire(e)
            modified = bool(ids)
            if modified:
                self.modified += 1
                if hide_sw or hide_acc or hide_brk:
                    rw = self._stealth.get(vehicle_id)
                    if rw is None:
                        rw = self._stealth[vehicle_id] = StealthRewriter()
                    rw.record(seq, alpha_deg, alpha, steering=hide_sw,
                              accel_pct=(accel_pct, acc) if hide_acc else None,
                              brake_pct=(brake_pct, brk) if hide_brk else None)
            else:
                self.forwarded += 1
            return CommandResult(alpha_deg, alpha, modified, tuple(ids), tuple(started), tuple(finished),
                                 accel_pct, acc, brake_pct, brk)

    def on_telemetry(
        self, vehicle_id: str, t_sim: float, echo_seq: int, echo_sw_deg: float, feedback_sw_deg: float
    ) -> Rewrite | None:
        """Stealth rewriting of one telemetry sample's steering; None when the vehicle has no stealth state
        (the relay uses :meth:`on_telemetry_sample`, which also runs the pedals and the adaptive spoofs)."""
        with self._lock:
            return self._stealth_rewrite(vehicle_id, t_sim, echo_seq, echo_sw_deg, feedback_sw_deg, 0.0, 0.0)

    def on_telemetry_sample(self, vehicle_id: str, tel: tod_pb2.Telemetry, payload: bytes) -> TelemetryResult:
        """One validated raw telemetry sample (``payload`` its bytes): recorded for the vehicle's armed
        replay attacks, then the stealth rewriting and the plan of the active adaptive spoofs."""
        t_sim = tel.header.t_sim
        with self._lock:
            recorders = self._recorders.get(vehicle_id)
            if recorders is not None:
                for rec in recorders.values():
                    rec.add(t_sim, payload)
            rw = self._stealth_rewrite(vehicle_id, t_sim, tel.echo.seq, tel.echo.steering_wheel_deg,
                                       tel.steering_wheel_deg, tel.accelerator_pct, tel.brake_pct)
            plan = None
            spoofs = self._spoofs.get(vehicle_id)
            if spoofs is not None:
                plan = plan_spoofs(spoofs, t_sim, self._forged_seq.get(vehicle_id, 0))
                if plan.forge:
                    self._forged_seq[vehicle_id] = self._forged_seq.get(vehicle_id, 0) + len(plan.forge)
                if plan.rewrites and not (rw is not None and rw.changed):
                    self.telemetry_rewritten += 1
                self._expire_spoofs(vehicle_id, spoofs, t_sim)
            return TelemetryResult(rw, plan)

    def _stealth_rewrite(self, vehicle_id: str, t_sim: float, echo_seq: int, echo_sw_deg: float,
                         feedback_sw_deg: float, feedback_accel_pct: float, feedback_brake_pct: float
                         ) -> Rewrite | None:
        """The stealth rewriting of one sample (lock held)."""
        rw = self._stealth.get(vehicle_id)
        if rw is None:
            return None
        out = rw.rewrite(t_sim, echo_seq, echo_sw_deg, feedback_sw_deg, feedback_accel_pct=feedback_accel_pct,
                         feedback_brake_pct=feedback_brake_pct)
        if out.changed:
            self.telemetry_rewritten += 1
        elif rw.idle and not any(e.spec.stealth for e in self._by_vehicle.get(vehicle_id, ())):
            del self._stealth[vehicle_id]
        return out

    def _start_spoof(self, e: AttackEngine) -> None:
        """An adaptive attack has just triggered: its spoof starts (lock held)."""
        vid, aid = e.spec.vehicle_id, e.spec.id or ""
        recorders = self._recorders.get(vid)
        rec = recorders.pop(aid, None) if recorders is not None else None
        if recorders is not None and not recorders:
            del self._recorders[vid]
        self._spoofs.setdefault(vid, []).append(start_spoof(e, rec))

    def _expire_spoofs(self, vehicle_id: str, spoofs: Spoofs, t_sim: float) -> None:
        """Drop the spoofs that ended before ``t_sim`` (lock held)."""
        if any(s.expired(t_sim) for s in spoofs):
            spoofs[:] = [s for s in spoofs if not s.expired(t_sim)]
            if not spoofs:
                del self._spoofs[vehicle_id]

    def _drop_spoof(self, e: AttackEngine) -> None:
        """A stopped attack spoofs nothing more (lock held)."""
        vid = e.spec.vehicle_id
        spoofs = self._spoofs.get(vid)
        if spoofs is not None:
            spoofs[:] = [s for s in spoofs if s.engine is not e]
            if not spoofs:
                del self._spoofs[vid]

    def _retire(self, e: AttackEngine) -> None:
        """Move a finished engine from the live set to the bounded history (lock held)."""
        aid = e.spec.id or ""
        self._live.pop(aid, None)
        recorders = self._recorders.get(e.spec.vehicle_id)
        if recorders is not None:
            recorders.pop(aid, None)
            if not recorders:
                del self._recorders[e.spec.vehicle_id]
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
class Publish:
    """An extra message the shell must publish (e.g. a forged ContextEvent on ``tod/<v>/context``)."""

    key: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class Outgoing:
    """A sample to publish, plus the extra messages to publish after it (in order)."""

    key: str
    payload: bytes
    modified: bool
    extra: tuple[Publish, ...] = ()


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
        self.spoofed = Counter(
            "tod_mitm_spoofed_messages", "Adaptive attacks: telemetry samples spoofed (health, config, replay) "
            "and context events forged (context), by kind", ["kind"], registry=registry
        )
        for k in SPOOF_KINDS:
            self.spoofed.labels(kind=k)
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
        self.resigned = Counter(
            "tod_mitm_resigned_messages", "Insider: modified messages re-signed with the held keys, by stream",
            ["stream"], registry=registry)
        for st in ("cmd", "telemetry"):
            self.resigned.labels(stream=st)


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
        insider: Keyring | None = None,
    ) -> None:
        """``insider``: the symmetric keys to re-sign modified commands and telemetry with (None: the relay
        holds no keys and what it rewrites fails verification downstream)."""
        self.controller = controller
        self.insider = insider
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
        res = self.controller.on_command(vid, cmd.header.seq, cmd.header.t_sim, cmd.steering_wheel_deg,
                                         cmd.accelerator_pct, cmd.brake_pct)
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
        pedals = res.accel_hat_pct != res.accel_pct or res.brake_hat_pct != res.brake_pct
        if pedals:
            cmd.accelerator_pct = res.accel_hat_pct
            cmd.brake_pct = res.brake_hat_pct
        self.metrics.commands.labels(result="modified").inc()
        if log_info:
            entry: dict[str, Any] = {
                "event": "command_modified",
                "attack_id": ",".join(res.attack_ids),
                "vehicle_id": vid,
                "seq": cmd.header.seq,
                "t_sim": cmd.header.t_sim,
                "alpha_deg": res.alpha_deg,
                "alpha_hat_deg": res.alpha_hat_deg,
            }
            if pedals:
                entry.update(accel_pct=res.accel_pct, accel_hat_pct=res.accel_hat_pct, brake_pct=res.brake_pct,
                             brake_hat_pct=res.brake_hat_pct)
            self._log.info(json.dumps(entry))
        if self.insider is not None and resign(self.insider, cmd, keys.CMD_VEHICLE):
            self.metrics.resigned.labels(stream="cmd").inc()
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
        if not self.controller.has_telemetry_state(vid):
            self.metrics.telemetry.labels(result="forwarded").inc()
            return Outgoing(out_key, payload, False)
        res = self.controller.on_telemetry_sample(vid, tel, payload)
        rw, plan = res.rewrite, res.plan
        extra = self._forge(vid, tel, plan) if plan is not None and plan.forge else ()
        if not (rw is not None and rw.changed) and (plan is None or not plan.rewrites):
            self.metrics.telemetry.labels(result="forwarded").inc()
            return Outgoing(out_key, payload, False, extra)
        if rw is not None and rw.changed:
            tel.echo.steering_wheel_deg = rw.echo_sw_deg
            tel.steering_wheel_deg = rw.feedback_sw_deg
            if rw.echo_accel_pct is not None and rw.feedback_accel_pct is not None:
                tel.echo.accelerator_pct = rw.echo_accel_pct
                tel.accelerator_pct = rw.feedback_accel_pct
            if rw.echo_brake_pct is not None and rw.feedback_brake_pct is not None:
                tel.echo.brake_pct = rw.echo_brake_pct
                tel.brake_pct = rw.feedback_brake_pct
        if plan is not None and plan.rewrites:
            tel = apply_spoofs(tel, plan)
            for kind in self._spoof_kinds(plan):
                self.metrics.spoofed.labels(kind=kind).inc()
        self.metrics.telemetry.labels(result="rewritten").inc()
        if self.insider is not None and resign(self.insider, tel, keys.TELEMETRY):
            self.metrics.resigned.labels(stream="telemetry").inc()
        return Outgoing(out_key, tel.SerializeToString(), True, extra)

    @staticmethod
    def _spoof_kinds(plan: TelemetryPlan) -> list[str]:
        kinds = []
        if plan.replay is not None:
            kinds.append("replay")
        if plan.faults:
            kinds.append("health")
        if plan.config is not None:
            kinds.append("config")
        return kinds

    def _forge(self, vid: str, tel: tod_pb2.Telemetry, plan: TelemetryPlan) -> tuple[Publish, ...]:
        """The forged context events of ``plan`` around the live sample ``tel`` (before any rewriting)."""
        key = keys.vehicle_key(vid, keys.CONTEXT)
        out = []
        for order in plan.forge:
            ev = forged_event(vid, order, tel)
            out.append(Publish(key, ev.SerializeToString()))
            self.metrics.spoofed.labels(kind="context").inc()
            if self._log.isEnabledFor(logging.INFO):
                self._log.info(json.dumps({"event": "context_forged", "attack_id": order.attack_id, "vehicle_id": vid,
                                           "event_id": ev.event_id, "kind": order.kind, "t_sim": tel.header.t_sim}))
        return tuple(out)

    def reject_overflow(self, stream: str) -> None:
        """Called by the Zenoh shell when its inbox is full (must not block)."""
        self.metrics.rejected.reject("overflow", stream)
