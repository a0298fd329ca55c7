"""operator-sim drives a fleet in one process (issue 9 item 3), over real Zenoh sessions.

``--fleet N`` adds fleet-0001..fleet-N on generated missions; one queryable answers a vehicle's
mission query with that vehicle's mission and a wildcard query with every vehicle's, each under its
own key; telemetry of every vehicle gets its command; completed missions are counted.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import zenoh
from prometheus_client import CollectorRegistry

from tod_common.zenoh_io import make_config
from tod_operator_sim.service import OperatorSimService, load_missions
from tod_operator_sim.settings import OperatorSimSettings, fleet_vehicle_id
from tod_proto import codec, keys, tod_pb2

N = 150


def test_fleet_settings_name_seed_and_drive_every_vehicle() -> None:
    s = OperatorSimSettings(missions=["van-1=seed:1"], fleet_size=3)
    assert s.mission_sources() == {"van-1": "seed:1", "fleet-0001": "seed:1001", "fleet-0002": "seed:1002",
                                   "fleet-0003": "seed:1003"}
    assert [s.driver_seed(v) for v in ("van-1", "fleet-0002", "fleet-0003")] == [0, 2, 3]
    assert fleet_vehicle_id(12) == "fleet-0012"


def test_one_station_answers_and_drives_a_fleet(zenoh_endpoint: str, zenoh_client: Any) -> None:
    settings = OperatorSimSettings(missions=["van-1=seed:1"], fleet_size=N, zenoh_connect=[zenoh_endpoint])
    missions = load_missions(settings)
    assert len(missions) == N + 1
    registry = CollectorRegistry()
    cmds: dict[str, int] = {}
    lock = threading.Lock()

    def on_cmd(sample: Any) -> None:
        vid = keys.parse_vehicle_key(str(sample.key_expr), keys.CMD_OPERATOR)
        with lock:
            cmds[str(vid)] = cmds.get(str(vid), 0) + 1

    sub = zenoh_client.declare_subscriber(keys.wildcard(keys.CMD_OPERATOR), on_cmd)
    stop = threading.Event()
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as session:
        svc = OperatorSimService(settings, session, registry, missions)
        th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
        th.start()
        try:
            time.sleep(0.5)
            # one vehicle's query: that vehicle's mission only, under its key
            one = [r.ok for r in zenoh_client.get(keys.vehicle_key("fleet-0042", keys.MISSION), timeout=5.0)
                   if r.ok is not None]
            assert [str(r.key_expr) for r in one] == ["tod/fleet-0042/mission"]
            m = codec.decode(tod_pb2.Mission, one[0].payload.to_bytes(), key_vehicle="fleet-0042")
            assert m.mission_id == missions["fleet-0042"].mission_id
            # a wildcard (discovery): every vehicle's, one reply each under its own key
            every = [r.ok for r in zenoh_client.get(keys.wildcard(keys.MISSION), timeout=5.0) if r.ok is not None]
            assert sorted(str(r.key_expr) for r in every) == sorted(keys.vehicle_key(v, keys.MISSION)
                                                                   for v in missions)
            # a vehicle that is not ours: no reply
            assert not [r for r in zenoh_client.get("tod/nobody/mission", timeout=1.0) if r.ok is not None]
            # telemetry of every vehicle at its route start, 3 ticks: 3 commands each
            for seq in range(3):
                for vid, mission in missions.items():
                    lon, lat = mission.origin.to_lonlat(*mission.route[0])
                    zenoh_client.put(keys.vehicle_key(vid, keys.TELEMETRY), tod_pb2.Telemetry(
                        header=codec.header(vid, seq, 0.1 * (seq + 1)), latitude_deg=lat, longitude_deg=lon,
                        battery_soc=0.9).SerializeToString())
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                with lock:
                    if sum(cmds.values()) >= 3 * len(missions):
                        break
                time.sleep(0.05)
        finally:
            stop.set()
            th.join(timeout=10)
            sub.undeclare()
    assert cmds == {vid: 3 for vid in missions}
    assert registry.get_sample_value("tod_operator_sim_commands_published_total") == 3 * len(missions)
    assert registry.get_sample_value("tod_operator_sim_missions_completed") == 0
