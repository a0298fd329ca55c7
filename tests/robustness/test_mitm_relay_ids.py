"""The MITM relay's vehicle table over real Zenoh (issue 9 item 3): nothing is recorded before its payload
decodes, hostile ids never are, a fleet larger than the table is relayed in full, idle vehicles are evicted
and come back.

(The lockout the issue describes, 1,024 garbage ids taking every slot for good, was removed in 70b7fd2:
the relay records a vehicle only after its payload decoded and validated, in an LRU with idle expiry.
These tests pin that at the Zenoh edge of the real service.)
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh
from helpers import wait_until
from prometheus_client import CollectorRegistry

from tod_common.zenoh_io import free_port, make_config
from tod_mitm_proxy.service import MitmService
from tod_mitm_proxy.settings import MitmSettings
from tod_proto import codec, tod_pb2

BLOCK = zenoh.CongestionControl.BLOCK
CAP = 64


def cmd(vid: str, seq: int) -> bytes:
    return tod_pb2.ControlCommand(header=codec.header(vid, seq, 0.1 * seq), steering_wheel_deg=1.0,
                                  accelerator_pct=10.0).SerializeToString()


def metric(reg: CollectorRegistry, name: str, **labels: str) -> float:
    v = reg.get_sample_value(name, labels)
    return 0.0 if v is None else v


@pytest.fixture
def stack() -> Iterator[tuple[Any, MitmService, CollectorRegistry]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(make_config("router", listen=[endpoint]))
    op = zenoh.open(make_config("client", connect=[endpoint]))
    mitm_session = zenoh.open(make_config("client", connect=[endpoint]))
    registry = CollectorRegistry()
    settings = MitmSettings(zenoh_connect=[endpoint], api_port=0, max_vehicles=CAP, vehicle_idle_s=1.0)
    mitm = MitmService(settings, mitm_session, registry)
    mitm.start()
    try:
        yield op, mitm, registry
    finally:
        mitm.stop()
        op.close()
        mitm_session.close()
        router.close()


def _delivered(op: Any) -> tuple[dict[str, int], threading.Lock, Any]:
    got: dict[str, int] = {}
    lock = threading.Lock()

    def on_cmd(sample: Any) -> None:
        with lock:
            key = str(sample.key_expr)
            got[key] = got.get(key, 0) + 1

    return got, lock, op.declare_subscriber("tod/*/cmd/vehicle", on_cmd)


def test_garbage_and_hostile_ids_are_never_recorded_then_the_real_vehicle_is(
        stack: tuple[Any, MitmService, CollectorRegistry]) -> None:
    op, mitm, reg = stack
    got, lock, sub = _delivered(op)
    time.sleep(0.3)
    for i in range(1100):  # more than the default table of 1,024, and 17x this one
        op.put(f"tod/g{i}/cmd/operator", b"\xff\xfe garbage", congestion_control=BLOCK)
        op.put(f"tod/g{i}/telemetry/raw", b"\x0a\x02\xff", congestion_control=BLOCK)
    for bad in ("x" * 65, "mitm", "a.b", "caf\u00e9"):
        op.put(f"tod/{bad}/cmd/operator", cmd("van-1", 1), congestion_control=BLOCK)
    op.put("tod/van-9/cmd/operator", cmd("van-8", 1), congestion_control=BLOCK)  # payload of another vehicle
    assert wait_until(lambda: metric(reg, "tod_mitm_rejected_messages_total", reason="malformed") >= 2200)
    assert wait_until(lambda: metric(reg, "tod_mitm_rejected_messages_total", reason="bad_vehicle_id") >= 4)
    time.sleep(0.3)
    assert mitm.relay.vehicle_count() == 0 and metric(reg, "tod_mitm_vehicles") == 0
    assert not mitm.relay.known("g0") and not mitm.relay.known("van-9")
    with lock:
        assert got == {}
    # the same id that sent garbage is recorded at its first valid payload, and relayed
    op.put("tod/g0/cmd/operator", cmd("g0", 1), congestion_control=BLOCK)
    assert wait_until(lambda: got.get("tod/g0/cmd/vehicle") == 1)
    assert mitm.relay.known("g0") and mitm.relay.vehicle_count() == 1
    sub.undeclare()


def test_a_fleet_larger_than_the_table_is_relayed_and_idle_vehicles_go_and_come_back(
        stack: tuple[Any, MitmService, CollectorRegistry]) -> None:
    op, mitm, reg = stack
    got, lock, sub = _delivered(op)
    time.sleep(0.3)
    n = 5 * CAP
    for seq in (1, 2):
        for i in range(n):
            op.put(f"tod/f{i}/cmd/operator", cmd(f"f{i}", seq), congestion_control=BLOCK)

    def all_twice() -> bool:
        with lock:
            return len(got) == n and all(c == 2 for c in got.values())

    assert wait_until(all_twice), "every vehicle of a fleet 5x the table is relayed, none refused"
    assert mitm.relay.vehicle_count() <= CAP
    assert metric(reg, "tod_mitm_vehicles_evicted_total", reason="capacity") >= n - CAP
    assert metric(reg, "tod_mitm_rejected_messages_total", reason="too_many_vehicles") == 0
    # idle for more than vehicle_idle_s: the sweep forgets them all
    assert wait_until(lambda: mitm.relay.vehicle_count() == 0, timeout=10.0)
    assert metric(reg, "tod_mitm_vehicles_evicted_total", reason="idle") >= 1
    # a vehicle that comes back is relayed and recorded again
    op.put("tod/f3/cmd/operator", cmd("f3", 3), congestion_control=BLOCK)
    assert wait_until(lambda: got.get("tod/f3/cmd/vehicle") == 3)
    assert mitm.relay.known("f3")
    sub.undeclare()
