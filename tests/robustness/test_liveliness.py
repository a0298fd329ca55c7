"""Discovery over Zenoh with real sessions: vehicles announce ``tod/<v>/alive`` liveliness tokens, and the
MITM's control queryable never answers queries that are not its own (``tod/*/mission`` gets no 404)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh
from helpers import wait_until
from prometheus_client import CollectorRegistry
from pydantic import ValidationError

from tod_common.zenoh_io import make_config
from tod_mitm_proxy.attacks import AttackSpec
from tod_mitm_proxy.service import MitmService
from tod_mitm_proxy.settings import MitmSettings
from tod_operator_sim.mission import generate_mission, to_geojson
from tod_operator_sim.service import OperatorSimService
from tod_operator_sim.settings import OperatorSimSettings
from tod_proto import codec, keys, tod_pb2
from tod_vehicle_sim.service import VehicleSimService
from tod_vehicle_sim.settings import VehicleSimSettings


def alive(session: Any) -> set[str]:
    """The vehicles alive right now, exactly as proto/README.md shows a plain client listing them."""
    out = set()
    for reply in session.liveliness().get("tod/*/alive", timeout=2.0):
        if reply.ok is not None:
            vid = keys.parse_alive_key(str(reply.ok.key_expr))
            if vid is not None:
                out.add(vid)
    return out


def test_alive_keys_and_the_reserved_id() -> None:
    assert keys.ALIVE == "alive"
    assert keys.alive_key("van-1") == "tod/van-1/alive" == keys.vehicle_key("van-1", keys.ALIVE)
    assert keys.parse_alive_key("tod/van-1/alive") == "van-1"
    assert keys.parse_alive_key("tod/*/alive") is None and keys.parse_alive_key("tod/van-1/mission") is None
    # "mitm" would collide with the attack-control namespace tod/mitm/**: refused everywhere
    assert not keys.valid_vehicle_id("mitm") and keys.valid_vehicle_id("mitm-1") and keys.valid_vehicle_id("MITM")
    with pytest.raises(ValueError, match="mitm"):
        keys.alive_key("mitm")
    assert keys.parse_vehicle_key("tod/mitm/mission", keys.MISSION) is None
    with pytest.raises(ValidationError, match="reserved"):
        AttackSpec(vehicle_id="mitm", profile="pulse")
    with pytest.raises(codec.BadMessage) as bad:
        codec.decode(tod_pb2.ControlCommand, tod_pb2.ControlCommand(
            header=tod_pb2.Header(schema_version=1, vehicle_id="mitm")).SerializeToString())
    assert bad.value.reason == "bad_vehicle_id"


def _mission_bytes(vid: str, seed: int) -> bytes:
    m = generate_mission(seed, vid)
    return tod_pb2.Mission(header=codec.header(vid, 0, 0.0), mission_id=m.mission_id,
                           geojson=json.dumps(to_geojson(m))).SerializeToString()


@pytest.fixture
def vehicles(zenoh_endpoint: str) -> Iterator[tuple[VehicleSimService, zenoh.Session, threading.Event,
                                                   threading.Thread]]:
    settings = VehicleSimSettings(vehicles=["van-1:ev1", "van-2:ev4"], time_scale=10.0,
                                  zenoh_connect=[zenoh_endpoint])
    session = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    svc = VehicleSimService(settings, session, CollectorRegistry())
    stop = threading.Event()
    th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    th.start()
    try:
        yield svc, session, stop, th
    finally:
        stop.set()
        th.join(timeout=10)
        session.close()  # type: ignore[no-untyped-call]


def test_vehicles_announce_themselves_and_leave(
    vehicles: tuple[VehicleSimService, zenoh.Session, threading.Event, threading.Thread], zenoh_client: Any
) -> None:
    svc, _session, stop, th = vehicles
    events: list[tuple[str, str]] = []
    lock = threading.Lock()

    def on_token(sample: Any) -> None:
        with lock:
            kind = "DELETE" if sample.kind == zenoh.SampleKind.DELETE else "PUT"
            events.append((kind, str(sample.key_expr)))

    sub = zenoh_client.liveliness().declare_subscriber("tod/*/alive", on_token, history=True)
    time.sleep(0.3)
    assert alive(zenoh_client) == set()  # no mission yet: not simulated, not announced
    zenoh_client.put(keys.vehicle_key("van-1", keys.MISSION), _mission_bytes("van-1", 3))
    assert wait_until(lambda: alive(zenoh_client) == {"van-1"})
    zenoh_client.put(keys.vehicle_key("van-2", keys.MISSION), _mission_bytes("van-2", 4))
    assert wait_until(lambda: alive(zenoh_client) == {"van-1", "van-2"})
    assert svc.metrics.vehicles._value.get() == 2
    # a clean shutdown undeclares every token: subscribers see them go
    stop.set()
    th.join(timeout=10)
    assert wait_until(lambda: alive(zenoh_client) == set())
    both = {"tod/van-1/alive", "tod/van-2/alive"}
    assert wait_until(lambda: {key for kind, key in events if kind == "DELETE"} == both)
    with lock:
        assert {key for kind, key in events if kind == "PUT"} == both
    sub.undeclare()


def test_a_dead_vehicle_process_disappears(zenoh_endpoint: str, zenoh_client: Any) -> None:
    """No clean shutdown at all: the session just goes away (as when the process is killed)."""
    session = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    svc = VehicleSimService(VehicleSimSettings(vehicles=["van-9:ev2"], zenoh_connect=[zenoh_endpoint]),
                            session, CollectorRegistry())
    svc.declare()
    zenoh_client.put(keys.vehicle_key("van-9", keys.MISSION), _mission_bytes("van-9", 5))
    assert wait_until(lambda: (svc.drain(), bool(svc.slots))[1])
    assert wait_until(lambda: alive(zenoh_client) == {"van-9"})
    session.close()  # type: ignore[no-untyped-call]
    assert wait_until(lambda: alive(zenoh_client) == set())


def test_mission_discovery_is_not_answered_by_the_mitm(zenoh_endpoint: str, zenoh_client: Any) -> None:
    mitm_session = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    op_session = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    registry = CollectorRegistry()
    mitm = MitmService(MitmSettings(zenoh_connect=[zenoh_endpoint]), mitm_session, registry, serve_api=False)
    m = generate_mission(7, "van-3")
    op = OperatorSimService(OperatorSimSettings(missions=["van-3=seed:7"], zenoh_connect=[zenoh_endpoint]),
                            op_session, CollectorRegistry(), {"van-3": m})
    stop = threading.Event()
    th = threading.Thread(target=op.run, args=(stop,), daemon=True)
    mitm.start()
    th.start()
    try:
        time.sleep(0.5)

        def replies(key: str, payload: bytes | None = None) -> tuple[list[Any], list[Any]]:
            got = list(zenoh_client.get(key, payload=payload, timeout=2.0))
            return [r.ok for r in got if r.ok is not None], [r.err for r in got if r.err is not None]

        # a vehicle's mission: exactly the operator station's answer, no 404 from the MITM
        ok, err = replies("tod/van-3/mission")
        assert err == [] and len(ok) == 1
        assert codec.decode(tod_pb2.Mission, ok[0].payload.to_bytes(), key_vehicle="van-3").mission_id == m.mission_id
        # wildcard discovery queries intersect tod/mitm/** but are not the MITM's: no reply from it
        for key in ("tod/*/mission", "tod/**", "tod/*/status"):
            _, err = replies(key)
            assert err == [], key
        assert registry.get_sample_value("tod_mitm_control_queries_total", {"result": "ignored"}) == 3
        # its own keys still work, and a typo under tod/mitm/ is told so
        ok, err = replies("tod/mitm/status")
        assert len(ok) == 1 and err == [] and json.loads(ok[0].payload.to_bytes())["forwarded"] == 0
        ok, err = replies("tod/mitm/statuz")
        assert ok == [] and json.loads(err[0].payload.to_bytes())["status"] == 404
        # a wildcard never arms an attack, even with a valid spec as payload
        spec = json.dumps({"vehicle_id": "van-3", "profile": "pulse"}).encode()
        ok, err = replies("tod/*/attacks/start", spec)
        assert ok == [] and err == [] and mitm.controller.list() == []
    finally:
        stop.set()
        th.join(timeout=10)
        mitm.stop()
        mitm_session.close()  # type: ignore[no-untyped-call]
        op_session.close()  # type: ignore[no-untyped-call]
