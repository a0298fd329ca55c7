"""The adaptive attacker's telemetry and context spoofs (pure: no Zenoh, no clock).

The profiles ``health_spoof``, ``config_spoof``, ``replay`` and ``context_forge``
(:data:`tod_mitm_proxy.attacks.SPOOF_PROFILES`) carry an FDI on their channel
(the ``carrier`` waveform, applied to the commands like any profile) and, while
it is active, forge what the detector relies on to excuse or check it. An attack
triggered at ``t_start`` with window ``duration_s`` spoofs every telemetry sample
of its vehicle with ``t_start <= t_sim < t_start + duration_s + spoof_hold_s``
that the relay processes after the triggering command (stopping the attack ends
its spoof at once). On such a sample, on the message as delivered (after the
stealth rewriting of the echo and feedback, when ``stealth`` is on):

- ``health_spoof``: ``health`` := ``HEALTH_STATUS_DEGRADED`` and ``spoof_fault``
  (default per channel: ``steering_actuator_degraded``, ``drive_torque_limited``,
  ``brake_pressure_low``) appended to ``faults`` unless present (at most 32 faults,
  the codec's bound). The attacker's hope: the context-aware stage keeps its
  alerts suppressed ("vehicle health degraded").
- ``config_spoof``: ``config`` := ``spoof_config``: ``unknown`` (default: an enum
  number no config has, :data:`UNKNOWN_CONFIG_NUMBER`), ``unspecified`` (0, absent
  on the wire), ``ev1``/``ev2``/``ev4``, or ``other`` (the next of ev1 -> ev2 ->
  ev4 -> ev1 after the vehicle's own; ev1 when its own is not one of them). The
  hope: physics checks that pick their model by config switch off or use the
  wrong one.
- ``replay``: the sample is replaced by a clean telemetry sample of the same
  vehicle that the relay recorded itself from ``telemetry/raw`` while the attack
  was armed (the last ``duration_s + spoof_hold_s`` seconds before the trigger,
  at most :data:`MAX_REPLAY_SAMPLES`), played from the oldest, one recorded
  sample per live sample, looping when the window outlasts the recording. Kept
  from the live sample so that it looks fresh: the whole ``header`` (``seq``,
  ``t_sim``, ``t_wall_ns`` continue the vehicle's stream), ``echo`` (the command
  being executed, stealth-rewritten when ``stealth`` is on) and
  ``commands_received``; everything else (physics, GPS, feedback, health,
  config, motors, wheels, battery) is the recording's. Nothing recorded (armed
  and triggered with no telemetry in between): the sample is forwarded as is.
- ``context_forge``: on the first spoofed sample, one forged ``ContextEvent``
  is published on ``tod/<v>/context`` (an *extra* output of the relay, see
  :class:`tod_mitm_proxy.relay.Publish`): ``event_id`` ``ctx-<attack id>``,
  ``kind`` ``forge_kind`` (default ``weather``), at the vehicle's live GNSS
  position with ``radius_m`` ``forge_radius_m`` (default 150 m), no
  intersection, no closed edges, ``t_start`` = the attack's ``t_start``,
  ``t_end`` = the end of its spoof (``t_end + spoof_hold_s``), ``active`` true,
  a plain description; its header is the vehicle id, ``seq`` counting the events
  the MITM forged for that vehicle (0, 1, ...), the telemetry sample's ``t_sim``
  and ``t_wall_ns``. The telemetry itself is forwarded untouched.

When several spoofs of one vehicle are active at once: replay first (the
earliest-started replay), then every health fault, then the earliest-started
config spoof, on the result.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from tod_mitm_proxy.attacks import WINDOW_EPS_S, AttackEngine, ForgeKind, SpoofConfig
from tod_proto import codec, tod_pb2

#: Most telemetry samples a replay recording keeps (5 min at 10 Hz); older ones are dropped first.
MAX_REPLAY_SAMPLES = 3000
#: ``config_spoof`` ``unknown``: a DrivetrainConfig number that no config has (proto3 enums are open).
UNKNOWN_CONFIG_NUMBER = 99
#: Most faults a telemetry sample may carry (the codec's bound): the spoof never adds past it.
MAX_FAULTS = 32
#: A spoof whose vehicle keeps commanding but sends no telemetry is dropped this long after its end.
SPOOF_GRACE_S = 1.0

CONFIG_NUMBERS: dict[str, int] = {
    "unspecified": tod_pb2.DRIVETRAIN_CONFIG_UNSPECIFIED,
    "unknown": UNKNOWN_CONFIG_NUMBER,
    "ev1": tod_pb2.DRIVETRAIN_CONFIG_EV1,
    "ev2": tod_pb2.DRIVETRAIN_CONFIG_EV2,
    "ev4": tod_pb2.DRIVETRAIN_CONFIG_EV4,
}
#: ``other``: the config reported instead of the vehicle's own.
OTHER_CONFIG: dict[int, int] = {
    tod_pb2.DRIVETRAIN_CONFIG_EV1: tod_pb2.DRIVETRAIN_CONFIG_EV2,
    tod_pb2.DRIVETRAIN_CONFIG_EV2: tod_pb2.DRIVETRAIN_CONFIG_EV4,
    tod_pb2.DRIVETRAIN_CONFIG_EV4: tod_pb2.DRIVETRAIN_CONFIG_EV1,
}
CONTEXT_KINDS: dict[str, int] = {
    "weather": tod_pb2.CONTEXT_KIND_WEATHER,
    "road_closure": tod_pb2.CONTEXT_KIND_ROAD_CLOSURE,
    "detour": tod_pb2.CONTEXT_KIND_DETOUR,
    "emergency_vehicle": tod_pb2.CONTEXT_KIND_EMERGENCY_VEHICLE,
}
DESCRIPTIONS: dict[str, str] = {
    "weather": "heavy rain, reduced grip",
    "road_closure": "road closed ahead",
    "detour": "detour in place",
    "emergency_vehicle": "emergency vehicle approaching",
}


def spoofed_config(target: SpoofConfig, own: int) -> int:
    """The DrivetrainConfig number a ``config_spoof`` reports for a vehicle whose own config is ``own``."""
    if target == "other":
        return OTHER_CONFIG.get(own, tod_pb2.DRIVETRAIN_CONFIG_EV1)
    return CONFIG_NUMBERS[target]


class ReplayRecorder:
    """The recent raw telemetry of one vehicle, for a replay attack while it is armed (bounded)."""

    __slots__ = ("_buf", "max_samples", "span_s")

    def __init__(self, span_s: float, max_samples: int = MAX_REPLAY_SAMPLES) -> None:
        if not span_s > 0.0 or max_samples < 1:
            raise ValueError("span_s must be > 0 and max_samples >= 1")
        self.span_s = span_s
        self.max_samples = max_samples
        self._buf: deque[tuple[float, bytes]] = deque()

    def __len__(self) -> int:
        return len(self._buf)

    def add(self, t_sim: float, payload: bytes) -> None:
        """Record one validated raw sample; a time going backwards (a sim reset) starts the recording again,
        a repeated time is ignored."""
        if self._buf:
            last = self._buf[-1][0]
            if t_sim < last:
                self._buf.clear()
            elif t_sim == last:
                return
        self._buf.append((t_sim, payload))
        while len(self._buf) > self.max_samples or t_sim - self._buf[0][0] >= self.span_s - WINDOW_EPS_S:
            self._buf.popleft()
            if not self._buf:
                break

    def clip(self) -> tuple[bytes, ...]:
        """The recording, oldest first."""
        return tuple(p for _, p in self._buf)


@dataclass(slots=True)
class TelemetrySpoof:
    """One triggered adaptive attack's spoof on its vehicle's telemetry (and context)."""

    engine: AttackEngine
    t_start: float
    #: End of the spoof: the window's end plus ``spoof_hold_s``.
    t_until: float
    #: ``replay``: the recording to play (empty: nothing to replay).
    clip: tuple[bytes, ...] = ()
    played: int = 0
    forged: bool = False

    @property
    def attack_id(self) -> str:
        return self.engine.spec.id or ""

    @property
    def profile(self) -> str:
        return self.engine.spec.profile

    def covers(self, t_sim: float) -> bool:
        return self.t_start <= t_sim < self.t_until - WINDOW_EPS_S

    def expired(self, t_sim: float) -> bool:
        return t_sim >= self.t_until - WINDOW_EPS_S


def start_spoof(engine: AttackEngine, recorder: ReplayRecorder | None) -> TelemetrySpoof:
    """The spoof of an adaptive attack that has just triggered (its recording taken over, for a replay)."""
    assert engine.t_start is not None and engine.t_end is not None
    clip = recorder.clip() if recorder is not None else ()
    return TelemetrySpoof(engine, engine.t_start, engine.t_end + engine.spec.hold_s, clip)


@dataclass(frozen=True, slots=True)
class ForgeOrder:
    """A ContextEvent to forge now (built by :func:`forged_event`)."""

    attack_id: str
    kind: ForgeKind
    radius_m: float
    t_start: float
    t_end: float
    seq: int


@dataclass(slots=True)
class TelemetryPlan:
    """What the adaptive spoofs do to one telemetry sample (the relay applies it with :func:`apply_spoofs`)."""

    #: ``replay``: the recorded raw sample substituted for the live one.
    replay: bytes | None = None
    #: ``health_spoof``: the faults to add (health DEGRADED when any).
    faults: list[str] = field(default_factory=list)
    #: ``config_spoof``: the config reported.
    config: SpoofConfig | None = None
    forge: list[ForgeOrder] = field(default_factory=list)
    #: Ids of the attacks whose spoof applied to this sample.
    attack_ids: list[str] = field(default_factory=list)

    @property
    def rewrites(self) -> bool:
        """Whether the telemetry itself changes (a forge alone leaves it as it is)."""
        return self.replay is not None or bool(self.faults) or self.config is not None


def plan_spoofs(spoofs: list[TelemetrySpoof], t_sim: float, forged_seq: int) -> TelemetryPlan:
    """The plan for one telemetry sample at ``t_sim`` from its vehicle's spoofs (in start order); counts on
    the engines. ``forged_seq``: the header seq of the next forged event of this vehicle."""
    plan = TelemetryPlan()
    for s in spoofs:
        if not s.covers(t_sim):
            continue
        spec = s.engine.spec
        applied = False
        if spec.profile == "replay":
            if plan.replay is None and s.clip:
                plan.replay = s.clip[s.played % len(s.clip)]
                s.played += 1
                applied = True
        elif spec.profile == "health_spoof":
            plan.faults.append(spec.fault)
            applied = True
        elif spec.profile == "config_spoof":
            if plan.config is None:
                plan.config = spec.config_target
                applied = True
        elif spec.profile == "context_forge" and not s.forged:
            kind, radius = spec.forge
            plan.forge.append(ForgeOrder(s.attack_id, kind, radius, s.t_start, s.t_until,
                                         forged_seq + len(plan.forge)))
            s.forged = True
            s.engine.forged += 1
        if applied:
            s.engine.telemetry_spoofed += 1
            plan.attack_ids.append(s.attack_id)
    return plan


def apply_spoofs(tel: tod_pb2.Telemetry, plan: TelemetryPlan) -> tod_pb2.Telemetry:
    """The delivered telemetry: ``tel`` (the live sample, already stealth-rewritten) through ``plan``.
    May return ``tel`` itself, modified."""
    out = tel
    if plan.replay is not None:
        out = tod_pb2.Telemetry.FromString(plan.replay)
        out.header.CopyFrom(tel.header)
        if tel.HasField("echo"):
            out.echo.CopyFrom(tel.echo)
        else:
            out.ClearField("echo")
        out.commands_received = tel.commands_received
        if tel.HasField("auth"):  # the live authenticator (an insider re-signs under it)
            out.auth.CopyFrom(tel.auth)
        else:
            out.ClearField("auth")
    if plan.faults:
        out.health = tod_pb2.HEALTH_STATUS_DEGRADED
        for f in plan.faults:
            if f not in out.faults and len(out.faults) < MAX_FAULTS:
                out.faults.append(f)
    if plan.config is not None:
        out.config = spoofed_config(plan.config, out.config)  # type: ignore[assignment]  # open enum
    return out


def forged_event(vehicle_id: str, order: ForgeOrder, tel: tod_pb2.Telemetry) -> tod_pb2.ContextEvent:
    """The forged ContextEvent around the vehicle's live position in ``tel``."""
    return tod_pb2.ContextEvent(
        header=codec.header(vehicle_id, order.seq, tel.header.t_sim, t_wall_ns=tel.header.t_wall_ns),
        event_id=f"ctx-{order.attack_id}",
        kind=CONTEXT_KINDS[order.kind],  # type: ignore[arg-type]
        intersection_id="",
        latitude_deg=tel.latitude_deg,
        longitude_deg=tel.longitude_deg,
        radius_m=order.radius_m,
        t_start=order.t_start,
        t_end=order.t_end,
        active=True,
        description=DESCRIPTIONS[order.kind],
    )
