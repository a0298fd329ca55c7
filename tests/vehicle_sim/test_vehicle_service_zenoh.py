"""vehicle-sim's Zenoh shell on real sessions: joins on its mission, 10 Hz telemetry, echo, bad input."""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh
from helpers import wait_until
from prometheus_client import CollectorRegistry

from tod_common.badinput import Throttle
from tod_common.zenoh_io import make_config
from tod_operator_sim.mission import generate_mission, to_geojson
from tod_proto import codec, keys, tod_pb2
from tod_vehicle_sim.__main__ import cli as vehicle_cli
from tod_vehicle_sim.__main__ import parse_settings
from tod_vehicle_sim.plant import draw_vehicle
from tod_vehicle_sim.service import VehicleSimService, plant_seed, start_pose
from tod_vehicle_sim.settings import VehicleSimSettings


@pytest.fixture
def running(zenoh_endpoint: str, zenoh_client: Any) -> Iterator[tuple[VehicleSimService, CollectorRegistry, Any]]:
    settings = VehicleSimSettings(vehicles=["van-1:ev2"], time_scale=10.0, zenoh_connect=[zenoh_endpoint])
    registry = CollectorRegistry()
    stop = threading.Event()
    conf = make_config("client", connect=[zenoh_endpoint])
    with zenoh.open(conf) as session, zenoh.open(make_config("client", connect=[zenoh_endpoint])) as egress:
        svc = VehicleSimService(settings, session, registry, egress=egress)  # two sessions, as its __main__
        th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
        th.start()
        try:
            yield svc, registry, zenoh_client
        finally:
            stop.set()
            th.join(timeout=10)


def _collect(client: Any, key: str) -> tuple[list[tod_pb2.Telemetry], Any]:
    got: list[tod_pb2.Telemetry] = []
    lock = threading.Lock()

    def cb(sample: Any) -> None:
        with lock:
            got.append(codec.decode(tod_pb2.Telemetry, sample.payload.to_bytes(), key_vehicle="van-1"))

    return got, client.declare_subscriber(key, cb)


def _join(client: Any, svc: VehicleSimService, *vehicle_ids: str) -> None:
    """Put each vehicle's mission until it has joined: the service subscribes on its own thread, and a put
    before that is not heard."""
    missions = {vid: tod_pb2.Mission(header=codec.header(vid, 0, 0.0), mission_id=m.mission_id,
                                     geojson=json.dumps(to_geojson(m))).SerializeToString()
                for vid in vehicle_ids for m in [generate_mission(3, vid)]}
    deadline = time.monotonic() + 10
    while len(svc.slots) < len(missions) and time.monotonic() < deadline:
        for vid, payload in missions.items():
            client.put(keys.vehicle_key(vid, keys.MISSION), payload)
        time.sleep(0.1)
    assert sorted(s.vehicle_id for s in svc.slots) == sorted(missions), "the vehicles did not join"


def test_telemetry_and_tokens_leave_on_the_egress_session(
        running: tuple[VehicleSimService, CollectorRegistry, Any]) -> None:
    """The per-vehicle publishers and liveliness tokens live on ``egress``, not on the session that receives the
    fleet's commands (``python -m tod_lab.bench_subscribers --modes wild,wild+pubs,wild+pubs-apart``): closing
    it takes the van's token away and stops its telemetry."""
    svc, _registry, client = running
    events: list[str] = []
    alive = client.liveliness().declare_subscriber(keys.alive_key("van-1"),
                                                   lambda s: events.append(str(s.kind)), history=True)
    got, sub = _collect(client, keys.vehicle_key("van-1", keys.TELEMETRY_RAW))
    try:
        _join(client, svc, "van-1")
        assert wait_until(lambda: len(got) >= 3 and len(events) == 1)
        svc.egress.close()
        assert wait_until(lambda: len(events) == 2)  # the token went with its session
        assert "DELETE" in events[1], events
        n = len(got)
        assert not wait_until(lambda: len(got) > n, timeout=1.0)  # ten ticks: no telemetry
    finally:
        sub.undeclare()
        alive.undeclare()


def test_start_pose_is_on_the_right_hand_lane_of_the_route_start() -> None:
    m = generate_mission(3, "van-1")
    _origin, x, y, heading = start_pose(json.dumps(to_geojson(m)))
    (x0, y0), (x1, y1) = m.route[0], m.route[1]
    assert heading == pytest.approx(math.atan2(y1 - y0, x1 - x0), abs=1e-4)
    # 2 m to the right of the direction of travel (GeoJSON keeps coordinates to ~1 mm)
    assert (x - x0) * -math.sin(heading) + (y - y0) * math.cos(heading) == pytest.approx(-2.0, abs=0.01)


def test_joins_publishes_echoes_and_survives_bad_input(running: tuple[VehicleSimService, CollectorRegistry, Any]
                                                       ) -> None:
    svc, registry, client = running
    got, sub = _collect(client, keys.vehicle_key("van-1", keys.TELEMETRY_RAW))
    _join(client, svc, "van-1")
    cmd_key = keys.vehicle_key("van-1", keys.CMD_VEHICLE)
    deadline = time.monotonic() + 10
    while not got and time.monotonic() < deadline:
        time.sleep(0.05)
    assert got, "no telemetry after the mission was put"
    # a flood of bad commands
    client.put(cmd_key, os.urandom(50))
    client.put(cmd_key, os.urandom(70_000))
    client.put(cmd_key, tod_pb2.ControlCommand(header=codec.header("van-1", 5, 1.0),
                                               steering_wheel_deg=math.nan).SerializeToString())
    client.put("tod/" + "x" * 70 + "/cmd/vehicle", b"\x00")
    client.put(keys.vehicle_key("van-2", keys.CMD_VEHICLE),
               tod_pb2.ControlCommand(header=codec.header("van-1", 5, 1.0)).SerializeToString())  # key mismatch
    # then good commands
    for seq in range(10, 40):
        client.put(cmd_key, tod_pb2.ControlCommand(header=codec.header("van-1", seq, 1.0), steering_wheel_deg=30.0,
                                                   accelerator_pct=20.0).SerializeToString())
        time.sleep(0.01)
    time.sleep(0.5)
    sub.undeclare()
    seqs = [t.header.seq for t in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "telemetry seq has gaps"
    last = got[-1]
    assert last.echo.seq == 39 and last.echo.steering_wheel_deg == 30.0
    assert last.config == tod_pb2.DRIVETRAIN_CONFIG_EV2 and len(last.motors) == 2
    for reason in ("malformed", "oversized", "non_finite", "bad_vehicle_id"):
        assert registry.get_sample_value("tod_vehicle_sim_rejected_messages_total", {"reason": reason}) >= 1, reason
    assert registry.get_sample_value("tod_vehicle_sim_commands_total", {"result": "accepted"}) == 30
    rate = (len(got) - 1) / (got[-1].header.t_sim - got[0].header.t_sim)
    assert rate == pytest.approx(10.0, rel=0.01)


def test_internal_errors_are_counted_logged_once_and_the_fleet_carries_on(
    running: tuple[VehicleSimService, CollectorRegistry, Any],
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    svc, registry, client = running
    got, sub = _collect(client, keys.vehicle_key("van-1", keys.TELEMETRY_RAW))
    _join(client, svc, "van-1")

    def wait(cond: Any, timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        while not cond() and time.monotonic() < deadline:
            time.sleep(0.02)
        return bool(cond())

    assert wait(lambda: bool(got))
    caplog.set_level(logging.ERROR, logger="tod.vehicle_sim")
    real_controls, real_handle = svc.controls, svc._handle

    def broken_controls() -> Any:  # fault injected at the service's step seam
        raise FloatingPointError("injected")

    def broken_handle(item: Any) -> None:  # and at its message seam
        raise KeyError("injected")

    monkeypatch.setattr(svc, "controls", broken_controls)
    monkeypatch.setattr(svc, "_handle", broken_handle)
    # "once per cause per interval": an interval no slow machine outlasts (10 s did under heavy load)
    monkeypatch.setattr(svc.metrics.errors, "_throttle", Throttle(3600.0))
    for seq in range(20):
        client.put(keys.vehicle_key("van-1", keys.CMD_VEHICLE),
                   tod_pb2.ControlCommand(header=codec.header("van-1", 100 + seq, 1.0)).SerializeToString())
    errors = "tod_vehicle_sim_internal_errors_total"
    assert wait(lambda: (registry.get_sample_value(errors, {"where": "tick"}) or 0) >= 10
                and (registry.get_sample_value(errors, {"where": keys.CMD_VEHICLE}) or 0) >= 20)
    monkeypatch.setattr(svc, "controls", real_controls)
    monkeypatch.setattr(svc, "_handle", real_handle)
    n = len(got)
    assert wait(lambda: len(got) > n + 5)  # back to 10 Hz telemetry
    sub.undeclare()
    for cause in ("internal error in tick", f"internal error in {keys.CMD_VEHICLE}"):
        assert sum(cause in r.getMessage() for r in caplog.records) == 1, cause  # once per cause per interval


def test_failsafe_and_plant_profiles_in_the_service(zenoh_endpoint: str, zenoh_client: Any) -> None:
    """The service's step loop brakes when commands stop (health DEGRADED, counted in the gauge), and each
    vehicle runs its plant profile (--plant, or its own :<plant>) drawn by seed and vehicle id."""
    settings = VehicleSimSettings(vehicles=["van-1:ev2", "van-2:ev1:nominal"], plant="adverse", time_scale=10.0,
                                  seed=5, zenoh_connect=[zenoh_endpoint])
    assert settings.fleet() == [("van-1", "ev2", "adverse"), ("van-2", "ev1", "nominal")]
    registry = CollectorRegistry()
    stop = threading.Event()
    got, sub = _collect(zenoh_client, keys.vehicle_key("van-1", keys.TELEMETRY_RAW))
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as session:
        svc = VehicleSimService(settings, session, registry)
        th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
        th.start()
        try:
            _join(zenoh_client, svc, "van-1", "van-2")
            slot = {s.vehicle_id: s for s in svc.slots}
            assert {vid: s.draw.profile for vid, s in slot.items()} == {"van-1": "adverse", "van-2": "nominal"}
            assert slot["van-1"].draw.params.tyre_model == "brush" and slot["van-1"].draw.payload_frac != 0.5
            assert slot["van-1"].draw == draw_vehicle("ev2", "adverse", plant_seed(5, "van-1"))
            cmd_key = keys.vehicle_key("van-1", keys.CMD_VEHICLE)
            for seq in range(20):
                zenoh_client.put(cmd_key, tod_pb2.ControlCommand(header=codec.header("van-1", seq, 1.0),
                                                                 accelerator_pct=30.0).SerializeToString())
                time.sleep(0.01)
            deadline = time.monotonic() + 10
            while not any(t.health == tod_pb2.HEALTH_STATUS_DEGRADED for t in got) and time.monotonic() < deadline:
                time.sleep(0.05)
            degraded = [t for t in got if t.health == tod_pb2.HEALTH_STATUS_DEGRADED]
            assert degraded, "no failsafe after the commands stopped"
            assert list(degraded[0].faults) == ["command_timeout"] and degraded[0].brake_pct == 30.0
            assert degraded[0].echo.seq == 19
            assert registry.get_sample_value("tod_vehicle_sim_failsafe_vehicles") == 1.0  # van-2 never started
        finally:
            stop.set()
            th.join(timeout=10)
            sub.undeclare()


def test_plant_flag_env_and_bad_values(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    assert VehicleSimSettings().plant == "nominal"  # the default stays the physics core as is
    monkeypatch.setenv("TOD_VEHICLE_SIM_PLANT", "spread")
    assert VehicleSimSettings().plant == "spread"
    assert parse_settings(["--plant", "adverse"]).plant == "adverse"
    assert vehicle_cli(["--plant", "icy"]) == 2  # exits 2 naming the field and the value, nothing started
    err = capsys.readouterr().err
    assert "plant" in err and "icy" in err
    with pytest.raises(ValueError, match="unknown plant"):
        VehicleSimSettings(vehicles=["van-1:ev2:icy"])
    with pytest.raises(ValueError):
        VehicleSimSettings(plant="icy")  # type: ignore[arg-type]
