"""What may excuse an anomaly, per alert kind, and only from evidence the attacker cannot write alone (pure).

Threat model (DESIGN §5): the man in the middle writes every unauthenticated byte,
and an insider holding a vehicle's keys writes its telemetry. So an excuse counts
only when it comes from a source that can be trusted for it:

- **context** (a dynamic driving factor: closure, detour, emergency vehicle, weather)
  counts only when the event was authenticated and published by an operator or
  infrastructure publisher (:data:`EXCUSING_ROLES`). Any other event is kept
  (:class:`Factors` of untrusted events, bounded) and counted, and an alert it would
  have suppressed says so in its evidence ("ignored unauthenticated context event <id>").
- **health** (the vehicle's own report) counts only when the telemetry carrying it
  was authenticated *and* the report is physically plausible (:func:`health_excuse`):
  each fault must be one the detector can check against what it sees itself, and the
  check must hold. An unknown fault cannot be checked, so it never excuses.
- **earlier deviation** (lateness explained by a wrong maneuver or off-route excursion
  the detector itself observed earlier) is the detector's own evidence.

Which excuses an alert kind admits is :data:`EXCUSES`, explicit: health excuses route
checks only, context excuses route checks and the turn signature (a detour legitimately
changes the maneuver at an intersection), nothing excuses the residual (no context
explains a vehicle that does not follow its operator's command) or integrity alerts.
:func:`decide` applies them in the order context, health, earlier deviation and
returns the reason (naming the factor and its publisher role, or the health report)
plus audit notes on every excuse it ignored.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum

from tod_detector.model import AlertKind

MAX_FACTORS_PER_VEHICLE = 256
#: Untrusted (unauthenticated / wrong role) context events kept per vehicle for audit (attacker-controlled: small).
MAX_UNTRUSTED_FACTORS_PER_VEHICLE = 32
#: Publisher roles whose authenticated context events may excuse an anomaly.
EXCUSING_ROLES = frozenset({"operator", "infrastructure"})

#: The faults the detector can check against its own observations (the vehicle-sim's failsafe).
COMMAND_TIMEOUT_FAULT = "command_timeout"
#: Operator commands and echo advances newer than this (sim s) contradict a command-timeout claim.
COMMAND_FRESH_S = 0.5
#: A vehicle in its command-timeout failsafe brakes: a speed rise above this since the claim began contradicts it.
FAILSAFE_SPEED_RISE_MPS = 0.5


class Excuse(StrEnum):
    CONTEXT = "context"
    HEALTH = "health"
    EARLIER_DEVIATION = "earlier_deviation"


_ROUTE = frozenset({Excuse.CONTEXT, Excuse.HEALTH})
#: The excuses each alert kind admits (a kind not listed admits none).
EXCUSES: Mapping[AlertKind, frozenset[Excuse]] = {
    AlertKind.ROUTE_WRONG_MANEUVER: _ROUTE,
    AlertKind.ROUTE_OFF_ROUTE: _ROUTE,
    AlertKind.ROUTE_TIME_WINDOW: _ROUTE | {Excuse.EARLIER_DEVIATION},
    AlertKind.PHYSICS_TURN_SIGNATURE: frozenset({Excuse.CONTEXT}),
    AlertKind.PHYSICS_RESIDUAL: frozenset(),
}


def allowed(kind: AlertKind) -> frozenset[Excuse]:
    return EXCUSES.get(kind, frozenset())


@dataclass(frozen=True, slots=True)
class Factor:
    event_id: str
    kind: str  # road_closure, detour, emergency_vehicle, weather
    intersection_id: str
    x: float
    y: float
    radius_m: float
    t_start: float
    t_end: float  # math.inf = until cancelled
    description: str
    #: who published it: an authenticated role, or None when the event was not authenticated
    publisher_role: str | None = None

    def covers(self, x: float, y: float, t_sim: float, intersection_id: str | None) -> bool:
        if not self.t_start <= t_sim <= self.t_end:
            return False
        if intersection_id and self.intersection_id and intersection_id == self.intersection_id:
            return True
        return math.hypot(x - self.x, y - self.y) <= self.radius_m

    @property
    def trusted(self) -> bool:
        return self.publisher_role in EXCUSING_ROLES

    @property
    def source(self) -> str:
        """How it was published, for reasons and audit notes."""
        if self.publisher_role is None:
            return "unauthenticated"
        return f"from {self.publisher_role}"


class Factors:
    """The active and past factors of one vehicle (bounded; oldest dropped first)."""

    def __init__(self, limit: int = MAX_FACTORS_PER_VEHICLE) -> None:
        self._by_id: dict[str, Factor] = {}
        self.limit = limit

    def add(self, f: Factor) -> None:
        self._by_id.pop(f.event_id, None)
        self._by_id[f.event_id] = f
        while len(self._by_id) > self.limit:
            self._by_id.pop(next(iter(self._by_id)))

    def cancel(self, event_id: str, t_sim: float) -> None:
        f = self._by_id.get(event_id)
        if f is not None and f.t_end > t_sim:
            self._by_id[event_id] = Factor(f.event_id, f.kind, f.intersection_id, f.x, f.y, f.radius_m,
                                           f.t_start, max(t_sim, f.t_start), f.description, f.publisher_role)

    def excuse(self, x: float, y: float, t_sim: float, intersection_id: str | None) -> Factor | None:
        for f in self._by_id.values():
            if f.covers(x, y, t_sim, intersection_id):
                return f
        return None

    def __len__(self) -> int:
        return len(self._by_id)


# -- health ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class HealthReport:
    """The vehicle's last health report as the detector received it."""

    status: str  # ok, degraded, fault, unknown (unspecified: treated as ok, excuses nothing)
    faults: tuple[str, ...] = ()
    authenticated: bool = False

    def describe(self) -> str:
        return f"vehicle health {self.status}" + (f" ({', '.join(self.faults)})" if self.faults else "")


@dataclass(frozen=True, slots=True)
class CommandEvidence:
    """What the detector saw itself that bears on a command-timeout claim (sim times)."""

    t_sim: float  # the telemetry sample the report came in
    last_operator_cmd_t: float | None = None  # t_sim of the newest operator command seen (cmd/operator)
    last_echo_advance_t: float | None = None  # t_sim of the last sample whose echo seq advanced
    speed_rise_mps: float = 0.0  # speed now minus speed when the current claim began


def _fault_check(fault: str, ev: CommandEvidence) -> str | None:
    """Why ``fault`` is implausible given the evidence, or None when it is plausible."""
    if fault != COMMAND_TIMEOUT_FAULT:
        return "unknown fault, cannot be checked"
    fresh_cmd = ev.last_operator_cmd_t is not None and ev.t_sim - ev.last_operator_cmd_t <= COMMAND_FRESH_S
    echo_moving = ev.last_echo_advance_t is not None and ev.t_sim - ev.last_echo_advance_t <= COMMAND_FRESH_S
    if fresh_cmd and echo_moving:
        return "the detector sees fresh operator commands and the vehicle's echo seq advancing"
    if ev.speed_rise_mps > FAILSAFE_SPEED_RISE_MPS:
        return f"the vehicle sped up by {ev.speed_rise_mps:.1f} m/s while claiming its braking failsafe"
    return None


def health_excuse(report: HealthReport, ev: CommandEvidence) -> tuple[str | None, str | None]:
    """(the suppression reason when the report excuses, else None; an audit note when it was refused).

    Excuses only a non-ok report in authenticated telemetry whose every fault is plausible."""
    if report.status in ("ok", "unknown"):
        return None, None
    what = report.describe()
    if not report.authenticated:
        return None, f"ignored {what}: not in authenticated telemetry"
    if not report.faults:
        return None, f"ignored {what}: no fault named, cannot be checked"
    for f in report.faults:
        why = _fault_check(f, ev)
        if why is not None:
            return None, f"ignored {what}: {f} implausible ({why})"
    return f"{what}, authenticated and plausible", None


# -- the decision ----------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Decision:
    reason: str | None  # None: the alert fires
    notes: tuple[str, ...] = ()  # excuses seen but not accepted (for the alert's evidence)


def decide(kind: AlertKind, *, factor: Factor | None = None, untrusted: Factor | None = None,
           health: tuple[str | None, str | None] = (None, None), health_status: str = "ok",
           earlier_deviation: str | None = None) -> Decision:
    """Whether an anomaly of ``kind`` is suppressed, and why (pure).

    ``factor``: a trusted factor covering it; ``untrusted``: an untrusted one covering it; ``health``:
    :func:`health_excuse`'s result; ``health_status``: the reported status (for notes on kinds health
    cannot excuse); ``earlier_deviation``: the earlier deviation that explains lateness, if any."""
    ok = allowed(kind)
    notes: list[str] = []
    reason: str | None = None
    if untrusted is not None:
        notes.append(f"ignored {untrusted.source} context event {untrusted.event_id}")
    if factor is not None:
        if Excuse.CONTEXT in ok:
            reason = (f"dynamic factor {factor.kind} {factor.event_id} ({factor.source}) active: "
                      f"{factor.description}").strip()
        else:
            notes.append(f"context event {factor.event_id} is not an excuse for {kind}")
    h_reason, h_note = health
    if Excuse.HEALTH in ok:
        if h_note is not None:
            notes.append(h_note)
        if reason is None and h_reason is not None:
            reason = h_reason
    elif health_status not in ("ok", "unknown"):
        notes.append(f"vehicle health {health_status} is not an excuse for {kind}")
    if reason is None and earlier_deviation is not None and Excuse.EARLIER_DEVIATION in ok:
        reason = f"delay explained by the earlier deviation at {earlier_deviation}"
    return Decision(reason, tuple(notes))
