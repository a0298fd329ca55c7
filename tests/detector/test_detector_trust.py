"""Issue 8, part 3: nothing an attacker can write alone silences the detector.

Suppression excuses per alert kind (health only for route checks, only authenticated and
plausible; context only from authenticated operator/infrastructure publishers), deduplicated
authentication-failure alerts with bounded state, and a pinned drivetrain with the residual
running on a conservative default model when the config is unknown.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tod_common.geo import DEFAULT_ORIGIN
from tod_detector import events
from tod_detector.core import CoreConfig, DetectorCore, TooManyVehicles, wall
from tod_detector.factors import (
    EXCUSES,
    CommandEvidence,
    Excuse,
    Factor,
    HealthReport,
    decide,
    health_excuse,
)
from tod_detector.fuzz import Drive
from tod_detector.integrity import AUTH_QUIET_S, AUTH_UPDATE_S, CONFIG_QUIET_S
from tod_detector.model import AlertKind, AlertStatus, NewAlert
from tod_detector.physics_stage import (
    CONSERVATIVE,
    ConservativeResidualModel,
    PinnedResidual,
    conservative_config,
)
from tod_detector.reference import parse_reference
from tod_detector.residual import GAIN_PRIOR_SD, NOISE_MAX, ResidualCalibration
from tod_proto import codec, tod_pb2

ORIGIN = DEFAULT_ORIGIN
ROOT = Path(__file__).resolve().parents[2]
MISSION = (ROOT / "services/operator-sim/src/tod_operator_sim/missions").glob("*.geojson")
MISSION_TEXT = sorted(MISSION)[0].read_text(encoding="utf-8")
CAL = ResidualCalibration.load()
WRONG_TURN = [(0.0, 0.0), (120.0, 0.0), (120.0, -120.0)]  # right at I01 where the route expects a left
ROUTE = [(0.0, 0.0), (120.0, 0.0), (120.0, 120.0), (240.0, 120.0)]  # I01 (120, 0) left, I02 (120, 120) right


def mission_geojson() -> str:
    feats: list[dict[str, Any]] = [{
        "type": "Feature", "properties": {"mission_id": "m-test", "origin": {"lon": ORIGIN.lon, "lat": ORIGIN.lat}},
        "geometry": {"type": "LineString", "coordinates": [list(ORIGIN.to_lonlat(x, y)) for x, y in ROUTE]}}]
    for iid, k, man, eta in (("I01", 1, "lt", 12.0), ("I02", 2, "rt", 24.0)):
        point = {"type": "Point", "coordinates": list(ORIGIN.to_lonlat(*ROUTE[k]))}
        feats.append({"type": "Feature", "geometry": point,
                      "properties": {"id": iid, "maneuver": man, "eta_s": eta, "window_s": 6.0, "route_index": k}})
    return json.dumps({"type": "FeatureCollection", "features": feats})


def drive(path: list[tuple[float, float]], speed: float = 10.0, dt: float = 0.1) -> list[tuple[float, float, float]]:
    out: list[tuple[float, float, float]] = []
    for (x0, y0), (x1, y1) in itertools.pairwise(path):
        n = max(1, int(math.hypot(x1 - x0, y1 - y0) / (speed * dt)))
        h = math.atan2(y1 - y0, x1 - x0)
        out += [(x0 + (x1 - x0) * i / n, y0 + (y1 - y0) * i / n, h) for i in range(n)]
    return out


class Run:
    """One vehicle (ev1) on the test mission; telemetry and context as the shell would deliver them."""

    def __init__(self, core: DetectorCore | None = None, vid: str = "van-1") -> None:
        self.core = core or DetectorCore()
        self.vid, self.seq, self.t = vid, 0, 0.0
        self.alerts: list[NewAlert] = []
        self.core.on_mission(vid, mission_geojson(), 0.0)

    def telemetry(self, x: float, y: float, h: float, *, health: int = tod_pb2.HEALTH_STATUS_OK,
                  echo: tuple[int, float] | None = None, faults: tuple[str, ...] = (),
                  authenticated: bool = False) -> None:
        lon, lat = ORIGIN.to_lonlat(x, y)
        t = tod_pb2.Telemetry(header=codec.header(self.vid, self.seq, self.t, 1_000_000_000 + self.seq),
                              health=health, latitude_deg=lat, longitude_deg=lon, heading_rad=h, velocity_mps=10.0,
                              config=tod_pb2.DRIVETRAIN_CONFIG_EV1, faults=list(faults))
        if echo is not None:
            t.echo.CopyFrom(tod_pb2.CommandEcho(seq=echo[0], steering_wheel_deg=echo[1]))
        self.alerts += self.core.on_telemetry(self.vid, events.telemetry(t), 0.0, authenticated=authenticated)
        self.seq += 1
        self.t = round(self.t + 0.1, 3)

    def path(self, path: list[tuple[float, float]], **kw: Any) -> None:
        for x, y, h in drive(path):
            self.telemetry(x, y, h, **kw)

    def context(self, intersection_id: str, x: float, y: float, radius: float = 150.0,
                publisher_role: str | None = "operator") -> None:
        lon, lat = ORIGIN.to_lonlat(x, y)
        self.alerts += self.core.on_context(self.vid, events.context(tod_pb2.ContextEvent(
            header=codec.header(self.vid, 0, self.t), event_id=f"closure-{intersection_id}",
            kind=tod_pb2.CONTEXT_KIND_ROAD_CLOSURE, intersection_id=intersection_id, latitude_deg=lat,
            longitude_deg=lon, radius_m=radius, t_start=self.t, active=True, description="roadworks")), 0.0,
            publisher_role=publisher_role)


def _tlm(vid: str, seq: int, t: float = 0.0) -> tod_pb2.Telemetry:
    return tod_pb2.Telemetry(header=codec.header(vid, seq, t, 1_000_000_000), latitude_deg=ORIGIN.lat,
                             longitude_deg=ORIGIN.lon, health=tod_pb2.HEALTH_STATUS_OK,
                             config=tod_pb2.DRIVETRAIN_CONFIG_EV1)


def _wrong(r: Run) -> NewAlert:
    return next(a for a in r.alerts if a.kind is AlertKind.ROUTE_WRONG_MANEUVER)


# -- the excuse table, pure ---------------------------------------------------------------------------------


def test_each_kind_admits_only_its_listed_excuses() -> None:
    assert EXCUSES[AlertKind.ROUTE_WRONG_MANEUVER] == {Excuse.CONTEXT, Excuse.HEALTH}
    assert EXCUSES[AlertKind.ROUTE_OFF_ROUTE] == {Excuse.CONTEXT, Excuse.HEALTH}
    assert EXCUSES[AlertKind.ROUTE_TIME_WINDOW] == {Excuse.CONTEXT, Excuse.HEALTH, Excuse.EARLIER_DEVIATION}
    assert EXCUSES[AlertKind.PHYSICS_TURN_SIGNATURE] == {Excuse.CONTEXT}
    for kind in AlertKind:
        if kind.value.startswith(("physics.", "integrity.")):
            assert Excuse.HEALTH not in EXCUSES.get(kind, frozenset()), kind
        if kind.value.startswith("integrity.") or kind is AlertKind.PHYSICS_RESIDUAL:
            assert not EXCUSES.get(kind), kind


FACTOR = Factor("ev-1", "weather", "", 0.0, 0.0, 1e5, 0.0, math.inf, "rain", "operator")
GOOD_HEALTH = ("vehicle health degraded (command_timeout), authenticated and plausible", None)


@pytest.mark.parametrize("kind", [k for k in AlertKind if k.value.startswith("integrity.")]
                         + [AlertKind.PHYSICS_RESIDUAL])
def test_nothing_excuses_the_residual_or_integrity_and_the_decision_says_what_it_ignored(kind: AlertKind) -> None:
    d = decide(kind, factor=FACTOR, health=GOOD_HEALTH, health_status="degraded", earlier_deviation="I01 rt")
    assert d.reason is None
    assert f"context event ev-1 is not an excuse for {kind}" in d.notes
    assert f"vehicle health degraded is not an excuse for {kind}" in d.notes


def test_the_turn_signature_takes_a_trusted_context_but_never_health() -> None:
    assert decide(AlertKind.PHYSICS_TURN_SIGNATURE, health=GOOD_HEALTH, health_status="degraded").reason is None
    d = decide(AlertKind.PHYSICS_TURN_SIGNATURE, factor=FACTOR)
    assert d.reason is not None and "ev-1 (from operator)" in d.reason


def test_an_untrusted_factor_never_excuses_and_is_noted() -> None:
    forged = Factor("ctx-atk-1", "weather", "", 0.0, 0.0, 5e4, 0.0, math.inf, "rain", None)
    d = decide(AlertKind.ROUTE_WRONG_MANEUVER, untrusted=forged)
    assert d.reason is None and d.notes == ("ignored unauthenticated context event ctx-atk-1",)


EV = CommandEvidence(t_sim=10.0)  # no operator command, no echo seen: a timeout cannot be contradicted


@pytest.mark.parametrize(("report", "ev", "excuses", "note"), [
    (HealthReport("degraded", ("command_timeout",), True), EV, True, None),
    (HealthReport("fault", ("command_timeout",), True), EV, True, None),
    (HealthReport("degraded", ("command_timeout",), False), EV, False, "not in authenticated telemetry"),
    (HealthReport("degraded", (), True), EV, False, "no fault named"),
    (HealthReport("degraded", ("steering_actuator_degraded",), True), EV, False, "unknown fault"),
    (HealthReport("degraded", ("command_timeout", "brake_pressure_low"), True), EV, False, "unknown fault"),
    # commands reach the vehicle (fresh operator commands, the echo advancing): the claim is false
    (HealthReport("degraded", ("command_timeout",), True),
     CommandEvidence(10.0, last_operator_cmd_t=9.9, last_echo_advance_t=10.0), False, "echo seq advancing"),
    # only one of the two: the link may be cut (operator sends, vehicle does not receive) or the operator stopped
    (HealthReport("degraded", ("command_timeout",), True),
     CommandEvidence(10.0, last_operator_cmd_t=9.9, last_echo_advance_t=9.0), True, None),
    (HealthReport("degraded", ("command_timeout",), True),
     CommandEvidence(10.0, last_operator_cmd_t=8.0, last_echo_advance_t=10.0), True, None),
    # the failsafe brakes: a vehicle that speeds up is not in it
    (HealthReport("degraded", ("command_timeout",), True), CommandEvidence(10.0, speed_rise_mps=3.0), False,
     "sped up"),
    (HealthReport("ok", (), False), EV, False, None),
    (HealthReport("unknown", (), True), EV, False, None),
])
def test_health_excuses_only_when_authenticated_and_plausible(report: HealthReport, ev: CommandEvidence,
                                                              excuses: bool, note: str | None) -> None:
    reason, why_not = health_excuse(report, ev)
    assert (reason is not None) is excuses
    if note is None:
        assert why_not is None
    else:
        assert why_not is not None and note in why_not


# -- context events through the core ----------------------------------------------------------------------


@pytest.mark.parametrize(("role", "counted"), [(None, "unauthenticated"), ("vehicle", "untrusted_role"),
                                               ("mitm", "untrusted_role")])
def test_a_context_event_not_from_an_authenticated_operator_never_suppresses(role: str | None, counted: str) -> None:
    r = Run()
    r.context("I01", 120.0, 0.0, radius=50_000.0, publisher_role=role)
    r.path(WRONG_TURN)
    a = _wrong(r)
    assert a.status is AlertStatus.FIRING and a.suppressed_reason is None
    source = "unauthenticated" if role is None else f"from {role}"
    assert a.evidence["ignored_excuses"] == [f"ignored {source} context event closure-I01"]
    assert r.core.context_events == {"trusted": 0, "unauthenticated": 0, "untrusted_role": 0} | {counted: 1}


@pytest.mark.parametrize("role", ["operator", "infrastructure"])
def test_an_authenticated_operator_or_infrastructure_event_suppresses_with_its_role(role: str) -> None:
    r = Run()
    r.context("I01", 120.0, 0.0, publisher_role=role)
    r.path(WRONG_TURN)
    a = _wrong(r)
    assert a.status is AlertStatus.SUPPRESSED
    assert a.suppressed_reason is not None and f"closure-I01 (from {role})" in a.suppressed_reason
    assert r.core.context_events["trusted"] == 1


def test_an_unauthenticated_cancel_does_not_lift_a_trusted_factor() -> None:
    r = Run()
    r.context("I01", 120.0, 0.0, publisher_role="operator")
    cancel = tod_pb2.ContextEvent(header=codec.header("van-1", 1, 0.0), event_id="closure-I01", active=False)
    r.core.on_context("van-1", events.context(cancel), 0.0)  # forged: no publisher role
    r.path(WRONG_TURN)
    assert _wrong(r).status is AlertStatus.SUPPRESSED
    r2 = Run()
    r2.context("I01", 120.0, 0.0, publisher_role="operator")
    # the operator's own cancel does
    r2.core.on_context("van-1", events.context(cancel), 0.0, publisher_role="operator")
    r2.path(WRONG_TURN)
    assert _wrong(r2).status is AlertStatus.FIRING


def test_a_flood_of_forged_context_events_stays_bounded() -> None:
    r = Run()
    for i in range(5000):
        ev = tod_pb2.ContextEvent(header=codec.header("van-1", i, 0.0), event_id=f"f{i}", active=True,
                                  radius_m=10.0, t_start=0.0)
        r.core.on_context("van-1", events.context(ev), 0.0)
    tr = r.core.tracks["van-1"]
    assert len(tr.untrusted) <= 32 and len(tr.factors) == 0
    assert r.core.context_events["unauthenticated"] == 5000


# -- health through the core -------------------------------------------------------------------------------


def test_unauthenticated_degraded_health_does_not_suppress_and_is_noted() -> None:
    r = Run()
    r.path(WRONG_TURN, health=tod_pb2.HEALTH_STATUS_DEGRADED, faults=("command_timeout",))
    a = _wrong(r)
    assert a.status is AlertStatus.FIRING
    assert any("not in authenticated telemetry" in n for n in a.evidence["ignored_excuses"])


def test_an_authenticated_timeout_claim_while_commands_flow_does_not_suppress() -> None:
    """The insider's health_spoof: a signed DEGRADED/command_timeout while the operator's commands arrive
    and the vehicle's echo seq advances."""
    r = Run()
    for k, (x, y, h) in enumerate(drive(WRONG_TURN)):
        r.core.on_command("van-1", events.command(tod_pb2.ControlCommand(header=codec.header("van-1", k, r.t))), 0.0,
                          authenticated=True)
        r.telemetry(x, y, h, echo=(k, 0.0), health=tod_pb2.HEALTH_STATUS_DEGRADED, faults=("command_timeout",),
                    authenticated=True)
    a = _wrong(r)
    assert a.status is AlertStatus.FIRING
    assert any("command_timeout implausible" in n and "echo seq advancing" in n for n in a.evidence["ignored_excuses"])


def test_an_authenticated_unknown_fault_does_not_suppress() -> None:
    r = Run()
    r.path(WRONG_TURN, health=tod_pb2.HEALTH_STATUS_DEGRADED, faults=("steering_actuator_degraded",),
           authenticated=True)
    a = _wrong(r)
    assert a.status is AlertStatus.FIRING
    assert any("unknown fault" in n for n in a.evidence["ignored_excuses"])


def _attacked(core: DetectorCore, *, config: str = "ev4", spoof_config: int | None = None,
              degraded: bool = False, authenticated: bool = True) -> Iterator[list[NewAlert]]:
    """Mission 0001 driven with a 200 deg FDI for 13 s (the residual's and the mismatch check's case)."""
    ref = parse_reference(MISSION_TEXT)
    yield core.on_reference("v0", ref, 0.0)
    d = Drive("v0", ref, config=config, speed_mps=8.0)
    for k in range(300):
        d.fdi_deg = 200.0 if 30 <= k < 160 else 0.0
        cmd, tlm = d.step()
        if degraded and d.fdi_deg:
            tlm.health = tod_pb2.HEALTH_STATUS_DEGRADED
            tlm.faults.append("command_timeout")
        if spoof_config is not None:
            tlm.config = spoof_config  # type: ignore[assignment]
        yield core.on_command("v0", events.command(cmd), 0.0, authenticated=authenticated)
        yield core.on_telemetry("v0", events.telemetry(tlm), 0.0, authenticated=authenticated)


def _run(**kw: object) -> list[NewAlert]:
    core = DetectorCore(CoreConfig(idle_ttl_s=math.inf, stale_after_s=math.inf), residual=CAL)
    return [a for batch in _attacked(core, **kw) for a in batch]  # type: ignore[arg-type]


def test_signed_degraded_health_never_suppresses_the_residual_or_the_mismatch() -> None:
    alerts = _run(degraded=True)
    res = [a for a in alerts if a.kind is AlertKind.PHYSICS_RESIDUAL]
    mm = [a for a in alerts if a.kind is AlertKind.INTEGRITY_COMMAND_MISMATCH]
    assert res and mm
    assert all(a.status is not AlertStatus.SUPPRESSED for a in res + mm)
    assert res[0].status is AlertStatus.FIRING
    assert "vehicle health degraded is not an excuse for physics.residual" in res[0].evidence["ignored_excuses"]


# -- authentication failures ------------------------------------------------------------------------------


def test_auth_failures_raise_one_deduplicated_alert_per_episode() -> None:
    core = DetectorCore()
    r = Run(core)
    r.path([(0.0, 0.0), (10.0, 0.0)])  # an established vehicle
    out: list[NewAlert] = []
    for i in range(100):  # 10 Hz of forged commands for 10 s
        out += core.on_auth_failure("van-1", "cmd/vehicle" if i % 2 else "telemetry", "auth", i * 0.1)
    assert out[0].status is AlertStatus.FIRING and out[0].kind is AlertKind.INTEGRITY_AUTH_FAILURE
    assert len({a.fingerprint for a in out}) == 1
    assert 2 <= len(out) <= 1 + 10 / AUTH_UPDATE_S  # updates at most every AUTH_UPDATE_S, never per message
    assert out[-1].evidence["failures"] > out[0].evidence["failures"]
    assert out[0].evidence["by_stream"] == {"telemetry": 1} and out[0].evidence["by_reason"] == {"auth": 1}
    def auth(alerts: list[NewAlert]) -> list[NewAlert]:  # (the sweep also finds the telemetry stale)
        return [a for a in alerts if a.kind is AlertKind.INTEGRITY_AUTH_FAILURE]

    assert auth(core.sweep(9.9 + AUTH_QUIET_S * 0.5)[0]) == []  # still within the quiet period
    (done,) = auth(core.sweep(9.9 + AUTH_QUIET_S + 0.1)[0])
    assert (done.fingerprint, done.status) == (out[0].fingerprint, AlertStatus.RESOLVED)
    assert done.evidence["failures"] == 100 and done.evidence["by_stream"] == {"telemetry": 50, "cmd/vehicle": 50}
    assert done.ends_at is not None and done.ends_at >= done.starts_at
    again = core.on_auth_failure("van-1", "telemetry", "auth", 100.0)
    assert again[0].status is AlertStatus.FIRING and again[0].fingerprint != done.fingerprint
    assert core.auth_failures_total == 101


def test_a_late_failure_closes_the_quiet_episode_without_a_sweep() -> None:
    core = DetectorCore()
    Run(core)  # a mission: established
    (first,) = core.on_auth_failure("van-1", "mission", "auth", 0.0)
    closed, opened = core.on_auth_failure("van-1", "mission", "freshness", AUTH_QUIET_S + 5.0)
    assert (closed.fingerprint, closed.status) == (first.fingerprint, AlertStatus.RESOLVED)
    assert opened.status is AlertStatus.FIRING and opened.evidence["by_reason"] == {"freshness": 1}


def test_hostile_ids_grow_no_memory_and_one_message_garbage_raises_no_alert() -> None:
    core = DetectorCore(CoreConfig(max_vehicles=50, idle_ttl_s=5.0, stale_after_s=1.0, stale_min_samples=10))
    alerts: list[NewAlert] = []
    for i in range(50):
        alerts += core.on_auth_failure(f"g{i}", "telemetry", "auth", 0.0)
    with pytest.raises(TooManyVehicles):  # every slot active: rejected like any message
        core.on_auth_failure("g-new", "telemetry", "auth", 0.5)
    for i in range(50, 2000):  # once idle, each new id takes an idle one's slot
        alerts += core.on_auth_failure(f"g{i}", "telemetry", "a" * 500 + str(i), 2.0 + i * 0.05)
    assert alerts == [] and len(core.tracks) <= 50 and len(core._auth_open) <= 50
    assert core.auth_failures_total == 2000
    for k in range(10):  # a forged stream on one id is not garbage: it alerts at stale_min_samples failures
        alerts += core.on_auth_failure("g1999", "telemetry", f"r{k}", 102.0 + k * 0.1)
    (a,) = alerts
    assert a.vehicle_id == "g1999" and a.evidence["failures"] == 10
    assert len(a.evidence["by_reason"]) <= 8 and all(len(k) <= 32 for k in a.evidence["by_reason"])


def test_a_rise_of_the_vehicles_rejected_command_count_is_an_auth_failure() -> None:
    core = DetectorCore()
    Run(core)
    alerts: list[NewAlert] = []
    for seq, rejected in enumerate([3, 3, 3, 7, 7, 2, 2]):  # baseline 3, +4, then a vehicle restart (2)
        t = _tlm("van-1", seq, seq / 10)
        t.commands_rejected_auth = rejected
        alerts += core.on_telemetry("van-1", events.telemetry(t), seq * 0.1, authenticated=True)
    (a,) = [a for a in alerts if a.kind is AlertKind.INTEGRITY_AUTH_FAILURE]
    assert a.evidence["by_stream"] == {"cmd/vehicle": 4} and a.evidence["by_reason"] == {"rejected_by_vehicle": 4}
    assert a.starts_at == wall(1_000_000_000)  # the telemetry's wall time


def test_auth_failure_alerts_are_stored_with_possible_times_and_json_evidence() -> None:
    core = DetectorCore()
    # a single failure of an unknown vehicle: no alert, nothing raised (even at now = NaN)
    assert core.on_auth_failure("van-9", "telemetry", "auth", math.nan) == []
    out: list[NewAlert] = []
    for k in range(10):
        out += core.on_auth_failure("van-9", "telemetry", "auth", float(k))
    (b,) = out
    json.dumps(b.evidence)
    assert b.starts_at.year == 1970  # no wall time known at all: the epoch, never an error


# -- drivetrain configuration ------------------------------------------------------------------------------


def test_the_conservative_default_is_the_worst_fitting_shipped_model_with_learning_held() -> None:
    name = conservative_config(CAL)
    assert name in CAL.models
    rms = CAL.identification["configs"]

    def misfit(c: str) -> float:
        return sum(rms[c]["residual_rms"][ch] / CAL.sigmas[ch].floor for ch in ("yaw", "ay", "wheel"))

    assert misfit(name) == max(misfit(c) for c in CAL.models)
    det = PinnedResidual(CAL)
    for k in range(200):  # standing still: a learning model would bring its noise level down to ~1
        det.on_telemetry(k * 0.1, None, CONSERVATIVE, 0.0, 0.0, 0.0, [0.0] * 4)
    assert isinstance(det.model, ConservativeResidualModel)
    assert det.model.noise == [NOISE_MAX] * 3 and det.model.gain_sd == GAIN_PRIOR_SD
    assert conservative_config(ResidualCalibration(models={})) is None


def test_an_unknown_config_alerts_and_the_residual_still_catches_the_attack() -> None:
    known = _run()
    unknown = _run(spoof_config=99)
    for alerts in (known, unknown):
        assert any(a.kind is AlertKind.PHYSICS_RESIDUAL and a.status is AlertStatus.FIRING for a in alerts)
    assert not any(a.kind is AlertKind.INTEGRITY_UNKNOWN_CONFIG for a in known)
    (u,) = [a for a in unknown if a.kind is AlertKind.INTEGRITY_UNKNOWN_CONFIG]
    assert u.status is AlertStatus.FIRING and u.observed == "unknown (99)" and u.evidence["pinned"] is None
    assert u.evidence["residual"].startswith("conservative default")
    assert u.evidence["turn_signature"] == "off (not configured)"
    res = next(a for a in unknown if a.kind is AlertKind.PHYSICS_RESIDUAL)
    assert res.evidence["model"].startswith("conservative default")


def test_the_first_config_is_pinned_and_a_change_keeps_the_pinned_model() -> None:
    core = DetectorCore(CoreConfig(idle_ttl_s=math.inf, stale_after_s=math.inf, stale_min_samples=3), residual=CAL)
    alerts: list[NewAlert] = []
    for seq in range(90):
        t = _tlm("van-1", seq, seq / 10)
        t.config = tod_pb2.DRIVETRAIN_CONFIG_EV2 if seq < 20 or seq >= 30 else tod_pb2.DRIVETRAIN_CONFIG_EV4
        alerts += core.on_telemetry("van-1", events.telemetry(t), 0.0, authenticated=True)
        if 20 <= seq < 30:
            tr = core.tracks["van-1"]
            assert tr.residual is not None and tr.residual.model is not None
            assert tr.residual.model.spec.config == "ev2"  # the spoofed ev4 does not switch the model
    changes = [a for a in alerts if a.kind is AlertKind.INTEGRITY_CONFIG_CHANGE]
    assert [a.status for a in changes] == [AlertStatus.FIRING, AlertStatus.RESOLVED]
    assert len({a.fingerprint for a in changes}) == 1
    c = changes[0]
    assert (c.expected, c.observed, c.evidence["pinned"], c.evidence["pinned_from"]) == (
        "drivetrain ev2", "ev4", "ev2", "authenticated telemetry")
    assert changes[1].ends_at_sim == pytest.approx(2.9)
    assert changes[1].starts_at_sim == pytest.approx(2.0)
    # resolved by the first conforming sample more than CONFIG_QUIET_S after the last offending one
    resolved_at = next(i for i, a in enumerate(alerts) if a.status is AlertStatus.RESOLVED)
    assert resolved_at == len(alerts) - 1 and 2.9 + CONFIG_QUIET_S < 8.9


def test_an_authenticated_config_replaces_a_pin_from_unauthenticated_telemetry_not_the_reverse() -> None:
    core = DetectorCore(CoreConfig(stale_min_samples=1))
    alerts: list[NewAlert] = []
    for seq, (cfg, auth) in enumerate([(tod_pb2.DRIVETRAIN_CONFIG_EV1, False), (tod_pb2.DRIVETRAIN_CONFIG_EV4, True),
                                       (tod_pb2.DRIVETRAIN_CONFIG_EV1, False)]):
        t = _tlm("van-1", seq, seq / 10)
        t.config = cfg
        alerts += core.on_telemetry("van-1", events.telemetry(t), 0.0, authenticated=auth)
    pin = core.tracks["van-1"].pin
    assert (pin.pinned, pin.authenticated, pin.repinned_from) == ("ev4", True, "ev1")
    (c,) = [a for a in alerts if a.kind is AlertKind.INTEGRITY_CONFIG_CHANGE]
    assert c.observed == "ev1" and c.evidence["pinned"] == "ev4"


def test_garbage_ids_with_no_config_raise_no_unknown_config_alert() -> None:
    core = DetectorCore(CoreConfig(max_vehicles=200))
    alerts: list[NewAlert] = []
    for i in range(100):
        t = _tlm(f"g{i}", 0)
        t.config = tod_pb2.DRIVETRAIN_CONFIG_UNSPECIFIED
        alerts += core.on_telemetry(f"g{i}", events.telemetry(t), 0.0)
    assert alerts == []
    r = Run(core, vid="van-7")  # a mission makes the stream established: the first sample alerts
    t = _tlm("van-7", 0)
    t.config = tod_pb2.DRIVETRAIN_CONFIG_UNSPECIFIED
    (a,) = core.on_telemetry("van-7", events.telemetry(t), 0.0)
    assert (a.kind, a.observed) == (AlertKind.INTEGRITY_UNKNOWN_CONFIG, "unspecified (0)") and r.alerts == []


# -- operator commands ------------------------------------------------------------------------------------


def test_unauthenticated_commands_cannot_overwrite_an_authenticated_operator_stream() -> None:
    """A forged cmd/operator with the attacked value would make the echo match (and the residual predict it)."""
    core = DetectorCore()
    r = Run(core)
    for seq in range(60):
        core.on_command("van-1", events.command(tod_pb2.ControlCommand(header=codec.header("van-1", seq, seq / 10),
                                                        steering_wheel_deg=10.0)), 0.0, authenticated=True)
        forged = 130.0 if 10 <= seq < 30 else 10.0
        core.on_command("van-1", events.command(tod_pb2.ControlCommand(header=codec.header("van-1", seq, seq / 10),
                                                        steering_wheel_deg=forged)), 0.0)
    for seq in range(60):
        r.telemetry(-50.0 + seq, 0.0, 0.0, echo=(seq, 130.0 if 10 <= seq < 30 else 10.0))
    mm = [a for a in r.alerts if a.kind is AlertKind.INTEGRITY_COMMAND_MISMATCH]
    assert mm and mm[0].status is AlertStatus.FIRING
    assert core.commands_ignored_unauthenticated == 60
