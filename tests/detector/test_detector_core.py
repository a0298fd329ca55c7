"""PCADS-CA core: each mechanism, suppression by dynamic factors and health, window edges, integrity."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from datetime import UTC, datetime
from typing import Any

import pytest

from tod_common.geo import DEFAULT_ORIGIN, GeoOrigin
from tod_detector import events
from tod_detector.core import CoreConfig, DetectorCore, TooManyVehicles, wall
from tod_detector.model import AlertKind, AlertStatus, NewAlert
from tod_detector.reference import parse_reference
from tod_proto import codec, tod_pb2

ORIGIN = DEFAULT_ORIGIN
ROUTE = [(0.0, 0.0), (120.0, 0.0), (120.0, 120.0), (240.0, 120.0)]
# I01 at (120, 0): east then north = left; I02 at (120, 120): north then east = right
INTERSECTIONS = [("I01", 1, "lt", 12.0, 6.0), ("I02", 2, "rt", 24.0, 6.0)]


def mission_geojson(route: list[tuple[float, float]] = ROUTE) -> str:
    feats = [{"type": "Feature", "geometry": {"type": "LineString",
                                              "coordinates": [list(ORIGIN.to_lonlat(x, y)) for x, y in route]},
              "properties": {"mission_id": "m-test", "origin": {"lon": ORIGIN.lon, "lat": ORIGIN.lat}}}]
    for iid, k, man, eta, win in INTERSECTIONS:
        point = {"type": "Point", "coordinates": list(ORIGIN.to_lonlat(*route[k]))}
        feats.append({"type": "Feature", "geometry": point,
                      "properties": {"id": iid, "maneuver": man, "eta_s": eta, "window_s": win, "route_index": k}})
    return json.dumps({"type": "FeatureCollection", "features": feats})


def drive(path: list[tuple[float, float]], speed: float = 10.0, dt: float = 0.1) -> list[tuple[float, float, float]]:
    """(x, y, heading) samples along a polyline at constant speed."""
    out: list[tuple[float, float, float]] = []
    for (x0, y0), (x1, y1) in itertools.pairwise(path):
        n = max(1, int(math.hypot(x1 - x0, y1 - y0) / (speed * dt)))
        h = math.atan2(y1 - y0, x1 - x0)
        out += [(x0 + (x1 - x0) * i / n, y0 + (y1 - y0) * i / n, h) for i in range(n)]
    return out


class Run:
    def __init__(self, core: DetectorCore | None = None, vid: str = "van-1") -> None:
        self.core = core or DetectorCore()
        self.vid = vid
        self.seq = 0
        self.t = 0.0
        self.alerts: list[NewAlert] = []
        self.core.on_mission(vid, mission_geojson(), 0.0)

    def telemetry(self, x: float, y: float, h: float, *, health: int = tod_pb2.HEALTH_STATUS_OK,
                  echo: tuple[int, float] | None = None, faults: tuple[str, ...] = (),
                  authenticated: bool = False) -> None:
        lon, lat = ORIGIN.to_lonlat(x, y)
        t = tod_pb2.Telemetry(header=codec.header(self.vid, self.seq, self.t, 1_000_000_000 + self.seq), health=health,
                              latitude_deg=lat, longitude_deg=lon, heading_rad=h, velocity_mps=10.0,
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

    def kinds(self, status: AlertStatus | None = None) -> list[tuple[str, str | None]]:
        return [(str(a.kind), a.intersection_id) for a in self.alerts if status is None or a.status is status]


def test_reference_table_from_the_mission() -> None:
    ref = parse_reference(mission_geojson())
    assert [(i.id, str(i.maneuver), i.route_index) for i in ref.intersections] == [("I01", "lt", 1), ("I02", "rt", 2)]
    assert ref.intersections[0].approach_heading == pytest.approx(0.0, abs=1e-6)
    assert ref.intersections[1].approach_heading == pytest.approx(math.pi / 2, abs=1e-6)
    assert ref.match(60.0, 5.0) == pytest.approx((5.0, 60.0), abs=0.01)


@pytest.mark.parametrize("bad", [
    "not json", '{"type": "Feature"}', '{"type": "FeatureCollection", "features": []}',
    mission_geojson().replace('"lt"', '"left"'), mission_geojson().replace('"eta_s": 12.0', '"eta_s": NaN'),
    mission_geojson().replace('"eta_s": 12.0', '"eta_s": -3'),
])
def test_malformed_missions_raise_value_error(bad: str) -> None:
    with pytest.raises(ValueError):
        parse_reference(bad)


def test_clean_drive_on_time_raises_nothing() -> None:
    r = Run()
    r.path(ROUTE)
    assert r.alerts == []
    tr = r.core.tracks["van-1"]
    assert tr.monitor is not None and tr.monitor.passed == 2


def test_wrong_maneuver_fires_with_expected_and_executed() -> None:
    r = Run()
    r.path([(0.0, 0.0), (120.0, 0.0), (120.0, -120.0)])  # right instead of left at I01
    wrong = [a for a in r.alerts if a.kind is AlertKind.ROUTE_WRONG_MANEUVER]
    assert len(wrong) == 1
    a = wrong[0]
    assert (a.intersection_id, a.expected, a.observed, a.status) == ("I01", "lt", "rt", AlertStatus.FIRING)
    assert a.evidence["heading_change_deg"] == pytest.approx(-90.0, abs=1.0)
    assert (str(AlertKind.ROUTE_OFF_ROUTE), None) in r.kinds(AlertStatus.FIRING)


def test_uturn_across_the_wrap_is_classified() -> None:
    r = Run()
    # heading west (pi) then back east (0): crosses +-180 in heading samples
    r.path([(0.0, 0.0), (120.0, 0.0), (125.0, 0.0), (125.0, 3.0), (0.0, 3.0)])
    a = next(a for a in r.alerts if a.kind is AlertKind.ROUTE_WRONG_MANEUVER)
    assert a.observed == "ut"


def test_closure_suppresses_the_detour_and_keeps_it_auditable() -> None:
    r = Run()
    r.path([(0.0, 0.0), (60.0, 0.0)])
    r.context("I01", 120.0, 0.0)
    r.path([(60.0, 0.0), (120.0, 0.0), (240.0, 0.0), (240.0, 120.0)])  # straight at I01: detour
    assert r.kinds(AlertStatus.FIRING) == []
    sup = [a for a in r.alerts if a.status is AlertStatus.SUPPRESSED]
    assert (str(AlertKind.ROUTE_WRONG_MANEUVER), "I01") in r.kinds(AlertStatus.SUPPRESSED)
    assert all("closure-I01" in (a.suppressed_reason or "") and "from operator" in (a.suppressed_reason or "")
               for a in sup if a.kind is AlertKind.ROUTE_WRONG_MANEUVER)


def test_factor_elsewhere_does_not_suppress() -> None:
    r = Run()
    r.context("I09", 2000.0, 2000.0, radius=100.0)
    r.path([(0.0, 0.0), (120.0, 0.0), (120.0, -120.0)])
    assert (str(AlertKind.ROUTE_WRONG_MANEUVER), "I01") in r.kinds(AlertStatus.FIRING)


def test_authenticated_plausible_degraded_health_suppresses_route_checks() -> None:
    """A command timeout the detector cannot contradict (it sees no operator command), authenticated."""
    r = Run()
    r.path([(0.0, 0.0), (120.0, 0.0), (120.0, -120.0)], health=tod_pb2.HEALTH_STATUS_DEGRADED,
           faults=("command_timeout",), authenticated=True)
    a = next(a for a in r.alerts if a.kind is AlertKind.ROUTE_WRONG_MANEUVER)
    assert a.status is AlertStatus.SUPPRESSED and "health degraded (command_timeout)" in (a.suppressed_reason or "")
    assert "authenticated and plausible" in (a.suppressed_reason or "")


@pytest.mark.parametrize(("start_delay", "fires"), [(0.0, False), (5.5, False), (6.5, True), (-6.5, True)])
def test_time_window_edges(start_delay: float, fires: bool) -> None:
    """I01 has eta 12 s, window 6 s; the drive reaches it at t=12 s plus the delay."""
    r = Run()
    r.t = start_delay
    r.path(ROUTE[:3])
    tw = [a for a in r.alerts if a.kind is AlertKind.ROUTE_TIME_WINDOW and a.intersection_id == "I01"]
    assert bool(tw) is fires
    if fires:
        assert tw[0].status is AlertStatus.FIRING
        assert ("late" in tw[0].summary) is (start_delay > 0)


def test_command_mismatch_opens_and_resolves() -> None:
    core = DetectorCore()
    r = Run(core)
    for seq in range(60):
        core.on_command("van-1", events.command(tod_pb2.ControlCommand(header=codec.header("van-1", seq, seq / 10),
                                                        steering_wheel_deg=10.0)), 0.0)
    for seq in range(60):
        sw = 130.0 if 10 <= seq < 30 else 10.0  # an FDI between seq 10 and 29
        r.telemetry(-50.0 + seq, 0.0, 0.0, echo=(seq, sw))
    mm = [a for a in r.alerts if a.kind is AlertKind.INTEGRITY_COMMAND_MISMATCH]
    assert mm[0].status is AlertStatus.FIRING and mm[0].evidence["max_sw_dev_deg"] == pytest.approx(120.0)
    assert mm[-1].status is AlertStatus.RESOLVED
    assert len({a.fingerprint for a in mm}) == 1


def test_stream_gap_is_reported() -> None:
    r = Run()
    r.telemetry(0.0, 0.0, 0.0)
    r.seq += 7
    r.telemetry(1.0, 0.0, 0.0)
    gap = [a for a in r.alerts if a.kind is AlertKind.INTEGRITY_STREAM_GAP]
    assert len(gap) == 1 and gap[0].evidence["missing"] == 7


def test_state_is_bounded() -> None:
    core = DetectorCore(CoreConfig(max_vehicles=3, idle_ttl_s=10.0, stale_after_s=1.0))
    for i in range(3):
        core.track(f"v{i}", now_mono=0.0)
    with pytest.raises(TooManyVehicles):
        core.track("v9", now_mono=0.5)  # every slot active within stale_after_s: a true rejection
    _, evicted = core.sweep(now_mono=11.0)
    assert sorted(evicted) == ["v0", "v1", "v2"] and core.tracks == {}


def _tlm(vid: str, seq: int, t: float = 0.0) -> tod_pb2.Telemetry:
    return tod_pb2.Telemetry(header=codec.header(vid, seq, t, 1_000_000_000), latitude_deg=ORIGIN.lat,
                             longitude_deg=ORIGIN.lon, health=tod_pb2.HEALTH_STATUS_OK,
                             config=tod_pb2.DRIVETRAIN_CONFIG_EV1)


def test_a_new_vehicle_is_admitted_at_the_cap_by_evicting_the_least_recently_seen_idle_one() -> None:
    core = DetectorCore(CoreConfig(max_vehicles=3, idle_ttl_s=300.0, stale_after_s=1.0))
    for seq in range(12):  # v0 has an established stream
        core.on_telemetry("v0", events.telemetry(_tlm("v0", seq, seq / 10)), now_mono=0.0)
    core.on_telemetry("v1", events.telemetry(_tlm("v1", 0)), now_mono=0.1)
    core.on_telemetry("v2", events.telemetry(_tlm("v2", 0)), now_mono=0.2)
    core.on_telemetry("v1", events.telemetry(_tlm("v1", 1)), now_mono=0.9)  # v1 becomes the most recently seen
    # at 1.05 s v0 is idle >= stale_after_s: a new vehicle gets its slot at once (no 300 s lockout)
    got = core.on_telemetry("v3", events.telemetry(_tlm("v3", 0)), now_mono=1.05)
    assert list(core.tracks) == ["v2", "v1", "v3"]
    # the evicted vehicle's stale alert is not lost: it comes with the call that evicted it
    assert [(a.vehicle_id, a.kind, a.status) for a in got] == [
        ("v0", AlertKind.INTEGRITY_STREAM_GAP, AlertStatus.FIRING)]
    alerts, evicted = core.sweep(now_mono=1.05)
    assert evicted == ["v0"] and alerts == []
    with pytest.raises(TooManyVehicles):  # v2 was seen 0.85 s ago, v1 and v3 even later
        core.on_telemetry("v4", events.telemetry(_tlm("v4", 0)), now_mono=1.05)


def test_one_message_garbage_ids_raise_no_stale_alerts_and_are_forgotten() -> None:
    core = DetectorCore(CoreConfig(max_vehicles=100, idle_ttl_s=5.0, stale_after_s=1.0))
    for i in range(100):
        core.on_telemetry(f"g{i}", events.telemetry(_tlm(f"g{i}", 0)), now_mono=0.0)
    for i in range(100, 200):  # the flood continues: each new id takes an idle one's slot
        core.on_telemetry(f"g{i}", events.telemetry(_tlm(f"g{i}", 0)), now_mono=2.0 + i * 1e-3)
    assert len(core.tracks) == 100 and "g0" not in core.tracks and "g199" in core.tracks
    with pytest.raises(TooManyVehicles):  # 100 ids seen within stale_after_s: now a true rejection
        core.on_telemetry("g200", events.telemetry(_tlm("g200", 0)), now_mono=2.5)
    alerts, evicted = core.sweep(now_mono=2.5)
    assert alerts == [] and len(evicted) == 100
    core.on_telemetry("real", events.telemetry(_tlm("real", 0)), now_mono=3.5)  # once they are idle, a newcomer gets in
    alerts, evicted = core.sweep(now_mono=8.0)  # idle TTL: the rest goes, still without alerts
    assert alerts == [] and len(evicted) == 100 and list(core.tracks) == ["real"]


def test_sweep_only_visits_idle_vehicles_and_keeps_the_active_ones() -> None:
    core = DetectorCore(CoreConfig(max_vehicles=5000, idle_ttl_s=10.0, stale_after_s=1.0))
    for seq in range(10):
        core.on_telemetry("old", events.telemetry(_tlm("old", seq, seq / 10)), now_mono=0.0)
    for i in range(4000):
        core.on_telemetry(f"v{i}", events.telemetry(_tlm(f"v{i}", 0)), now_mono=5.0)
    alerts, evicted = core.sweep(now_mono=5.5)
    assert [a.vehicle_id for a in alerts] == ["old"] and evicted == []
    assert core.sweep(now_mono=5.6) == ([], [])
    alerts, evicted = core.sweep(now_mono=10.5)
    assert alerts == [] and evicted == ["old"] and len(core.tracks) == 4000


def test_a_vehicle_whose_telemetry_the_shell_shed_is_not_alerted_stale_for_a_bounded_while() -> None:
    """Overload: the shell's queue dropped the vehicle's telemetry (``shed_heard``), so it talks and the detector
    does not keep up: no stale alert, until ``shed_stale_max_s`` after its last handled sample (a key on the wire
    is enough to be dropped: the excuse never silences a silent vehicle for good). Controls: a vehicle not shed is
    alerted at once, and the same vehicle without ``shed_heard``."""
    core = DetectorCore(CoreConfig(stale_after_s=1.0, shed_stale_max_s=5.0))
    for vid in ("shed", "silent"):
        for seq in range(10):
            core.on_telemetry(vid, events.telemetry(_tlm(vid, seq, seq / 10)), now_mono=0.0)
    shed = {"shed"}
    alerts, _ = core.sweep(now_mono=1.5, shed_heard=shed.__contains__)
    assert [a.vehicle_id for a in alerts] == ["silent"] and core.stale_excused == 1
    for t in (2.0, 2.6, 3.7, 4.8):
        assert core.sweep(now_mono=t, shed_heard=shed.__contains__) == ([], [])
    (late,), _ = core.sweep(now_mono=5.9, shed_heard=shed.__contains__)  # 5.9 s after its last handled sample
    assert late.vehicle_id == "shed" and late.status is AlertStatus.FIRING
    assert core.stale_excused == 4  # at 1.5, 2.6, 3.7 and 4.8 (looked at again a stale interval later)
    control = DetectorCore(CoreConfig(stale_after_s=1.0, shed_stale_max_s=5.0))
    for seq in range(10):
        control.on_telemetry("shed", events.telemetry(_tlm("shed", seq, seq / 10)), now_mono=0.0)
    (a,), _ = control.sweep(now_mono=1.5)
    assert a.vehicle_id == "shed" and control.stale_excused == 0


def test_stale_alert_resolves_when_telemetry_returns() -> None:
    core = DetectorCore(CoreConfig(stale_after_s=1.0))
    r = Run(core)
    r.telemetry(0.0, 0.0, 0.0)
    (stale,), _ = core.sweep(now_mono=2.0)
    assert stale.status is AlertStatus.FIRING and stale.ends_at is None and stale.ends_at_sim is None
    r.telemetry(1.0, 0.0, 0.0)
    back = [a for a in r.alerts if a.fingerprint == stale.fingerprint]
    assert len(back) == 1 and back[0].status is AlertStatus.RESOLVED
    assert back[0].ends_at_sim is not None and back[0].ends_at_sim >= stale.starts_at_sim
    assert back[0].ends_at is not None and back[0].ends_at >= stale.starts_at


def test_firing_alerts_have_no_end_and_no_alert_ends_before_it_starts() -> None:
    core = DetectorCore()
    r = Run(core)
    for seq in range(60):
        core.on_command("van-1", events.command(tod_pb2.ControlCommand(header=codec.header("van-1", seq, seq / 10),
                                                        steering_wheel_deg=10.0)), 0.0)
    for seq in range(60):
        r.telemetry(-50.0 + seq, 0.0, 0.0, echo=(seq, 130.0 if 10 <= seq < 30 else 10.0))
    r.path([(10.0, 0.0), (120.0, 0.0), (120.0, -120.0), (120.0, -130.0)])  # wrong turn, off route
    kinds = {a.kind for a in r.alerts}
    assert {AlertKind.ROUTE_WRONG_MANEUVER, AlertKind.ROUTE_OFF_ROUTE, AlertKind.INTEGRITY_COMMAND_MISMATCH} <= kinds
    for a in r.alerts:
        if a.status is AlertStatus.FIRING:
            assert a.ends_at is None and a.ends_at_sim is None, a
        if a.ends_at_sim is not None:
            assert a.ends_at_sim >= a.starts_at_sim and a.ends_at is not None and a.ends_at >= a.starts_at


def test_wall_times_are_clamped_to_the_store_range() -> None:
    assert wall(2**63 - 1) == datetime(2200, 1, 1, tzinfo=UTC)
    assert wall(-1) == wall(0) == datetime(1970, 1, 1, tzinfo=UTC)
    assert wall(1_500_000_000_123_456_789) == datetime(2017, 7, 14, 2, 40, 0, 123456, tzinfo=UTC)
    core = DetectorCore()
    r = Run(core)
    t = _tlm("van-1", 9)
    t.header.t_wall_ns = 2**63 - 1  # a gap alert on a sample from the far future
    (gap,) = (core.on_telemetry("van-1", events.telemetry(_tlm("van-1", 5)), 0.0)
              + core.on_telemetry("van-1", events.telemetry(t), 0.0))
    assert gap.starts_at.year == 2200 and r.alerts == []


def test_on_reference_installs_a_parsed_mission_and_refuses_unusable_ones() -> None:
    core = DetectorCore()
    ref = parse_reference(mission_geojson())
    assert core.on_reference("van-1", ref, 0.0) == []
    tr = core.tracks["van-1"]
    assert tr.ref is ref and tr.monitor is not None
    assert core.on_reference("van-1", parse_reference(mission_geojson()), 0.0) == []  # same mission: kept
    assert core.tracks["van-1"].ref is ref
    for bad, what in ((dataclasses.replace(ref, origin=GeoOrigin(lon=0.0, lat=89.99)), "origin"),
                      (dataclasses.replace(ref, route_xy=ref.route_xy * 1e12), "route"),
                      (dataclasses.replace(ref, intersections=(dataclasses.replace(ref.intersections[0],
                                                                                   eta_s=math.inf),)), "I01")):
        with pytest.raises(ValueError, match=what):  # whoever built the reference, the core checks it
            core.on_reference("van-2", bad, 0.0)
    assert "van-2" not in core.tracks


@pytest.mark.interpreted  # replaces CommandIntegrity.on_echo on an instance
def test_default_on_error_logs_once_per_cause(caplog: pytest.LogCaptureFixture) -> None:
    core = DetectorCore()
    Run(core)
    tr = core.tracks["van-1"]
    boom = RuntimeError("boom")

    def fail(*_: object) -> None:
        raise boom

    tr.commands.on_echo = fail  # type: ignore[method-assign]
    for seq in range(5):
        t = _tlm("van-1", seq)
        t.echo.seq = seq
        core.on_telemetry("van-1", events.telemetry(t), 0.0)
    errors = [r for r in caplog.records if "internal error in check.integrity" in r.getMessage()]
    assert len(errors) == 1 and errors[0].exc_info is not None


def test_a_publisher_restart_resynchronises_the_gap_accounting() -> None:
    r = Run()
    for seq in (0, 1, 5000):  # a jump (counted), then the vehicle restarts from 0
        r.seq = seq
        r.telemetry(0.0, 0.0, 0.0)
    r.seq = 0
    r.telemetry(0.0, 0.0, 0.0)
    r.seq = 10
    r.telemetry(0.0, 0.0, 0.0)  # a gap after the restart is still found
    gaps = [a.evidence["missing"] for a in r.alerts if a.kind is AlertKind.INTEGRITY_STREAM_GAP]
    assert gaps == [4998, 9]
    st = r.core.tracks["van-1"].seqs["telemetry"]
    assert (st.gaps, st.missing, st.received) == (2, 5007, 5)


def test_a_vehicle_that_comes_back_after_eviction_resolves_its_stale_alert() -> None:
    core = DetectorCore(CoreConfig(idle_ttl_s=5.0, stale_after_s=1.0))
    for seq in range(10):
        core.on_telemetry("v0", events.telemetry(_tlm("v0", seq, seq / 10)), now_mono=0.0)
    (stale,), _ = core.sweep(now_mono=2.0)
    assert core.sweep(now_mono=6.0) == ([], ["v0"])
    (back,) = core.on_telemetry("v0", events.telemetry(_tlm("v0", 100, 60.0)), now_mono=100.0)
    assert (back.fingerprint, back.status, back.ends_at_sim) == (stale.fingerprint, AlertStatus.RESOLVED, 60.0)


def test_an_adopted_vehicle_never_heard_gets_the_stale_alert_once_resolved_by_its_telemetry() -> None:
    """Partitioned detectors: the shell asks ``adopted_silent`` for a vehicle adopted ``stale_after_s`` ago and not
    heard since; the alert is the core's stale alert (kind, severity, evidence, text) and its first telemetry
    resolves it, whether the vehicle was untracked or had a track from a mission or command only."""
    core = DetectorCore(CoreConfig(stale_after_s=1.0))
    adopted_ns = 1_700_000_000_000_000_000
    a = core.adopted_silent("v0", adopted_ns, "b", "token")
    assert a is not None and a.kind is AlertKind.INTEGRITY_STREAM_GAP and a.status is AlertStatus.FIRING
    assert a.evidence == {"stream": "telemetry", "stale_after_s": 1.0, "reason": "adopted, never heard",
                          "adopted_by": "b", "vouched_by": "token"}
    assert a.starts_at == wall(adopted_ns) and a.summary == "v0: telemetry stale since its adoption by shard b " \
        "(never heard by it)"
    assert core.adopted_silent("v0", adopted_ns, "b", "token") is None  # once: its open stale alert is kept
    assert core.sweep(now_mono=5.0) == ([], [])  # no track, nothing else raised
    (back,) = core.on_telemetry("v0", events.telemetry(_tlm("v0", 1, 42.0)), now_mono=6.0)
    assert (back.fingerprint, back.status, back.ends_at_sim) == (a.fingerprint, AlertStatus.RESOLVED, 42.0)
    assert back.summary == "v0: telemetry was stale from its adoption by shard b (never heard by it) to t_sim=42.0s"
    assert core.adopted_silent("v0", adopted_ns, "b", "token") is None  # heard: the core's own staleness applies

    core.on_command("v1", events.command(tod_pb2.ControlCommand(header=codec.header("v1", 1, 0.0, 1_000_000_000))),
                    now_mono=6.0)
    b = core.adopted_silent("v1", adopted_ns, "b", "firing_alerts")  # a track without telemetry: still never heard
    assert b is not None and core.tracks["v1"].stale_alert == b
    resolved = [x for x in core.on_telemetry("v1", events.telemetry(_tlm("v1", 1, 3.0)), now_mono=7.0)
                if x.fingerprint == b.fingerprint]
    assert [x.status for x in resolved] == [AlertStatus.RESOLVED]


def test_a_vouched_vehicle_counts_as_established_from_its_first_sample() -> None:
    """An adopted vehicle whose stream its previous owner established needs no ``stale_min_samples`` again; an
    unvouched one does (as before), and release forgets the vouch."""
    core = DetectorCore(CoreConfig(stale_after_s=1.0, stale_min_samples=10))
    core.vouch("v0")
    core.on_telemetry("v0", events.telemetry(_tlm("v0", 1, 1.0)), now_mono=0.0)
    core.on_telemetry("v1", events.telemetry(_tlm("v1", 1, 1.0)), now_mono=0.0)
    alerts, _ = core.sweep(now_mono=2.0)
    assert [a.vehicle_id for a in alerts] == ["v0"] and "adopted_by" not in alerts[0].evidence
    assert core.release("v0")
    core.on_telemetry("v0", events.telemetry(_tlm("v0", 2, 2.0)), now_mono=3.0)
    assert core.sweep(now_mono=5.0) == ([], [])  # released: no longer vouched for
