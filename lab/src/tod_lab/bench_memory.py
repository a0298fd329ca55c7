"""``tod bench memory``: the detector's resident memory with N vehicles tracked (issue 9 target: RSS <= 1 GB with
10,000 vehicles).

``tod bench memory [--vehicles N] [--ticks T] [--tracemalloc K] [--json F] [--no-progress]``

In this process, as ``python -m tod_detector`` builds it: the real :class:`~tod_detector.service.DetectorService`
(a real Zenoh session without endpoints, authentication required with a generated key file), the real core with
``max_vehicles`` >= N (shipped turn-signature model, residual calibration), a SQLite store. Then:

1. **missions**: every vehicle's signed mission (the fleet bench's recorded drives, :mod:`tod_lab.fleet_wire`,
   one mission per vehicle under its own id and mission id) parsed by the mission worker's parser and installed
   through the service (``install_missions``): N parsed references, N route monitors.
2. **traffic**: ``T`` ticks of every vehicle through the real per-message path (``handle_batch``: decode,
   verify, the core's checks; the physics stage's flush per tick): a Telemetry and a ControlCommand per
   vehicle per tick, from the vehicle's recorded drive at its own offset.
3. **fill**: the per-vehicle state bounded by a sample count that T ticks do not fill is topped up through the
   objects' own methods with the drive's next commands (the two sent-command rings: the integrity check's and
   the residual's, 512 each), so the figure is the state at its bound, as after ~51 s of driving; the
   turn-signature ring and the alert trace ring are fixed arrays allocated with the vehicle.

Printed and in the JSON: the process RSS (``/proc/self/status`` VmRSS) after setup, after the missions, after the
traffic and after the fill; ``per_vehicle_bytes`` = (RSS after the fill - RSS after setup) / N; with
``--tracemalloc K`` the K allocation sites holding the most Python heap at the end (tracemalloc is started
before the missions; it slows the run ~2x and its own bookkeeping is excluded from the top list, not from RSS).

JSON fields: ``vehicles``, ``ticks``, ``auth``, ``rss_mb`` {setup, missions, traffic, filled}, ``per_vehicle_bytes``,
``target_mb`` (1024), ``within_target``, ``messages``, ``alerts``, ``tracked`` (the core's vehicles at the end),
``with_mission`` (of them), ``sent_rings_min_fill`` (the least filled sent-command ring of any vehicle, of 512),
``publish_views_ms`` (publications, mean, max: the ingest worker's publications of the REST API's vehicle views,
after each batch and mission install; with every vehicle touched in each tick), ``gc_full_pass_ms`` and
``gc_tracked_objects`` (one full pass of the cyclic garbage collector over this state, which stops every thread,
and the objects it walks),
``wall_s`` {missions, traffic, fill}, ``top_allocations`` [{where, mb, blocks}], ``loadavg`` (1-minute, before,
after).
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

TARGET_MB = 1024
#: The count-bounded rings a vehicle's commands fill (the integrity check's and the residual's sent commands).
SENT_FILL = 512


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


def _progress(enabled: bool) -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TimeRemainingColumn(), TextColumn("{task.fields[info]}"), console=Console(stderr=True),
                    disable=not enabled)


def run(vehicles: int, ticks: int, *, top: int = 0, progress: bool = True) -> dict[str, Any]:
    import zenoh
    from prometheus_client import CollectorRegistry

    from tod_common import keyring as keyring_mod
    from tod_common.badinput import ErrorLog
    from tod_common.secoc import AuthConfig, Signer, new_epoch
    from tod_common.zenoh_io import Received, make_config
    from tod_detector.core import CoreConfig, DetectorCore
    from tod_detector.missions import parse_mission
    from tod_detector.physics_stage import shipped_stage
    from tod_detector.residual import ResidualCalibration
    from tod_detector.service import INGEST_BATCH, DetectorService
    from tod_detector.store_sqlite import SqliteAlertRepository
    from tod_lab import fleet_gen, fleet_wire
    from tod_operator_sim.mission import to_geojson
    from tod_proto import codec, keys, tod_pb2

    logging.getLogger("tod.detector").setLevel(logging.ERROR)
    load0 = os.getloadavg()[0]
    rec_s = max(60.0, 0.1 * (ticks + SENT_FILL) + 10.0)
    recs = fleet_wire.record(seconds=rec_s)
    with tempfile.TemporaryDirectory(prefix="tod-bench-memory-") as tmp, _progress(progress) as prog, \
            zenoh.open(make_config("peer")) as session:
        keys_path = Path(tmp) / "keys.json"
        keyring_mod.write_key_file(keys_path, keyring_mod.generate(), overwrite=True)
        ring = keyring_mod.read_key_file(keys_path)
        registry = CollectorRegistry()
        errors = ErrorLog(registry, "tod_detector_internal_errors_total", logging.getLogger("tod.detector"))
        repo = SqliteAlertRepository(str(Path(tmp) / "alerts.sqlite"), registry=registry)
        # stale_after_s / idle_ttl_s beyond the run: the bench feeds vehicles one after the other, slower than
        # 10 Hz each, which must not read as stale streams or idle vehicles
        core = DetectorCore(CoreConfig(max_vehicles=max(vehicles, 10_000), stale_after_s=86_400.0,
                                       idle_ttl_s=86_400.0),
                            turn_stage=shipped_stage(lambda _f: None), residual=ResidualCalibration.load(),
                            on_error=errors.report)
        svc = DetectorService(session, core, repo, registry, auth=AuthConfig(ring, True), errors=errors)
        signer = Signer(ring, "operator")
        epoch = new_epoch()
        gc.collect()
        rss = {"setup": rss_mb()}
        if top:
            tracemalloc.start()
        t0 = time.monotonic()
        task = prog.add_task("missions", total=vehicles, info="")
        fleet = []
        for i in range(vehicles):
            vid = fleet_gen.vehicle_id(i)
            p = fleet_gen.plan(i, vehicles, recs, 0.1 * (ticks + SENT_FILL), 0)
            m = fleet_wire.mission_for(recs[p.rec], vid)
            msg = tod_pb2.Mission(header=codec.header(vid, 0, 0.0), mission_id=m.mission_id,
                                  geojson=json.dumps(to_geojson(m)))
            svc._on_parsed(parse_mission(Received(keys.MISSION, keys.vehicle_key(vid, keys.MISSION),
                                                  signer.payload(msg, keys.MISSION), time.time_ns())))
            fleet.append((vid, recs[p.rec], p.offset,
                          fleet_wire.StreamEncoder(vid, keys.TELEMETRY, "tod.v1.Telemetry", ring, "vehicle", epoch),
                          fleet_wire.StreamEncoder(vid, keys.CMD_OPERATOR, "tod.v1.ControlCommand", ring, "operator",
                                                   epoch)))
            if (i + 1) % 256 == 0 or i + 1 == vehicles:
                svc.install_missions()
                prog.update(task, completed=i + 1, info=f"RSS {rss_mb():.0f} MB")
        wall = {"missions": round(time.monotonic() - t0, 1)}
        rss["missions"] = rss_mb()
        t0 = time.monotonic()
        task = prog.add_task("traffic", total=ticks, info="")
        messages = alerts = 0
        for k in range(ticks):
            items = []
            for vid, rec, off, tel, cmd in fleet:
                rk = min(off + k, len(rec) - 1)
                now = time.time_ns()
                items.append(Received(keys.TELEMETRY, keys.vehicle_key(vid, keys.TELEMETRY),
                                      tel.encode(rec.telemetry[rk], rec.telemetry_seq[rk], rec.t_sim[rk], now), now))
                items.append(Received(keys.CMD_OPERATOR, keys.vehicle_key(vid, keys.CMD_OPERATOR),
                                      cmd.encode(rec.commands[rk], rec.command_seq[rk], rec.t_sim[rk], now), now))
            for j in range(0, len(items), INGEST_BATCH):
                alerts += len(svc.handle_batch(items[j:j + INGEST_BATCH]))
            alerts += len(svc.flush())
            publish = getattr(svc, "publish_views", None)  # the REST API's views (absent before issue 9's)
            if publish is not None:
                publish()
            messages += len(items)
            prog.update(task, completed=k + 1, info=f"RSS {rss_mb():.0f} MB")
        alerts += len(svc.sweep())
        wall["traffic"] = round(time.monotonic() - t0, 1)
        rss["traffic"] = rss_mb()
        t0 = time.monotonic()
        task = prog.add_task("fill", total=vehicles, info="")
        for i, (vid, rec, off, _tel, _cmd) in enumerate(fleet):
            tr = core.tracks.get(vid)
            if tr is None:
                continue
            for k in range(ticks, ticks + SENT_FILL):  # the drive's next commands, as on_command stores them
                rk = min(off + k, len(rec) - 1)
                c = tod_pb2.ControlCommand.FromString(rec.commands[rk])
                seq = rec.command_seq[rk] + (k - (rk - off))  # past the recording's end: seqs keep increasing
                tr.commands.on_sent(seq, c.steering_wheel_deg, c.accelerator_pct, c.brake_pct)
                if tr.residual is not None:
                    tr.residual.on_command(seq, c.steering_wheel_deg, c.accelerator_pct, c.brake_pct)
            if (i + 1) % 256 == 0 or i + 1 == vehicles:
                prog.update(task, completed=i + 1, info=f"RSS {rss_mb():.0f} MB")
        wall["fill"] = round(time.monotonic() - t0, 1)
        gc.collect()
        tg = time.perf_counter()
        gc.collect()  # a full pass over this state: how long the cyclic collector stops every thread
        gc_full_ms = round(1000 * (time.perf_counter() - tg), 1)
        gc_objects = len(gc.get_objects())
        rss["filled"] = rss_mb()
        top_allocs: list[dict[str, Any]] = []
        if top:
            snap = tracemalloc.take_snapshot().filter_traces(
                (tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, "<frozen importlib*")))
            for stat in snap.statistics("lineno")[:top]:
                fr = stat.traceback[0]
                top_allocs.append({"where": f"{fr.filename.rsplit('/src/', 1)[-1]}:{fr.lineno}",
                                   "mb": round(stat.size / 2**20, 2), "blocks": stat.count})
            tracemalloc.stop()
        tracked = len(core.tracks)
        pub = getattr(svc, "views", None)
        views_ms = {"publications": pub.publications,
                    "mean": round(1000 * pub.publish_s / pub.publications, 2) if pub.publications else None,
                    "max": round(1000 * pub.publish_max_s, 2)} if pub is not None else None
        fill = [min(len(tr.commands._sent), len(tr.residual.sent) if tr.residual is not None else 0)
                for tr in core.tracks.values()]
        missions = sum(1 for tr in core.tracks.values() if tr.ref is not None)
        repo.close()
    per_vehicle = (rss["filled"] - rss["setup"]) * 2**20 / max(1, vehicles)
    return {"vehicles": vehicles, "ticks": ticks, "auth": True,
            "rss_mb": {k: round(v, 1) for k, v in rss.items()}, "per_vehicle_bytes": round(per_vehicle),
            "target_mb": TARGET_MB, "within_target": rss["filled"] <= TARGET_MB, "messages": messages,
            "alerts": alerts, "tracked": tracked, "with_mission": missions,
            "sent_rings_min_fill": min(fill, default=0), "wall_s": wall,
            "publish_views_ms": views_ms,
            "gc_full_pass_ms": gc_full_ms, "gc_tracked_objects": gc_objects, "top_allocations": top_allocs,
            "loadavg": [round(load0, 2), round(os.getloadavg()[0], 2)]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tod bench memory", description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicles", type=int, default=10_000, metavar="N")
    p.add_argument("--ticks", type=int, default=10, metavar="T", help="ticks of traffic per vehicle (1..600)")
    p.add_argument("--tracemalloc", type=int, default=0, metavar="K", help="print the K largest allocation sites")
    p.add_argument("--json", type=Path, default=None, metavar="F")
    p.add_argument("--no-progress", action="store_true")
    ns = p.parse_args(argv)
    if not (1 <= ns.vehicles <= 50_000 and 1 <= ns.ticks <= 600 and ns.tracemalloc >= 0):
        p.error("--vehicles 1..50000, --ticks 1..600, --tracemalloc >= 0")
    res = run(ns.vehicles, ns.ticks, top=ns.tracemalloc, progress=not ns.no_progress)
    r = res["rss_mb"]
    print(f"memory: {res['vehicles']} vehicles tracked ({res['tracked']} at the end), {res['ticks']} ticks of traffic "
          f"({res['messages']} messages, {res['alerts']} alerts), auth on; load {res['loadavg'][0]} -> "
          f"{res['loadavg'][1]}")
    print(f"  RSS setup {r['setup']} MB, missions {r['missions']} MB, traffic {r['traffic']} MB, "
          f"filled {r['filled']} MB (target {TARGET_MB} MB: {'ok' if res['within_target'] else 'EXCEEDED'})")
    print(f"  per vehicle {res['per_vehicle_bytes'] / 1024:.1f} KiB; wall {res['wall_s']}; views published in "
          f"{res['publish_views_ms']} ms")
    print(f"  a full gc pass over {res['gc_tracked_objects']} tracked objects: {res['gc_full_pass_ms']} ms")
    for a in res["top_allocations"]:
        print(f"  {a['mb']:8.2f} MB {a['blocks']:9d} blocks  {a['where']}")
    if ns.json is not None:
        ns.json.parent.mkdir(parents=True, exist_ok=True)
        ns.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
