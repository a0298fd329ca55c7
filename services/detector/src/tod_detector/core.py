"""The detection core: per-vehicle state and the checks, fed with the shell's events (pure).

No I/O, no clock, no wire types: wall times come from the events (``t_wall_ns``) or are
passed in. The imperative shell (:mod:`tod_detector.service`) decodes and verifies samples,
hands their :mod:`tod_detector.events` (plain typed snapshots; a mission as its GeoJSON text)
to ``on_*`` and persists/publishes the :class:`NewAlert` objects returned.

Robustness contract:

- No event of a message that passes :func:`tod_proto.codec.decode` makes an ``on_*`` method
  raise (``on_mission``/``on_reference`` raise ``ValueError`` for a mission that is
  not usable, :class:`TooManyVehicles` when the vehicle cannot be admitted).
- Each check runs isolated (:data:`WHERE` names them): an exception inside one is
  reported as ``on_error(where, exc)`` and the other checks still run; alerts built
  before or after it are returned, never dropped.
- Per-vehicle state is bounded and evicted without lockouts: tracks are kept in
  least-recently-seen order; at ``max_vehicles`` the least recently seen vehicle
  idle for at least ``stale_after_s`` makes room for a new one (only vehicles seen
  within ``stale_after_s`` count against :class:`TooManyVehicles`); :meth:`sweep`
  only walks idle entries from the old end. An evicted vehicle's stale alert is
  never lost (the next ``on_*`` or :meth:`sweep` returns it).
- A stale-telemetry alert needs an established stream (``stale_min_samples``
  samples, or a mission), so one-message garbage ids raise none; it resolves
  when telemetry returns.
- Alert times are possible: wall times clamped to the store's range
  (:func:`wall`), a firing alert has no end, an end is never before its start.

Trust (issue 8, DESIGN §5: nothing an attacker can write alone may silence a check):

- Suppression: each alert kind admits only the excuses :data:`tod_detector.factors.EXCUSES`
  lists (health: route checks only; context: route checks and the turn signature; nothing
  excuses the residual or integrity alerts). A context event excuses only when it came
  authenticated from an ``operator`` or ``infrastructure`` publisher (``on_context``'s
  ``publisher_role``); others are kept per vehicle (bounded), counted in
  :attr:`DetectorCore.context_events`, and noted in the evidence of an alert they would have
  suppressed (``ignored_excuses``). A health report excuses only when it came in authenticated
  telemetry and is plausible (:func:`tod_detector.factors.health_excuse`).
- Authentication failures (``on_auth_failure``, and a rise of the vehicle's own
  ``commands_rejected_auth`` count in telemetry) open one ``integrity.auth_failure`` episode
  per vehicle: one firing alert (re-sent with its counts at most every ``AUTH_UPDATE_S``),
  resolved after ``AUTH_QUIET_S`` (monotonic) without a failure. A vehicle that has no
  established stream raises it only after ``stale_min_samples`` failures (one-message garbage
  ids raise none); every failure is counted (:attr:`DetectorCore.auth_failures_total`).
- Drivetrain: pinned per vehicle (:class:`tod_detector.integrity.ConfigPin`). An unknown report
  raises ``integrity.unknown_config``, a known one other than the pin ``integrity.config_change``
  (one alert per episode, resolved after ``CONFIG_QUIET_S`` of conforming reports, once the stream
  is established); the residual runs on the pinned model, or on the conservative default
  (:class:`tod_detector.physics_stage.PinnedResidual`) until a known config is pinned; the turn
  stage uses the pinned config and is off without one.
- Once a vehicle's operator stream has been seen authenticated, unauthenticated operator
  commands are ignored (counted in :attr:`DetectorCore.commands_ignored_unauthenticated`): they
  would otherwise overwrite the sent commands the echo and the residual are checked against.

Console (issue 10):

- :meth:`DetectorCore.mission` returns a vehicle's mission GeoJSON as received (the text is kept
  bounded, :data:`MAX_MISSION_KEEP_CHARS` per vehicle and :data:`MAX_MISSIONS_KEPT_CHARS` in total,
  parsed once on the first request; beyond the bounds, or when no text was handed in, the
  FeatureCollection is rebuilt from the parsed reference).
- ``physics.residual`` and ``physics.turn_signature`` alerts carry ``evidence["trace"]``: the last
  :data:`TRACE_SAMPLES` telemetry samples (~20 s at 10 Hz) of the signals that explain them
  (:data:`TRACE_SERIES`), from a fixed per-vehicle numpy ring (:class:`TraceRing`, only when a
  physics stage runs) freed with the vehicle.

State is keyed by vehicle id only, so vehicles can be partitioned across detector instances.
"""

from __future__ import annotations

import json
import logging
import math
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import numpy.typing as npt

from tod_common.badinput import Throttle
from tod_common.maneuver import Maneuver
from tod_common.seq import SeqTracker
from tod_detector.events import (
    CONFIG,
    CONFIG_UNSPECIFIED,
    CONTEXT_KIND,
    HEALTH,
    Command,
    CommandEcho,
    ContextEvent,
    Telemetry,
)
from tod_detector.factors import COMMAND_TIMEOUT_FAULT as TIMEOUT_FAULT
from tod_detector.factors import (
    EXCUSING_ROLES,
    MAX_UNTRUSTED_FACTORS_PER_VEHICLE,
    CommandEvidence,
    Decision,
    Factor,
    Factors,
    HealthReport,
    decide,
    health_excuse,
)
from tod_detector.integrity import (
    AUTH_QUIET_S,
    AuthEpisode,
    AuthFailures,
    CommandIntegrity,
    ConfigEpisode,
    ConfigPin,
    MismatchEpisode,
)
from tod_detector.model import AlertKind, AlertStatus, Location, NewAlert, Severity, fingerprint
from tod_detector.physics_stage import CONSERVATIVE, PinnedResidual, TurnSignatureStage, TurnVerdict
from tod_detector.physics_stage import GATE_M as TURN_GATE_M
from tod_detector.reference import Reference, parse_reference
from tod_detector.residual import ResidualCalibration, ResidualStep
from tod_detector.route_monitor import ManeuverObservation, OffRouteObservation, RouteMonitor, in_window
from tod_proto import codec

log = logging.getLogger("tod.detector.core")

#: The bounded ``where`` values passed to ``on_error``.
WHERE = ("seq", "state", "context", "check.integrity", "check.residual", "check.route", "check.turn_signature",
         "sweep")
ErrorHandler = Callable[[str, BaseException], None]

#: The bounded keys of :attr:`DetectorCore.context_events`.
CONTEXT_TRUST = ("trusted", "unauthenticated", "untrusted_role")
MANEUVER_WORDS = {Maneuver.STRAIGHT: "straight", Maneuver.LEFT: "left turn", Maneuver.RIGHT: "right turn",
                  Maneuver.UTURN: "U-turn"}


#: A residual episode closes (resolved) after this long without a CUSUM alarm (sim seconds).
RESIDUAL_QUIET_S = 3.0
#: A seq this far behind the last one seen restarts the stream's accounting (a publisher restart).
SEQ_RESTART_BACK = 1000
#: After the detector's own ingest dropped operator commands of a vehicle (overload), echoes of a seq it never saw
#: are not counted as unknown for this long (monotonic s): the command was shed here, not forged on the way.
SHED_GRACE_S = 2.0
#: A vehicle whose telemetry the shell shed (overload) is alerted stale at most this long after its last handled
#: sample (wall s): the overload's flapping stale alerts are not raised, a silent vehicle is still alerted.
SHED_STALE_MAX_S = 10.0


#: Largest number of features/intersections/route points of a usable reference, and its extent (m).
MAX_REFERENCE_POINTS = 100_000
MAX_REFERENCE_EXTENT_M = 1e8

#: Mission GeoJSON text kept per vehicle for :meth:`DetectorCore.mission`, and in total (characters).
MAX_MISSION_KEEP_CHARS = 256 * 1024
MAX_MISSIONS_KEPT_CHARS = 32 * 1024 * 1024

#: The alert trace (``evidence["trace"]``): samples kept per vehicle (~20 s at 10 Hz), the signals and
#: the decimals they are rounded to.
TRACE_SAMPLES = 200
TRACE_SERIES = ("residual_score", "cusum_over_h", "yaw_rate_meas_degps", "yaw_rate_pred_degps",
                "steering_sent_deg", "steering_echo_deg", "speed_mps")
TRACE_DECIMALS = (2, 3, 2, 2, 1, 1, 2)

_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)
_DEG = 180.0 / math.pi


class TooManyVehicles(Exception):
    """Every one of ``max_vehicles`` vehicles is active; the message is rejected (and counted) by the shell."""


def wall(t_wall_ns: int) -> datetime:
    """The UTC datetime of ``t_wall_ns``, clamped to 1970-01-01 .. 2200-01-01 (the codec's and the store's range)."""
    ns = min(max(t_wall_ns, 0), codec.T_WALL_NS_MAX)
    return _EPOCH + timedelta(microseconds=int(ns) // 1000)


def _loc(lat: float, lon: float) -> Location | None:
    """A Location, or None when the point is not a valid WGS-84 position (a rounding excess is clamped)."""
    if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90.000001 and abs(lon) <= 180.000001):
        return None
    return Location(lat=min(90.0, max(-90.0, lat)), lon=min(180.0, max(-180.0, lon)))


def check_reference(ref: Reference) -> None:
    """``ValueError`` unless the reference is usable by the core (finite, bounded geometry, valid origin).

    :func:`tod_detector.reference.parse_reference` output normally passes; this keeps the core's
    arithmetic safe whatever reference it is handed."""
    o = ref.origin
    if not (math.isfinite(o.lat) and math.isfinite(o.lon) and abs(o.lat) <= 89.0 and abs(o.lon) <= 180.0):
        raise ValueError("mission origin must be a finite position within +-89 deg latitude")
    xy = ref.route_xy
    if xy.ndim != 2 or xy.shape[1] != 2 or not 2 <= xy.shape[0] <= MAX_REFERENCE_POINTS:
        raise ValueError("mission route must have 2..100000 points")
    if not bool(np.all(np.abs(xy) <= MAX_REFERENCE_EXTENT_M)):  # also False for NaN
        raise ValueError("mission route has non-finite or too distant points")
    if len(ref.intersections) > MAX_REFERENCE_POINTS:
        raise ValueError("mission has too many intersections")
    for it in ref.intersections:
        if not (abs(it.x) <= MAX_REFERENCE_EXTENT_M and abs(it.y) <= MAX_REFERENCE_EXTENT_M
                and abs(it.lat) <= 90.0 and abs(it.lon) <= 180.0 and 0.0 <= it.eta_s <= codec.T_SIM_MAX
                and 0.0 <= it.window_s <= codec.T_SIM_MAX and math.isfinite(it.approach_heading)
                and 1 <= it.route_index < xy.shape[0]):
            raise ValueError(f"mission intersection {it.id[:64]!r} is out of range")


class TraceRing:
    """The last ``size`` samples of :data:`TRACE_SERIES` of one vehicle (a fixed numpy ring, no per-sample
    allocation beyond the row written)."""

    __slots__ = ("_buf", "_count", "_next")

    def __init__(self, size: int = TRACE_SAMPLES) -> None:
        self._buf: npt.NDArray[np.float64] = np.full((max(1, size), 1 + len(TRACE_SERIES)), np.nan)
        self._next = 0
        self._count = 0

    def __len__(self) -> int:
        return self._count

    @property
    def nbytes(self) -> int:
        return int(self._buf.nbytes)

    def add(self, row: tuple[float, ...]) -> None:
        """One sample: (t_sim, *the values of :data:`TRACE_SERIES`); NaN for a signal not available."""
        self._buf[self._next] = row
        self._next = (self._next + 1) % self._buf.shape[0]
        self._count = min(self._count + 1, self._buf.shape[0])

    def snapshot(self, threshold: dict[str, float] | None = None,
                 marks: dict[str, float] | None = None) -> dict[str, Any]:
        """``{"t_sim": [...], "series": {name: [...]}, "threshold": {...}, "marks": {...}}``, oldest first,
        rounded; a non-finite value is null, a series with no value at all is left out."""
        n, size = self._count, self._buf.shape[0]
        rows = self._buf[:n] if n < size else np.roll(self._buf, -self._next, axis=0)
        rows = rows[np.isfinite(rows[:, 0])]
        out: dict[str, Any] = {"t_sim": [round(x, 2) for x in rows[:, 0].tolist()], "series": {}}
        for j, (name, digits) in enumerate(zip(TRACE_SERIES, TRACE_DECIMALS, strict=True), start=1):
            col = rows[:, j]
            ok = np.isfinite(col)
            if not bool(ok.any()):
                continue
            out["series"][name] = [round(x, digits) if good else None
                                   for x, good in zip(col.tolist(), ok.tolist(), strict=True)]
        if threshold:
            out["threshold"] = {k: round(v, 3) for k, v in threshold.items()
                                if k in out["series"] and math.isfinite(v)}
        if marks:
            out["marks"] = {k: round(v, 2) for k, v in marks.items() if math.isfinite(v)}
        return out


def mission_from_reference(ref: Reference) -> dict[str, Any]:
    """The mission FeatureCollection rebuilt from a parsed reference (route and intersections; the
    properties the reference does not keep, such as the grid, are absent)."""
    o = ref.origin
    coords = [[round(lon, 8), round(lat, 8)] for lon, lat in (o.to_lonlat(x, y) for x, y in ref.route_xy.tolist())]
    feats: list[dict[str, Any]] = [{"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords},
                                    "properties": {"kind": "route", "mission_id": ref.mission_id,
                                                   "origin": {"lon": o.lon, "lat": o.lat}}}]
    for it in ref.intersections:
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [it.lon, it.lat]},
                      "properties": {"kind": "intersection", "id": it.id, "maneuver": str(it.maneuver),
                                     "eta_s": it.eta_s, "window_s": it.window_s, "route_index": it.route_index}})
    return {"type": "FeatureCollection", "properties": {"mission_id": ref.mission_id, "rebuilt": True},
            "features": feats}


class LogErrors:
    """The default ``on_error``: log each cause (where + exception type) once per interval, with a count."""

    def __init__(self, interval_s: float = 60.0) -> None:
        self._throttle = Throttle(interval_s)

    def __call__(self, where: str, exc: BaseException) -> None:
        now, held = self._throttle.admit(f"{where}:{type(exc).__qualname__}")
        if now:
            log.error("internal error in %s: %r%s", where, exc, f" (+{held} more since last report)" if held else "",
                      exc_info=(type(exc), exc, exc.__traceback__))


@dataclass
class LastTelemetry:
    t_sim: float
    t_wall_ns: int
    x: float
    y: float
    lat: float
    lon: float
    speed_mps: float
    heading_rad: float
    health: str
    faults: list[str]
    config: str
    authenticated: bool = False  # the sample came in authenticated telemetry


@dataclass
class VehicleTrack:
    vehicle_id: str
    ref: Reference | None = None
    monitor: RouteMonitor | None = None
    factors: Factors = field(default_factory=Factors)  # trusted context events (may excuse)
    untrusted: Factors = field(  # the others, kept for audit (never excuse)
        default_factory=lambda: Factors(MAX_UNTRUSTED_FACTORS_PER_VEHICLE))
    commands: CommandIntegrity = field(default_factory=CommandIntegrity)
    seqs: dict[str, SeqTracker] = field(default_factory=dict)
    last: LastTelemetry | None = None
    last_seen_mono: float = 0.0  # any message
    last_telemetry_mono: float = 0.0
    #: when the sweep last found its telemetry heard but shed by the detector's own queue (see :meth:`sweep`)
    shed_heard_mono: float = -math.inf
    telemetry_samples: int = 0
    stale: bool = False
    stale_alert: NewAlert | None = None  # the open stale alert, resolved when telemetry returns
    deviations: deque[tuple[float, str]] = field(  # (t_sim, what) for later lateness
        default_factory=lambda: deque(maxlen=MAX_DEVIATIONS))
    residual: PinnedResidual | None = None
    residual_episode: ResidualEpisode | None = None
    residual_episodes: int = 0
    residual_peak: float = 0.0  # highest CUSUM statistic relative to its threshold seen so far
    auth: AuthFailures = field(default_factory=AuthFailures)
    rejected_auth_last: int | None = None  # the vehicle's commands_rejected_auth last reported
    pin: ConfigPin = field(default_factory=ConfigPin)
    config_alerts: dict[str, NewAlert] = field(default_factory=dict)  # announced open config episodes
    ops_authenticated: bool = False  # an authenticated operator command was seen
    #: monotonic time the detector's own ingest last dropped one of the vehicle's operator commands (-inf: never)
    commands_shed_mono: float = -math.inf
    # what bears on a command-timeout claim (sim times), see tod_detector.factors.health_excuse
    last_operator_cmd_t: float | None = None
    last_echo_seq: int | None = None
    last_echo_advance_t: float | None = None
    claim_since_t: float | None = None
    claim_speed_min: float = 0.0
    trace: TraceRing | None = None  # the physics signals of the last ~20 s (when a physics stage runs)
    mission_text: str | None = None  # the mission GeoJSON as received, until first requested
    mission_chars: int = 0  # its length, counted against MAX_MISSIONS_KEPT_CHARS
    mission_doc: dict[str, Any] | None = None  # the parsed (or rebuilt) mission, once requested


#: Deviations remembered per vehicle (they explain later lateness).
MAX_DEVIATIONS = 256


@dataclass
class ResidualEpisode:
    number: int
    t_start: float
    t_last_alarm: float
    alarms: int
    peak_score: float


@dataclass(frozen=True)
class CoreConfig:
    max_vehicles: int = 1000
    idle_ttl_s: float = 300.0  # wall seconds without any message before a vehicle is forgotten
    stale_after_s: float = 2.0  # wall seconds without telemetry before integrity.stream_gap (stale)
    #: telemetry samples (or a mission) before a vehicle's stream counts as established (stale alerts)
    stale_min_samples: int = 10
    #: wall seconds after its ingest shed a vehicle's commands during which an unknown echo seq is excused
    shed_grace_s: float = SHED_GRACE_S
    #: wall seconds without a *handled* telemetry sample after which a vehicle is alerted stale even though the
    #: detector's own queue shed its samples meanwhile (overload delays a stale alert by at most this, never more)
    shed_stale_max_s: float = SHED_STALE_MAX_S


class DetectorCore:
    def __init__(self, config: CoreConfig | None = None, turn_stage: TurnSignatureStage | None = None,
                 residual: ResidualCalibration | None = None, on_error: ErrorHandler | None = None) -> None:
        """``turn_stage``: the paper's LSTM rule (None = off); ``residual``: the calibration of the
        physics residual detector (None = off); ``on_error(where, exc)``: called when a check raises
        (``where`` is one of :data:`WHERE`; default: :class:`LogErrors`)."""
        self.config = config or CoreConfig()
        #: Vehicles in least-recently-seen order (the first is the oldest).
        self.tracks: OrderedDict[str, VehicleTrack] = OrderedDict()
        #: Vehicles whose telemetry is not (yet) stale, in order of their last telemetry sample.
        self._fresh: OrderedDict[str, VehicleTrack] = OrderedDict()
        self._memory = max(1024, 4 * self.config.max_vehicles)  # bound of the ids remembered after eviction
        self._evicted: deque[str] = deque(maxlen=self._memory)
        #: Open stale alerts of evicted vehicles, and of adopted ones never heard (bounded): resolved if the vehicle
        #: comes back.
        self._gone: OrderedDict[str, NewAlert] = OrderedDict()
        #: Adopted vehicles whose stream a previous owner established (:meth:`vouch`), bounded.
        self._vouched: OrderedDict[str, None] = OrderedDict()
        self._outbox: list[NewAlert] = []  # alerts built outside a return path (eviction on admission)
        self.turn_stage = turn_stage
        self.residual_calibration = residual
        self.on_error: ErrorHandler = on_error if on_error is not None else LogErrors()
        #: Times a residual detector's numeric guard reset its predictor (non-finite or overflowing arithmetic).
        self.numeric_resets = 0
        #: Context events received, by trust (:data:`CONTEXT_TRUST`): only "trusted" ones may excuse.
        self.context_events: dict[str, int] = dict.fromkeys(CONTEXT_TRUST, 0)
        #: Authentication failures counted (reported by the shell, or by the vehicles in telemetry).
        self.auth_failures_total = 0
        #: Unauthenticated operator commands ignored because the vehicle's operator stream is authenticated.
        self.commands_ignored_unauthenticated = 0
        #: Vehicles with an open auth-failure episode, in order of their last failure (oldest first).
        self._auth_open: OrderedDict[str, VehicleTrack] = OrderedDict()
        #: (t_wall_ns, now_mono) of the latest telemetry: wall times of events that carry none.
        self._wall_anchor: tuple[int, float] | None = None
        #: Characters of mission GeoJSON text kept across the vehicles (bounded by MAX_MISSIONS_KEPT_CHARS).
        self.mission_chars_kept = 0
        #: Messages missing from a stream's sequence that the detector's own ingest dropped (overload), by stream:
        #: counted, never an integrity.stream_gap alert.
        self.shed_gap_messages: dict[str, int] = {}
        #: Echoes of a command seq never seen, not counted as unknown because the detector shed commands then.
        self.shed_echoes_excused = 0
        #: Stale checks passed because the shell's own queue shed the vehicle's telemetry (:meth:`sweep`).
        self.stale_excused = 0

    # -- state ---------------------------------------------------------------------------------------
    def track(self, vehicle_id: str, now_mono: float) -> VehicleTrack:
        """The vehicle's state, admitted if new (:class:`TooManyVehicles` when every slot is active)."""
        tr = self.tracks.get(vehicle_id)
        if tr is not None:
            self.tracks.move_to_end(vehicle_id)
        else:
            if len(self.tracks) >= self.config.max_vehicles:
                self._make_room(vehicle_id, now_mono)
            tr = self.tracks[vehicle_id] = VehicleTrack(vehicle_id)
            if self.residual_calibration is not None:
                tr.residual = PinnedResidual(self.residual_calibration)
                # one ring of the operator's sent commands per vehicle: the residual's and the integrity check's
                # are fed the same commands (on_command; the second add of the newest entry is a no-op)
                tr.residual.sent = tr.commands.sent
            if self.residual_calibration is not None or self.turn_stage is not None:
                tr.trace = TraceRing()
            if (open_stale := self._gone.pop(vehicle_id, None)) is not None:
                tr.stale, tr.stale_alert = True, open_stale  # its first telemetry resolves it
        tr.last_seen_mono = now_mono
        return tr

    def _make_room(self, vehicle_id: str, now_mono: float) -> None:
        """Evict the least recently seen vehicle if it is idle for ``stale_after_s``, else refuse."""
        oldest = next(iter(self.tracks.values()), None)
        if oldest is None or now_mono - oldest.last_seen_mono < self.config.stale_after_s:
            raise TooManyVehicles(vehicle_id)
        self._evict(oldest)

    def _evict(self, tr: VehicleTrack) -> None:
        vid = tr.vehicle_id
        self.tracks.pop(vid, None)
        self._drop_mission(tr)
        tr.trace = None
        self._fresh.pop(vid, None)
        self._evicted.append(vid)
        if not tr.stale and self._established(tr):
            self._build("sweep", self._outbox, self._mark_stale, tr)
        if self._auth_open.pop(vid, None) is not None and tr.auth.open is not None and tr.auth.open.announced:
            ep, tr.auth.open = tr.auth.open, None
            self._outbox.append(self._auth_alert(tr, ep, ep.t_last_mono, closed=True, evicted=True))
        if tr.stale_alert is not None:
            self._gone[vid] = tr.stale_alert
            while len(self._gone) > self._memory:
                self._gone.popitem(last=False)
        if self.turn_stage is not None:
            self._guard("check.turn_signature", self.turn_stage.forget, vid)

    def release(self, vehicle_id: str) -> bool:
        """Forget a vehicle another detector now owns (partitioned detectors): its state is dropped without any
        alert (no stale telemetry, no closed episode: its stream moved, it did not stop). False if unknown."""
        self._gone.pop(vehicle_id, None)
        self._vouched.pop(vehicle_id, None)
        tr = self.tracks.pop(vehicle_id, None)
        if tr is None:
            return False
        self._drop_mission(tr)
        tr.trace = None
        self._fresh.pop(vehicle_id, None)
        self._auth_open.pop(vehicle_id, None)
        if self.turn_stage is not None:
            self._guard("check.turn_signature", self.turn_stage.forget, vehicle_id)
        return True

    def _established(self, tr: VehicleTrack) -> bool:
        return tr.last is not None and (tr.telemetry_samples >= self.config.stale_min_samples or tr.ref is not None
                                        or tr.vehicle_id in self._vouched)

    # -- partitioned detectors (tod_detector.sharding) -------------------------------------------------
    def vouch(self, vehicle_id: str) -> None:
        """The vehicle was adopted from a shard that heard it (its liveliness token is up, or it has firing alerts):
        its stream counts as established here from its first telemetry sample, as it was at its previous owner
        (stale alerts need no ``stale_min_samples`` again). Bounded; forgotten on :meth:`release`."""
        self._vouched[vehicle_id] = None
        self._vouched.move_to_end(vehicle_id)
        while len(self._vouched) > self._memory:
            self._vouched.popitem(last=False)

    def adopted_silent(self, vehicle_id: str, t_wall_ns: int, adopted_by: str, vouched_by: str) -> NewAlert | None:
        """The ``integrity.stream_gap`` stale alert of a vehicle this detector adopted ``stale_after_s`` ago (at
        wall time ``t_wall_ns``) and has not heard since: its previous owner's stale timer died with it. The
        shell calls it once per adoption (``tod_detector.sharding.AdoptionWatch``) for a vehicle some evidence
        says was talking (``vouched_by``: its token, its firing alerts). None if it has telemetry here or an open
        stale alert already. Its first telemetry resolves it, as any stale alert (:meth:`track`, ``_state``)."""
        tr = self.tracks.get(vehicle_id)
        if (tr is not None and (tr.last is not None or tr.stale)) or vehicle_id in self._gone:
            return None
        alert = stale_alert(vehicle_id, 0.0, t_wall_ns, None, self.config.stale_after_s,
                            adopted_by=adopted_by, vouched_by=vouched_by)
        if tr is not None:  # a mission or a command arrived, no telemetry: its next telemetry resolves it
            tr.stale, tr.stale_alert = True, alert
        else:  # untracked: like an evicted vehicle's open stale alert, resolved when it comes back
            self._gone[vehicle_id] = alert
            while len(self._gone) > self._memory:
                self._gone.popitem(last=False)
        return alert

    def _drain(self) -> list[NewAlert]:
        out, self._outbox = self._outbox, []
        return out

    def _report(self, where: str, exc: BaseException) -> None:
        try:
            self.on_error(where, exc)
        except Exception:  # a failing error handler must not break the core either
            log.exception("on_error raised while reporting an internal error in %s", where)

    def _guard(self, where: str, fn: Callable[..., object], *args: Any) -> bool:
        """Run one check, ``fn(*args)``; an exception is reported (never raised). True when it completed."""
        try:
            fn(*args)
        except Exception as exc:
            self._report(where, exc)
            return False
        return True

    def _build(self, where: str, alerts: list[NewAlert], build: Callable[..., NewAlert | None], *args: Any) -> None:
        """Append the alert ``build(*args)`` returns (if any) to ``alerts``; an exception is reported."""
        try:
            a = build(*args)
        except Exception as exc:
            self._report(where, exc)
            return
        if a is not None:
            alerts.append(a)

    def _seq(self, tr: VehicleTrack, stream: str, header: Any, alerts: list[NewAlert], shed: int = 0) -> None:
        """``shed``: messages of this stream the detector's own ingest dropped just before this one (overload):
        that much of a gap is the detector's, counted in :attr:`shed_gap_messages` and not alerted."""
        st = tr.seqs.get(stream)
        if st is None or (st.last is not None and header.seq + SEQ_RESTART_BACK < st.last):
            # first message, or the publisher restarted (or one hostile seq far ahead): count from here on
            # instead of ignoring every later message as out of order
            st = tr.seqs[stream] = SeqTracker(received=st.received, gaps=st.gaps, missing=st.missing,
                                              out_of_order=st.out_of_order) if st else SeqTracker()
        lost = st.observe(header.seq)
        if lost <= 0:
            return
        own = min(lost, shed)
        if own > 0:
            self.shed_gap_messages[stream] = self.shed_gap_messages.get(stream, 0) + own
            lost -= own
            if lost <= 0:
                return
        t = header.t_sim
        pos = self._where(tr)
        alerts.append(NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, AlertKind.INTEGRITY_STREAM_GAP, stream, int(t // 60)),
            vehicle_id=tr.vehicle_id, kind=AlertKind.INTEGRITY_STREAM_GAP,
            severity=Severity.WARNING if lost > 5 else Severity.INFO, status=AlertStatus.FIRING,
            starts_at_sim=t, starts_at=wall(header.t_wall_ns), location=pos,
            evidence={"stream": stream, "missing": lost, "missing_total": st.missing, "gaps_total": st.gaps},
            summary=f"{tr.vehicle_id}: {lost} message(s) missing on {stream} before seq {header.seq}",
        ))

    @staticmethod
    def _where(tr: VehicleTrack) -> Location | None:
        return None if tr.last is None else _loc(tr.last.lat, tr.last.lon)

    # -- inputs --------------------------------------------------------------------------------------
    def on_mission(self, vid: str, geojson: str, now_mono: float) -> list[NewAlert]:
        """Parse a mission's GeoJSON and install its reference table (``ValueError`` when it is malformed)."""
        try:
            ref = parse_reference(geojson)
        except ValueError:
            raise
        except (RecursionError, TypeError, AttributeError, KeyError, IndexError, OverflowError) as exc:
            raise ValueError(f"mission is malformed ({type(exc).__name__})") from None
        return self.on_reference(vid, ref, now_mono, geojson=geojson)

    def on_reference(self, vid: str, ref: Reference, now_mono: float, *, geojson: str | None = None
                     ) -> list[NewAlert]:
        """Install an already parsed reference table (``ValueError`` when :func:`check_reference` refuses it).

        ``geojson``: the text ``ref`` was parsed from (:func:`tod_detector.reference.parse_reference`
        accepted it), kept within bounds for :meth:`mission`. The same ``mission_id`` again is a no-op
        (the text is taken only if none was kept); another one replaces the route state."""
        tr = self.tracks.get(vid)
        if tr is not None and tr.ref is not None and tr.ref.mission_id == ref.mission_id:
            self.track(vid, now_mono)
            if geojson is not None and tr.mission_text is None and tr.mission_doc is None:
                self._keep_mission(tr, geojson)
            return self._drain()
        check_reference(ref)
        tr = self.track(vid, now_mono)
        tr.ref, tr.monitor = ref, RouteMonitor(ref, gate_m=TURN_GATE_M if self.turn_stage is not None else None)
        tr.deviations.clear()
        self._drop_mission(tr)
        if geojson is not None:
            self._keep_mission(tr, geojson)
        return self._drain()

    # -- the mission as received (console) -----------------------------------------------------------
    def _keep_mission(self, tr: VehicleTrack, text: str) -> None:
        n = len(text) if isinstance(text, str) else 0
        if 0 < n <= MAX_MISSION_KEEP_CHARS and self.mission_chars_kept + n <= MAX_MISSIONS_KEPT_CHARS:
            tr.mission_text, tr.mission_chars = text, n
            self.mission_chars_kept += n

    def _drop_mission(self, tr: VehicleTrack) -> None:
        self.mission_chars_kept = max(0, self.mission_chars_kept - tr.mission_chars)
        tr.mission_text, tr.mission_chars, tr.mission_doc = None, 0, None

    def mission(self, vehicle_id: str) -> dict[str, Any] | None:
        """The vehicle's mission GeoJSON FeatureCollection as received (parsed once, then cached), or rebuilt
        from its reference when the text was not kept; None when the vehicle or its mission is unknown.

        The dict is shared: callers must not modify it."""
        tr = self.tracks.get(vehicle_id)
        if tr is None or tr.ref is None:
            return None
        if tr.mission_doc is None:
            doc: Any = None
            if tr.mission_text is not None:
                try:
                    doc = json.loads(tr.mission_text)
                except (ValueError, RecursionError):
                    doc = None
                tr.mission_text = None  # the budget stays counted (mission_chars) while the doc is kept
            if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
                doc = mission_from_reference(tr.ref)
            tr.mission_doc = doc
        return tr.mission_doc

    def on_context(self, vid: str, ev: ContextEvent, now_mono: float, *,
                   publisher_role: str | None = None) -> list[NewAlert]:
        """``publisher_role``: the role whose key authenticated the event, None when it was not
        authenticated. Only ``operator`` and ``infrastructure`` events may excuse an anomaly; the others
        are kept (bounded) and counted for audit, and cancel only their own kind."""
        tr = self.track(vid, now_mono)
        self._guard("context", self._context, tr, ev, publisher_role)
        return self._drain()

    def _context(self, tr: VehicleTrack, ev: ContextEvent, publisher_role: str | None) -> None:
        role = publisher_role[:32] if isinstance(publisher_role, str) else None
        trusted = role in EXCUSING_ROLES
        self.context_events["trusted" if trusted else "unauthenticated" if role is None else "untrusted_role"] += 1
        factors = tr.factors if trusted else tr.untrusted
        if not ev.active:
            factors.cancel(ev.event_id[:128], ev.header.t_sim)
            return
        origin = tr.ref.origin if tr.ref is not None else None
        x, y = origin.to_xy(ev.longitude_deg, ev.latitude_deg) if origin is not None else (math.inf, math.inf)
        factors.add(Factor(
            event_id=ev.event_id[:128], kind=CONTEXT_KIND.get(ev.kind, "unspecified"),
            intersection_id=ev.intersection_id[:64], x=x, y=y, radius_m=ev.radius_m,
            t_start=ev.t_start, t_end=ev.t_end if ev.t_end > 0 else math.inf, description=ev.description[:200],
            publisher_role=role,
        ))

    # -- authentication failures ---------------------------------------------------------------------
    def on_auth_failure(self, vid: str, stream: str, reason: str, now_mono: float, *,
                        t_wall_ns: int | None = None) -> list[NewAlert]:
        """A message of ``vid`` on ``stream`` failed verification for ``reason`` (the shell rejected it).

        Counted, and one deduplicated ``integrity.auth_failure`` alert per episode (see the module
        docstring); admission as for any message (:class:`TooManyVehicles` at the cap). ``t_wall_ns``:
        the wall time of the failure when the shell has one (else estimated from the last telemetry)."""
        tr = self.track(vid, now_mono)
        alerts = self._drain()
        self._guard("check.integrity", self._auth, tr, str(stream), str(reason), now_mono, t_wall_ns, 1, alerts)
        return alerts

    def _estimate_wall(self, tr: VehicleTrack, now_mono: float) -> int:
        anchor = (tr.last.t_wall_ns, tr.last_telemetry_mono) if tr.last is not None else self._wall_anchor
        if anchor is None:
            return 0
        dt = now_mono - anchor[1]
        return anchor[0] + (int(dt * 1e9) if math.isfinite(dt) and abs(dt) < 1e9 else 0)

    def _auth(self, tr: VehicleTrack, stream: str, reason: str, now_mono: float, t_wall_ns: int | None, n: int,
              alerts: list[NewAlert]) -> None:
        self.auth_failures_total += n
        t_sim = tr.last.t_sim if tr.last is not None else 0.0
        wall_ns = t_wall_ns if isinstance(t_wall_ns, int) else self._estimate_wall(tr, now_mono)
        closed, ep = tr.auth.record(stream, reason, now_mono, t_sim, wall_ns, n)
        if closed is not None and closed.announced:
            alerts.append(self._auth_alert(tr, closed, now_mono, closed=True))
        self._auth_open[tr.vehicle_id] = tr
        self._auth_open.move_to_end(tr.vehicle_id)
        known = tr.ref is not None or tr.telemetry_samples >= self.config.stale_min_samples
        if not (ep.announced or known or ep.failures >= self.config.stale_min_samples):
            return  # a vehicle with no mission nor established stream: alert once it is not one-message garbage
        if tr.auth.due(ep, now_mono):
            ep.announced, ep.t_emit_mono, ep.failures_emitted = True, now_mono, ep.failures
            alerts.append(self._auth_alert(tr, ep, now_mono, closed=False))

    def _auth_alert(self, tr: VehicleTrack, ep: AuthEpisode, now_mono: float, *, closed: bool,
                    evicted: bool = False) -> NewAlert:
        start = wall(ep.t_wall_ns)
        end_sim = max(ep.t_start_sim, tr.last.t_sim if tr.last is not None else ep.t_start_sim)
        streams = ", ".join(sorted(ep.by_stream))
        evidence: dict[str, Any] = {"failures": ep.failures, "by_stream": dict(ep.by_stream),
                                    "by_reason": dict(ep.by_reason), "failures_total": tr.auth.total,
                                    "quiet_s": AUTH_QUIET_S}
        if evicted:
            evidence["vehicle_evicted"] = True
        return NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, AlertKind.INTEGRITY_AUTH_FAILURE, ep.number, ep.t_wall_ns),
            vehicle_id=tr.vehicle_id, kind=AlertKind.INTEGRITY_AUTH_FAILURE, severity=Severity.CRITICAL,
            status=AlertStatus.RESOLVED if closed else AlertStatus.FIRING,
            starts_at_sim=ep.t_start_sim, ends_at_sim=end_sim if closed else None,
            starts_at=start, ends_at=max(start, wall(self._estimate_wall(tr, now_mono))) if closed else None,
            location=self._where(tr), expected="every message carries a valid authenticator and freshness",
            observed=f"{ep.failures} message(s) failed verification",
            evidence=evidence,
            summary=(f"{tr.vehicle_id}: {ep.failures} message(s) failed authentication on {streams}"
                     + (" (no failure since)" if closed else "")),
        )

    def _rejected_auth(self, tr: VehicleTrack, t: Telemetry, now_mono: float,
                       alerts: list[NewAlert]) -> None:
        """The vehicle's own count of commands it rejected for a bad authenticator: a rise is a failure."""
        n = t.commands_rejected_auth
        prev, tr.rejected_auth_last = tr.rejected_auth_last, n
        if prev is not None and n > prev:  # the first report is the baseline; a drop is a restart
            self._auth(tr, "cmd/vehicle", "rejected_by_vehicle", now_mono, t.header.t_wall_ns, n - prev, alerts)

    def on_command(self, vid: str, cmd: Command, now_mono: float, *,
                   authenticated: bool = False, shed: int = 0) -> list[NewAlert]:
        """An operator command as sent (cmd/operator); ``authenticated``: it verified; ``shed``: commands of the
        vehicle the detector's own ingest dropped just before this one (overload)."""
        tr = self.track(vid, now_mono)
        alerts = self._drain()
        if shed > 0:
            tr.commands_shed_mono = now_mono
        if authenticated:
            tr.ops_authenticated = True
        elif tr.ops_authenticated:
            self.commands_ignored_unauthenticated += 1
            return alerts
        header = cmd.header
        if math.isfinite(header.t_sim):
            tr.last_operator_cmd_t = header.t_sim
        seq, sw, acc, brk = header.seq, cmd.steering_wheel_deg, cmd.accelerator_pct, cmd.brake_pct
        # each check isolated as _guard isolates them (written out: this runs per command)
        report = self._report
        try:
            tr.commands.on_sent(seq, sw, acc, brk)
        except Exception as exc:
            report("check.integrity", exc)
        if tr.residual is not None:
            try:
                tr.residual.on_command(seq, sw, acc, brk)
            except Exception as exc:
                report("check.residual", exc)
        if self.turn_stage is not None:
            try:
                self.turn_stage.on_command(vid, header.t_sim, sw)
            except Exception as exc:
                report("check.turn_signature", exc)
        try:
            self._seq(tr, "cmd/operator", header, alerts, shed)
        except Exception as exc:
            report("seq", exc)
        return alerts

    def on_telemetry(self, vid: str, t: Telemetry, now_mono: float, *,
                     authenticated: bool = False, shed: int = 0, commands_shed: bool = False) -> list[NewAlert]:
        """A telemetry sample; ``authenticated``: it verified (its health report and config may be trusted).

        ``shed``: telemetry samples of the vehicle the detector's own ingest dropped just before this one;
        ``commands_shed``: its ingest holds dropped operator commands of the vehicle not handed over yet (overload:
        an echo of a command never seen is then not counted as unknown)."""
        tr = self.track(vid, now_mono)
        if commands_shed:
            tr.commands_shed_mono = now_mono
        alerts = self._drain()
        tr.telemetry_samples += 1
        tr.last_telemetry_mono = now_mono
        self._fresh[vid] = tr
        self._fresh.move_to_end(vid)
        # each check isolated as _guard/_build isolate them (written out: this runs per sample)
        report = self._report
        header = t.header
        try:
            self._seq(tr, "telemetry", header, alerts, shed)
        except Exception as exc:
            report("seq", exc)
        try:
            self._state(tr, t, alerts)
            state_ok = True
        except Exception as exc:
            report("state", exc)
            state_ok = False
        if state_ok and tr.last is not None:
            tr.last.authenticated = bool(authenticated)
            self._wall_anchor = (header.t_wall_ns, now_mono)
        try:
            self._observe_commands(tr, t)
        except Exception as exc:
            report("check.integrity", exc)
        if t.echo is not None:
            try:
                a = self._integrity(tr, t, t.echo, now_mono)
                if a is not None:
                    alerts.append(a)
            except Exception as exc:
                report("check.integrity", exc)
        try:
            self._config(tr, t, bool(authenticated), alerts)
        except Exception as exc:
            report("check.integrity", exc)
        try:
            self._rejected_auth(tr, t, now_mono, alerts)
        except Exception as exc:
            report("check.integrity", exc)
        pinned = tr.pin.pinned
        if self.turn_stage is not None:
            try:
                self.turn_stage.on_telemetry(vid, pinned or "unknown", t)
            except Exception as exc:
                report("check.turn_signature", exc)
        if tr.residual is not None:
            try:
                a = self._residual(tr, t, pinned or CONSERVATIVE)
                if a is not None:
                    alerts.append(a)
            except Exception as exc:
                report("check.residual", exc)
        elif tr.trace is not None:
            try:
                self._record(tr, t, None)
            except Exception as exc:
                report("check.turn_signature", exc)
        if tr.monitor is not None and state_ok and tr.last is not None:
            try:
                self._route(tr, t, alerts)
            except Exception as exc:
                report("check.route", exc)
        return alerts

    def _state(self, tr: VehicleTrack, t: Telemetry, alerts: list[NewAlert]) -> None:
        if tr.ref is not None:
            x, y = tr.ref.origin.to_xy(t.longitude_deg, t.latitude_deg)
        else:
            x, y = math.nan, math.nan
        header, faults = t.header, t.faults
        tr.last = LastTelemetry(header.t_sim, header.t_wall_ns, x, y, t.latitude_deg, t.longitude_deg,
                                t.velocity_mps, t.heading_rad, HEALTH.get(t.health, "unknown"),
                                [f[:64] for f in faults[:8]] if faults else [], CONFIG.get(t.config, "unknown"))
        if tr.stale:
            tr.stale = False
            if tr.stale_alert is not None:
                alerts.append(self._stale_resolved(tr.stale_alert, t))
                tr.stale_alert = None

    def _observe_commands(self, tr: VehicleTrack, t: Telemetry) -> None:
        """What the detector sees itself of the command flow: echo advances, a command-timeout claim's course."""
        now = t.header.t_sim
        if t.echo is not None:
            s = t.echo.seq
            if tr.last_echo_seq is not None and tr.last_echo_seq < s <= tr.last_echo_seq + SEQ_RESTART_BACK:
                tr.last_echo_advance_t = now
            if tr.last_echo_seq is None or s > tr.last_echo_seq or s + SEQ_RESTART_BACK < tr.last_echo_seq:
                tr.last_echo_seq = s
        v = t.velocity_mps if math.isfinite(t.velocity_mps) else 0.0
        faults = t.faults
        if faults and TIMEOUT_FAULT in faults[:8]:
            if tr.claim_since_t is None:
                tr.claim_since_t, tr.claim_speed_min = now, v
            tr.claim_speed_min = min(tr.claim_speed_min, v)
        else:
            tr.claim_since_t = None

    # -- drivetrain configuration --------------------------------------------------------------------
    def _config(self, tr: VehicleTrack, t: Telemetry, authenticated: bool, alerts: list[NewAlert]) -> None:
        reported = CONFIG.get(t.config)
        pin = tr.pin
        if reported is not None and reported == pin.pinned and pin.unknown is None and pin.change is None:
            # the pinned drivetrain again with no episode open (nearly every sample): what pin.observe and the
            # announcements below do then
            if authenticated:
                pin.authenticated = True
            return
        label = reported if reported is not None else (
            "unspecified (0)" if t.config == CONFIG_UNSPECIFIED else f"unknown ({int(t.config)})")
        for which, ep, closed in tr.pin.observe(reported, label, authenticated, t.header.t_sim):
            if closed and tr.config_alerts.pop(which, None) is not None:
                alerts.append(self._config_alert(tr, which, ep, t, closed=True))
        if self._established(tr):
            for which in ("unknown", "change"):
                open_ep = tr.pin.unknown if which == "unknown" else tr.pin.change
                if open_ep is not None and not open_ep.announced:
                    open_ep.announced = True
                    tr.config_alerts[which] = self._config_alert(tr, which, open_ep, t, closed=False)
                    alerts.append(tr.config_alerts[which])

    def _turn_stage_state(self, pinned: str | None) -> str:
        stage = self.turn_stage
        if stage is None:
            return "off (not configured)"
        fs = stage.feature_set_of.get(pinned) if pinned is not None else None
        if fs is None or fs not in stage.classifiers:
            return "off: no turn model for an unknown drivetrain" if pinned is None else f"off: no model for {pinned}"
        return f"on (pinned {pinned}, feature set {fs})"

    def _config_alert(self, tr: VehicleTrack, which: str, ep: ConfigEpisode, t: Telemetry, *,
                      closed: bool) -> NewAlert:
        pin = tr.pin
        kind = AlertKind.INTEGRITY_UNKNOWN_CONFIG if which == "unknown" else AlertKind.INTEGRITY_CONFIG_CHANGE
        key = pin.pinned or CONSERVATIVE
        evidence: dict[str, Any] = {
            "reported": ep.reported, "pinned": pin.pinned,
            "pinned_from": None if pin.pinned is None else (
                "authenticated telemetry" if pin.authenticated else "unauthenticated telemetry"),
            "samples": ep.samples,
            "residual": tr.residual.describe(key) if tr.residual is not None else "off (not configured)",
            "turn_signature": self._turn_stage_state(pin.pinned)}
        if pin.repinned_from is not None:
            evidence["repinned_from"] = pin.repinned_from
        expected = f"drivetrain {pin.pinned}" if pin.pinned is not None else "a known drivetrain (ev1, ev2, ev4)"
        what = "an unknown drivetrain" if which == "unknown" else f"drivetrain {ep.reported}"
        return NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, kind, ep.number, ep.t_start),
            vehicle_id=tr.vehicle_id, kind=kind,
            severity=Severity.WARNING if which == "unknown" else Severity.CRITICAL,
            status=AlertStatus.RESOLVED if closed else AlertStatus.FIRING,
            starts_at_sim=ep.t_start, ends_at_sim=max(ep.t_start, ep.t_last) if closed else None,
            starts_at=wall(t.header.t_wall_ns), ends_at=wall(t.header.t_wall_ns) if closed else None,
            location=self._where(tr), expected=expected, observed=ep.reported, evidence=evidence,
            summary=(f"{tr.vehicle_id} reports {what} ({ep.reported}) since t={ep.t_start:.1f}s; the residual runs "
                     f"{evidence['residual']}" + (f", back to {expected} since" if closed else "")),
        )

    def _integrity(self, tr: VehicleTrack, t: Telemetry, echo: CommandEcho, now_mono: float) -> NewAlert | None:
        cmds = tr.commands
        excused = cmds.excused_unknown
        ep = cmds.on_echo(t.header.t_sim, echo.seq, echo.steering_wheel_deg, echo.accelerator_pct,
                          echo.brake_pct, shed=now_mono - tr.commands_shed_mono <= self.config.shed_grace_s)
        self.shed_echoes_excused += cmds.excused_unknown - excused
        return None if ep is None else self._mismatch_alert(tr, ep, t)

    def _route(self, tr: VehicleTrack, t: Telemetry, alerts: list[NewAlert]) -> None:
        assert tr.monitor is not None and tr.last is not None
        vid, mon, x, y, h, now = tr.vehicle_id, tr.monitor, tr.last.x, tr.last.y, t.heading_rad, t.header.t_sim
        maneuvers, offs = mon.update(now, x, y, h)
        stage = self.turn_stage
        if stage is not None:
            try:
                if (nxt := mon.approaching(x, y, h, TURN_GATE_M)) is not None:
                    stage.approach(vid, nxt, now)
            except Exception as exc:
                self._report("check.turn_signature", exc)
        for m in maneuvers:
            if stage is not None:
                self._guard("check.turn_signature", stage.passed, vid, m.intersection.id, m.t_center)
            self._build("check.route", alerts, self._maneuver_alert, tr, m, t)
        for o in offs:
            self._build("check.route", alerts, self._off_route_alert, tr, o, t)

    def sweep(self, now_mono: float, shed_heard: Callable[[str], bool] | None = None
              ) -> tuple[list[NewAlert], list[str]]:
        """Stale telemetry alerts and idle eviction; returns (alerts, vehicle ids evicted since the last sweep).

        ``shed_heard(vehicle_id)``: whether the shell's own queue dropped telemetry of the vehicle within the last
        ``stale_after_s`` (overload: the vehicle talks, the detector does not keep up). Such a vehicle is not
        alerted stale, for at most ``shed_stale_max_s`` after its last handled sample (counted in
        :attr:`stale_excused`): a key on the wire is enough to be dropped, so the excuse is bounded.

        Bounded work: only idle entries are visited, from the least recently seen end."""
        alerts = self._drain()
        stale_after, max_excuse = self.config.stale_after_s, self.config.shed_stale_max_s
        while self._fresh:
            tr = next(iter(self._fresh.values()))
            if now_mono - max(tr.last_telemetry_mono, tr.shed_heard_mono) < stale_after:
                break
            if shed_heard is not None and now_mono - tr.last_telemetry_mono < max_excuse \
                    and shed_heard(tr.vehicle_id):
                tr.shed_heard_mono = now_mono  # looked at again stale_after_s from now
                self._fresh.move_to_end(tr.vehicle_id)
                self.stale_excused += 1
                continue
            del self._fresh[tr.vehicle_id]
            if not tr.stale and self._established(tr):
                self._build("sweep", alerts, self._mark_stale, tr)
        while self._auth_open:
            tr = next(iter(self._auth_open.values()))
            ep = tr.auth.open
            if ep is not None and not now_mono - ep.t_last_mono > AUTH_QUIET_S:
                break
            del self._auth_open[tr.vehicle_id]
            if (done := tr.auth.quiet(now_mono)) is not None and done.announced:
                alerts.append(self._auth_alert(tr, done, now_mono, closed=True))
        while self.tracks:
            tr = next(iter(self.tracks.values()))
            if not now_mono - tr.last_seen_mono > self.config.idle_ttl_s:
                break
            self._evict(tr)
        alerts.extend(self._drain())
        evicted = list(self._evicted)
        self._evicted.clear()
        return alerts, evicted

    def _mark_stale(self, tr: VehicleTrack) -> NewAlert:
        assert tr.last is not None
        tr.stale = True
        tr.stale_alert = stale_alert(tr.vehicle_id, tr.last.t_sim, tr.last.t_wall_ns, self._where(tr),
                                     self.config.stale_after_s)
        return tr.stale_alert

    @staticmethod
    def _stale_resolved(a: NewAlert, t: Telemetry) -> NewAlert:
        end_sim = max(a.starts_at_sim, t.header.t_sim)
        end_wall = max(a.starts_at, wall(t.header.t_wall_ns))
        return a.model_copy(update={
            "status": AlertStatus.RESOLVED, "ends_at_sim": end_sim, "ends_at": end_wall,
            "evidence": {**a.evidence, "resumed_at_sim": end_sim},
            "summary": stale_summary(a.vehicle_id, a.starts_at_sim, end_sim, a.evidence.get("adopted_by")),
        })

    def flush_physics(self) -> list[NewAlert]:
        """Classify the turn windows waiting across all vehicles (one model call per feature set)."""
        out = self._drain()
        stage = self.turn_stage
        if stage is None:
            return out
        verdicts: list[TurnVerdict] = []
        self._guard("check.turn_signature", self._flush_into, stage, verdicts)
        for v in verdicts:
            self._build("check.turn_signature", out, self._turn_alert, v)
        return out

    def _flush_into(self, stage: TurnSignatureStage, verdicts: list[TurnVerdict]) -> None:
        verdicts.extend(stage.flush(on_error=self._report))

    def _turn_alert(self, v: TurnVerdict) -> NewAlert | None:
        tr = self.tracks.get(v.vehicle_id)
        if tr is None or tr.ref is None or not v.anomalous:
            return None
        it = v.intersection
        status, reason, notes = self._decide(tr, AlertKind.PHYSICS_TURN_SIGNATURE, it.x, it.y, v.t_center, it.id)
        t_wall = tr.last.t_wall_ns if tr.last is not None else 0
        return NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, AlertKind.PHYSICS_TURN_SIGNATURE, tr.ref.mission_id, it.id),
            vehicle_id=tr.vehicle_id, kind=AlertKind.PHYSICS_TURN_SIGNATURE, severity=Severity.CRITICAL,
            status=status, starts_at_sim=v.t_center, starts_at=wall(t_wall),
            location=_loc(it.lat, it.lon), intersection_id=it.id, expected=str(it.maneuver),
            observed=v.predicted,
            evidence=_noted({"log_proba": {c: round(p, 4) for c, p in v.log_proba.items()},
                             "rule": "log P(expected) < log P(other)", "t_decided": round(v.t_decided, 2),
                             **_traced(self._trace(tr, turn=v.t_center, decided=v.t_decided))}, notes),
            summary=(f"{tr.vehicle_id}: the physical signature at {it.id} looks like a "
                     f"{MANEUVER_WORDS[Maneuver(v.predicted)]}, not the expected "
                     f"{MANEUVER_WORDS[it.maneuver]}"),
            suppressed_reason=reason,
        )

    def _residual(self, tr: VehicleTrack, t: Telemetry, config: str) -> NewAlert | None:
        assert tr.residual is not None
        step = tr.residual.on_telemetry(
            t.header.t_sim, t.echo.seq if t.echo is not None else None, config, t.velocity_mps,
            t.yaw_rate_radps, t.ay_mps2, t.wheel_speed_radps)
        if step.reset:
            self.numeric_resets += 1
        if tr.trace is not None:
            self._record(tr, t, step)
        h = tr.residual.cusum.h
        tr.residual_peak = max(tr.residual_peak, (h if step.alarm else step.cusum) / h)
        now = t.header.t_sim
        ep = tr.residual_episode
        if step.alarm:
            if ep is None or now - ep.t_last_alarm > RESIDUAL_QUIET_S:
                tr.residual_episodes += 1
                ep = tr.residual_episode = ResidualEpisode(tr.residual_episodes, now, now, 1, step.score)
                return self._residual_alert(tr, ep, t, closed=False)
            ep.t_last_alarm, ep.alarms, ep.peak_score = now, ep.alarms + 1, max(ep.peak_score, step.score)
            return None
        if ep is not None and now - ep.t_last_alarm > RESIDUAL_QUIET_S:
            tr.residual_episode = None
            return self._residual_alert(tr, ep, t, closed=True)
        return None

    def _record(self, tr: VehicleTrack, t: Telemetry, step: ResidualStep | None) -> None:
        """One row of the vehicle's trace ring (the residual step's values when the residual runs)."""
        assert tr.trace is not None
        nan = math.nan
        score = cusum = pred = sent = nan
        e = t.echo
        echo = e.steering_wheel_deg if e is not None else nan
        t_sim = t.header.t_sim
        det = tr.residual
        if det is not None and step is not None:
            h = det.cusum.h
            score, cusum = step.score, (h if step.alarm else step.cusum) / h
            r = step.residual
            if r is not None and r.t_sim == t_sim:
                pred = r.yaw_pred * _DEG
            if e is not None and (sw := det.sent.sw_deg(e.seq)) is not None:
                sent = sw
        tr.trace.add((t_sim, score, cusum, t.yaw_rate_radps * _DEG, pred, sent, echo, t.velocity_mps))

    def _trace(self, tr: VehicleTrack, **marks: float) -> dict[str, Any] | None:
        """The trace for an alert's evidence (None when the vehicle has none)."""
        if tr.trace is None or not len(tr.trace):
            return None
        threshold: dict[str, float] = {}
        if tr.residual is not None:
            threshold = {"cusum_over_h": 1.0, "residual_score": tr.residual.cusum.k}
        return tr.trace.snapshot(threshold, marks)

    def _residual_alert(self, tr: VehicleTrack, ep: ResidualEpisode, t: Telemetry, closed: bool
                        ) -> NewAlert:
        # nothing excuses the residual: the decision only collects audit notes on what was reported
        x, y = (tr.last.x, tr.last.y) if tr.last is not None else (math.nan, math.nan)
        _, _, notes = self._decide(tr, AlertKind.PHYSICS_RESIDUAL, x, y, t.header.t_sim, None)
        status = AlertStatus.RESOLVED if closed else AlertStatus.FIRING
        marks = {"start": ep.t_start, "last_alarm": ep.t_last_alarm} if closed else {"start": ep.t_start}
        return NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, AlertKind.PHYSICS_RESIDUAL, ep.number, ep.t_start),
            vehicle_id=tr.vehicle_id, kind=AlertKind.PHYSICS_RESIDUAL, severity=Severity.CRITICAL, status=status,
            starts_at_sim=ep.t_start, ends_at_sim=max(ep.t_start, ep.t_last_alarm) if closed else None,
            starts_at=wall(t.header.t_wall_ns), ends_at=wall(t.header.t_wall_ns) if closed else None,
            location=self._where(tr), expected="response of the operator's command (single-track model)",
            observed=f"residual score {ep.peak_score:.1f}",
            evidence=_noted({"peak_score": round(ep.peak_score, 2), "alarms": ep.alarms,
                             "cusum_k": tr.residual.cusum.k if tr.residual else None,
                             "cusum_h": tr.residual.cusum.h if tr.residual else None,
                             "model": tr.residual.describe(tr.pin.pinned or CONSERVATIVE) if tr.residual else None,
                             **_traced(self._trace(tr, **marks))},
                            notes),
            summary=(f"{tr.vehicle_id}: the vehicle's yaw/lateral response does not follow the operator's "
                     f"command since t={ep.t_start:.1f}s"),
        )

    # -- alert construction --------------------------------------------------------------------------
    @staticmethod
    def health_inputs(tr: VehicleTrack) -> tuple[HealthReport, CommandEvidence]:
        """The vehicle's last health report and what the detector saw itself that bears on it."""
        last = tr.last
        if last is None:
            return HealthReport("unknown"), CommandEvidence(0.0)
        rise = 0.0
        if tr.claim_since_t is not None and math.isfinite(last.speed_mps):
            rise = last.speed_mps - tr.claim_speed_min
        return (HealthReport(last.health, tuple(last.faults), last.authenticated),
                CommandEvidence(last.t_sim, tr.last_operator_cmd_t, tr.last_echo_advance_t, rise))

    def decision(self, tr: VehicleTrack, kind: AlertKind, x: float, y: float, t_sim: float, iid: str | None,
                 earlier_deviation: str | None = None) -> Decision:
        """Whether an anomaly of ``kind`` at (x, y, t_sim) is excused (:func:`tod_detector.factors.decide`)."""
        report, ev = self.health_inputs(tr)
        return decide(kind, factor=tr.factors.excuse(x, y, t_sim, iid),
                      untrusted=tr.untrusted.excuse(x, y, t_sim, iid), health=health_excuse(report, ev),
                      health_status=report.status, earlier_deviation=earlier_deviation)

    def _decide(self, tr: VehicleTrack, kind: AlertKind, x: float, y: float, t_sim: float, iid: str | None,
                earlier_deviation: str | None = None) -> tuple[AlertStatus, str | None, tuple[str, ...]]:
        d = self.decision(tr, kind, x, y, t_sim, iid, earlier_deviation)
        return (AlertStatus.SUPPRESSED if d.reason else AlertStatus.FIRING), d.reason, d.notes

    def _maneuver_alert(self, tr: VehicleTrack, m: ManeuverObservation, t: Telemetry) -> NewAlert | None:
        it = m.intersection
        assert tr.ref is not None
        base: dict[str, Any] = {
                "vehicle_id": tr.vehicle_id, "starts_at_sim": m.t_enter, "starts_at": wall(t.header.t_wall_ns),
                "location": _loc(it.lat, it.lon), "intersection_id": it.id}
        if m.executed != it.maneuver:
            status, reason, notes = self._decide(tr, AlertKind.ROUTE_WRONG_MANEUVER, it.x, it.y, m.t_center, it.id)
            tr.deviations.append((m.t_center, f"{it.id} {m.executed}"))
            return NewAlert(  # a point event: open (no end) until an operator resolves it
                fingerprint=fingerprint(tr.vehicle_id, AlertKind.ROUTE_WRONG_MANEUVER, tr.ref.mission_id, it.id),
                kind=AlertKind.ROUTE_WRONG_MANEUVER, severity=Severity.CRITICAL, status=status,
                expected=str(it.maneuver), observed=str(m.executed),
                evidence=_noted({"heading_change_deg": round(m.heading_change_deg, 1),
                                 "mission_id": tr.ref.mission_id, "t_exit_sim": t.header.t_sim}, notes),
                summary=(f"{tr.vehicle_id} made a {MANEUVER_WORDS[m.executed]} at {it.id} where the route "
                         f"expects a {MANEUVER_WORDS[it.maneuver]}"),
                suppressed_reason=reason, **base,
            )
        if in_window(it, m.t_center):
            return None
        late = m.t_center > it.eta_s + it.window_s
        earlier = [d for d in tr.deviations if d[0] < m.t_center]
        status, reason, notes = self._decide(tr, AlertKind.ROUTE_TIME_WINDOW, it.x, it.y, m.t_center, it.id,
                                             earlier[-1][1] if late and earlier else None)
        return NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, AlertKind.ROUTE_TIME_WINDOW, tr.ref.mission_id, it.id),
            kind=AlertKind.ROUTE_TIME_WINDOW, severity=Severity.WARNING, status=status,
            expected=f"{it.eta_s - it.window_s:.1f}..{it.eta_s + it.window_s:.1f}s", observed=f"{m.t_center:.1f}s",
            evidence=_noted({"eta_s": it.eta_s, "window_s": it.window_s, "t_sim": round(m.t_center, 2),
                             "mission_id": tr.ref.mission_id}, notes),
            summary=(f"{tr.vehicle_id} reached {it.id} {'late' if late else 'early'}: t={m.t_center:.0f}s, "
                     f"expected {it.eta_s:.0f}±{it.window_s:.0f}s"),
            suppressed_reason=reason, **base,
        )

    def _off_route_alert(self, tr: VehicleTrack, o: OffRouteObservation, t: Telemetry) -> NewAlert:
        assert tr.ref is not None
        status, reason, notes = self._decide(tr, AlertKind.ROUTE_OFF_ROUTE, o.x, o.y, o.t_start, None)
        if o.ended_at is None:
            tr.deviations.append((o.t_start, "off-route"))
        lon, lat = tr.ref.origin.to_lonlat(o.x, o.y)
        closed = o.ended_at is not None
        return NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, AlertKind.ROUTE_OFF_ROUTE, tr.ref.mission_id, o.excursion),
            vehicle_id=tr.vehicle_id, kind=AlertKind.ROUTE_OFF_ROUTE, severity=Severity.WARNING,
            status=AlertStatus.RESOLVED if closed and status is AlertStatus.FIRING else status,
            starts_at_sim=o.t_start, ends_at_sim=max(o.t_start, o.ended_at) if o.ended_at is not None else None,
            starts_at=wall(t.header.t_wall_ns), ends_at=wall(t.header.t_wall_ns) if closed else None,
            location=_loc(lat, lon) or self._where(tr),
            evidence=_noted({"max_distance_m": round(o.distance_m, 1), "excursion": o.excursion,
                             "mission_id": tr.ref.mission_id}, notes),
            summary=(f"{tr.vehicle_id} left the route corridor at t={o.t_start:.0f}s"
                     + (f", back at t={o.ended_at:.0f}s" if o.ended_at is not None else "")),
            suppressed_reason=reason,
        )

    def _mismatch_alert(self, tr: VehicleTrack, ep: MismatchEpisode, t: Telemetry) -> NewAlert:
        closed = ep.ended_at is not None
        return NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, AlertKind.INTEGRITY_COMMAND_MISMATCH, ep.episode, ep.t_start),
            vehicle_id=tr.vehicle_id, kind=AlertKind.INTEGRITY_COMMAND_MISMATCH, severity=Severity.CRITICAL,
            status=AlertStatus.RESOLVED if closed else AlertStatus.FIRING,
            starts_at_sim=ep.t_start, ends_at_sim=max(ep.t_start, ep.ended_at) if ep.ended_at is not None else None,
            starts_at=wall(t.header.t_wall_ns), ends_at=wall(t.header.t_wall_ns) if closed else None,
            location=self._where(tr), expected="echo equals the operator's command",
            observed=("unknown command seq" if ep.unknown_seq else f"steering off by {ep.max_sw_dev_deg:.1f} deg"),
            evidence={"max_sw_dev_deg": round(ep.max_sw_dev_deg, 2),
                      "max_pedal_dev_pct": round(ep.max_pedal_dev_pct, 2),
                      "samples": ep.samples, "unknown_seq": ep.unknown_seq},
            summary=(f"{tr.vehicle_id}: executed command differs from the operator's "
                     f"(steering up to {ep.max_sw_dev_deg:.0f} deg off) since t={ep.t_start:.1f}s"),
        )


def stale_summary(vid: str, since_sim: float, end_sim: float | None = None, adopted_by: object = None) -> str:
    """The text of a stale-telemetry alert (``end_sim``: resolved); ``adopted_by``: raised by that shard for a
    vehicle it adopted and never heard (:meth:`DetectorCore.adopted_silent`; no sample, so no sim time)."""
    if adopted_by is not None:
        since = f"its adoption by shard {adopted_by} (never heard by it)"
        return (f"{vid}: telemetry stale since {since}" if end_sim is None
                else f"{vid}: telemetry was stale from {since} to t_sim={end_sim:.1f}s")
    return (f"{vid}: telemetry stale since t_sim={since_sim:.1f}s" if end_sim is None
            else f"{vid}: telemetry was stale from t_sim={since_sim:.1f}s to {end_sim:.1f}s")


def stale_alert(vid: str, t_sim: float, t_wall_ns: int, location: Location | None, stale_after_s: float, *,
                adopted_by: str | None = None, vouched_by: str | None = None) -> NewAlert:
    """The firing ``integrity.stream_gap`` stale-telemetry alert of ``vid`` silent since ``t_sim`` /
    ``t_wall_ns`` (its last sample; for an adopted vehicle never heard, the adoption's wall time and sim 0.0)."""
    evidence: dict[str, Any] = {"stream": "telemetry", "stale_after_s": stale_after_s}
    parts: tuple[object, ...] = (t_sim,)
    if adopted_by is not None:
        evidence.update(reason="adopted, never heard", adopted_by=adopted_by, vouched_by=vouched_by)
        parts = ("adopted", adopted_by, t_wall_ns)
    return NewAlert(
        fingerprint=fingerprint(vid, AlertKind.INTEGRITY_STREAM_GAP, "stale", *parts),
        vehicle_id=vid, kind=AlertKind.INTEGRITY_STREAM_GAP, severity=Severity.WARNING,
        status=AlertStatus.FIRING, starts_at_sim=t_sim, starts_at=wall(t_wall_ns), location=location,
        evidence=evidence, summary=stale_summary(vid, t_sim, adopted_by=adopted_by),
    )


def _traced(trace: dict[str, Any] | None) -> dict[str, Any]:
    return {} if trace is None else {"trace": trace}


def _noted(evidence: dict[str, Any], notes: tuple[str, ...]) -> dict[str, Any]:
    """``evidence`` with the excuses a decision ignored (``ignored_excuses``), when there were any."""
    if notes:
        evidence["ignored_excuses"] = list(notes)
    return evidence


def firing(alerts: Iterable[NewAlert]) -> list[NewAlert]:
    return [a for a in alerts if a.status is AlertStatus.FIRING]
