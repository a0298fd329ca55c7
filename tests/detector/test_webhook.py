"""The Alertmanager webhook sender against real uvicorn servers acting as receivers.

The detector's app (its lifespan runs the sender) over a real SQLite file sends to a receiver that
records what ``POST /api/v2/alerts`` got, checked against Alertmanager's ``PostableAlert`` shape;
a receiver that fails first shows the retries with backoff, one that refuses and one that is down
show the drops, each counted.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh
from fastapi import FastAPI, Request, Response
from helpers import wait_until
from prometheus_client import CollectorRegistry
from pydantic import AnyUrl, AwareDatetime, BaseModel, ConfigDict

from tod_common.tokens import TokenConfig, WriteAuth
from tod_common.zenoh_io import free_port, make_config
from tod_detector.api import create_app
from tod_detector.model import AlertKind, AlertStatus, NewAlert, Severity, fingerprint
from tod_detector.server import ApiServer
from tod_detector.settings import DetectorSettings
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_detector.views import NoVehicles
from tod_detector.webhook import WebhookSender
from tod_proto import codec, keys, tod_pb2

TOKEN = "webhook-test-token-0123456789abc"
T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)


class PostableAlert(BaseModel):
    """Alertmanager's API v2 ``postableAlert`` (openapi: labels required; the rest optional)."""

    model_config = ConfigDict(extra="forbid")

    labels: dict[str, str]
    annotations: dict[str, str] = {}
    startsAt: AwareDatetime | None = None
    endsAt: AwareDatetime | None = None
    generatorURL: AnyUrl | None = None


@dataclass
class Receiver:
    """A receiver on a real uvicorn server: answers ``fail_first`` times with ``fail_status``, then 200."""

    fail_first: int = 0
    fail_status: int = 503
    posts: list[list[dict[str, Any]]] = field(default_factory=list)
    attempts: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def app(self) -> FastAPI:
        app = FastAPI()

        @app.post("/api/v2/alerts")
        async def alerts(request: Request) -> Response:
            body = await request.json()
            with self.lock:
                self.attempts += 1
                if self.attempts <= self.fail_first:
                    return Response(status_code=self.fail_status)
                self.posts.append(body)
            return Response(status_code=200)

        return app

    def alerts(self) -> list[dict[str, Any]]:
        with self.lock:
            return [a for post in self.posts for a in post]


def alert(n: int, vehicle_id: str = "van-1", status: AlertStatus = AlertStatus.FIRING) -> NewAlert:
    return NewAlert(fingerprint=fingerprint(vehicle_id, "wrong", n), vehicle_id=vehicle_id,
                    kind=AlertKind.ROUTE_WRONG_MANEUVER, severity=Severity.CRITICAL, status=status,
                    starts_at_sim=float(n), starts_at=T0, intersection_id=f"i{n}", expected="lt", observed="rt",
                    summary=f"{vehicle_id} turned right at i{n}")


@dataclass
class Detector:
    url: str
    repo: SqliteAlertRepository
    registry: CollectorRegistry
    client: httpx.Client

    def metric(self, name: str, **labels: str) -> float:
        return self.registry.get_sample_value(name, labels) or 0.0


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[Callable[..., Detector]]:
    stack: list[Any] = []

    def start(*receivers: str, **settings: Any) -> Detector:
        registry = CollectorRegistry()
        repo = SqliteAlertRepository(tmp_path / f"alerts-{len(stack)}.db")
        cfg = DetectorSettings(webhook_urls=list(receivers), webhook_backoff_s=0.05, public_url="http://soc:8080",
                               **settings)
        app = create_app(cfg, repo=repo, vehicles=NoVehicles(), readiness=dict, registry=registry,
                         auth=WriteAuth("detector", TokenConfig(TOKEN.encode()), registry))
        server = ApiServer(app)
        server.start()
        client = httpx.Client(base_url=server.url, timeout=10.0, headers={"Authorization": f"Bearer {TOKEN}"})
        stack.append((server, repo, client))
        return Detector(server.url, repo, registry, client)

    try:
        yield start
    finally:
        for server, repo, client in reversed(stack):
            client.close()
            server.stop()
            repo.close()


@pytest.fixture
def receivers() -> Iterator[Callable[..., tuple[Receiver, str]]]:
    servers: list[ApiServer] = []

    def start(**kw: Any) -> tuple[Receiver, str]:
        r = Receiver(**kw)
        server = ApiServer(r.app())
        server.start()
        servers.append(server)
        return r, server.url

    try:
        yield start
    finally:
        for s in servers:
            s.stop()


def test_alerts_reach_the_receiver_in_alertmanager_shape(serve: Callable[..., Detector],
                                                          receivers: Callable[..., tuple[Receiver, str]]) -> None:
    rx, url = receivers()
    d = serve(url)
    stored, _ = d.repo.upsert(alert(1))  # as the ingest worker stores it
    assert wait_until(lambda: len(rx.alerts()) == 1)
    [sent] = rx.alerts()
    PostableAlert.model_validate(sent)
    assert sent["labels"] == {"alertname": "route.wrong_maneuver", "vehicle_id": "van-1",
                              "kind": "route.wrong_maneuver", "severity": "critical", "intersection_id": "i1",
                              "source": "pcads-detector"}
    assert sent["annotations"] == {"summary": "van-1 turned right at i1", "alert_id": stored.id, "lifecycle": "open",
                                   "expected": "lt", "observed": "rt"}
    assert sent["generatorURL"] == f"http://soc:8080/api/v1/alerts/{stored.id}"
    assert datetime.fromisoformat(sent["startsAt"]) == T0
    assert datetime.fromisoformat(sent["endsAt"]) > datetime.now(UTC) + timedelta(minutes=3)  # firing: 4 x resend
    assert d.client.post(f"/api/v1/alerts/{stored.id}/ack").status_code == 200  # nothing for Alertmanager
    assert d.client.post(f"/api/v1/alerts/{stored.id}/resolve").status_code == 200
    assert wait_until(lambda: len(rx.alerts()) == 2)
    resolved = rx.alerts()[1]
    assert datetime.fromisoformat(resolved["endsAt"]) <= datetime.now(UTC)  # resolved: ended
    assert resolved["annotations"]["lifecycle"] == "resolved"
    # counted once the receiver's answer is back, which is after the receiver recorded the alert
    assert wait_until(lambda: d.metric("tod_detector_webhook_alerts_sent_total",
                                       receiver=url.removeprefix("http://")) == 2.0)
    assert d.metric("tod_detector_webhook_requests_total", receiver=url.removeprefix("http://"), result="ok") == 2.0


def test_silenced_and_suppressed_alerts_are_stored_but_not_sent(serve: Callable[..., Detector],
                                                               receivers: Callable[..., tuple[Receiver, str]]) -> None:
    rx, url = receivers()
    d = serve(url)
    r = d.client.post("/api/v1/silences", json={"matchers": [{"name": "vehicle_id", "value": "van-2"}],
                                                 "endsAt": (datetime.now(UTC) + timedelta(hours=1)).isoformat(),
                                                 "comment": "van-2 in the workshop"})
    assert r.status_code == 201
    silenced, _ = d.repo.upsert(alert(1, vehicle_id="van-2"))
    d.repo.upsert(alert(2, status=AlertStatus.SUPPRESSED))
    d.repo.upsert(alert(3))  # the marker: once it arrived, the ones before were judged
    assert wait_until(lambda: len(rx.alerts()) == 1)
    assert [a["labels"]["intersection_id"] for a in rx.alerts()] == ["i3"]
    assert d.metric("tod_detector_webhook_alerts_silenced_total") == 1.0
    assert d.client.get(f"/api/v1/alerts/{silenced.id}").json()["lifecycle"]["silenced_by"] == [r.json()["id"]]


def test_a_failing_receiver_is_retried_with_backoff(serve: Callable[..., Detector],
                                                   receivers: Callable[..., tuple[Receiver, str]]) -> None:
    rx, url = receivers(fail_first=2, fail_status=503)
    d = serve(url)
    d.repo.upsert(alert(1))
    assert wait_until(lambda: len(rx.alerts()) == 1)
    label = url.removeprefix("http://")
    # the sender counts the delivery once the receiver's answer is back, which is after the receiver recorded it
    assert wait_until(lambda: d.metric("tod_detector_webhook_alerts_sent_total", receiver=label) == 1.0)
    assert rx.attempts == 3
    assert d.metric("tod_detector_webhook_retries_total", receiver=label) == 2.0
    assert d.metric("tod_detector_webhook_requests_total", receiver=label, result="failed") == 2.0
    assert d.metric("tod_detector_webhook_alerts_sent_total", receiver=label) == 1.0


def test_a_refusing_and_an_unreachable_receiver_drop_and_count(serve: Callable[..., Detector],
                                                              receivers: Callable[..., tuple[Receiver, str]]) -> None:
    refusing, url = receivers(fail_first=10**6, fail_status=400)
    down = f"http://127.0.0.1:{free_port()}"
    d = serve(url, down, webhook_max_attempts=3)
    d.repo.upsert(alert(1))
    label_down = down.removeprefix("http://")
    assert wait_until(lambda: d.metric("tod_detector_webhook_alerts_dropped_total", receiver=label_down,
                                       reason="retries_exhausted") == 1.0)
    assert d.metric("tod_detector_webhook_retries_total", receiver=label_down) == 2.0
    assert wait_until(lambda: d.metric("tod_detector_webhook_alerts_dropped_total", receiver=url.removeprefix("http://"),
                                       reason="rejected") == 1.0)
    assert refusing.attempts == 1  # a 4xx is not retried


def test_firing_alerts_are_resent_and_a_full_queue_drops_counted(serve: Callable[..., Detector],
                                                                receivers: Callable[..., tuple[Receiver, str]]) -> None:
    rx, url = receivers()
    d = serve(url, webhook_resend_s=0.2)
    d.repo.upsert(alert(1))
    d.repo.upsert(alert(2, status=AlertStatus.RESOLVED))
    assert wait_until(lambda: sum(a["labels"]["intersection_id"] == "i1" for a in rx.alerts()) >= 3)
    assert sum(a["labels"]["intersection_id"] == "i2" for a in rx.alerts()) == 1  # resolved: sent once
    registry = CollectorRegistry()
    sender = WebhookSender(["http://127.0.0.1:9"], registry, base_url="http://soc", queue_max=2)  # never started
    stored = d.repo.get(d.repo.changes(0)[0].alert.id)
    assert stored is not None
    for _ in range(5):
        sender.offer(stored)
    assert registry.get_sample_value("tod_detector_webhook_alerts_dropped_total",
                                     {"receiver": "127.0.0.1:9", "reason": "queue_full"}) == 3.0
    assert registry.get_sample_value("tod_detector_webhook_queue_depth", {"receiver": "127.0.0.1:9"}) == 2.0
    sender.stop()
    assert registry.get_sample_value("tod_detector_webhook_alerts_dropped_total",
                                     {"receiver": "127.0.0.1:9", "reason": "shutdown"}) == 2.0


def test_receiver_urls_are_validated() -> None:
    with pytest.raises(ValueError, match="not an http"):
        DetectorSettings(webhook_urls=["ftp://alertmanager:9093"])
    assert WebhookSender(["http://am:9093/", "http://am2:9093/api/v2/alerts"], CollectorRegistry(),
                         base_url="x").receivers == ["http://am:9093/api/v2/alerts", "http://am2:9093/api/v2/alerts"]


def _telemetry(vid: str, seq: int) -> bytes:
    return tod_pb2.Telemetry(header=codec.header(vid, seq, 0.1 * seq), health=tod_pb2.HEALTH_STATUS_OK,
                             latitude_deg=48.137, longitude_deg=11.575, velocity_mps=5.0).SerializeToString()


@pytest.mark.e2e
def test_the_detector_process_streams_and_sends_what_ingest_stores(
        zenoh_endpoint: str, tmp_path: Path, receivers: Callable[..., tuple[Receiver, str]]) -> None:
    """python -m tod_detector --webhook-url ...: a stream gap seen over Zenoh reaches an SSE client and the
    receiver; an operator's ack over REST (principal from the token file) reaches the SSE client."""
    rx, rx_url = receivers()
    port = free_port()
    tokens = tmp_path / "tokens"
    tokens.write_text(f"carol:{TOKEN}\n")
    env = {**os.environ, "TOD_DETECTOR_TOKEN_FILE": str(tokens), "TOD_DETECTOR_TOKEN": ""}
    with (tmp_path / "detector.log").open("wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "tod_detector", "--connect", zenoh_endpoint, "--api-port",
                                 str(port), "--db", str(tmp_path / "alerts.db"), "--webhook-url", rx_url,
                                 "--public-url", "http://soc.example:8080"],
                                stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path, env=env)
    url = f"http://127.0.0.1:{port}"

    def ready() -> bool:
        assert proc.poll() is None, (tmp_path / "detector.log").read_text()
        try:
            return httpx.get(f"{url}/readyz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        assert wait_until(ready, 30.0), "detector did not become ready"
        with httpx.Client(base_url=url, timeout=20.0) as client, \
                client.stream("GET", "/api/v1/alerts/stream") as stream, \
                zenoh.open(make_config("client", connect=[zenoh_endpoint])) as session:
            lines = stream.iter_lines()
            assert next(lines).startswith(":")  # the stream is open: what follows is live
            for seq in (1, 2, 3, 4, 9):  # a gap before seq 9
                session.put(keys.vehicle_key("van-e2e", keys.TELEMETRY), _telemetry("van-e2e", seq))
            data = next(line for line in lines if line.startswith("data: "))
            alert = json.loads(data.removeprefix("data: "))
            assert (alert["vehicle_id"], alert["kind"]) == ("van-e2e", "integrity.stream_gap")
            assert wait_until(lambda: any(a["annotations"]["alert_id"] == alert["id"] for a in rx.alerts()))
            sent = next(a for a in rx.alerts() if a["annotations"]["alert_id"] == alert["id"])
            assert sent["generatorURL"] == f"http://soc.example:8080/api/v1/alerts/{alert['id']}"
            r = client.post(f"/api/v1/alerts/{alert['id']}/ack", headers={"Authorization": f"Bearer {TOKEN}"})
            assert r.status_code == 200, r.text
            data = next(line for line in lines if line.startswith("data: "))
            acked = json.loads(data.removeprefix("data: "))
            assert acked["id"] == alert["id"] and acked["lifecycle"]["audit"][-1]["actor"] == "carol"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
