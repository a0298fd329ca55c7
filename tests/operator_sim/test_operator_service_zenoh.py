"""operator-sim's Zenoh shell on real sessions: mission put + queryable, commands per telemetry, bad input."""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from typing import Any

import pytest
import zenoh
from prometheus_client import CollectorRegistry

from tod_common.zenoh_io import make_config
from tod_operator_sim.mission import from_geojson, generate_mission
from tod_operator_sim.service import OperatorSimService
from tod_operator_sim.settings import OperatorSimSettings
from tod_proto import codec, keys, tod_pb2


def _telemetry(vid: str, seq: int, x: float, y: float, origin: Any, **kw: float) -> bytes:
    lon, lat = origin.to_lonlat(x, y)
    return tod_pb2.Telemetry(header=codec.header(vid, seq, 0.1 * (seq + 1)), latitude_deg=lat, longitude_deg=lon,
                             battery_soc=0.9, **kw).SerializeToString()


def test_operator_station_over_zenoh(zenoh_endpoint: str, zenoh_client: Any) -> None:
    m = generate_mission(5, "van-7")
    settings = OperatorSimSettings(missions=["van-7=seed:5"], zenoh_connect=[zenoh_endpoint])
    registry = CollectorRegistry()
    cmds: list[tod_pb2.ControlCommand] = []
    sub = zenoh_client.declare_subscriber(
        keys.vehicle_key("van-7", keys.CMD_OPERATOR),
        lambda s: cmds.append(codec.decode(tod_pb2.ControlCommand, s.payload.to_bytes(), key_vehicle="van-7")))
    stop = threading.Event()
    conf = make_config("client", connect=[zenoh_endpoint])
    with zenoh.open(conf) as session, zenoh.open(make_config("client", connect=[zenoh_endpoint])) as egress:
        # two sessions, as its __main__: the command publishers on egress (closed at the end: no more commands)
        svc = OperatorSimService(settings, session, registry, {"van-7": m}, egress=egress)
        th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
        th.start()
        try:
            time.sleep(0.5)
            # the mission queryable answers with the generated mission
            replies = list(zenoh_client.get(keys.vehicle_key("van-7", keys.MISSION), timeout=3.0))
            msg = codec.decode(tod_pb2.Mission, replies[0].ok.payload.to_bytes(), key_vehicle="van-7")
            assert from_geojson(json.loads(msg.geojson)) == m
            tkey = keys.vehicle_key("van-7", keys.TELEMETRY)
            # bad input first
            zenoh_client.put(tkey, os.urandom(40))
            zenoh_client.put(tkey, _telemetry("van-7", 0, 0, 0, m.origin, velocity_mps=math.inf))
            zenoh_client.put("tod/" + "y" * 80 + "/telemetry", b"\x01")
            zenoh_client.put(keys.vehicle_key("van-7", keys.CONTEXT), tod_pb2.ContextEvent(
                header=codec.header("van-7", 0, 1.0), kind=tod_pb2.CONTEXT_KIND_ROAD_CLOSURE, active=True,
                closed_edges=[tod_pb2.GridEdge(from_node="zz", to_node="1_1")]).SerializeToString())
            # then good telemetry: one command per sample
            x, y = m.route[0]
            for seq in range(1, 21):
                zenoh_client.put(tkey, _telemetry("van-7", seq, x, y, m.origin))
                time.sleep(0.01)
            deadline = time.monotonic() + 5
            while len(cmds) < 20 and time.monotonic() < deadline:
                time.sleep(0.05)
            egress.close()  # the commands leave on egress: telemetry still comes in, no command goes out
            zenoh_client.put(tkey, _telemetry("van-7", 21, x, y, m.origin))
            time.sleep(0.5)
        finally:
            stop.set()
            th.join(timeout=10)
            sub.undeclare()
    assert len(cmds) == 20
    assert [c.header.seq for c in cmds] == list(range(20))
    assert all(0.0 <= c.accelerator_pct <= 100.0 and abs(c.steering_wheel_deg) <= 540.0 for c in cmds)
    for reason in ("malformed", "non_finite", "bad_vehicle_id"):
        assert registry.get_sample_value("tod_operator_sim_rejected_messages_total", {"reason": reason}) >= 1, reason
    assert registry.get_sample_value("tod_operator_sim_commands_published_total") == 20


def test_internal_errors_are_counted_and_logged_once_per_cause(
    zenoh_endpoint: str, zenoh_client: Any, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    m = generate_mission(5, "van-7")
    settings = OperatorSimSettings(missions=["van-7=seed:5"], zenoh_connect=[zenoh_endpoint])
    registry = CollectorRegistry()
    stop = threading.Event()
    cmds: list[bytes] = []
    sub = zenoh_client.declare_subscriber(keys.vehicle_key("van-7", keys.CMD_OPERATOR),
                                          lambda s: cmds.append(s.payload.to_bytes()))
    caplog.set_level(logging.ERROR, logger="tod.operator_sim")
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as session:
        svc = OperatorSimService(settings, session, registry, {"van-7": m})
        real = svc.on_telemetry

        def flaky(op: Any, t: tod_pb2.Telemetry) -> None:  # fault injected at the driver seam
            if t.header.seq < 30:
                raise ArithmeticError("injected")
            real(op, t)

        monkeypatch.setattr(svc, "on_telemetry", flaky)
        th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
        th.start()
        try:
            time.sleep(0.5)
            tkey = keys.vehicle_key("van-7", keys.TELEMETRY)
            x, y = m.route[0]
            for seq in range(40):
                zenoh_client.put(tkey, _telemetry("van-7", seq, x, y, m.origin))
                time.sleep(0.005)
            deadline = time.monotonic() + 5
            while len(cmds) < 10 and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            stop.set()
            th.join(timeout=10)
            sub.undeclare()
    assert len(cmds) == 10  # the station carried on after 30 failures
    assert registry.get_sample_value("tod_operator_sim_internal_errors_total", {"where": keys.TELEMETRY}) == 30
    assert sum("internal error in telemetry" in r.getMessage() for r in caplog.records) == 1
    assert not any(r.exc_info and "internal error" not in r.getMessage() for r in caplog.records)


def test_a_wildcard_mission_query_gets_one_reply_per_vehicle(zenoh_endpoint: str, zenoh_client: Any) -> None:
    missions = {vid: generate_mission(seed, vid) for vid, seed in (("van-7", 5), ("van-8", 6))}
    settings = OperatorSimSettings(missions=["van-7=seed:5", "van-8=seed:6"], zenoh_connect=[zenoh_endpoint])
    stop = threading.Event()
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as session:
        svc = OperatorSimService(settings, session, CollectorRegistry(), missions)
        th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
        th.start()
        try:
            time.sleep(0.5)
            replies = [r.ok for r in zenoh_client.get(keys.wildcard(keys.MISSION), timeout=3.0) if r.ok is not None]
        finally:
            stop.set()
            th.join(timeout=10)
    by_key = {str(s.key_expr): s.payload.to_bytes() for s in replies}
    assert set(by_key) == {keys.vehicle_key(v, keys.MISSION) for v in missions}
    for vid, m in missions.items():
        msg = codec.decode(tod_pb2.Mission, by_key[keys.vehicle_key(vid, keys.MISSION)], key_vehicle=vid)
        assert from_geojson(json.loads(msg.geojson)) == m


def test_the_driver_profile_setting_reaches_the_drivers(zenoh_endpoint: str) -> None:
    m = generate_mission(5, "van-7")
    styles = {}
    for profile in ("fixed", "calm", "aggressive"):
        settings = OperatorSimSettings(missions=["van-7=seed:5"], zenoh_connect=[zenoh_endpoint],
                                       driver_profile=profile)
        with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as session:
            styles[profile] = OperatorSimService(settings, session, CollectorRegistry(), {"van-7": m}).ops[
                "van-7"].driver.style
    assert styles["calm"].cruise_kmh < styles["aggressive"].cruise_kmh
    assert len({s.cruise_kmh for s in styles.values()}) == 3
