"""The detection core: per-vehicle state and the checks, fed with decoded messages (pure).

No I/O, no clock: wall times come from the messages (``t_wall_ns``) or are
passed in. The imperative shell (:mod:`tod_detector.service`) decodes samples,
calls ``on_*`` and persists/publishes the :class:`NewAlert` objects returned.
Per-vehicle state is bounded (``max_vehicles``, idle eviction) and keyed by
vehicle id only, so vehicles can be partitioned across detector instances.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from tod_common.maneuver import Maneuver
from tod_common.seq import SeqTracker
from tod_detector.factors import Factor, Factors, suppression_reason
from tod_detector.integrity import CommandIntegrity, MismatchEpisode
from tod_detector.model import AlertKind, AlertStatus, Location, NewAlert, Severity, fingerprint
from tod_detector.physics_stage import GATE_M as TURN_GATE_M
from tod_detector.physics_stage import TurnSignatureStage
from tod_detector.reference import Reference, parse_reference
from tod_detector.residual import ResidualCalibration, ResidualDetector
from tod_detector.route_monitor import ManeuverObservation, OffRouteObservation, RouteMonitor, in_window
from tod_proto import tod_pb2

HEALTH = {tod_pb2.HEALTH_STATUS_OK: "ok", tod_pb2.HEALTH_STATUS_DEGRADED: "degraded",
          tod_pb2.HEALTH_STATUS_FAULT: "fault", tod_pb2.HEALTH_STATUS_UNSPECIFIED: "unknown"}
CONFIG = {tod_pb2.DRIVETRAIN_CONFIG_EV1: "ev1", tod_pb2.DRIVETRAIN_CONFIG_EV2: "ev2",
          tod_pb2.DRIVETRAIN_CONFIG_EV4: "ev4"}
CONTEXT_KIND = {tod_pb2.CONTEXT_KIND_ROAD_CLOSURE: "road_closure", tod_pb2.CONTEXT_KIND_DETOUR: "detour",
                tod_pb2.CONTEXT_KIND_EMERGENCY_VEHICLE: "emergency_vehicle", tod_pb2.CONTEXT_KIND_WEATHER: "weather"}
MANEUVER_WORDS = {Maneuver.STRAIGHT: "straight", Maneuver.LEFT: "left turn", Maneuver.RIGHT: "right turn",
                  Maneuver.UTURN: "U-turn"}


#: A residual episode closes (resolved) after this long without a CUSUM alarm (sim seconds).
RESIDUAL_QUIET_S = 3.0


class TooManyVehicles(Exception):
    """The vehicle limit is reached; the message is rejected (and counted) by the shell."""


def wall(t_wall_ns: int) -> datetime:
    return datetime.fromtimestamp(t_wall_ns / 1e9, UTC) if t_wall_ns > 0 else datetime.fromtimestamp(0, UTC)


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


@dataclass
class VehicleTrack:
    vehicle_id: str
    ref: Reference | None = None
    monitor: RouteMonitor | None = None
    factors: Factors = field(default_factory=Factors)
    commands: CommandIntegrity = field(default_factory=CommandIntegrity)
    seqs: dict[str, SeqTracker] = field(default_factory=dict)
    last: LastTelemetry | None = None
    last_seen_mono: float = 0.0
    stale: bool = False
    deviations: list[tuple[float, str]] = field(default_factory=list)  # (t_sim, what) for later lateness
    residual: ResidualDetector | None = None
    residual_episode: ResidualEpisode | None = None
    residual_episodes: int = 0
    residual_peak: float = 0.0  # highest CUSUM statistic relative to its threshold seen so far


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


class DetectorCore:
    def __init__(self, config: CoreConfig | None = None, turn_stage: TurnSignatureStage | None = None,
                 residual: ResidualCalibration | None = None) -> None:
        """``turn_stage``: the paper's LSTM rule (None = off); ``residual``: the calibration of the
        physics residual detector (None = off)."""
        self.config = config or CoreConfig()
        self.tracks: dict[str, VehicleTrack] = {}
        self.turn_stage = turn_stage
        self.residual_calibration = residual

    # -- state ---------------------------------------------------------------------------------------
    def track(self, vehicle_id: str, now_mono: float) -> VehicleTrack:
        tr = self.tracks.get(vehicle_id)
        if tr is None:
            if len(self.tracks) >= self.config.max_vehicles:
                raise TooManyVehicles(vehicle_id)
            tr = self.tracks[vehicle_id] = VehicleTrack(vehicle_id)
            if self.residual_calibration is not None:
                tr.residual = ResidualDetector(self.residual_calibration)
        tr.last_seen_mono = now_mono
        return tr

    def _seq(self, tr: VehicleTrack, stream: str, header: Any) -> list[NewAlert]:
        st = tr.seqs.setdefault(stream, SeqTracker())
        lost = st.observe(header.seq)
        if lost <= 0:
            return []
        t = header.t_sim
        pos = self._where(tr)
        return [NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, AlertKind.INTEGRITY_STREAM_GAP, stream, int(t // 60)),
            vehicle_id=tr.vehicle_id, kind=AlertKind.INTEGRITY_STREAM_GAP,
            severity=Severity.WARNING if lost > 5 else Severity.INFO, status=AlertStatus.FIRING,
            starts_at_sim=t, starts_at=wall(header.t_wall_ns), location=pos,
            evidence={"stream": stream, "missing": lost, "missing_total": st.missing, "gaps_total": st.gaps},
            summary=f"{tr.vehicle_id}: {lost} message(s) missing on {stream} before seq {header.seq}",
        )]

    @staticmethod
    def _where(tr: VehicleTrack) -> Location | None:
        return None if tr.last is None else Location(lat=tr.last.lat, lon=tr.last.lon)

    # -- inputs --------------------------------------------------------------------------------------
    def on_mission(self, vid: str, msg: tod_pb2.Mission, now_mono: float) -> list[NewAlert]:
        """Install the mission's reference table (``ValueError`` when it is malformed)."""
        ref = parse_reference(msg.geojson)
        tr = self.track(vid, now_mono)
        if tr.ref is not None and tr.ref.mission_id == ref.mission_id:
            return []
        tr.ref, tr.monitor, tr.deviations = ref, RouteMonitor(ref), []
        return []

    def on_context(self, vid: str, ev: tod_pb2.ContextEvent, now_mono: float) -> list[NewAlert]:
        tr = self.track(vid, now_mono)
        if not ev.active:
            tr.factors.cancel(ev.event_id, ev.header.t_sim)
            return []
        origin = tr.ref.origin if tr.ref is not None else None
        x, y = origin.to_xy(ev.longitude_deg, ev.latitude_deg) if origin is not None else (math.inf, math.inf)
        tr.factors.add(Factor(
            event_id=ev.event_id[:128], kind=CONTEXT_KIND.get(ev.kind, "unspecified"),
            intersection_id=ev.intersection_id[:64], x=x, y=y, radius_m=ev.radius_m,
            t_start=ev.t_start, t_end=ev.t_end if ev.t_end > 0 else math.inf, description=ev.description[:200],
        ))
        return []

    def on_command(self, vid: str, cmd: tod_pb2.ControlCommand, now_mono: float) -> list[NewAlert]:
        tr = self.track(vid, now_mono)
        tr.commands.on_sent(cmd.header.seq, cmd.steering_wheel_deg, cmd.accelerator_pct, cmd.brake_pct)
        if tr.residual is not None:
            tr.residual.on_command(cmd.header.seq, cmd.steering_wheel_deg, cmd.accelerator_pct, cmd.brake_pct)
        if self.turn_stage is not None:
            self.turn_stage.on_command(vid, cmd.header.t_sim, cmd.steering_wheel_deg)
        return self._seq(tr, "cmd/operator", cmd.header)

    def on_telemetry(self, vid: str, t: tod_pb2.Telemetry, now_mono: float) -> list[NewAlert]:
        tr = self.track(vid, now_mono)
        alerts = self._seq(tr, "telemetry", t.header)
        if tr.ref is not None:
            x, y = tr.ref.origin.to_xy(t.longitude_deg, t.latitude_deg)
        else:
            x, y = math.nan, math.nan
        tr.last = LastTelemetry(t.header.t_sim, t.header.t_wall_ns, x, y, t.latitude_deg, t.longitude_deg,
                                t.velocity_mps, t.heading_rad, HEALTH.get(t.health, "unknown"),
                                list(t.faults)[:8], CONFIG.get(t.config, "unknown"))
        if tr.stale:
            tr.stale = False
        if t.HasField("echo"):
            ep = tr.commands.on_echo(t.header.t_sim, t.echo.seq, t.echo.steering_wheel_deg,
                                     t.echo.accelerator_pct, t.echo.brake_pct)
            if ep is not None:
                alerts.append(self._mismatch_alert(tr, ep, t))
        if self.turn_stage is not None:
            self.turn_stage.on_telemetry(vid, tr.last.config, t)
        if tr.residual is not None:
            alerts.extend(self._residual(tr, t))
        if tr.monitor is not None:
            maneuvers, offs = tr.monitor.update(t.header.t_sim, x, y, t.heading_rad)
            if self.turn_stage is not None and (
                    nxt := tr.monitor.approaching(x, y, t.heading_rad, TURN_GATE_M)) is not None:
                self.turn_stage.approach(vid, nxt, t.header.t_sim)
            for m in maneuvers:
                if self.turn_stage is not None:
                    self.turn_stage.passed(vid, m.intersection.id, m.t_center)
                if (a := self._maneuver_alert(tr, m, t)) is not None:
                    alerts.append(a)
            alerts.extend(self._off_route_alert(tr, o, t) for o in offs)
        return alerts

    def sweep(self, now_mono: float) -> tuple[list[NewAlert], list[str]]:
        """Stale telemetry alerts and idle eviction; returns (alerts, evicted vehicle ids)."""
        alerts: list[NewAlert] = []
        evicted = [vid for vid, tr in self.tracks.items() if now_mono - tr.last_seen_mono > self.config.idle_ttl_s]
        for vid in evicted:
            del self.tracks[vid]
            if self.turn_stage is not None:
                self.turn_stage.forget(vid)
        for tr in self.tracks.values():
            if tr.last is None or tr.stale or now_mono - tr.last_seen_mono < self.config.stale_after_s:
                continue
            tr.stale = True
            alerts.append(NewAlert(
                fingerprint=fingerprint(tr.vehicle_id, AlertKind.INTEGRITY_STREAM_GAP, "stale", tr.last.t_sim),
                vehicle_id=tr.vehicle_id, kind=AlertKind.INTEGRITY_STREAM_GAP, severity=Severity.WARNING,
                status=AlertStatus.FIRING, starts_at_sim=tr.last.t_sim, starts_at=wall(tr.last.t_wall_ns),
                location=self._where(tr),
                evidence={"stream": "telemetry", "stale_after_s": self.config.stale_after_s},
                summary=f"{tr.vehicle_id}: telemetry stale since t_sim={tr.last.t_sim:.1f}s",
            ))
        return alerts, evicted

    def flush_physics(self) -> list[NewAlert]:
        """Classify the turn windows waiting across all vehicles (one model call per feature set)."""
        if self.turn_stage is None:
            return []
        out = []
        for v in self.turn_stage.flush():
            tr = self.tracks.get(v.vehicle_id)
            if tr is None or tr.ref is None or not v.anomalous:
                continue
            it = v.intersection
            status, reason = self._decide(tr, it.x, it.y, v.t_center, it.id)
            t_wall = tr.last.t_wall_ns if tr.last is not None else 0
            out.append(NewAlert(
                fingerprint=fingerprint(tr.vehicle_id, AlertKind.PHYSICS_TURN_SIGNATURE, tr.ref.mission_id, it.id),
                vehicle_id=tr.vehicle_id, kind=AlertKind.PHYSICS_TURN_SIGNATURE, severity=Severity.CRITICAL,
                status=status, starts_at_sim=v.t_center, starts_at=wall(t_wall),
                location=Location(lat=it.lat, lon=it.lon), intersection_id=it.id, expected=str(it.maneuver),
                observed=v.predicted,
                evidence={"log_proba": {c: round(p, 4) for c, p in v.log_proba.items()},
                          "rule": "log P(expected) < log P(other)", "t_decided": round(v.t_decided, 2)},
                summary=(f"{tr.vehicle_id}: the physical signature at {it.id} looks like a "
                         f"{MANEUVER_WORDS[Maneuver(v.predicted)]}, not the expected "
                         f"{MANEUVER_WORDS[it.maneuver]}"),
                suppressed_reason=reason,
            ))
        return out

    def _residual(self, tr: VehicleTrack, t: tod_pb2.Telemetry) -> list[NewAlert]:
        assert tr.residual is not None and tr.last is not None
        step = tr.residual.on_telemetry(
            t.header.t_sim, t.echo.seq if t.HasField("echo") else None, tr.last.config, t.velocity_mps,
            t.yaw_rate_radps, t.ay_mps2, list(t.wheel_speed_radps))
        h = tr.residual.cusum.h
        tr.residual_peak = max(tr.residual_peak, (h if step.alarm else step.cusum) / h)
        now = t.header.t_sim
        ep = tr.residual_episode
        if step.alarm:
            if ep is None or now - ep.t_last_alarm > RESIDUAL_QUIET_S:
                tr.residual_episodes += 1
                ep = tr.residual_episode = ResidualEpisode(tr.residual_episodes, now, now, 1, step.score)
                return [self._residual_alert(tr, ep, t, closed=False)]
            ep.t_last_alarm, ep.alarms, ep.peak_score = now, ep.alarms + 1, max(ep.peak_score, step.score)
            return []
        if ep is not None and now - ep.t_last_alarm > RESIDUAL_QUIET_S:
            tr.residual_episode = None
            return [self._residual_alert(tr, ep, t, closed=True)]
        return []

    def _residual_alert(self, tr: VehicleTrack, ep: ResidualEpisode, t: tod_pb2.Telemetry, closed: bool
                        ) -> NewAlert:
        assert tr.last is not None
        health, faults = tr.last.health, tr.last.faults
        reason = suppression_reason(None, "ok" if health == "unknown" else health, faults)
        status = AlertStatus.SUPPRESSED if reason else (AlertStatus.RESOLVED if closed else AlertStatus.FIRING)
        return NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, AlertKind.PHYSICS_RESIDUAL, ep.number, ep.t_start),
            vehicle_id=tr.vehicle_id, kind=AlertKind.PHYSICS_RESIDUAL, severity=Severity.CRITICAL, status=status,
            starts_at_sim=ep.t_start, ends_at_sim=ep.t_last_alarm if closed else None,
            starts_at=wall(t.header.t_wall_ns), ends_at=wall(t.header.t_wall_ns) if closed else None,
            location=self._where(tr), expected="response of the operator's command (single-track model)",
            observed=f"residual score {ep.peak_score:.1f}",
            evidence={"peak_score": round(ep.peak_score, 2), "alarms": ep.alarms,
                      "cusum_k": tr.residual.cusum.k if tr.residual else None,
                      "cusum_h": tr.residual.cusum.h if tr.residual else None},
            summary=(f"{tr.vehicle_id}: the vehicle's yaw/lateral response does not follow the operator's "
                     f"command since t={ep.t_start:.1f}s"),
            suppressed_reason=reason,
        )

    # -- alert construction --------------------------------------------------------------------------
    def _decide(self, tr: VehicleTrack, x: float, y: float, t_sim: float, iid: str | None
                ) -> tuple[AlertStatus, str | None]:
        health = tr.last.health if tr.last is not None else "unknown"
        faults = tr.last.faults if tr.last is not None else []
        reason = suppression_reason(tr.factors.excuse(x, y, t_sim, iid), "ok" if health == "unknown" else health,
                                    faults)
        return (AlertStatus.SUPPRESSED, reason) if reason else (AlertStatus.FIRING, None)

    def _maneuver_alert(self, tr: VehicleTrack, m: ManeuverObservation, t: tod_pb2.Telemetry) -> NewAlert | None:
        it = m.intersection
        assert tr.ref is not None
        loc = Location(lat=it.lat, lon=it.lon)
        base: dict[str, Any] = {
                "vehicle_id": tr.vehicle_id, "starts_at_sim": m.t_enter, "starts_at": wall(t.header.t_wall_ns),
                "location": loc, "intersection_id": it.id}
        if m.executed != it.maneuver:
            status, reason = self._decide(tr, it.x, it.y, m.t_center, it.id)
            tr.deviations.append((m.t_center, f"{it.id} {m.executed}"))
            return NewAlert(
                fingerprint=fingerprint(tr.vehicle_id, AlertKind.ROUTE_WRONG_MANEUVER, tr.ref.mission_id, it.id),
                kind=AlertKind.ROUTE_WRONG_MANEUVER, severity=Severity.CRITICAL, status=status,
                expected=str(it.maneuver), observed=str(m.executed), ends_at_sim=t.header.t_sim,
                evidence={"heading_change_deg": round(m.heading_change_deg, 1), "mission_id": tr.ref.mission_id},
                summary=(f"{tr.vehicle_id} made a {MANEUVER_WORDS[m.executed]} at {it.id} where the route "
                         f"expects a {MANEUVER_WORDS[it.maneuver]}"),
                suppressed_reason=reason, **base,
            )
        if in_window(it, m.t_center):
            return None
        status, reason = self._decide(tr, it.x, it.y, m.t_center, it.id)
        late = m.t_center > it.eta_s + it.window_s
        earlier = [d for d in tr.deviations if d[0] < m.t_center]
        if status is AlertStatus.FIRING and late and earlier:
            status, reason = AlertStatus.SUPPRESSED, f"delay explained by the earlier deviation at {earlier[-1][1]}"
        return NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, AlertKind.ROUTE_TIME_WINDOW, tr.ref.mission_id, it.id),
            kind=AlertKind.ROUTE_TIME_WINDOW, severity=Severity.WARNING, status=status,
            expected=f"{it.eta_s - it.window_s:.1f}..{it.eta_s + it.window_s:.1f}s", observed=f"{m.t_center:.1f}s",
            evidence={"eta_s": it.eta_s, "window_s": it.window_s, "t_sim": round(m.t_center, 2),
                      "mission_id": tr.ref.mission_id},
            summary=(f"{tr.vehicle_id} reached {it.id} {'late' if late else 'early'}: t={m.t_center:.0f}s, "
                     f"expected {it.eta_s:.0f}±{it.window_s:.0f}s"),
            suppressed_reason=reason, **base,
        )

    def _off_route_alert(self, tr: VehicleTrack, o: OffRouteObservation, t: tod_pb2.Telemetry) -> NewAlert:
        assert tr.ref is not None
        status, reason = self._decide(tr, o.x, o.y, o.t_start, None)
        if o.ended_at is None:
            tr.deviations.append((o.t_start, "off-route"))
        lon, lat = tr.ref.origin.to_lonlat(o.x, o.y)
        return NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, AlertKind.ROUTE_OFF_ROUTE, tr.ref.mission_id, o.excursion),
            vehicle_id=tr.vehicle_id, kind=AlertKind.ROUTE_OFF_ROUTE, severity=Severity.WARNING,
            status=AlertStatus.RESOLVED if o.ended_at is not None and status is AlertStatus.FIRING else status,
            starts_at_sim=o.t_start, ends_at_sim=o.ended_at, starts_at=wall(t.header.t_wall_ns),
            ends_at=wall(t.header.t_wall_ns) if o.ended_at is not None else None,
            location=Location(lat=lat, lon=lon),
            evidence={"max_distance_m": round(o.distance_m, 1), "excursion": o.excursion,
                      "mission_id": tr.ref.mission_id},
            summary=(f"{tr.vehicle_id} left the route corridor at t={o.t_start:.0f}s"
                     + (f", back at t={o.ended_at:.0f}s" if o.ended_at is not None else "")),
            suppressed_reason=reason,
        )

    def _mismatch_alert(self, tr: VehicleTrack, ep: MismatchEpisode, t: tod_pb2.Telemetry) -> NewAlert:
        closed = ep.ended_at is not None
        return NewAlert(
            fingerprint=fingerprint(tr.vehicle_id, AlertKind.INTEGRITY_COMMAND_MISMATCH, ep.episode, ep.t_start),
            vehicle_id=tr.vehicle_id, kind=AlertKind.INTEGRITY_COMMAND_MISMATCH, severity=Severity.CRITICAL,
            status=AlertStatus.RESOLVED if closed else AlertStatus.FIRING,
            starts_at_sim=ep.t_start, ends_at_sim=ep.ended_at, starts_at=wall(t.header.t_wall_ns),
            ends_at=wall(t.header.t_wall_ns) if closed else None, location=self._where(tr),
            expected="echo equals the operator's command",
            observed=("unknown command seq" if ep.unknown_seq else f"steering off by {ep.max_sw_dev_deg:.1f} deg"),
            evidence={"max_sw_dev_deg": round(ep.max_sw_dev_deg, 2),
                      "max_pedal_dev_pct": round(ep.max_pedal_dev_pct, 2),
                      "samples": ep.samples, "unknown_seq": ep.unknown_seq},
            summary=(f"{tr.vehicle_id}: executed command differs from the operator's "
                     f"(steering up to {ep.max_sw_dev_deg:.0f} deg off) since t={ep.t_start:.1f}s"),
        )


def firing(alerts: Iterable[NewAlert]) -> list[NewAlert]:
    return [a for a in alerts if a.status is AlertStatus.FIRING]
