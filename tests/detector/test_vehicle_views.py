"""The REST API reads published vehicle views and its own store connections, never a lock of the hot path (issue 9).

The ingest worker publishes an immutable snapshot of the vehicle views (after each batch while it keeps up, every
0.25 s when saturated: :class:`tod_detector.vehicle_views.ViewPublisher`); ``/api/v1/vehicles`` and friends read it,
and the alert list reads the SQLite store through a read-only connection of its own (WAL). The end-to-end test
runs the real service loop on a real Zenoh session, telemetry published over the router, the real app behind
uvicorn, and answers while the test holds both the core's lock and the store's writer lock: an API that took
either would block there (and the request time out).
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh
from helpers import wait_until
from prometheus_client import CollectorRegistry

from tod_common.zenoh_io import declare_publisher, make_config
from tod_detector import events
from tod_detector.api import create_app
from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.fleet_view import ConsoleVehicles
from tod_detector.model import AlertKind, AlertStatus, NewAlert, Severity
from tod_detector.server import ApiServer
from tod_detector.service import DetectorService
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_detector.vehicle_views import ViewPublisher
from tod_proto import codec, keys, tod_pb2


def _tel(vid: str, k: int) -> tod_pb2.Telemetry:
    return tod_pb2.Telemetry(header=codec.header(vid, k, 0.1 * k), config=tod_pb2.DRIVETRAIN_CONFIG_EV2,
                             velocity_mps=5.0, latitude_deg=48.1 + 1e-5 * k, longitude_deg=11.5,
                             health=tod_pb2.HEALTH_STATUS_OK, battery_soc=0.9)


def test_published_views_are_immutable_and_follow_the_core() -> None:
    core, lock, pub = DetectorCore(CoreConfig(idle_ttl_s=10.0)), threading.Lock(), ViewPublisher()
    assert pub.publish(core, lock) == 0 and dict(pub.current()) == {}
    core.on_telemetry("van-1", events.telemetry(_tel("van-1", 1)), 0.0)
    assert dict(pub.current()) == {}  # nothing published yet: the API sees the last publication
    pub.touch("van-1")
    assert pub.publish(core, lock) == 1
    first = pub.current()
    assert first["van-1"].last is not None and first["van-1"].last.t_sim == pytest.approx(0.1)
    with pytest.raises(TypeError):
        first["van-2"] = first["van-1"]  # type: ignore[index]
    core.on_telemetry("van-1", events.telemetry(_tel("van-1", 2)), 1.0)
    core.on_telemetry("van-2", events.telemetry(_tel("van-2", 1)), 1.0)
    pub.touch_all(["van-1", "van-2"])
    assert pub.publish(core, lock) == 2
    second = pub.current()
    assert first["van-1"].last is not None and first["van-1"].last.t_sim == pytest.approx(0.1)  # unchanged
    assert second["van-1"].last is not None and second["van-1"].last.t_sim == pytest.approx(0.2)
    assert sorted(second) == ["van-1", "van-2"]
    _alerts, evicted = core.sweep(20.0)  # idle past idle_ttl_s: both evicted
    assert sorted(evicted) == ["van-1", "van-2"]
    pub.touch_all(evicted)
    pub.publish(core, lock)
    assert dict(pub.current()) == {} and sorted(second) == ["van-1", "van-2"]


def _gap_alert(vid: str) -> NewAlert:
    from datetime import UTC, datetime

    return NewAlert(fingerprint=f"fp-{vid}", vehicle_id=vid, kind=AlertKind.INTEGRITY_STREAM_GAP,
                    severity=Severity.WARNING, status=AlertStatus.FIRING, starts_at_sim=1.0,
                    starts_at=datetime.now(UTC), summary=f"{vid}: gap")


def test_the_api_answers_while_the_hot_path_holds_the_core_and_store_locks(
        zenoh_endpoint: str, zenoh_client: Any, tmp_path: Path) -> None:
    repo = SqliteAlertRepository(tmp_path / "alerts.sqlite")
    repo.upsert(_gap_alert("van-9"))
    core = DetectorCore(CoreConfig(max_vehicles=8))
    svc = DetectorService(zenoh_client, core, repo, CollectorRegistry())
    app = create_app(repo=repo, vehicles=ConsoleVehicles(core, svc.lock, repo, published=svc.views.current),
                     readiness=dict, registry=CollectorRegistry())
    stop = threading.Event()
    worker = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    pub_session = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    pub = declare_publisher(pub_session, keys.vehicle_key("van-1", keys.TELEMETRY))
    try:
        with ApiServer(app) as server, httpx.Client(base_url=server.url, timeout=5.0) as client:
            worker.start()

            def seen(k: int) -> bool:
                pub.put(_tel("van-1", k).SerializeToString())
                items = client.get("/api/v1/vehicles").json()["items"]
                return any(i["vehicle_id"] == "van-1" and i["last_seen_sim"] is not None for i in items)

            k = iter(range(1, 10_000))
            assert wait_until(lambda: seen(next(k)))  # published by the ingest worker's tick
            with svc.lock, repo._lock:  # the hot path holds the core and the store's writer: reads go on
                r = client.get("/api/v1/vehicles")
                assert r.status_code == 200 and [i["vehicle_id"] for i in r.json()["items"]] == ["van-1"]
                r = client.get("/api/v1/vehicles/van-1")
                assert r.status_code == 200 and r.json()["speed_mps"] == pytest.approx(5.0)
                r = client.get("/api/v1/alerts", params={"vehicle_id": "van-9"})
                assert r.status_code == 200 and [a["vehicle_id"] for a in r.json()["items"]] == ["van-9"]
            assert client.get("/api/v1/vehicles/nobody").status_code == 404
    finally:
        stop.set()
        worker.join(10)
        pub.undeclare()
        pub_session.close()
        repo.close()
