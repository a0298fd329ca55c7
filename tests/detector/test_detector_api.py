"""The detector's REST API against a real uvicorn server on a free loopback port (real SQLite behind it).

The only fake is at the named seam :class:`tod_detector.views.VehicleDirectory`
(the detection core implements it).
"""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from prometheus_client import CollectorRegistry

from tod_common.geo import DEFAULT_ORIGIN
from tod_common.tokens import TokenConfig, WriteAuth
from tod_detector.__main__ import cli as detector_cli
from tod_detector.__main__ import parse_settings
from tod_detector.api import create_app
from tod_detector.core import DetectorCore
from tod_detector.fleet_view import ConsoleVehicles
from tod_detector.model import Alert, AlertKind, AlertStatus, Location, NewAlert, Severity, fingerprint
from tod_detector.repository import AlertQuery
from tod_detector.server import ApiServer
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_detector.views import FleetItem, MissionProgress, VehicleState, VehicleSummary

T0 = datetime(2026, 5, 1, 12, 0, 0, tzinfo=UTC)
TOKEN = "test-detector-token-0123456789ab"
HOSTILE = "<script>alert(1)</script>"
HOSTILE_SEGMENT = "<img src=x onerror=alert(1)>"  # no '/': stays one path segment


class MemoryVehicles:
    """In-memory VehicleDirectory (the seam the detection core implements)."""

    def __init__(self) -> None:
        self.states: dict[str, VehicleState] = {}
        self.missions: dict[str, dict[str, Any]] = {}

    def list_vehicles(self) -> list[VehicleSummary]:
        return [VehicleSummary(**s.model_dump(include=set(VehicleSummary.model_fields))) for s in self.states.values()]

    def vehicle(self, vehicle_id: str) -> VehicleState | None:
        return self.states.get(vehicle_id)

    def mission(self, vehicle_id: str) -> dict[str, Any] | None:
        return self.missions.get(vehicle_id)

    def fleet(self) -> list[FleetItem]:
        return [FleetItem(vehicle_id=s.vehicle_id, config=s.config, position=s.position, speed_mps=s.speed_mps,
                          heading_deg=s.heading_deg, alerts_firing=s.alerts_firing, mission_id=s.mission_id,
                          mission_progress=s.mission_progress, last_seen_sim=s.last_seen_sim)
                for s in self.states.values()]


@dataclass
class Api:
    client: httpx.Client
    repo: SqliteAlertRepository
    vehicles: MemoryVehicles
    checks: dict[str, bool]
    server: ApiServer
    ids: list[str] = field(default_factory=list)  # seeded alerts, oldest first


def seed_alert(n: int, vehicle_id: str, kind: AlertKind, severity: Severity, status: AlertStatus) -> NewAlert:
    return NewAlert(
        fingerprint=fingerprint(vehicle_id, kind, n),
        vehicle_id=vehicle_id,
        kind=kind,
        severity=severity,
        status=status,
        starts_at_sim=float(n),
        starts_at=T0 + timedelta(minutes=n),
        location=Location(lat=48.0 + n / 1000, lon=11.0),
        intersection_id=f"i{n}",
        expected="lt",
        observed="rt",
        evidence={"log_p": [-0.1, -2.3]},
        summary=f"{vehicle_id}: {kind.value} #{n}",
        suppressed_reason="closure" if status is AlertStatus.SUPPRESSED else None,
    )


SEED = [
    ("van-1", AlertKind.ROUTE_WRONG_MANEUVER, Severity.CRITICAL, AlertStatus.FIRING),
    ("van-1", AlertKind.ROUTE_OFF_ROUTE, Severity.WARNING, AlertStatus.SUPPRESSED),
    ("van-2", AlertKind.ROUTE_TIME_WINDOW, Severity.WARNING, AlertStatus.RESOLVED),
    ("van-2", AlertKind.INTEGRITY_STREAM_GAP, Severity.INFO, AlertStatus.FIRING),
    ("van-1", AlertKind.INTEGRITY_COMMAND_MISMATCH, Severity.CRITICAL, AlertStatus.FIRING),
]


@pytest.fixture
def api(tmp_path: Path) -> Iterator[Api]:
    repo = SqliteAlertRepository(tmp_path / "alerts.db")
    vehicles = MemoryVehicles()
    checks = {"zenoh": True, "database": True}
    registry = CollectorRegistry()
    app = create_app(repo=repo, vehicles=vehicles, readiness=lambda: dict(checks), registry=registry,
                     auth=WriteAuth("detector", TokenConfig(TOKEN.encode()), registry))
    server = ApiServer(app, "127.0.0.1", 0)
    server.start()
    try:
        with httpx.Client(base_url=server.url, timeout=5.0) as client:
            a = Api(client, repo, vehicles, checks, server)
            a.ids = [repo.upsert(seed_alert(n, *spec))[0].id for n, spec in enumerate(SEED)]
            yield a
    finally:
        server.stop()
        repo.close()


def ids_of(r: httpx.Response) -> list[str]:
    assert r.status_code == 200, r.text
    return [a["id"] for a in r.json()["items"]]


def test_list_alerts_newest_first_with_filters(api: Api) -> None:
    ids = api.ids
    r = api.client.get("/api/v1/alerts")
    assert r.headers["content-type"] == "application/json"
    assert ids_of(r) == ids[::-1] and r.json()["next_cursor"] is None
    get = api.client.get
    assert ids_of(get("/api/v1/alerts", params={"vehicle_id": "van-2"})) == [ids[3], ids[2]]
    assert ids_of(get("/api/v1/alerts", params={"kind": "route.off_route"})) == [ids[1]]
    assert ids_of(get("/api/v1/alerts", params={"severity": "critical"})) == [ids[4], ids[0]]
    assert ids_of(get("/api/v1/alerts", params={"status": "firing", "vehicle_id": "van-1"})) == [ids[4], ids[0]]
    assert ids_of(get("/api/v1/alerts", params={"vehicle_id": "van-9"})) == []
    window = {"since": (T0 + timedelta(minutes=1)).isoformat(), "until": "2026-05-01T14:03:00+02:00"}
    assert ids_of(get("/api/v1/alerts", params=window)) == [ids[2], ids[1]]
    assert ids_of(get("/api/v1/alerts", params={"since": "2026-05-01T12:03:00Z"})) == [ids[4], ids[3]]
    assert ids_of(get("/api/v1/alerts", params={"until": "2026-05-01T12:01:00"})) == [ids[0]]  # naive = UTC


def test_alert_json_shape(api: Api) -> None:
    body = api.client.get("/api/v1/alerts", params={"limit": 1}).json()["items"][0]
    assert Alert.model_validate(body) == api.repo.get(api.ids[-1])
    assert body["kind"] == "integrity.command_mismatch" and body["status"] == "firing"
    assert body["starts_at"].endswith("Z") or body["starts_at"].endswith("+00:00")
    assert body["location"] == {"lat": 48.004, "lon": 11.0} and body["evidence"] == {"log_p": [-0.1, -2.3]}


def test_pagination_follows_next_cursor(api: Api) -> None:
    for n in range(5, 23):
        api.repo.upsert(seed_alert(n, "van-3", AlertKind.ROUTE_WRONG_MANEUVER, Severity.CRITICAL, AlertStatus.FIRING))
    expected = [a.id for a in api.repo.query(AlertQuery(), limit=1000).items]
    assert len(expected) == 23
    seen: list[str] = []
    params: dict[str, Any] = {"limit": 5}
    pages = 0
    while True:
        r = api.client.get("/api/v1/alerts", params=params)
        seen.extend(ids_of(r))
        pages += 1
        if r.json()["next_cursor"] is None:
            break
        params["cursor"] = r.json()["next_cursor"]
        # an alert raised while paging does not disturb the pages
        api.repo.upsert(seed_alert(100 + pages, "van-4", AlertKind.ROUTE_OFF_ROUTE, Severity.INFO, AlertStatus.FIRING))
    assert seen == expected and pages == 5
    # the filters apply to every page
    r = api.client.get("/api/v1/alerts", params={"vehicle_id": "van-1", "limit": 2})
    r2 = api.client.get("/api/v1/alerts", params={"vehicle_id": "van-1", "limit": 2, "cursor": r.json()["next_cursor"]})
    assert ids_of(r) + ids_of(r2) == [api.ids[4], api.ids[1], api.ids[0]] and r2.json()["next_cursor"] is None
    assert len(ids_of(api.client.get("/api/v1/alerts", params={"limit": 1000}))) == 23 + pages - 1


def test_one_alert_and_404(api: Api) -> None:
    r = api.client.get(f"/api/v1/alerts/{api.ids[1]}")
    assert r.status_code == 200 and Alert.model_validate(r.json()) == api.repo.get(api.ids[1])
    assert r.json()["suppressed_reason"] == "closure"
    r = api.client.get("/api/v1/alerts/alr-00000000000000000000000000")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["type"] == "about:blank" and body["title"] == "Not Found" and body["status"] == 404
    assert "alr-00000000000000000000000000" in body["detail"]
    for path in ("/api/v1/nothing", "/api/v1/alerts/a/b"):
        r = api.client.get(path)
        assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    r = api.client.delete(f"/api/v1/alerts/{api.ids[0]}")  # a write without the token: refused before routing
    assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json"
    r = api.client.delete(f"/api/v1/alerts/{api.ids[0]}", headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 405 and r.json()["status"] == 405 and r.headers["allow"] == "GET"


@pytest.mark.parametrize(
    ("path", "params", "name"),
    [
        ("/api/v1/alerts", {"limit": "0"}, "limit"),
        ("/api/v1/alerts", {"limit": "1001"}, "limit"),
        ("/api/v1/alerts", {"limit": "ten"}, "limit"),
        ("/api/v1/alerts", {"kind": "route.teleport"}, "kind"),
        ("/api/v1/alerts", {"severity": "apocalyptic"}, "severity"),
        ("/api/v1/alerts", {"status": "pending"}, "status"),
        ("/api/v1/alerts", {"since": "yesterday"}, "since"),
        ("/api/v1/alerts", {"until": "2026-13-45T99:00:00Z"}, "until"),
        ("/api/v1/alerts", {"since": "0.5"}, "since"),  # pydantic alone takes numbers as Unix times
        ("/api/v1/alerts", {"until": "1777636800"}, "until"),
        ("/api/v1/alerts", {"since": "2026-05-01"}, "since"),  # a date is not a date-time
        ("/api/v1/alerts", {"since": "10000-01-01T00:00:00Z"}, "since"),
        ("/api/v1/alerts", {"since": "2026-05-02T00:00:00Z", "until": "2026-05-01T00:00:00Z"}, "until"),
        ("/api/v1/alerts", {"cursor": "definitely-not-a-cursor"}, "cursor"),
        ("/api/v1/alerts", {"cursor": HOSTILE}, "cursor"),
        ("/api/v1/alerts", {"vehicle_id": HOSTILE}, "vehicle_id"),
        ("/api/v1/alerts", {"vehicle_id": "v" * 65}, "vehicle_id"),
        ("/api/v1/alerts", {"vehicle_id": ""}, "vehicle_id"),
        (f"/api/v1/vehicles/{HOSTILE_SEGMENT}", {}, "vehicle_id"),
        ("/api/v1/vehicles/" + "v" * 65, {}, "vehicle_id"),
        ("/api/v1/vehicles/van%201", {}, "vehicle_id"),
        (f"/api/v1/alerts/{HOSTILE_SEGMENT}", {}, "alert_id"),
    ],
)
def test_bad_parameters_are_422_problems_naming_the_parameter(
    api: Api, path: str, params: dict[str, str], name: str
) -> None:
    r = api.client.get(path, params=params)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["type"] == "about:blank" and body["status"] == 422 and body["title"]
    assert set(body) == {"type", "title", "status", "detail", "errors"}  # the one 422 shape
    assert [set(e) for e in body["errors"]] == [{"name", "reason"}]
    assert [e["name"] for e in body["errors"]] == [name] and body["errors"][0]["reason"]
    assert f"'{name}'" in body["detail"]
    if name == "cursor":  # malformed or well-formed but not issued: the same words
        assert body["errors"][0]["reason"] == "not a cursor returned by this API (use next_cursor)"
    assert HOSTILE not in r.text and "<script>" not in r.text and "<img" not in r.text  # never reflected


def test_any_date_time_is_a_valid_bound_answered_exactly(api: Api) -> None:
    """Issue 11: these answered 500 (SQLite integer overflow; astimezone overflow at year 1, +14:00)."""
    extreme = api.repo.upsert(
        seed_alert(50, "van-9", AlertKind.ROUTE_OFF_ROUTE, Severity.INFO, AlertStatus.FIRING).model_copy(
            update={"starts_at": datetime(9999, 12, 31, 23, 59, 59, tzinfo=UTC)}
        )
    )[0]
    assert extreme.starts_at == datetime(2200, 1, 1, tzinfo=UTC)  # clamped to the store's range
    everything = [extreme.id, *api.ids[::-1]]
    get = api.client.get
    assert ids_of(get("/api/v1/alerts", params={"since": "9999-12-31T23:59:59Z"})) == []
    assert ids_of(get("/api/v1/alerts", params={"since": "0001-01-01T00:00:00Z"})) == everything
    assert ids_of(get("/api/v1/alerts", params={"until": "0001-01-01T00:00:00+14:00"})) == []
    widest = {"since": "0001-01-01T00:00:00+14:00", "until": "9999-12-31T23:59:59.999999-23:59"}
    assert ids_of(get("/api/v1/alerts", params=widest)) == everything
    assert ids_of(get("/api/v1/alerts", params={"since": "2200-01-01T00:00:00Z"})) == [extreme.id]
    below = {"since": "2199-12-31T23:59:59Z", "until": "2200-01-01T00:00:00Z"}
    assert ids_of(get("/api/v1/alerts", params=below)) == []
    assert ids_of(get("/api/v1/alerts", params={"since": "2026-05-01 12:01:00"})) == everything[:5]  # space, naive
    # 14 h before since, although both are "year 1": compared exactly, not overflowing
    r = get("/api/v1/alerts", params={"since": "0001-01-01T00:00:00Z", "until": "0001-01-01T00:00:00+14:00"})
    assert r.status_code == 422 and [e["name"] for e in r.json()["errors"]] == ["until"]
    assert datetime.fromisoformat(get(f"/api/v1/alerts/{extreme.id}").json()["starts_at"]) == extreme.starts_at


def test_a_hostile_path_with_a_slash_is_an_unreflected_404(api: Api) -> None:
    r = api.client.get(f"/api/v1/vehicles/{HOSTILE}")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert "<script>" not in r.text


def test_several_bad_parameters_are_all_named(api: Api) -> None:
    body = api.client.get("/api/v1/alerts", params={"limit": "0", "kind": "x"}).json()
    assert {e["name"] for e in body["errors"]} == {"limit", "kind"}
    assert "'limit'" in body["detail"] and "'kind'" in body["detail"]


def test_vehicles_list_and_state(api: Api) -> None:
    assert api.client.get("/api/v1/vehicles").json() == {"items": []}
    latest = api.repo.query(AlertQuery(vehicle_id="van-1"), limit=10).items
    api.vehicles.states["van-1"] = VehicleState(
        vehicle_id="van-1",
        config="ev2",
        last_seen_sim=12.5,
        last_seen=T0,
        mission_id="m-1",
        alerts_firing=2,
        position=Location(lat=48.1, lon=11.6),
        speed_mps=8.3,
        heading_deg=91.0,
        mission_progress=MissionProgress(
            next_intersection_id="i4", intersections_passed=3, intersections_total=9, off_route=False
        ),
        health="ok",
        latest_alerts=latest,
    )
    api.vehicles.states["van-2"] = VehicleState(vehicle_id="van-2")
    r = api.client.get("/api/v1/vehicles")
    assert r.status_code == 200
    items = r.json()["items"]
    assert [v["vehicle_id"] for v in items] == ["van-1", "van-2"]
    assert items[0] == {
        "vehicle_id": "van-1",
        "config": "ev2",
        "last_seen_sim": 12.5,
        "last_seen": items[0]["last_seen"],
        "mission_id": "m-1",
        "alerts_firing": 2,
    }
    assert datetime.fromisoformat(items[0]["last_seen"]) == T0
    r = api.client.get("/api/v1/vehicles/van-1")
    assert r.status_code == 200
    state = VehicleState.model_validate(r.json())
    assert state == api.vehicles.states["van-1"]
    assert r.json()["mission_progress"]["intersections_passed"] == 3
    assert [a["id"] for a in r.json()["latest_alerts"]] == [api.ids[4], api.ids[1], api.ids[0]]
    assert api.client.get("/api/v1/vehicles/van-2").json()["position"] is None
    r = api.client.get("/api/v1/vehicles/van-7")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["status"] == 404 and "van-7" in r.json()["detail"]


def test_healthz_and_readyz(api: Api) -> None:
    r = api.client.get("/healthz")
    assert r.status_code == 200 and r.json() == {"status": "ok"}
    r = api.client.get("/readyz")
    assert r.status_code == 200 and r.json() == {"zenoh": True, "database": True}
    api.checks["database"] = False
    r = api.client.get("/readyz")
    assert r.status_code == 503 and r.json() == {"zenoh": True, "database": False}
    assert api.client.get("/healthz").status_code == 200  # liveness does not depend on readiness


def test_readyz_reflects_a_real_database_lock(tmp_path: Path) -> None:
    import sqlite3

    repo = SqliteAlertRepository(tmp_path / "alerts.db", busy_timeout_s=0.05)
    app = create_app(
        repo=repo,
        vehicles=MemoryVehicles(),
        readiness=lambda: {"database": repo.writable()},
        registry=CollectorRegistry(),
    )
    other = sqlite3.connect(tmp_path / "alerts.db", isolation_level=None)
    try:
        with ApiServer(app) as server, httpx.Client(base_url=server.url, timeout=5.0) as client:
            assert client.get("/readyz").status_code == 200
            other.execute("BEGIN IMMEDIATE")
            r = client.get("/readyz")
            assert r.status_code == 503 and r.json() == {"database": False}
            other.execute("ROLLBACK")
            assert client.get("/readyz").status_code == 200
    finally:
        other.close()
        repo.close()


def test_metrics_count_requests_by_route_template(api: Api) -> None:
    api.client.get(f"/api/v1/alerts/{api.ids[0]}")
    api.client.get("/api/v1/alerts/alr-unknown")
    api.client.get("/api/v1/alerts", params={"limit": "0"})
    api.client.get("/no/such/path/van-1")
    api.client.request("BREW", "/api/v1/alerts", headers={"Authorization": f"Bearer {TOKEN}"})
    api.client.request("BREW", "/api/v1/alerts")  # unknown methods need the token too: refused before routing
    r = api.client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    assert 'tod_detector_http_requests_total{method="GET",route="/api/v1/alerts/{alert_id}",status="200"} 1.0' in text
    assert 'tod_detector_http_requests_total{method="GET",route="/api/v1/alerts/{alert_id}",status="404"} 1.0' in text
    assert 'tod_detector_http_requests_total{method="GET",route="/api/v1/alerts",status="422"} 1.0' in text
    assert 'tod_detector_http_requests_total{method="GET",route="unmatched",status="404"} 1.0' in text
    assert 'tod_detector_http_requests_total{method="OTHER",route="/api/v1/alerts",status="405"} 1.0' in text
    assert 'tod_detector_http_requests_total{method="OTHER",route="unmatched",status="401"} 1.0' in text
    assert 'tod_detector_http_auth_failures_total{reason="missing"} 1.0' in text
    assert 'tod_detector_http_request_seconds_bucket{le="+Inf",route="/api/v1/alerts/{alert_id}"} 2.0' in text
    assert api.ids[0] not in text and "alr-unknown" not in text and "van-1" not in text  # bounded labels


def test_storage_failure_is_a_500_problem(api: Api) -> None:
    api.repo.close()
    r = api.client.get("/api/v1/alerts")
    assert r.status_code == 500 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["status"] == 500 and "closed" not in r.text  # no internals leaked
    assert api.client.get("/api/v1/alerts").status_code == 500  # the connection stays usable
    metrics = api.client.get("/metrics").text
    assert 'route="/api/v1/alerts",status="500"' in metrics
    assert 'tod_detector_internal_errors_total{where="api"} 2.0' in metrics  # counted, logged once per cause


def test_docs_and_openapi(api: Api) -> None:
    r = api.client.get("/docs")
    assert r.status_code == 200 and "swagger" in r.text.lower()
    spec = api.client.get("/openapi.json").json()
    assert spec["info"]["title"] == "PCADS detector" and spec["info"]["version"] == "0.1.0"
    assert spec["info"]["description"]
    for path in (
        "/api/v1/alerts",
        "/api/v1/alerts/{alert_id}",
        "/api/v1/vehicles",
        "/api/v1/vehicles/{vehicle_id}",
        "/healthz",
        "/readyz",
        "/metrics",
    ):
        assert path in spec["paths"], path
        assert spec["paths"][path]["get"]["summary"]
    alerts = spec["paths"]["/api/v1/alerts"]["get"]
    assert {p["name"] for p in alerts["parameters"]} == {
        "vehicle_id",
        "kind",
        "severity",
        "status",
        "since",
        "until",
        "cursor",
        "limit",
        "lifecycle",
    }
    problem = alerts["responses"]["422"]["content"]
    assert list(problem) == ["application/problem+json"]
    assert problem["application/problem+json"]["schema"] == {"$ref": "#/components/schemas/Problem"}
    assert (
        "application/problem+json" in spec["paths"]["/api/v1/alerts/{alert_id}"]["get"]["responses"]["404"]["content"]
    )


def test_server_binds_a_free_port_and_stops() -> None:
    app = create_app(repo=SqliteAlertRepository(":memory:"),
                      vehicles=MemoryVehicles(), readiness=lambda: {}, registry=CollectorRegistry())
    server = ApiServer(app, "127.0.0.1", 0)
    assert server.port == 0
    server.start(timeout=10)
    port = server.port
    assert port > 0 and server.url == f"http://127.0.0.1:{port}"
    assert httpx.get(f"{server.url}/healthz", timeout=5).json() == {"status": "ok"}
    assert httpx.get(f"{server.url}/readyz", timeout=5).status_code == 200  # no checks: ready
    with pytest.raises(RuntimeError, match="already started"):
        server.start()
    server.stop()
    server.stop()  # idempotent
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", port)) != 0


def test_server_reports_a_taken_port() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        server = ApiServer(
            create_app(repo=SqliteAlertRepository(":memory:"),
                      vehicles=MemoryVehicles(), readiness=dict, registry=CollectorRegistry()),
            "127.0.0.1",
            taken,
        )
        with pytest.raises(OSError):
            server.start()


def _mission_geojson() -> str:
    route = [(0.0, 0.0), (120.0, 0.0), (120.0, 120.0)]
    feats: list[dict[str, Any]] = [{"type": "Feature", "geometry": {
        "type": "LineString", "coordinates": [list(DEFAULT_ORIGIN.to_lonlat(x, y)) for x, y in route]},
        "properties": {"mission_id": "m-api", "origin": {"lon": DEFAULT_ORIGIN.lon, "lat": DEFAULT_ORIGIN.lat}}}]
    point = {"type": "Point", "coordinates": list(DEFAULT_ORIGIN.to_lonlat(120, 0))}
    feats.append({"type": "Feature", "geometry": point,
                  "properties": {"id": "I01", "maneuver": "lt", "eta_s": 12.0, "window_s": 6.0, "route_index": 1}})
    return json.dumps({"type": "FeatureCollection", "features": feats})


def test_the_mission_a_real_core_received_is_served_as_geojson(tmp_path: Path) -> None:
    core, lock = DetectorCore(), threading.Lock()
    text = _mission_geojson()
    core.on_mission("van-7", text, 0.0)
    repo = SqliteAlertRepository(tmp_path / "alerts.db")
    registry = CollectorRegistry()
    app = create_app(repo=repo, vehicles=ConsoleVehicles(core, lock, repo), readiness=dict, registry=registry)
    try:
        with ApiServer(app) as server, httpx.Client(base_url=server.url, timeout=5.0) as client:
            r = client.get("/api/v1/vehicles/van-7/mission")
            assert r.status_code == 200 and r.headers["content-type"] == "application/geo+json"
            assert r.json() == json.loads(text)  # as the detector received it
            for missing in ("van-8", "nobody"):
                r = client.get(f"/api/v1/vehicles/{missing}/mission")
                assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
            assert client.get(f"/api/v1/vehicles/{HOSTILE_SEGMENT}/mission").status_code == 422
        [item] = ConsoleVehicles(core, lock, repo).fleet()  # the map's view of it: a mission, no telemetry yet
        assert (item.vehicle_id, item.mission_id, item.position, item.alerts_firing) == ("van-7", "m-api", None, 0)
        assert item.mission_progress.intersections_total == 1 and not item.stale
    finally:
        repo.close()


def test_every_setting_is_a_flag_parsed_by_pydantic_settings(monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("TOD_DETECTOR_API_PORT", "9000")
    monkeypatch.setenv("TOD_DETECTOR_SSE_MAX_CLIENTS", "5")
    s = parse_settings(["--connect", "tcp/a:1", "--zenoh-connect", "tcp/b:2", "--webhook-url", "http://am:9093",
                        "--webhook-urls", "http://am2:9093", "--no-require-auth", "--db", "x.sqlite",
                        "--webhook-backoff-s", "0.25"])
    assert (s.api_port, s.sse_max_clients) == (9000, 5)  # the environment where no flag says otherwise
    assert s.zenoh_connect == ["tcp/a:1", "tcp/b:2"] and s.webhook_urls == ["http://am:9093", "http://am2:9093"]
    assert (s.require_auth, s.db, s.webhook_backoff_s) == (False, "x.sqlite", 0.25)
    assert parse_settings(["--api-port", "0"]).api_port == 0  # a flag beats the environment
    assert detector_cli(["--api-port", "70000"]) == 2  # exits 2 naming the field, nothing started
    assert "api_port" in capsys.readouterr().err
    assert detector_cli(["--webhook-url", "ftp://am"]) == 2
    assert detector_cli(["--no-such-flag"]) == 2
    assert detector_cli(["--help"]) == 0 and "--sse-send-timeout-s" in capsys.readouterr().out
