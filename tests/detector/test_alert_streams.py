"""The live event streams against a real uvicorn server over a real SQLite file.

Alerts stored by another thread (as the ingest worker stores them) and lifecycle changes made over
REST arrive as ``event: alert`` with the store's change sequence as id; ``Last-Event-ID`` resumes
after a restart of the whole app on the same file; the fleet stream ticks; the client limit and the
slow-client cut-off are counted. (Delivery latency is a benchmark: ``python -m tod_detector.bench_streams``.)
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import pytest
from prometheus_client import CollectorRegistry

from tod_common.tokens import TokenConfig, WriteAuth
from tod_detector.api import create_app
from tod_detector.model import AlertKind, AlertStatus, Location, NewAlert, Severity, fingerprint
from tod_detector.server import ApiServer
from tod_detector.settings import DetectorSettings
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_detector.views import FleetItem, MissionProgress, NoVehicles

TOKEN = "stream-test-token-0123456789abcd"
T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)


class Fleet(NoVehicles):
    """A VehicleDirectory whose fleet the test moves (the seam the detection core implements)."""

    def __init__(self) -> None:
        self.items: list[FleetItem] = []

    def fleet(self) -> list[FleetItem]:
        return list(self.items)


def alert(n: int, evidence: dict[str, Any] | None = None) -> NewAlert:
    return NewAlert(fingerprint=fingerprint("van-1", "gap", n), vehicle_id="van-1",
                    kind=AlertKind.INTEGRITY_STREAM_GAP, severity=Severity.WARNING, status=AlertStatus.FIRING,
                    starts_at_sim=float(n), starts_at=T0, summary=f"gap #{n}", evidence=evidence or {})


@dataclass
class Served:
    path: Path
    settings: DetectorSettings
    registry: CollectorRegistry = field(default_factory=CollectorRegistry)
    fleet: Fleet = field(default_factory=Fleet)
    repo: SqliteAlertRepository | None = None
    server: ApiServer | None = None

    def start(self) -> str:
        self.registry = CollectorRegistry()
        self.repo = SqliteAlertRepository(self.path)
        app = create_app(self.settings, repo=self.repo, vehicles=self.fleet, readiness=dict, registry=self.registry,
                         auth=WriteAuth("detector", TokenConfig(TOKEN.encode()), self.registry))
        self.server = ApiServer(app)
        self.server.start()
        return self.server.url

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
        if self.repo is not None:
            self.repo.close()

    def metric(self, name: str, **labels: str) -> float:
        return self.registry.get_sample_value(name, labels) or 0.0


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    s = Served(tmp_path / "alerts.db", DetectorSettings(sse_max_clients=2, sse_send_timeout_s=0.3))
    try:
        yield s
    finally:
        s.stop()


def events(response: httpx.Response) -> Iterator[dict[str, str]]:
    """The SSE events of a streaming response (fields of each, comments under ``comment``)."""
    current: dict[str, str] = {}
    for line in response.iter_lines():
        if line == "":
            if current:
                yield current
            current = {}
            continue
        name, _, value = line.partition(":")
        key = name or "comment"
        current[key] = (current.get(key, "") + "\n" if key in current else "") + value.removeprefix(" ")


class Sse:
    """One response's events, read in order (``next()``: any event; ``next("alert")``: the next of a kind)."""

    def __init__(self, response: httpx.Response) -> None:
        self._events = events(response)

    def next(self, kind: str | None = None) -> dict[str, str]:
        for e in self._events:
            if kind is None or e.get("event") == kind:
                return e
        raise AssertionError("the stream ended")


def test_stored_and_lifecycle_changes_arrive_with_the_change_sequence(served: Served) -> None:
    url = served.start()
    assert served.repo is not None
    old = served.repo.upsert(alert(0))[0]  # before the client connects: not replayed to a fresh client
    with httpx.Client(base_url=url, timeout=10.0) as client, client.stream("GET", "/api/v1/alerts/stream") as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        stream = Sse(r)
        hello = stream.next()
        assert hello["comment"] == "pcads alerts" and hello["retry"] == "1000"
        stored: list[Any] = []
        worker = threading.Thread(target=lambda: stored.append(served.repo.upsert(alert(1))[0]))  # type: ignore[union-attr]
        worker.start()  # as the ingest worker stores an alert
        first = stream.next("alert")
        worker.join()
        assert json.loads(first["data"]) == stored[0].model_dump(mode="json") and first["id"] == "2"
        ack = client.post(f"/api/v1/alerts/{old.id}/ack", json={"comment": "seen"},
                          headers={"Authorization": f"Bearer {TOKEN}"})
        assert ack.status_code == 200
        second = stream.next("alert")
        assert second["id"] == "3" and json.loads(second["data"]) == ack.json()
        assert json.loads(second["data"])["lifecycle"]["state"] == "acknowledged"
    assert served.metric("tod_detector_sse_events_total", stream="alerts") == 2.0


def test_last_event_id_resumes_after_a_restart(served: Served) -> None:
    served.start()
    assert served.repo is not None
    ids = [served.repo.upsert(alert(n))[0].id for n in range(4)]
    served.repo.upsert(alert(1, evidence={"again": True}))  # change 5: alert 1's latest
    served.stop()
    url = served.start()  # a new app and server on the same file: a restarted detector
    with httpx.Client(base_url=url, timeout=10.0) as client:
        with client.stream("GET", "/api/v1/alerts/stream", headers={"Last-Event-ID": "2"}) as r:
            stream = Sse(r)
            got = [stream.next("alert") for _ in range(3)]
        assert [(e["id"], json.loads(e["data"])["id"]) for e in got] == [("3", ids[2]), ("4", ids[3]), ("5", ids[1])]
        assert json.loads(got[2]["data"])["evidence"] == {"again": True}
        with client.stream("GET", "/api/v1/alerts/stream", params={"last_event_id": 4}) as r:
            assert Sse(r).next("alert")["id"] == "5"
        with client.stream("GET", "/api/v1/alerts/stream", headers={"Last-Event-ID": "elsewhere-7"}) as r:
            stream = Sse(r)
            assert "comment" in stream.next()  # not a change sequence: from now on
            served.repo.upsert(alert(9))  # type: ignore[union-attr]
            assert stream.next("alert")["id"] == "6"
        r2 = client.get("/api/v1/alerts/stream", params={"last_event_id": "-1"})
        assert r2.status_code == 422 and r2.json()["errors"][0]["name"] == "last_event_id"


def test_the_fleet_stream_ticks_with_each_vehicles_state(served: Served) -> None:
    served.fleet.items = [FleetItem(vehicle_id="van-1", config="ev2", position=Location(lat=48.1, lon=11.5),
                                    heading_deg=90.0, speed_mps=8.0, alerts_firing=1, severity=Severity.CRITICAL,
                                    mission_id="m-1", mission_progress=MissionProgress(intersections_total=4),
                                    last_seen_sim=12.5)]
    url = served.start()
    with httpx.Client(base_url=url, timeout=10.0) as client, client.stream("GET", "/api/v1/vehicles/stream") as r:
        stream = Sse(r)
        first = json.loads(stream.next("vehicles")["data"])
        assert first["items"][0] == {
            "vehicle_id": "van-1", "config": "ev2", "position": {"lat": 48.1, "lon": 11.5}, "heading_deg": 90.0,
            "speed_mps": 8.0, "alerts_firing": 1, "severity": "critical", "mission_id": "m-1",
            "mission_progress": {"next_intersection_id": None, "intersections_passed": 0, "intersections_total": 4,
                                 "off_route": False},
            "last_seen_sim": 12.5, "stale": False}
        served.fleet.items = []
        assert json.loads(stream.next("vehicles")["data"]) == {"items": []}


def test_the_client_limit_is_a_counted_503(served: Served) -> None:
    url = served.start()
    with httpx.Client(base_url=url, timeout=10.0) as client, \
            client.stream("GET", "/api/v1/alerts/stream") as a, client.stream("GET", "/api/v1/alerts/stream") as b:
        opened = [Sse(a), Sse(b)]  # kept: a dropped reader closes its response
        assert all("comment" in sse.next() for sse in opened)
        r = client.get("/api/v1/alerts/stream")
        assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
        assert r.headers["retry-after"] == "5"
    assert served.metric("tod_detector_sse_disconnects_total", stream="alerts", reason="too_many") == 1.0


def test_a_client_that_stops_reading_is_cut_off_and_never_blocks_the_store(served: Served) -> None:
    url = served.start()
    assert served.repo is not None and served.server is not None
    sock = socket.create_connection(("127.0.0.1", served.server.port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 65536)
    try:
        sock.sendall(b"GET /api/v1/alerts/stream HTTP/1.1\r\nHost: x\r\n\r\n")
        head = sock.recv(4096)  # the headers and the hello comment: the stream is open from now on
        assert head.startswith(b"HTTP/1.1 200")
        big = {"samples": ["x" * 1000] * 200}  # ~200 kB per event: socket buffers fill within a few events
        for n in range(60):
            served.repo.upsert(alert(n, evidence=big))  # the writer never waits for the stream client
        assert served.repo.last_change() == 60
        time.sleep(1.0)  # the stream stays stalled longer than its send timeout (0.3 s)
        sock.settimeout(10.0)
        received = 0
        while True:  # now read: what the server had queued, then the end of the stream
            chunk = sock.recv(1 << 20)
            if not chunk or chunk.endswith(b"0\r\n\r\n"):
                break
            received += len(chunk)
    finally:
        sock.close()
    assert served.metric("tod_detector_sse_disconnects_total", stream="alerts", reason="slow") == 1.0
    assert served.metric("tod_detector_sse_events_total", stream="alerts") < 60  # it was cut off before the end
    # it resumes from its last id like any client
    with httpx.Client(base_url=url, timeout=10.0) as client, \
            client.stream("GET", "/api/v1/alerts/stream", params={"last_event_id": 59}) as r:
        assert Sse(r).next("alert")["id"] == "60"


def test_a_failing_store_ends_the_stream_counted(served: Served) -> None:
    url = served.start()
    assert served.repo is not None
    with httpx.Client(base_url=url, timeout=10.0) as client, client.stream("GET", "/api/v1/alerts/stream") as r:
        stream = Sse(r)
        assert "comment" in stream.next()
        served.repo.close()  # the next read of the stream (its poll) fails
        with pytest.raises(AssertionError, match="ended"):
            stream.next("alert")
    assert served.metric("tod_detector_sse_disconnects_total", stream="alerts", reason="store") == 1.0
