"""The naive per-message baseline of ``tod bench fleet`` (in-process, no transport).

Definition: the detector's own per-message path as shipped when the load test was written,
``DetectorService.handle`` (one ``codec.decode``, one authentication check, one ``DetectorCore``
call under the lock, a Prometheus counter and two histogram observations per message), plus the
per-tick ``flush`` of the batched physics stage, run in ONE thread on messages already in memory
(recorded, signed payloads of ``vehicles`` vehicles for ``ticks`` ticks, missions installed first),
alerts stored in a SQLite file. No Zenoh transport, no callback threads, no GIL contention: it is
an upper bound of what a per-message design gets out of one core, and the figure a detector built
for throughput (issue 9 item 2: ">= 10x the naive baseline") is compared with.

Its figure is ``msgs_per_cpu_s`` (messages handled per CPU second of this thread's process).
"""

from __future__ import annotations

import json
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import zenoh
from prometheus_client import CollectorRegistry

from tod_common.badinput import ErrorLog
from tod_common.keyring import Keyring
from tod_common.secoc import AUTH_OFF, AuthConfig, Signer, new_epoch
from tod_common.zenoh_io import Received, make_config
from tod_lab import fleet_gen, fleet_wire
from tod_operator_sim.mission import to_geojson
from tod_proto import codec, keys, tod_pb2


def run(recs: list[fleet_wire.Recording], keyring: Keyring | None, *, vehicles: int = 200,
        ticks: int = 50) -> dict[str, Any]:
    """Handle ``vehicles`` x ``ticks`` x 2 messages through the detector's per-message path; the figures."""
    from tod_detector.core import CoreConfig, DetectorCore
    from tod_detector.missions import parse_mission
    from tod_detector.physics_stage import shipped_stage
    from tod_detector.residual import ResidualCalibration
    from tod_detector.service import DetectorService
    from tod_detector.store_sqlite import SqliteAlertRepository

    logging.getLogger("tod.detector").setLevel(logging.ERROR)
    auth = AuthConfig(keyring, True) if keyring is not None else AUTH_OFF
    epoch = new_epoch()
    mission_signer = Signer(keyring, "operator") if keyring is not None else None
    with tempfile.TemporaryDirectory(prefix="tod-naive-") as tmp, \
            zenoh.open(make_config("peer")) as session:  # a real session with no endpoint: publishes go nowhere
        registry = CollectorRegistry()
        errors = ErrorLog(registry, "tod_detector_internal_errors_total", logging.getLogger("tod.detector"))
        repo = SqliteAlertRepository(str(Path(tmp) / "naive.sqlite"), registry=registry)
        core = DetectorCore(CoreConfig(max_vehicles=vehicles + 16), turn_stage=shipped_stage(lambda _f: None),
                            residual=ResidualCalibration.load(), on_error=errors.report)
        svc = DetectorService(session, core, repo, registry, auth=auth, errors=errors)
        plans = [fleet_gen.plan(i, vehicles, recs, ticks * fleet_gen.TICK_S, 0) for i in range(vehicles)]
        encoders = []
        for i, p in enumerate(plans):
            vid = fleet_gen.vehicle_id(i)
            m = fleet_wire.mission_for(recs[p.rec], vid)
            msg = tod_pb2.Mission(header=codec.header(vid, 0, 0.0), mission_id=m.mission_id,
                                  geojson=json.dumps(to_geojson(m)))
            payload = msg.SerializeToString() if mission_signer is None else mission_signer.payload(msg, keys.MISSION)
            parsed = parse_mission(Received(keys.MISSION, keys.vehicle_key(vid, keys.MISSION), payload,
                                            time.time_ns()))
            svc._on_parsed(parsed)  # the mission worker's hand-over (authenticated there)
            encoders.append((vid, p,
                             fleet_wire.StreamEncoder(vid, keys.TELEMETRY, "tod.v1.Telemetry", keyring, "vehicle",
                                                      epoch),
                             fleet_wire.StreamEncoder(vid, keys.CMD_OPERATOR, "tod.v1.ControlCommand", keyring,
                                                      "operator", epoch)))
        svc.install_missions()
        items: list[Received] = []
        for k in range(ticks):
            for vid, p, tel, cmd in encoders:
                rec = recs[p.rec]
                rk = min(p.offset + k, len(rec) - 1)
                now = time.time_ns()
                items.append(Received(keys.TELEMETRY, keys.vehicle_key(vid, keys.TELEMETRY),
                                      tel.encode(rec.telemetry[rk], rec.telemetry_seq[rk], rec.t_sim[rk], now), now))
                items.append(Received(keys.CMD_OPERATOR, keys.vehicle_key(vid, keys.CMD_OPERATOR),
                                      cmd.encode(rec.commands[rk], rec.command_seq[rk], rec.t_sim[rk], now), now))
        per_tick = 2 * len(encoders)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        for j, item in enumerate(items):
            svc.handle(item)
            if (j + 1) % per_tick == 0:
                svc.flush()
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        accepted = sum(svc.metrics.messages.labels(stream=s, result="accepted")._value.get()
                       for s in (keys.TELEMETRY, keys.CMD_OPERATOR))
        repo.close()
    n = len(items)
    return {"definition": "DetectorService.handle per message + flush per tick, one thread, no transport",
            "vehicles": vehicles, "ticks": ticks, "messages": n, "accepted": int(accepted),
            "cpu_s": round(cpu, 4), "wall_s": round(wall, 4),
            "us_per_msg": round(cpu / n * 1e6, 2) if n else None,
            "msgs_per_cpu_s": round(n / cpu, 1) if cpu > 0 else None}


def main(argv: list[str] | None = None) -> int:
    """``python -m tod_lab.fleet_naive``: the baseline alone, ``--repeats`` times on the same recordings (their
    median and every run's figure); ``--recordings F`` keeps the drives between invocations (recorded if absent)."""
    import argparse
    import statistics
    import sys

    from tod_common.keyring import generate, parse_keyring

    p = argparse.ArgumentParser(prog="python -m tod_lab.fleet_naive", description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", type=int, default=200)
    p.add_argument("--ticks", type=int, default=50)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-auth", action="store_true", help="unsigned messages, authentication off")
    p.add_argument("--recordings", type=Path, default=None, metavar="F", help="load (or record and save) drives here")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    ns = p.parse_args(argv)
    if ns.recordings is not None and ns.recordings.exists():
        recs = fleet_wire.load(ns.recordings)
    else:
        recs = fleet_wire.record(seconds=max(30.0, ns.ticks * fleet_gen.TICK_S + 10.0))
        if ns.recordings is not None:
            fleet_wire.save(recs, ns.recordings)
    ring = None if ns.no_auth else parse_keyring(generate())
    runs = [run(recs, ring, vehicles=ns.vehicles, ticks=ns.ticks) for _ in range(max(1, ns.repeats))]
    us = [r["us_per_msg"] for r in runs]
    out = {**runs[-1], "repeats": len(runs), "us_per_msg_runs": us, "us_per_msg": statistics.median(us)}
    if ns.json:
        print(json.dumps(out))
    else:
        print(f"naive baseline: {out['messages']} messages x {len(runs)}, {out['accepted']} accepted, "
              f"median {out['us_per_msg']:.1f} us CPU per message (runs: {', '.join(f'{u:.1f}' for u in us)})",
              file=sys.stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
