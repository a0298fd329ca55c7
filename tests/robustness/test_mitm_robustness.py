"""MITM robustness: no vehicle lockout, bounded per-vehicle state, request bodies bounded however they are
sent, readiness that follows the live Zenoh link, and internal errors counted instead of a traceback each."""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
import zenoh
from helpers import wait_until
from prometheus_client import CollectorRegistry

from tod_common.tokens import TokenConfig, WriteAuth
from tod_common.zenoh_io import free_port, make_config
from tod_mitm_proxy.__main__ import zenoh_config
from tod_mitm_proxy.api import MAX_BODY_BYTES, ApiServer, create_app
from tod_mitm_proxy.attacks import AttackSpec
from tod_mitm_proxy.relay import AttackController, Relay, RelayMetrics
from tod_mitm_proxy.service import MitmService
from tod_mitm_proxy.settings import MitmSettings
from tod_proto import codec, tod_pb2

BLOCK = zenoh.CongestionControl.BLOCK


def cmd_bytes(vid: str, seq: int, t: float, sw: float = 0.0) -> bytes:
    return tod_pb2.ControlCommand(
        header=codec.header(vid, seq, t), steering_wheel_deg=sw, accelerator_pct=10.0
    ).SerializeToString()


def tel_bytes(vid: str, seq: int, t: float, echo_seq: int, echo_sw: float) -> bytes:
    return tod_pb2.Telemetry(
        header=codec.header(vid, seq, t),
        battery_soc=0.5,
        steering_wheel_deg=echo_sw,
        echo=tod_pb2.CommandEcho(seq=echo_seq, steering_wheel_deg=echo_sw),
    ).SerializeToString()


class FakeClock:
    """The relay's injected monotonic clock (its named seam), advanced by the test."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def make_relay(clock: Callable[[], float] = time.monotonic, **kw: Any) -> tuple[Relay, AttackController, Any]:
    reg = CollectorRegistry()
    ctl = AttackController()
    log = logging.getLogger("test.mitm.robust")
    return Relay(ctl, RelayMetrics(reg, ctl, log), log, clock=clock, **kw), ctl, reg


def metric(reg: CollectorRegistry, name: str, **labels: str) -> float:
    v = reg.get_sample_value(name, labels)
    return 0.0 if v is None else v


# -- 1. lockout -------------------------------------------------------------------------------------


def test_2000_garbage_ids_then_a_real_vehicle_is_relayed() -> None:
    relay, _, reg = make_relay()  # default cap: 1024 vehicles
    for i in range(2000):
        assert relay.on_command(f"tod/g{i}/cmd/operator", b"\xff\xfe not a command") is None
        assert relay.on_telemetry(f"tod/g{i}/telemetry/raw", b"\x08\x96\x01\xff") is None
    assert metric(reg, "tod_mitm_rejected_messages_total", reason="malformed") == 4000
    assert relay.vehicle_count() == 0  # garbage never takes a slot
    raw = cmd_bytes("van-new", 1, 0.1)
    out = relay.on_command("tod/van-new/cmd/operator", raw)
    assert out is not None and out.payload is raw and out.key == "tod/van-new/cmd/vehicle"
    assert relay.known("van-new") and metric(reg, "tod_mitm_vehicles") == 1


def test_2000_valid_vehicles_never_lock_out_the_next_one() -> None:
    relay, _, reg = make_relay(max_vehicles=1024)
    for i in range(2000):
        assert relay.on_command(f"tod/v{i}/cmd/operator", cmd_bytes(f"v{i}", 0, 0.0)) is not None
    assert relay.vehicle_count() == 1024  # bounded
    assert metric(reg, "tod_mitm_vehicles_evicted_total", reason="capacity") == 2000 - 1024
    out = relay.on_command("tod/van-real/cmd/operator", cmd_bytes("van-real", 0, 0.0))
    assert out is not None and relay.known("van-real") and relay.vehicle_count() == 1024
    assert metric(reg, "tod_mitm_rejected_messages_total", reason="too_many_vehicles") == 0


def test_idle_vehicles_are_forgotten_but_a_live_attack_survives() -> None:
    clock = FakeClock()
    relay, ctl, reg = make_relay(clock, max_vehicles=8, idle_s=60.0)
    view = ctl.start(AttackSpec(vehicle_id="van-1", profile="pulse", magnitude_deg=30.0, duration_s=100.0,
                                stealth=True))
    out = relay.on_command("tod/van-1/cmd/operator", cmd_bytes("van-1", 1, 0.1, 5.0))
    assert out is not None and out.modified and ctl.has_stealth_state("van-1")
    relay.on_command("tod/van-2/cmd/operator", cmd_bytes("van-2", 1, 0.1))
    clock.now += 30.0
    relay.on_command("tod/van-2/cmd/operator", cmd_bytes("van-2", 2, 0.2))
    clock.now += 31.0  # van-1 idle for 61 s, van-2 for 31 s
    assert relay.sweep() == 1
    assert not relay.known("van-1") and relay.known("van-2")
    assert metric(reg, "tod_mitm_vehicles_evicted_total", reason="idle") == 1
    assert metric(reg, "tod_mitm_vehicles") == 1
    # the idle vehicle's attack (and the stealth state it needs) are kept: it is attacked when it returns
    live = ctl.get(view.id)
    assert live is not None and live.state.value == "active" and ctl.has_stealth_state("van-1")
    out = relay.on_command("tod/van-1/cmd/operator", cmd_bytes("van-1", 2, 0.2, 5.0))
    assert out is not None and out.modified
    assert codec.decode(tod_pb2.ControlCommand, out.payload).steering_wheel_deg == 35.0
    # once its attack is over, the stealth state of an idle vehicle goes with it
    ctl.stop(view.id)
    clock.now += 61.0
    relay.sweep()
    assert not relay.known("van-1") and not ctl.has_stealth_state("van-1")
    assert relay.vehicle_count() == 0


# -- 1 over real Zenoh: garbage flood, then a real vehicle; publishers bounded ----------------------


@pytest.fixture
def stack() -> Iterator[tuple[zenoh.Session, MitmService, CollectorRegistry]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(make_config("router", listen=[endpoint]))
    op = zenoh.open(make_config("client", connect=[endpoint]))
    mitm_session = zenoh.open(make_config("client", connect=[endpoint]))
    registry = CollectorRegistry()
    settings = MitmSettings(zenoh_connect=[endpoint], api_port=0, max_vehicles=8)
    mitm = MitmService(settings, mitm_session, registry)
    mitm.start()
    try:
        yield op, mitm, registry
    finally:
        mitm.stop()
        op.close()  # type: ignore[no-untyped-call]
        mitm_session.close()  # type: ignore[no-untyped-call]
        router.close()  # type: ignore[no-untyped-call]


def test_over_zenoh_a_garbage_flood_does_not_lock_out_and_publishers_stay_bounded(
    stack: tuple[zenoh.Session, MitmService, CollectorRegistry],
) -> None:
    op, mitm, registry = stack
    delivered: list[str] = []
    lock = threading.Lock()

    def on_cmd(sample: Any) -> None:
        with lock:
            delivered.append(str(sample.key_expr))

    sub = op.declare_subscriber("tod/*/cmd/vehicle", on_cmd)
    time.sleep(0.3)
    for i in range(2000):
        op.put(f"tod/g{i}/cmd/operator", b"\xff garbage", congestion_control=BLOCK)
    assert wait_until(lambda: metric(registry, "tod_mitm_rejected_messages_total", reason="malformed") >= 2000)
    # 20 real vehicles (more than the cap of 8): every one is relayed
    for k in range(3):
        for i in range(20):
            op.put(f"tod/van-{i}/cmd/operator", cmd_bytes(f"van-{i}", k, 0.1 * k), congestion_control=BLOCK)
    assert wait_until(lambda: len(delivered) >= 60)
    with lock:
        assert {f"tod/van-{i}/cmd/vehicle" for i in range(20)} == set(delivered)
    assert mitm.relay.vehicle_count() <= 8
    assert all(len(cache) <= 8 for cache in mitm._caches)  # per-vehicle publishers bounded too
    sub.undeclare()  # type: ignore[no-untyped-call]


def test_internal_errors_are_counted_and_logged_once_per_cause(
    stack: tuple[zenoh.Session, MitmService, CollectorRegistry],
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    op, mitm, registry = stack
    real = mitm.controller.on_command

    def flaky(vehicle_id: str, *args: Any) -> Any:  # fault injected at the controller seam
        if vehicle_id == "van-bug":
            raise ZeroDivisionError("injected")
        return real(vehicle_id, *args)

    monkeypatch.setattr(mitm.controller, "on_command", flaky)
    got: list[bytes] = []
    sub = op.declare_subscriber("tod/van-ok/cmd/vehicle", lambda s: got.append(s.payload.to_bytes()))
    time.sleep(0.3)
    caplog.set_level(logging.ERROR, logger="tod.mitm_proxy")
    for k in range(50):
        op.put("tod/van-bug/cmd/operator", cmd_bytes("van-bug", k, 0.1 * k), congestion_control=BLOCK)
    op.put("tod/van-ok/cmd/operator", cmd_bytes("van-ok", 1, 0.1), congestion_control=BLOCK)
    assert wait_until(lambda: metric(registry, "tod_mitm_internal_errors_total", where="command") >= 50 and got)
    records = [r for r in caplog.records if "internal error in command" in r.getMessage()]
    assert len(records) == 1 and "ZeroDivisionError" in records[0].getMessage()  # once per cause per interval
    sub.undeclare()  # type: ignore[no-untyped-call]


# -- 2. request bodies bounded however they are sent -----------------------------------------------


TOKEN = "test-robust-token-0123456789abcd"  # writes need it; the size limits hold for authorised clients
AUTH = f"Authorization: Bearer {TOKEN}\r\n".encode()


@pytest.fixture
def api() -> Iterator[tuple[ApiServer, AttackController]]:
    reg = CollectorRegistry()
    ctl = AttackController()
    metrics = RelayMetrics(reg, ctl, logging.getLogger("test.mitm.robust.api"))
    server = ApiServer(create_app(ctl, reg, errors=metrics.errors,
                                  auth=WriteAuth("mitm", TokenConfig(TOKEN.encode()), reg)), "127.0.0.1", 0)
    server.start()
    try:
        yield server, ctl
    finally:
        server.stop()


def _chunked_post(server: ApiServer, body: bytes, chunk: int = 16 * 1024) -> tuple[int, dict[str, str], bytes]:
    """POST ``body`` with Transfer-Encoding: chunked (no Content-Length) on a raw socket."""
    with socket.create_connection((server.host, server.port), timeout=10.0) as s:
        s.sendall(
            b"POST /api/v1/attacks HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n" + AUTH
            + b"Transfer-Encoding: chunked\r\n\r\n"
        )
        for i in range(0, len(body), chunk):
            part = body[i : i + chunk]
            s.sendall(f"{len(part):x}\r\n".encode() + part + b"\r\n")
        s.sendall(b"0\r\n\r\n")
        data = b""
        while b"\r\n\r\n" not in data:
            data += s.recv(65536)
        head, _, rest = data.partition(b"\r\n\r\n")
        lines = head.decode().split("\r\n")
        status = int(lines[0].split()[1])
        headers = {k.lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
        need = int(headers.get("content-length", "0"))
        while len(rest) < need:
            more = s.recv(65536)
            if not more:
                break
            rest += more
        return status, headers, rest[:need]


def test_a_chunked_body_over_the_limit_gets_413(api: tuple[ApiServer, AttackController]) -> None:
    server, ctl = api
    pad = " " * (MAX_BODY_BYTES + 4096)  # valid JSON once parsed: only its size is wrong
    big = json.dumps({"vehicle_id": "van-1", "profile": "pulse"}).replace("{", "{" + pad, 1).encode()
    status, headers, body = _chunked_post(server, big)
    assert status == 413 and headers["content-type"] == "application/problem+json"
    assert json.loads(body)["status"] == 413
    assert ctl.list() == []  # nothing armed from the oversized body
    # just under the limit, chunked: accepted
    ok = json.dumps({"vehicle_id": "van-1", "profile": "pulse"}).replace("{", "{" + " " * 1000, 1).encode()
    status, _, body = _chunked_post(server, ok)
    assert status == 201 and json.loads(body)["vehicle_id"] == "van-1"


def test_httpx_generator_bodies_are_bounded_too(api: tuple[ApiServer, AttackController]) -> None:
    server, ctl = api

    def gen(total: int) -> Iterator[bytes]:
        head = b'{"vehicle_id": "van-2", "profile": "ramp", "magnitude_deg": 5.0'
        yield head
        sent = len(head)
        while sent < total:
            yield b" " * 8192
            sent += 8192
        yield b"}"

    with httpx.Client(base_url=server.url, timeout=10.0, headers={"Authorization": f"Bearer {TOKEN}"}) as client:
        r = client.post("/api/v1/attacks", content=gen(2000), headers={"content-type": "application/json"})
        assert r.status_code == 201, r.text
        r = client.post("/api/v1/attacks", content=gen(MAX_BODY_BYTES + 8192),
                        headers={"content-type": "application/json"})
        assert r.status_code == 413 and r.headers["content-type"] == "application/problem+json"
    assert [v.spec.vehicle_id for v in ctl.list()] == ["van-2"]


def test_a_content_length_over_the_limit_is_refused_before_the_body_is_read(
    api: tuple[ApiServer, AttackController],
) -> None:
    server, _ = api
    with socket.create_connection((server.host, server.port), timeout=10.0) as s:
        s.sendall(
            b"POST /api/v1/attacks HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n" + AUTH
            + f"Content-Length: {MAX_BODY_BYTES + 1}\r\n\r\n".encode()
            + b"{}"  # the rest never comes: the answer must not wait for it
        )
        data = b""
        while b"\r\n\r\n" not in data:
            data += s.recv(65536)
    assert data.startswith(b"HTTP/1.1 413 ")


# -- 3. readiness follows the live router link -------------------------------------------------------


def test_readyz_follows_the_router_and_the_relay_resumes() -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = zenoh.open(make_config("router", listen=[endpoint]))
    settings = MitmSettings(zenoh_connect=[endpoint], api_port=0)
    mitm_session = zenoh.open(zenoh_config(settings))  # the process's own config (fast reconnect)
    mitm = MitmService(settings, mitm_session, CollectorRegistry())
    mitm.start()
    assert mitm.api is not None
    client = httpx.Client(base_url=mitm.api.url, timeout=5.0)
    op: Any = None
    try:
        r = client.get("/readyz")
        assert r.status_code == 200 and r.json() == {"started": True, "zenoh": True}
        router.close()  # type: ignore[no-untyped-call]
        t0 = time.monotonic()
        assert wait_until(lambda: client.get("/readyz").status_code == 503, 20.0)
        down_s = time.monotonic() - t0
        assert client.get("/readyz").json() == {"started": True, "zenoh": False}
        assert client.get("/healthz").status_code == 200  # liveness does not follow the router
        router = zenoh.open(make_config("router", listen=[endpoint]))  # back on the same port
        t0 = time.monotonic()
        assert wait_until(lambda: client.get("/readyz").status_code == 200, 30.0)
        up_s = time.monotonic() - t0
        print(f"readyz: 503 {down_s:.2f} s after the router closed, 200 {up_s:.2f} s after it came back")
        # and the relay works again through the new router
        op = zenoh.open(make_config("client", connect=[endpoint]))
        got: list[bytes] = []
        sub = op.declare_subscriber("tod/van-r/cmd/vehicle", lambda s: got.append(s.payload.to_bytes()))
        pub = op.declare_publisher("tod/van-r/cmd/operator")
        assert wait_until(lambda: (pub.put(cmd_bytes("van-r", 1, 0.1)), bool(got))[1], 20.0)
        sub.undeclare()  # type: ignore[no-untyped-call]
        pub.undeclare()  # type: ignore[no-untyped-call]
    finally:
        client.close()
        mitm.stop()
        if op is not None:
            op.close()
        mitm_session.close()  # type: ignore[no-untyped-call]
        router.close()  # type: ignore[no-untyped-call]
