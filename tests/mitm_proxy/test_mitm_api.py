"""REST API of the MITM against a real uvicorn server on a free loopback port."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from google.protobuf import json_format
from prometheus_client import CollectorRegistry

from tod_common.tokens import TokenConfig, WriteAuth
from tod_mitm_proxy import specwire
from tod_mitm_proxy.api import ApiServer, create_app
from tod_mitm_proxy.attacks import AttackSpec, Trigger
from tod_mitm_proxy.relay import AttackController, RelayMetrics
from tod_proto import tod_pb2

TOKEN = "test-mitm-token-0123456789abcdef"  # writes need it (tests/robustness/test_write_tokens.py: without)


@pytest.fixture
def api() -> Iterator[tuple[httpx.Client, AttackController]]:
    reg = CollectorRegistry()
    ctl = AttackController(max_live=3)
    RelayMetrics(reg, ctl, logging.getLogger("test.mitm.api"))
    server = ApiServer(create_app(ctl, reg, auth=WriteAuth("mitm", TokenConfig(TOKEN.encode()), reg)), "127.0.0.1", 0)
    server.start()
    try:
        with httpx.Client(base_url=server.url, timeout=5.0, headers={"Authorization": f"Bearer {TOKEN}"}) as client:
            yield client, ctl
    finally:
        server.stop()


def body(**kw: Any) -> dict[str, Any]:
    b: dict[str, Any] = {"vehicle_id": "van-1", "profile": "pulse", "magnitude_deg": 90.0, "duration_s": 2.0}
    b.update(kw)
    return b


def test_start_list_get_stop(api: tuple[httpx.Client, AttackController]) -> None:
    client, ctl = api
    r = client.post("/api/v1/attacks", json=body(trigger={"kind": "mid_turn"}, stealth=True))
    assert r.status_code == 201, r.text
    atk = r.json()
    assert atk["id"] == "atk-1" and atk["state"] == "armed" and atk["stealth"] is True
    assert r.headers["location"] == "/api/v1/attacks/atk-1"
    assert atk["spec"]["trigger"]["kind"] == "mid_turn"
    assert ctl.get("atk-1") is not None

    r = client.get("/api/v1/attacks")
    assert r.status_code == 200 and [a["id"] for a in r.json()["attacks"]] == ["atk-1"]
    assert client.get("/api/v1/attacks/atk-1").json()["profile"] == "pulse"

    r = client.get("/api/v1/status")
    assert r.status_code == 200 and r.json()["forwarded"] == 0 and len(r.json()["attacks"]) == 1

    r = client.delete("/api/v1/attacks/atk-1")
    assert r.status_code == 200 and r.json()["state"] == "stopped"


@pytest.mark.parametrize(
    ("patch", "field"),
    [
        ({"profile": "lasers"}, "profile"),
        ({"magnitude_deg": "NaN"}, "magnitude_deg"),
        ({"duration_s": -2.0}, "duration_s"),
        ({"trigger": {"kind": "at_time"}}, "trigger.t_sim"),
        ({"profile": "custom", "waveform": [[0, 1], [0, 2]]}, "waveform"),
        ({"vehicle_id": "../x"}, "vehicle_id"),
        ({"vehicle_id": "a/b"}, "vehicle_id"),
        ({"vehicle_id": "x" * 65}, "vehicle_id"),
        ({"surprise": True}, "surprise"),
    ],
)
def test_422_problem_names_the_field(
    api: tuple[httpx.Client, AttackController], patch: dict[str, Any], field: str
) -> None:
    client, ctl = api
    r = client.post("/api/v1/attacks", json=body(**patch))
    assert r.status_code == 422
    assert r.headers["content-type"].startswith("application/problem+json")
    p = r.json()
    assert p["status"] == 422 and field in [e["name"] for e in p["errors"]]
    # the one 422 shape of every service: name and reason (the former field/message aliases are gone)
    assert all({"name", "reason"} <= set(e) and not {"field", "message"} & set(e) for e in p["errors"]), p
    assert field in p["detail"]
    assert ctl.list() == []


def test_422_on_non_json_and_413_on_huge(api: tuple[httpx.Client, AttackController]) -> None:
    client, _ = api
    r = client.post("/api/v1/attacks", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    r = client.post("/api/v1/attacks", content=b"x" * (300 * 1024), headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_404_and_409(api: tuple[httpx.Client, AttackController]) -> None:
    client, _ = api
    for method, path in (
        ("DELETE", "/api/v1/attacks/nope"),
        ("GET", "/api/v1/attacks/nope"),
        ("GET", "/nowhere"),
    ):
        r = client.request(method, path)
        assert r.status_code == 404
        assert r.headers["content-type"].startswith("application/problem+json")
    assert client.post("/api/v1/attacks", json=body(id="x1")).status_code == 201
    r = client.post("/api/v1/attacks", json=body(id="x1"))
    assert r.status_code == 409 and "x1" in r.json()["detail"]
    client.post("/api/v1/attacks", json=body())
    client.post("/api/v1/attacks", json=body())
    assert client.post("/api/v1/attacks", json=body()).status_code == 409  # max_live=3
    r = client.delete("/api/v1/attacks")
    assert r.status_code == 200 and len(r.json()["stopped"]) == 3


def test_metrics_and_health(api: tuple[httpx.Client, AttackController]) -> None:
    client, _ = api
    assert client.get("/healthz").json() == {"status": "ok"}
    text = client.get("/metrics").text
    assert 'tod_mitm_commands_total{result="forwarded"} 0.0' in text
    assert "tod_mitm_attack_active 0.0" in text
    assert client.get("/openapi.json").json()["paths"]["/api/v1/attacks"]


def test_proto_json_mapping_and_binary_bodies_arm_the_same_attack(api: tuple[httpx.Client, AttackController]) -> None:
    """pydantic spec -> proto -> JSON mapping (and binary) -> REST -> the same attack."""
    client, ctl = api
    spec = AttackSpec(vehicle_id="van-1", profile="custom", waveform=[(0.0, 0.0), (0.5, 90.0), (1.0, 0.0)],
                      trigger=Trigger(kind="at_time", t_sim=0.0, straight_threshold_deg=0.0), stealth=True)
    msg = specwire.to_proto(spec)
    r = client.post("/api/v1/attacks", content=json_format.MessageToJson(msg),
                    headers={"content-type": "application/json"})
    assert r.status_code == 201, r.text
    view = ctl.get(r.json()["id"])
    assert view is not None and view.spec == spec.with_id(view.id)
    r = client.post("/api/v1/attacks", content=msg.SerializeToString(),
                    headers={"content-type": "application/x-protobuf"})
    assert r.status_code == 201, r.text
    view = ctl.get(r.json()["id"])
    assert view is not None and view.spec == spec.with_id(view.id)
    assert r.json()["spec"]["waveform"] == [[0.0, 0.0], [0.5, 90.0], [1.0, 0.0]]


def test_bad_proto_bodies_and_media_types(api: tuple[httpx.Client, AttackController]) -> None:
    client, ctl = api
    r = client.post("/api/v1/attacks", content=b"\xff\xfe\x00", headers={"content-type": "application/x-protobuf"})
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    bad = tod_pb2.AttackSpec(vehicle_id="van-1", profile="sine").SerializeToString()
    r = client.post("/api/v1/attacks", content=bad, headers={"content-type": "application/x-protobuf"})
    assert r.status_code == 422 and [e["name"] for e in r.json()["errors"]] == ["period_s"]
    r = client.post("/api/v1/attacks", json={"vehicleId": "van-1", "profile": "pulse", "durationS": -1.0})
    assert r.status_code == 422 and [e["name"] for e in r.json()["errors"]] == ["duration_s"]
    r = client.post("/api/v1/attacks", content=b"vehicle_id=v", headers={"content-type": "text/plain"})
    assert r.status_code == 415 and r.json()["status"] == 415
    assert ctl.list() == []


def test_liveness_and_readiness_are_separate() -> None:
    reg = CollectorRegistry()
    ctl = AttackController()
    state = {"zenoh": True}
    live = [True]
    server = ApiServer(create_app(ctl, reg, lambda: dict(state), live=lambda: live[0]), "127.0.0.1", 0)
    server.start()
    try:
        with httpx.Client(base_url=server.url, timeout=5.0) as c:
            assert c.get("/readyz").status_code == 200 and c.get("/readyz").json() == {"zenoh": True}
            state["zenoh"] = False
            r = c.get("/readyz")
            assert r.status_code == 503 and r.json() == {"zenoh": False}
            assert c.get("/healthz").status_code == 200
            live[0] = False
            r = c.get("/healthz")
            assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
    finally:
        server.stop()


def test_an_unexpected_exception_is_a_counted_500_problem(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    reg = CollectorRegistry()
    ctl = AttackController()
    metrics = RelayMetrics(reg, ctl, logging.getLogger("test.mitm.api.errors"))

    def broken() -> Any:  # fault injected at the controller seam
        raise RuntimeError("injected")

    monkeypatch.setattr(ctl, "list", broken)
    server = ApiServer(create_app(ctl, reg, errors=metrics.errors), "127.0.0.1", 0)
    server.start()
    caplog.set_level(logging.ERROR)
    try:
        with httpx.Client(base_url=server.url, timeout=5.0) as c:
            for _ in range(5):
                r = c.get("/api/v1/attacks")
                assert r.status_code == 500 and r.headers["content-type"] == "application/problem+json"
                assert "injected" not in r.text  # no internals leak to the client
            assert c.get("/api/v1/status").status_code == 200  # the server carries on
    finally:
        server.stop()
    assert reg.get_sample_value("tod_mitm_internal_errors_total", {"where": "api"}) == 5
    assert sum("internal error in api" in r.getMessage() for r in caplog.records) == 1
