"""The relay end to end over real Zenoh sessions on loopback (router + clients, scouting off)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
import zenoh
from google.protobuf import json_format
from helpers import wait_until
from prometheus_client import CollectorRegistry

from tod_common.zenoh_io import free_port, make_config
from tod_mitm_proxy import specwire
from tod_mitm_proxy.attacks import AttackSpec, Trigger
from tod_mitm_proxy.service import MitmService
from tod_mitm_proxy.settings import MitmSettings
from tod_proto import codec, tod_pb2

V = "van-7"
#: Test publishers block instead of dropping under a burst, so every loss would be the relay's.
BLOCK = zenoh.CongestionControl.BLOCK


def cmd_bytes(seq: int, t: float, sw: float) -> bytes:
    return tod_pb2.ControlCommand(
        header=codec.header(V, seq, t), steering_wheel_deg=sw, accelerator_pct=20.0
    ).SerializeToString()


def tel_bytes(seq: int, t: float, echo_seq: int, echo_sw: float) -> bytes:
    return tod_pb2.Telemetry(
        header=codec.header(V, seq, t),
        battery_soc=0.5,
        yaw_rate_radps=0.02 * echo_sw,
        steering_wheel_deg=echo_sw,
        echo=tod_pb2.CommandEcho(seq=echo_seq, steering_wheel_deg=echo_sw),
    ).SerializeToString()


class Collector:
    def __init__(self) -> None:
        self.items: list[bytes] = []
        self._lock = threading.Lock()

    def __call__(self, sample: Any) -> None:
        with self._lock:
            self.items.append(sample.payload.to_bytes())

    def snapshot(self) -> list[bytes]:
        with self._lock:
            return list(self.items)


@dataclass
class Stack:
    op: zenoh.Session
    veh: zenoh.Session
    mitm: MitmService
    registry: CollectorRegistry
    delivered: Collector
    telemetry: Collector
    egress: zenoh.Session

    def metric(self, name: str, **labels: str) -> float:
        v = self.registry.get_sample_value(name, labels)
        return 0.0 if v is None else v

    def query(self, key: str, payload: bytes | None = None) -> tuple[bool, Any]:
        return self.query_enc(key, payload, None)

    def query_enc(self, key: str, payload: bytes | None, encoding: Any) -> tuple[bool, Any]:
        for reply in self.op.get(key, payload=payload, encoding=encoding, timeout=5.0):
            if reply.ok is not None:
                return True, json.loads(reply.ok.payload.to_bytes())
            assert reply.err is not None
            return False, json.loads(reply.err.payload.to_bytes())
        raise AssertionError(f"no reply on {key}")


TOKEN = "test-mitm-zenoh-token-0123456789"  # the REST writes need the proxy's token


@pytest.fixture
def stack(monkeypatch: pytest.MonkeyPatch) -> Iterator[Stack]:
    monkeypatch.delenv("TOD_MITM_TOKEN_FILE", raising=False)
    monkeypatch.setenv("TOD_MITM_TOKEN", TOKEN)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = zenoh.open(make_config("router", listen=[endpoint]))
    sessions = [zenoh.open(make_config("client", connect=[endpoint])) for _ in range(4)]
    op, veh, mitm_session, egress = sessions  # the relay's two sessions, as its __main__ opens them
    registry = CollectorRegistry()
    settings = MitmSettings(zenoh_mode="client", zenoh_connect=[endpoint], api_port=0)
    mitm = MitmService(settings, mitm_session, registry, egress=egress)
    delivered, telemetry = Collector(), Collector()
    subs = [
        veh.declare_subscriber(f"tod/{V}/cmd/vehicle", delivered),
        op.declare_subscriber(f"tod/{V}/telemetry", telemetry),
    ]
    mitm.start()
    st = Stack(op, veh, mitm, registry, delivered, telemetry, egress)
    # warm-up: wait until routes are in place end to end
    pub = op.declare_publisher(f"tod/{V}/cmd/operator")
    assert wait_until(lambda: (pub.put(cmd_bytes(0, 0.0, 0.0)), bool(delivered.snapshot()))[1], 10.0)
    pub.undeclare()  # type: ignore[no-untyped-call]
    time.sleep(0.2)
    delivered.items.clear()
    try:
        yield st
    finally:
        mitm.stop()
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        for sess in sessions:
            sess.close()  # type: ignore[no-untyped-call]
        router.close()  # type: ignore[no-untyped-call]


def test_idle_relay_preserves_every_message_in_order(stack: Stack) -> None:
    pub = stack.op.declare_publisher(f"tod/{V}/cmd/operator", congestion_control=BLOCK)
    sent = [cmd_bytes(k, k * 0.1, (k % 37) - 18.0) for k in range(1, 501)]
    for raw in sent:
        pub.put(raw)
    assert wait_until(lambda: len(stack.delivered.snapshot()) >= len(sent))
    assert stack.delivered.snapshot() == sent  # identical bytes, in order, nothing dropped
    assert stack.metric("tod_mitm_commands_total", result="forwarded") >= 500
    assert stack.metric("tod_mitm_commands_total", result="modified") == 0


def test_relayed_streams_leave_on_the_egress_session_and_its_link_counts_for_readiness(stack: Stack) -> None:
    """The per-vehicle publishers live on ``egress`` (a session holding them pays for them per received sample,
    ``python -m tod_lab.bench_subscribers``): with it closed nothing more is delivered, the failed puts are
    counted, and the relay is not ready."""
    pub = stack.op.declare_publisher(f"tod/{V}/cmd/operator", congestion_control=BLOCK)
    pub.put(cmd_bytes(1, 0.1, 3.0))
    assert wait_until(lambda: len(stack.delivered.snapshot()) == 1)
    assert stack.mitm.readiness()["zenoh"]
    stack.egress.close()  # type: ignore[no-untyped-call]
    assert not stack.mitm.readiness()["zenoh"]
    pub.put(cmd_bytes(2, 0.2, 3.0))
    assert wait_until(lambda: stack.metric("tod_mitm_internal_errors_total", where="command") >= 1)
    assert len(stack.delivered.snapshot()) == 1  # received by the relay, never sent on the data session


def test_attack_over_zenoh_control_modifies_only_window_and_stealth_echo(stack: Stack) -> None:
    ok, atk = stack.query(
        "tod/mitm/attacks/start",
        json.dumps(
            {
                "vehicle_id": V,
                "profile": "pulse",
                "magnitude_deg": 100.0,
                "duration_s": 1.0,
                "trigger": {"kind": "at_time", "t_sim": 2.0},
                "stealth": True,
            }
        ).encode(),
    )
    assert ok, atk
    assert atk["state"] == "armed"
    ok, err = stack.query("tod/mitm/attacks/start", b'{"vehicle_id": "a/b", "profile": "pulse"}')
    assert not ok and err["status"] == 422 and "vehicle_id" in [e["name"] for e in err["errors"]]
    assert all("field" not in e and e["reason"] for e in err["errors"]), err  # the REST 422 shape
    ok, err = stack.query("tod/mitm/attacks/start", b"")
    assert not ok and err["status"] == 422 and [e["name"] for e in err["errors"]] == ["body"]

    cmd_pub = stack.op.declare_publisher(f"tod/{V}/cmd/operator", congestion_control=BLOCK)
    tel_pub = stack.veh.declare_publisher(f"tod/{V}/telemetry/raw", congestion_control=BLOCK)
    n = 40
    for k in range(1, n + 1):
        cmd_pub.put(cmd_bytes(k, k * 0.1, 5.0))
        assert wait_until(lambda want=k: len(stack.delivered.snapshot()) >= want)  # type: ignore[misc]
        got = codec.decode(tod_pb2.ControlCommand, stack.delivered.snapshot()[-1])
        tel_pub.put(tel_bytes(k, k * 0.1 + 0.05, got.header.seq, got.steering_wheel_deg))
    assert wait_until(lambda: len(stack.telemetry.snapshot()) >= n)
    cmds = [codec.decode(tod_pb2.ControlCommand, b) for b in stack.delivered.snapshot()]
    for c in cmds:
        in_window = 2.0 <= c.header.t_sim < 3.0 - 1e-9
        assert c.steering_wheel_deg == (105.0 if in_window else 5.0), c.header.t_sim
    assert sum(c.steering_wheel_deg == 105.0 for c in cmds) == 10
    tels = [codec.decode(tod_pb2.Telemetry, b) for b in stack.telemetry.snapshot()]
    assert all(t.echo.steering_wheel_deg == 5.0 for t in tels)  # stealth: echo shows the operator's value
    assert sum(t.yaw_rate_radps == pytest.approx(0.02 * 105.0) for t in tels) == 10  # physics untouched

    ok, status = stack.query("tod/mitm/status")
    assert ok and status["modified"] == 10 and status["attacks"][0]["state"] == "done"
    assert status["attacks"][0]["t_start"] == pytest.approx(2.0)
    ok, lst = stack.query("tod/mitm/attacks")
    assert ok and lst["attacks"][0]["id"] == atk["id"]
    ok, stopped = stack.query("tod/mitm/attacks/stop", json.dumps({"id": "nope"}).encode())
    assert not ok and stopped["status"] == 404
    ok, stopped = stack.query("tod/mitm/attacks/stop")
    assert ok and stopped == {"stopped": []}
    assert stack.metric("tod_mitm_commands_total", result="modified") == 10


def test_malformed_payloads_counted_relay_carries_on(stack: Stack) -> None:
    pub = stack.op.declare_publisher(f"tod/{V}/cmd/operator", congestion_control=BLOCK)
    bad_key = stack.op.declare_publisher("tod/bad.id/cmd/operator", congestion_control=BLOCK)
    good1, good2 = cmd_bytes(1, 0.1, 1.0), cmd_bytes(2, 0.2, 2.0)
    pub.put(good1)
    pub.put(b"\xff\xfe garbage")
    pub.put(b"\x00" * (codec.MAX_PAYLOAD_BYTES + 10))
    pub.put(tod_pb2.ControlCommand(header=codec.header(V, 3, 0.3), steering_wheel_deg=float("nan")).SerializeToString())
    bad_key.put(good1)
    pub.put(good2)
    assert wait_until(lambda: len(stack.delivered.snapshot()) >= 2)
    reasons = ("malformed", "oversized", "non_finite", "bad_vehicle_id")
    assert wait_until(lambda: all(stack.metric("tod_mitm_rejected_messages_total", reason=r) >= 1 for r in reasons))
    time.sleep(0.1)
    assert stack.delivered.snapshot() == [good1, good2]
    for reason in reasons:
        assert stack.metric("tod_mitm_rejected_messages_total", reason=reason) == 1, reason


def test_rest_api_served_by_the_service(stack: Stack) -> None:
    assert stack.mitm.api is not None
    with httpx.Client(base_url=stack.mitm.api.url, timeout=5.0, headers={"Authorization": f"Bearer {TOKEN}"}) as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/readyz").json() == {"started": True, "zenoh": True}
        r = c.post("/api/v1/attacks", json={"vehicle_id": V, "profile": "freeze", "trigger": {"kind": "turn_start"}})
        assert r.status_code == 201
        assert c.post("/api/v1/attacks", json={"vehicle_id": V, "profile": "sine"}).status_code == 422
        assert c.delete("/api/v1/attacks/atk-999").status_code == 404
        assert c.delete(f"/api/v1/attacks/{r.json()['id']}").status_code == 200
        assert "tod_mitm_attack_active" in c.get("/metrics").text


def test_control_accepts_every_attackspec_form_over_zenoh(stack: Stack) -> None:
    spec = AttackSpec(vehicle_id=V, profile="sine", magnitude_deg=10.0, period_s=1.0,
                      trigger=Trigger(kind="at_time", t_sim=0.0))
    msg = specwire.to_proto(spec)
    forms: list[tuple[bytes, Any]] = [
        (msg.SerializeToString(), zenoh.Encoding.APPLICATION_PROTOBUF),  # binary, by encoding
        (msg.SerializeToString(), None),  # binary, no encoding: not JSON, so protobuf
        (json_format.MessageToJson(msg).encode(), zenoh.Encoding.APPLICATION_JSON),  # proto3 JSON mapping
        (spec.model_dump_json().encode(), None),  # snake_case JSON
    ]
    ids = []
    for payload, encoding in forms:
        replies = list(stack.op.get("tod/mitm/attacks/start", payload=payload, encoding=encoding, timeout=5.0))
        assert len(replies) == 1 and replies[0].ok is not None, replies[0].err.payload.to_string()
        ids.append(json.loads(replies[0].ok.payload.to_bytes())["id"])
    for aid in ids:
        view = stack.mitm.controller.get(aid)
        assert view is not None and view.spec == spec.with_id(aid)
    # a protobuf encoding on a JSON payload is taken at its word: not a valid binary AttackSpec
    ok, err = stack.query_enc("tod/mitm/attacks/start", spec.model_dump_json().encode(),
                              zenoh.Encoding.APPLICATION_PROTOBUF)
    assert not ok and err["status"] == 422
