"""PCADS-CA core: each mechanism, suppression by dynamic factors and health, window edges, integrity."""

from __future__ import annotations

import itertools
import json
import math

import pytest

from tod_common.geo import DEFAULT_ORIGIN
from tod_detector.core import CoreConfig, DetectorCore, TooManyVehicles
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
        self.core.on_mission(vid, tod_pb2.Mission(header=codec.header(vid, 0, 0.0), geojson=mission_geojson()), 0.0)

    def telemetry(self, x: float, y: float, h: float, *, health: int = tod_pb2.HEALTH_STATUS_OK,
                  echo: tuple[int, float] | None = None) -> None:
        lon, lat = ORIGIN.to_lonlat(x, y)
        t = tod_pb2.Telemetry(header=codec.header(self.vid, self.seq, self.t, 1_000_000_000 + self.seq), health=health,
                              latitude_deg=lat, longitude_deg=lon, heading_rad=h, velocity_mps=10.0)
        if echo is not None:
            t.echo.CopyFrom(tod_pb2.CommandEcho(seq=echo[0], steering_wheel_deg=echo[1]))
        self.alerts += self.core.on_telemetry(self.vid, t, 0.0)
        self.seq += 1
        self.t = round(self.t + 0.1, 3)

    def path(self, path: list[tuple[float, float]], **kw: int) -> None:
        for x, y, h in drive(path):
            self.telemetry(x, y, h, **kw)

    def context(self, intersection_id: str, x: float, y: float, radius: float = 150.0) -> None:
        lon, lat = ORIGIN.to_lonlat(x, y)
        self.core.on_context(self.vid, tod_pb2.ContextEvent(
            header=codec.header(self.vid, 0, self.t), event_id=f"closure-{intersection_id}",
            kind=tod_pb2.CONTEXT_KIND_ROAD_CLOSURE, intersection_id=intersection_id, latitude_deg=lat,
            longitude_deg=lon, radius_m=radius, t_start=self.t, active=True, description="roadworks"), 0.0)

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
    assert all("closure-I01" in (a.suppressed_reason or "") for a in sup if a.kind is AlertKind.ROUTE_WRONG_MANEUVER)


def test_factor_elsewhere_does_not_suppress() -> None:
    r = Run()
    r.context("I09", 2000.0, 2000.0, radius=100.0)
    r.path([(0.0, 0.0), (120.0, 0.0), (120.0, -120.0)])
    assert (str(AlertKind.ROUTE_WRONG_MANEUVER), "I01") in r.kinds(AlertStatus.FIRING)


def test_degraded_health_suppresses() -> None:
    r = Run()
    r.path([(0.0, 0.0), (120.0, 0.0), (120.0, -120.0)], health=tod_pb2.HEALTH_STATUS_DEGRADED)
    a = next(a for a in r.alerts if a.kind is AlertKind.ROUTE_WRONG_MANEUVER)
    assert a.status is AlertStatus.SUPPRESSED and "health degraded" in (a.suppressed_reason or "")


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
        core.on_command("van-1", tod_pb2.ControlCommand(header=codec.header("van-1", seq, seq / 10),
                                                        steering_wheel_deg=10.0), 0.0)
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
        core.track("v9", now_mono=0.0)
    _, evicted = core.sweep(now_mono=11.0)
    assert sorted(evicted) == ["v0", "v1", "v2"] and core.tracks == {}


def test_stale_telemetry_is_reported_once() -> None:
    core = DetectorCore(CoreConfig(stale_after_s=1.0))
    r = Run(core)
    r.telemetry(0.0, 0.0, 0.0)
    alerts, _ = core.sweep(now_mono=2.0)
    assert [a.kind for a in alerts] == [AlertKind.INTEGRITY_STREAM_GAP]
    assert core.sweep(now_mono=3.0)[0] == []
