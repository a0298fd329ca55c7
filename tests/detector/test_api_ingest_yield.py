"""The ingest worker yields to the REST requests in flight, within its budget (issue 9: REST p99 under ingest load).

The API counts its requests in flight (:class:`tod_detector.api.inflight.InFlightGate`); the ingest worker waits
for them between messages (:meth:`RequestsInFlight.pause`), at most ``yield_share`` of its wall time. End to end:
the real service loop fed over a real Zenoh router, the real app behind uvicorn (:class:`ApiServer`), a request
held in flight by a route the test adds (its endpoint waits until the test lets it answer): the worker yields
to it (``tod_detector_ingest_yield_seconds_total`` > 0) and still handles every message published meanwhile; with
a budget of 0 it never waits (every pause refused, counted). An event stream is not a request in flight.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh
from helpers import wait_until
from prometheus_client import CollectorRegistry

from tod_common.zenoh_io import declare_publisher, make_config
from tod_detector.api import create_app
from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.fleet_view import ConsoleVehicles
from tod_detector.inflight import RequestsInFlight
from tod_detector.server import ApiServer
from tod_detector.service import DetectorService
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_proto import codec, keys, tod_pb2


def _tel(vid: str, k: int) -> bytes:
    return tod_pb2.Telemetry(header=codec.header(vid, k, 0.1 * k), config=tod_pb2.DRIVETRAIN_CONFIG_EV2,
                             velocity_mps=5.0, latitude_deg=48.1 + 1e-5 * k, longitude_deg=11.5,
                             health=tod_pb2.HEALTH_STATUS_OK, battery_soc=0.9).SerializeToString()


def _value(registry: CollectorRegistry, name: str, **labels: str) -> float:
    v = registry.get_sample_value(name, labels)
    return 0.0 if v is None else v


def test_pauses_stay_within_the_budget_while_a_request_never_completes() -> None:
    """A request that never completes: the waits add up to at most ``share`` per second of wall time (plus the
    bucket's one second's worth, and the last wait's overshoot: it is repaid before the next one)."""
    share = 0.1
    gate = RequestsInFlight(share)
    gate.enter()
    waits: list[float] = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.6:
        waits.append(gate.pause())
    elapsed = time.monotonic() - t0
    assert sum(waits) > 0.0
    assert sum(waits) <= share * (1.0 + elapsed) + max(waits)
    assert gate.refused > 0  # the budget was spent: the rest of the time went to the worker
    gate.leave()
    assert gate.count == 0


@pytest.mark.parametrize("share", [-0.1, 1.5])
def test_a_share_outside_0_1_is_refused(share: float) -> None:
    with pytest.raises(ValueError, match="yield share"):
        RequestsInFlight(share)


@dataclass
class Served:
    svc: DetectorService
    registry: CollectorRegistry
    url: str
    publish: Any  # k -> None: one telemetry sample of van-1
    release: threading.Event


@pytest.fixture(params=[0.2, 0.0], ids=["budget", "no-budget"])
def served(request: pytest.FixtureRequest, zenoh_endpoint: str, zenoh_client: Any,
           tmp_path: Path) -> Iterator[Served]:
    repo = SqliteAlertRepository(tmp_path / "alerts.sqlite")
    registry = CollectorRegistry()
    svc = DetectorService(zenoh_client, DetectorCore(CoreConfig(max_vehicles=8)), repo, registry,
                          yield_share=request.param)
    app = create_app(repo=repo, vehicles=ConsoleVehicles(svc.core, svc.lock, repo, published=svc.views.current),
                     readiness=dict, registry=CollectorRegistry(), in_flight=svc.requests)
    release = threading.Event()

    def hold() -> dict[str, bool]:  # a def endpoint: the thread pool, like the alert list
        return {"released": release.wait(60.0)}

    app.add_api_route("/test/hold", hold, methods=["GET"])
    stop = threading.Event()
    worker = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    pub_session = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    pub = declare_publisher(pub_session, keys.vehicle_key("van-1", keys.TELEMETRY))
    try:
        with ApiServer(app) as server:
            worker.start()
            yield Served(svc, registry, server.url, lambda k: pub.put(_tel("van-1", k)), release)
            release.set()
    finally:
        release.set()
        stop.set()
        worker.join(10)
        pub.undeclare()
        pub_session.close()
        repo.close()


def _accepted(s: Served) -> float:
    return _value(s.registry, "tod_detector_messages_total", stream=keys.TELEMETRY, result="accepted")


def test_the_worker_yields_to_a_request_in_flight_and_keeps_ingesting(served: Served) -> None:
    s = served
    k = iter(range(1, 1_000_000))
    assert wait_until(lambda: (s.publish(next(k)), _accepted(s) > 0)[1])  # the loop runs, the stream is routed
    answer: list[httpx.Response] = []
    held = threading.Thread(target=lambda: answer.append(httpx.get(f"{s.url}/test/hold", timeout=60.0)))
    held.start()
    assert wait_until(lambda: s.svc.requests.count == 1)
    before = _accepted(s)
    # while the request stays in flight (it never completes on its own), the worker handles every new message
    assert wait_until(lambda: (s.publish(next(k)), _accepted(s) >= before + 200)[1])
    assert s.svc.requests.count == 1 and not answer
    yielded = _value(s.registry, "tod_detector_ingest_yield_seconds_total")
    refused = _value(s.registry, "tod_detector_ingest_yield_refused_total")
    if s.svc.requests.share > 0.0:
        assert yielded > 0.0  # it waited for the request
    else:
        assert yielded == 0.0 and refused > 0  # no budget: never waits, every pause refused and counted
    s.release.set()
    held.join(10)
    assert answer and answer[0].status_code == 200 and answer[0].json() == {"released": True}
    assert wait_until(lambda: s.svc.requests.count == 0)


def test_an_event_stream_is_not_a_request_in_flight(served: Served) -> None:
    with httpx.stream("GET", f"{served.url}/api/v1/alerts/stream", timeout=10.0) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        assert wait_until(lambda: served.svc.requests.count == 0)  # open, yet nothing to wait for
    r = httpx.get(f"{served.url}/api/v1/alerts", timeout=10.0)
    assert r.status_code == 200 and wait_until(lambda: served.svc.requests.count == 0)  # counted in and out
