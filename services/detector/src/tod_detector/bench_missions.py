"""``python -m tod_detector.bench_missions``: other vehicles' processing while one vehicle floods missions.

Runs the detector service in this process (its real core, store and Zenoh
session, on a loopback router) and, in child processes, a publisher of
telemetry + commands for ``--vehicles`` good vehicles, and a hostile one that,
in every other phase, puts ``--hostile-rate`` of the biggest missions the
contract allows per second (2,000 route points and 2,000 intersections,
~0.4 MB, each with a new mission id). Baseline and hostile phases alternate
(``--rounds``) and are pooled, so a change of the machine's load does not decide
the comparison. It prints the good vehicles' per-message processing time
(p50/p99/max) and queueing delay without and with the hostile flood, their
ratio (target: p99 within 2x), the mission worker's figures and the stale
alerts raised on good vehicles (expected: none).

The mission builders are also used by the robustness tests.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from prometheus_client import CollectorRegistry

from tod_common.clock import SIM_DT
from tod_common.geo import DEFAULT_ORIGIN, GeoOrigin
from tod_common.zenoh_io import Received, free_port, make_config
from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.missions import MISSION_DUTY
from tod_detector.model import AlertKind
from tod_detector.reference import MAX_INTERSECTIONS, MAX_ROUTE_POINTS
from tod_detector.repository import AlertQuery
from tod_detector.service import DetectorService
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_proto import codec, keys, tod_pb2

# -- missions (pure) ---------------------------------------------------------------------------------

STEP_M = 10.0


def route_xy(n_points: int) -> list[tuple[float, float]]:
    """A route east along y=0 with a vertex every 10 m."""
    return [(STEP_M * i, 0.0) for i in range(n_points)]


def mission_doc(mission_id: str, n_points: int, n_intersections: int, *, origin: GeoOrigin = DEFAULT_ORIGIN,
                route_index: bool = True) -> dict[str, Any]:
    """A mission FeatureCollection: ``n_points`` route vertices, ``n_intersections`` straight-on
    intersections on the interior vertices (route order)."""
    coords = [[round(v, 7) for v in origin.to_lonlat(x, y)] for x, y in route_xy(n_points)]
    feats: list[dict[str, Any]] = [{
        "type": "Feature", "geometry": {"type": "LineString", "coordinates": coords},
        "properties": {"kind": "route", "mission_id": mission_id, "origin": {"lon": origin.lon, "lat": origin.lat}}}]
    for k in range(n_intersections):
        ri = 1 + k % max(1, n_points - 2)
        p: dict[str, Any] = {"id": f"I{k:04d}", "maneuver": "st", "eta_s": round(ri * 1.0, 1), "window_s": 20.0}
        if route_index:
            p["route_index"] = ri
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": coords[ri]}, "properties": p})
    return {"type": "FeatureCollection", "features": feats}


def mission_text(mission_id: str, n_points: int, n_intersections: int, **kw: Any) -> str:
    return json.dumps(mission_doc(mission_id, n_points, n_intersections, **kw), separators=(",", ":"))


def big_mission(mission_id: str) -> str:
    """The biggest mission the bounds allow (2,000 route points, 2,000 intersections, ~0.4 MB)."""
    return mission_text(mission_id, MAX_ROUTE_POINTS, MAX_INTERSECTIONS)


def over_bounds_mission(mission_id: str, n_points: int = 10_000, n_intersections: int = 9_000) -> str:
    """Within the 2 MiB of the wire contract, over the complexity bounds (by default the 1.5 MB mission
    with 10,000 route points and 9,000 intersections that once took the detector 2 s to parse)."""
    return mission_text(mission_id, n_points, n_intersections, route_index=False)


def nested_mission(mission_id: str, depth: int) -> str:
    """A small valid mission carrying a ``depth``-deep nested list in its properties."""
    text = mission_text(mission_id, 12, 10)
    return text[:-1] + ',"properties":{"x":' + "[" * depth + "]" * depth + "}}"


def mission_message(vid: str, seq: int, geojson: str, mission_id: str = "") -> bytes:
    return tod_pb2.Mission(header=codec.header(vid, seq, 0.0), mission_id=mission_id,
                           geojson=geojson).SerializeToString()


def telemetry_message(vid: str, seq: int, t_sim: float, x: float, origin: GeoOrigin = DEFAULT_ORIGIN) -> bytes:
    lon, lat = origin.to_lonlat(x, 0.0)
    return tod_pb2.Telemetry(
        header=codec.header(vid, seq, t_sim), latitude_deg=lat, longitude_deg=lon, velocity_mps=10.0,
        heading_rad=0.0, battery_soc=0.8, health=tod_pb2.HEALTH_STATUS_OK, config=tod_pb2.DRIVETRAIN_CONFIG_EV1,
        echo=tod_pb2.CommandEcho(seq=seq, steering_wheel_deg=0.0, accelerator_pct=10.0),
    ).SerializeToString()


def command_message(vid: str, seq: int, t_sim: float) -> bytes:
    return tod_pb2.ControlCommand(header=codec.header(vid, seq, t_sim), steering_wheel_deg=0.0,
                                  accelerator_pct=10.0).SerializeToString()


# -- publishers (child processes) --------------------------------------------------------------------

def publish_good(endpoint: str, vehicles: list[str], seconds: float, time_scale: float) -> None:
    """Each vehicle: its mission, then a command and a telemetry sample per sim step, for ``seconds``."""
    with zenoh.open(make_config("client", connect=[endpoint])) as s:
        pubs = {(v, st): s.declare_publisher(keys.vehicle_key(v, st)) for v in vehicles
                for st in (keys.TELEMETRY, keys.CMD_OPERATOR)}
        for v in vehicles:
            s.put(keys.vehicle_key(v, keys.MISSION), mission_message(v, 0, mission_text(f"m-{v}", 400, 40)))
        dt = SIM_DT / time_scale
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < seconds:
            t_sim = n * SIM_DT
            for v in vehicles:
                pubs[(v, keys.CMD_OPERATOR)].put(command_message(v, n, t_sim))
                pubs[(v, keys.TELEMETRY)].put(telemetry_message(v, n, t_sim, (t_sim * 10.0) % 3000.0))
            n += 1
            time.sleep(max(0.0, t0 + n * dt - time.monotonic()))


def publish_hostile(endpoint: str, vid: str, rate_hz: float, go: Any, done: Any) -> None:
    """Big missions, each with a new mission id, at ``rate_hz`` while ``go`` is set, until ``done`` is."""
    base = big_mission("m-hostile-@@@@@@")
    with zenoh.open(make_config("client", connect=[endpoint])) as s:
        pub = s.declare_publisher(keys.vehicle_key(vid, keys.MISSION))
        n = 0
        while not done.is_set():
            if not go.wait(0.1):
                continue
            t0, k = time.monotonic(), 0
            while go.is_set() and not done.is_set():
                mid = f"m-hostile-{n:06d}"
                pub.put(mission_message(vid, n, base.replace("m-hostile-@@@@@@", mid), mid))
                n, k = n + 1, k + 1
                time.sleep(max(0.0, t0 + k / rate_hz - time.monotonic()))


# -- the bench -----------------------------------------------------------------------------------------

def _pct(v: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(v), q)) if v else math.nan


def run(vehicles: int, seconds: float, hostile_rate: float, time_scale: float, duty: float = MISSION_DUTY,
        rounds: int = 3) -> dict[str, Any]:
    """``rounds`` x (a baseline phase, then a hostile phase) of ``seconds`` each, pooled per phase
    (interleaving keeps a change of the machine's load from deciding the comparison)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    good = [f"good-{i}" for i in range(vehicles)]
    proc_s: dict[str, list[float]] = {"baseline": [], "hostile": []}
    queue_s: dict[str, list[float]] = {"baseline": [], "hostile": []}
    phase = ["warmup"]
    ctx = mp.get_context("spawn")
    go, done = ctx.Event(), ctx.Event()
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(make_config("router", listen=[endpoint])), \
            zenoh.open(make_config("client", connect=[endpoint])) as session:
        repo = SqliteAlertRepository(Path(tmp) / "bench.sqlite")
        stale_after = max(2.0 / time_scale, 10 * SIM_DT / time_scale)
        core = DetectorCore(CoreConfig(max_vehicles=1000, idle_ttl_s=300.0, stale_after_s=stale_after))
        service = DetectorService(session, core, repo, CollectorRegistry(), tick_s=SIM_DT / time_scale,
                                  mission_duty=duty)
        handle = service.handle

        def timed(item: Received) -> Any:
            t0 = time.perf_counter()
            out = handle(item)
            if phase[0] in proc_s and item.key.startswith("tod/good-"):
                proc_s[phase[0]].append(time.perf_counter() - t0)
                queue_s[phase[0]].append((time.time_ns() - item.recv_ns) / 1e9)
            return out

        service.handle = timed  # type: ignore[method-assign]
        stop = threading.Event()
        worker = threading.Thread(target=service.run, args=(stop,), name="bench-detector")
        worker.start()
        warm = 4.0
        total = warm + 2 * rounds * (seconds + 1.0) + 1.0
        pub = ctx.Process(target=publish_good, args=(endpoint, good, total, time_scale))
        hostile = ctx.Process(target=publish_hostile, args=(endpoint, "hostile-1", hostile_rate, go, done))
        pub.start()
        hostile.start()
        time.sleep(warm)  # both children are up and the good missions installed
        for _ in range(rounds):
            for name in ("baseline", "hostile"):
                if name == "hostile":
                    go.set()
                phase[0] = name
                time.sleep(seconds)
                phase[0] = "gap"
                go.clear()
                time.sleep(1.0)  # the flood's backlog drains outside the figures
        done.set()
        hostile.join()
        pub.join()
        time.sleep(1.0)
        stop.set()
        worker.join()
        stale = [a for a in repo.query(AlertQuery(kind=AlertKind.INTEGRITY_STREAM_GAP), limit=1000).items
                 if a.vehicle_id.startswith("good-")]
        m = service.metrics
        missions = {r: m.messages.labels(stream=keys.MISSION, result=r)._value.get()
                    for r in ("accepted", "superseded", "rejected")}
        parse_sum = service.metrics.mission_parse._sum.get()
        repo.close()
    out: dict[str, Any] = {"vehicles": vehicles, "rounds": rounds, "seconds_per_phase": seconds,
                           "time_scale": time_scale, "hostile_missions_per_s": hostile_rate, "mission_duty": duty,
                           "switch_interval_ms": sys.getswitchinterval() * 1e3}
    for name in ("baseline", "hostile"):
        out[name] = {"messages": len(proc_s[name]),
                     "processing_ms": {q: round(_pct(proc_s[name], p) * 1e3, 3)
                                       for q, p in (("p50", 50), ("p99", 99), ("max", 100))},
                     "queueing_ms": {q: round(_pct(queue_s[name], p) * 1e3, 3)
                                     for q, p in (("p50", 50), ("p99", 99), ("max", 100))}}
    out["p99_ratio"] = round(out["hostile"]["processing_ms"]["p99"] / out["baseline"]["processing_ms"]["p99"], 2)
    out["queueing_p99_ratio"] = round(out["hostile"]["queueing_ms"]["p99"] / out["baseline"]["queueing_ms"]["p99"], 2)
    out["missions"] = {**{k: int(v) for k, v in missions.items()}, "parse_seconds_total": round(parse_sum, 3)}
    out["stale_alerts_on_good_vehicles"] = len(stale)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_detector.bench_missions", description=__doc__.split("\n")[0])
    p.add_argument("--vehicles", type=int, default=20, help="good vehicles (default 20)")
    p.add_argument("--seconds", type=float, default=5.0, help="length of each phase (default 5)")
    p.add_argument("--rounds", type=int, default=3, help="baseline + hostile rounds, interleaved (default 3)")
    p.add_argument("--hostile-rate", type=float, default=5.0, help="hostile missions per second (default 5)")
    p.add_argument("--time-scale", type=float, default=1.0, help="sim steps at 10 Hz x this (default 1)")
    p.add_argument("--duty", type=float, default=MISSION_DUTY,
                   help=f"share of one core for mission parsing (default {MISSION_DUTY})")
    p.add_argument("--switch-interval-ms", type=float, help="the interpreter's thread switch interval (default 5)")
    a = p.parse_args(argv)
    if a.switch_interval_ms is not None:
        sys.setswitchinterval(a.switch_interval_ms / 1e3)
    res = run(a.vehicles, a.seconds, a.hostile_rate, a.time_scale, a.duty, a.rounds)
    for name in ("baseline", "hostile"):
        r = res[name]
        print(f"{name:9s} {r['messages']:6d} msgs  processing p50 {r['processing_ms']['p50']:.3f} ms  "
              f"p99 {r['processing_ms']['p99']:.3f} ms  max {r['processing_ms']['max']:.1f} ms  |  queueing "
              f"p99 {r['queueing_ms']['p99']:.3f} ms  max {r['queueing_ms']['max']:.1f} ms")
    print(f"p99 processing hostile/baseline: {res['p99_ratio']}x (target <= 2x); "
          f"queueing p99 ratio {res['queueing_p99_ratio']}x")
    print(f"missions: {res['missions']}; stale alerts on good vehicles: {res['stale_alerts_on_good_vehicles']}")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
