"""vehicle-sim at fleet scale (issue 9 item 3).

The bulk telemetry builder is bit for bit the per-vehicle reference (the lab's traces and every
published figure depend on it: random poses, origins on the whole globe, echoes, faults); ``--fleet N``
names the vans operator-sim drives; a fleet joins through its mission queryable without the tick
thread waiting on one query per vehicle (real Zenoh).
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import numpy as np
import zenoh
from prometheus_client import CollectorRegistry

from tod_common.geo import GeoOrigin
from tod_common.zenoh_io import make_config
from tod_operator_sim.mission import generate_mission, to_geojson
from tod_proto import codec, keys, tod_pb2
from tod_vehicle_sim.__main__ import parse_settings
from tod_vehicle_sim.loop import StepLoop
from tod_vehicle_sim.plant import World, draw_vehicle
from tod_vehicle_sim.service import VehicleSimService
from tod_vehicle_sim.settings import VehicleSimSettings
from tod_vehicle_sim.telemetry import Row, build_fleet_telemetry, build_telemetry


def test_bulk_telemetry_is_bit_for_bit_the_per_vehicle_builder() -> None:
    n = 120
    rng = np.random.default_rng(11)
    loop = StepLoop(command_timeout_s=0.5, noise_rng=np.random.default_rng(1), world=World(1))
    for i in range(n):
        cfg = ("ev1", "ev2", "ev4")[i % 3]
        origin = GeoOrigin(lon=float(rng.uniform(-179, 179)), lat=float(rng.uniform(-85, 85)))
        loop.join(f"v{i}", cfg, origin, float(rng.uniform(-5e3, 5e3)), float(rng.uniform(-5e3, 5e3)),
                  float(rng.uniform(-7, 7)), draw_vehicle(cfg, "spread", i))
    for i in range(n):
        if i % 4:
            loop.command(i, tod_pb2.ControlCommand(header=codec.header(f"v{i}", 1, 0.1),
                                                   steering_wheel_deg=float(rng.uniform(-500, 500)),
                                                   accelerator_pct=float(rng.uniform(0, 60))))
    compared = 0
    for k in range(15):
        sig = loop.plant.step(loop.controls(), loop.dt)
        rows = [Row(s.vehicle_id, s.config, k, 0.1 * k, s.origin,
                    tod_pb2.CommandEcho(seq=k, steering_wheel_deg=1.5) if i % 2 else None, i, ["x"] if i % 5 == 0
                    else [], i % 3) for i, s in enumerate(loop.slots)]
        bulk = build_fleet_telemetry(sig, rows)
        for i, r in enumerate(rows):
            one = build_telemetry(sig, i, vehicle_id=r.vehicle_id, config=r.config, seq=r.seq, t_sim=r.t_sim,
                                  origin=r.origin, echo=r.echo, commands_received=r.commands_received,
                                  faults=r.faults, commands_rejected_auth=r.commands_rejected_auth)
            bulk[i].header.t_wall_ns = one.header.t_wall_ns
            assert bulk[i].SerializeToString(deterministic=True) == one.SerializeToString(deterministic=True), (k, i)
            compared += 1
    assert compared == 15 * n
    assert build_fleet_telemetry(sig, []) == []


def test_fleet_flag_names_the_vans_operator_sim_drives() -> None:
    s = VehicleSimSettings(vehicles=["van-1:ev4"], fleet_size=4)
    assert [v for v, _c, _p in s.fleet()] == ["van-1", "fleet-0001", "fleet-0002", "fleet-0003", "fleet-0004"]
    assert [c for _v, c, _p in s.fleet()][1:] == ["ev1", "ev2", "ev4", "ev1"]
    assert parse_settings(["--fleet", "7"]).fleet_size == 7


def test_a_fleet_joins_through_its_queryable_and_publishes(zenoh_endpoint: str, zenoh_client: Any) -> None:
    n = 120
    settings = VehicleSimSettings(vehicles=[], fleet_size=n, time_scale=5.0, zenoh_connect=[zenoh_endpoint])
    vids = [v for v, _c, _p in settings.fleet()]
    missions = {v: tod_pb2.Mission(header=codec.header(v, 0, 0.0), mission_id=f"m-{v}",
                                   geojson=json.dumps(to_geojson(generate_mission(j, v)))).SerializeToString()
                for j, v in enumerate(vids)}
    queryable = zenoh_client.declare_queryable(
        keys.wildcard(keys.MISSION),
        lambda q: (lambda v: q.reply(keys.vehicle_key(v, keys.MISSION), missions[v]) if v in missions else None)(
            keys.parse_vehicle_key(str(q.key_expr), keys.MISSION)))
    seen: set[str] = set()
    lock = threading.Lock()

    def on_tel(sample: Any) -> None:
        with lock:
            seen.add(str(keys.parse_vehicle_key(str(sample.key_expr), keys.TELEMETRY_RAW)))

    sub = zenoh_client.declare_subscriber(keys.wildcard(keys.TELEMETRY_RAW), on_tel)
    stop = threading.Event()
    registry = CollectorRegistry()
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as session:
        svc = VehicleSimService(settings, session, registry)
        th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
        th.start()
        try:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                with lock:
                    if len(seen) == n:
                        break
                time.sleep(0.05)
        finally:
            stop.set()
            th.join(timeout=10)
            sub.undeclare()
            queryable.undeclare()
    assert len(svc.slots) == n
    assert seen == set(vids)
    assert registry.get_sample_value("tod_vehicle_sim_vehicles") == n
