"""schemathesis against the detector's own OpenAPI schema, served by a real uvicorn over real SQLite.

Every operation gets schemathesis's example, coverage (boundary values such as
``since=9999-12-31T23:59:59Z`` or ``until=0001-01-01T00:00:00+14:00``) and fuzzing
phases, positive and negative inputs, derandomized and bounded. Every built-in
check runs: no server error, status code / content type / headers / body conform
to the schema, invalid input is rejected, valid input accepted. The store is
seeded with alerts at and beyond the store's time range (built directly and by a
real :class:`DetectorCore` from telemetry with ``t_wall_ns`` = INT64_MAX and 0),
and the vehicle directory is the service's real :class:`ConsoleVehicles` over that
core. Writes (lifecycle, silences) are called with the token. The two event streams never end,
so they are left to tests/detector/test_alert_streams.py.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import httpx
import pytest
import schemathesis
from prometheus_client import CollectorRegistry, generate_latest
from schemathesis.checks import positive_data_acceptance

from tod_common.tokens import TokenConfig, WriteAuth
from tod_detector import events
from tod_detector.api import create_app
from tod_detector.core import DetectorCore
from tod_detector.fleet_view import ConsoleVehicles
from tod_detector.model import AlertKind, AlertStatus, Location, NewAlert, Severity, fingerprint
from tod_detector.repository import AlertQuery, exact_ns
from tod_detector.server import ApiServer
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_proto import codec, tod_pb2

INT64_MAX = 2**63 - 1
TOKEN = "test-schemathesis-detector-token-0123"  # sent with every case: the undeclared-method checks pass the
# write guard (it refuses any method but GET/HEAD/OPTIONS without it) and must then see 405
MAX_EXAMPLES = 100  # per operation, fuzzing phase (examples and coverage phases add their own cases)


def _alert(n: int, starts_at: datetime, **kw: Any) -> NewAlert:
    fields: dict[str, Any] = {
        "fingerprint": fingerprint("seed", n),
        "vehicle_id": f"van-{n % 3}",
        "kind": list(AlertKind)[n % len(AlertKind)],
        "severity": list(Severity)[n % len(Severity)],
        "status": list(AlertStatus)[n % len(AlertStatus)],
        "starts_at_sim": float(n),
        "starts_at": starts_at,
        "location": Location(lat=48.1, lon=11.5),
        "evidence": {"n": n},
        "summary": f"seed #{n}",
    }
    fields.update(kw)
    return NewAlert(**fields)


def _seed_alerts() -> list[NewAlert]:
    t0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)
    plus14 = timezone(timedelta(hours=14))
    return [
        _alert(0, t0),
        _alert(1, t0 + timedelta(minutes=1), ends_at=t0 + timedelta(minutes=2), ends_at_sim=120.0),
        _alert(2, datetime.min),  # naive year 1: before the store's range
        _alert(3, datetime.min.replace(tzinfo=plus14)),  # astimezone(UTC) of this overflows
        _alert(4, datetime.max.replace(tzinfo=UTC), ends_at=datetime.max),  # beyond the range
        _alert(5, t0, starts_at_sim=float("inf"), ends_at_sim=float("nan"), evidence={"x": float("nan")}),
        _alert(6, t0 - timedelta(days=365 * 50), status=AlertStatus.SUPPRESSED, suppressed_reason="closure"),
    ]


def _telemetry(vid: str, seq: int, t_wall_ns: int) -> tod_pb2.Telemetry:
    """Not through codec.decode: it now bounds t_wall_ns, but the store must not rely on that."""
    return tod_pb2.Telemetry(
        header=codec.header(vid, seq, 0.1 * seq, t_wall_ns),
        health=tod_pb2.HEALTH_STATUS_OK,
        latitude_deg=48.137,
        longitude_deg=11.575,
        heading_rad=1.0,
        velocity_mps=8.0,
    )


@dataclass
class Detector:
    url: str
    repo: SqliteAlertRepository
    registry: CollectorRegistry


@pytest.fixture(scope="module")
def detector(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Detector]:
    path: Path = tmp_path_factory.mktemp("schemathesis") / "alerts.db"
    registry = CollectorRegistry()
    repo = SqliteAlertRepository(path, max_age_s=30 * 86400.0, max_rows=1000, registry=registry)
    core = DetectorCore()
    lock = threading.Lock()
    for a in _seed_alerts():
        repo.upsert(a)
    # the core builds alerts from extreme but valid wall times: a seq gap on each stream
    for vid, walls in (("van-max", [INT64_MAX, INT64_MAX]), ("van-zero", [0, 0]), ("van-now", [None, None])):
        for seq, wall in zip((1, 5), walls, strict=True):
            t = _telemetry(vid, seq, 1_700_000_000_000_000_000 if wall is None else wall)
            with lock:
                built = core.on_telemetry(vid, events.telemetry(t), 0.0)
            for a in built:
                repo.upsert(a)
    assert repo.rows >= len(_seed_alerts()) + 2  # the gap alerts of van-max and van-zero are stored
    app = create_app(
        repo=repo,
        vehicles=ConsoleVehicles(core, lock, repo),
        readiness=lambda: {"zenoh": True, "database": repo.writable()},
        registry=registry,
        auth=WriteAuth("detector", TokenConfig(TOKEN.encode()), registry),
    )
    server = ApiServer(app, "127.0.0.1", 0)
    server.start()
    try:
        yield Detector(server.url, repo, registry)
    finally:
        server.stop()
        repo.close()


class _SchemaOnly:
    """Stands in for the repository and the vehicles while the app only renders its OpenAPI document."""

    def __getattr__(self, name: str) -> Any:
        raise AssertionError(f"not used to build the schema: {name}")

    def listen(self, _listener: Any) -> None:
        pass


def _openapi() -> dict[str, Any]:
    stub: Any = _SchemaOnly()
    app = create_app(repo=stub, vehicles=stub, readiness=dict, registry=CollectorRegistry())
    return app.openapi()


# Loaded at collection (one test per operation); schemathesis.pytest.from_fixture would load it from the
# running server, but 4.32.5's lazy loader reads `request.node._nodeid`, which pytest 9 no longer has.
# The served document is asserted equal to this one below.
OPENAPI = _openapi()
STREAMS = ("/api/v1/alerts/stream", "/api/v1/vehicles/stream")
schema = schemathesis.openapi.from_dict(OPENAPI).exclude(path=list(STREAMS))
schema.config.generation.update(max_examples=MAX_EXAMPLES, deterministic=True, database="none")
schema.config.seed = 11  # the same cases on every run and in any test order
REVERSED_WINDOW = {"name": "until", "reason": "must not be before since"}


def test_the_served_schema_is_the_one_tested(detector: Detector) -> None:
    served = httpx.get(f"{detector.url}/openapi.json", timeout=10.0).json()
    assert served == OPENAPI and len(OPENAPI["paths"]) >= 7


def _reversed_window(case: Any) -> bool:
    """``until`` before ``since``: the one rule of the API that OpenAPI cannot state (a 422 naming ``until``)."""
    query = case.query or {}
    since, until = query.get("since"), query.get("until")
    if not (isinstance(since, str) and isinstance(until, str)):
        return False
    try:
        return exact_ns(datetime.fromisoformat(since)) > exact_ns(datetime.fromisoformat(until))
    except ValueError:
        return False


SILENCE_WINDOW = ("endsAt must be after startsAt (or after now)", "endsAt must be in the future",
                  "a silence may last at most 366 days")


SILENCE_REGEX = ("Value error, not a valid regular expression",
                 "Value error, a regex may have at most 3 quantifiers and no quantified group")


def _silence_window(problem: dict[str, Any]) -> bool:
    """The rules of a silence OpenAPI cannot state: its window (vs now) and a regex matcher's syntax."""
    errors = problem.get("errors") or []
    return bool(errors) and all(
        (e["name"] == "endsAt" and e["reason"] in SILENCE_WINDOW)
        or (e["name"].startswith("matchers.") and e["reason"] in SILENCE_REGEX) for e in errors)


@schema.parametrize()
def test_detector_api_conforms_and_never_fails(case: Any, detector: Detector) -> None:
    response = case.call(base_url=detector.url, headers={"Authorization": f"Bearer {TOKEN}"})
    excluded = []
    if response.status_code == 422 and response.json().get("errors") == [REVERSED_WINDOW]:
        assert _reversed_window(case)  # given for exactly that, and then the parameters may each be schema-valid
        excluded = [positive_data_acceptance]
    elif response.status_code == 422 and case.path == "/api/v1/silences" and _silence_window(response.json()):
        excluded = [positive_data_acceptance]  # a window ending in the past or before it starts: not in OpenAPI
    case.validate_response(response, excluded_checks=excluded)


def test_every_stored_alert_and_vehicle_conforms(detector: Detector) -> None:
    """Random ids rarely exist: read each seeded alert and vehicle by id, with every check."""
    alerts = detector.repo.query(AlertQuery(), limit=1000).items
    assert len(alerts) >= 9
    for a in alerts:
        case = schema["/api/v1/alerts/{alert_id}"]["GET"].Case(path_parameters={"alert_id": a.id})
        assert case.call_and_validate(base_url=detector.url).status_code == 200
    for vid in ("van-max", "van-zero", "van-now"):
        case = schema["/api/v1/vehicles/{vehicle_id}"]["GET"].Case(path_parameters={"vehicle_id": vid})
        assert case.call_and_validate(base_url=detector.url).json()["vehicle_id"] == vid
    for query in ({"limit": 1000}, {"limit": 1, "vehicle_id": "van-max"}, {"since": "2199-12-31T23:59:59Z"}):
        response = schema["/api/v1/alerts"]["GET"].Case(query=query).call_and_validate(base_url=detector.url)
        assert response.status_code == 200 and response.json()["items"]


def test_the_hostile_bounds_of_the_issue_are_answered(detector: Detector) -> None:
    """The three requests of issue 11 that answered 500, and their neighbours, exactly."""
    stored = {a.id: a for a in detector.repo.query(AlertQuery(), limit=1000).items}
    with httpx.Client(base_url=detector.url, timeout=10.0) as client:

        def ids(**params: str) -> set[str]:
            r = client.get("/api/v1/alerts", params={**params, "limit": "1000"})
            assert r.status_code == 200, r.text
            return {a["id"] for a in r.json()["items"]}

        assert ids(since="9999-12-31T23:59:59Z") == set()  # after every stored (clamped) time
        assert ids(since="0001-01-01T00:00:00Z") == set(stored)
        assert ids(until="0001-01-01T00:00:00+14:00") == set()
        assert ids(until="9999-12-31T23:59:59.999999-23:59") == set(stored)
        clamped_high = {i for i, a in stored.items() if a.starts_at == datetime(2200, 1, 1, tzinfo=UTC)}
        assert len(clamped_high) >= 2  # year 9999 and INT64_MAX ns
        assert ids(since="2200-01-01T00:00:00Z") == clamped_high
        r = client.get("/api/v1/alerts", params={"since": "9999-12-31T23:59:59Z", "until": "0001-01-01T00:00:00Z"})
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
        assert [e["name"] for e in r.json()["errors"]] == ["until"]
        assert "9999" not in r.text  # values are never echoed
        assert client.get("/api/v1/vehicles/van-max").status_code == 200
    assert b'tod_detector_http_requests_total{method="GET",route="/api/v1/alerts",status="500"}' not in (
        generate_latest(detector.registry)
    )

