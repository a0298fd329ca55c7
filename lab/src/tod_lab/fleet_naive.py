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

import contextlib
import json
import logging
import tempfile
import time
from collections.abc import Iterator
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


@contextlib.contextmanager
def detector_service(keyring: Keyring | None, max_vehicles: int) -> Iterator[tuple[Any, Any]]:
    """The detector's service (its per-message path) over a SQLite store in a temporary directory and a real
    Zenoh session with no endpoint (its publications go nowhere): ``(service, repository)``."""
    from tod_detector.core import CoreConfig, DetectorCore
    from tod_detector.physics_stage import shipped_stage
    from tod_detector.residual import ResidualCalibration
    from tod_detector.service import DetectorService
    from tod_detector.store_sqlite import SqliteAlertRepository

    logging.getLogger("tod.detector").setLevel(logging.ERROR)
    auth = AuthConfig(keyring, True) if keyring is not None else AUTH_OFF
    with tempfile.TemporaryDirectory(prefix="tod-naive-") as tmp, zenoh.open(make_config("peer")) as session:
        registry = CollectorRegistry()
        errors = ErrorLog(registry, "tod_detector_internal_errors_total", logging.getLogger("tod.detector"))
        repo = SqliteAlertRepository(str(Path(tmp) / "naive.sqlite"), registry=registry)
        core = DetectorCore(CoreConfig(max_vehicles=max_vehicles), turn_stage=shipped_stage(lambda _f: None),
                            residual=ResidualCalibration.load(), on_error=errors.report)
        try:
            yield DetectorService(session, core, repo, registry, auth=auth, errors=errors), repo
        finally:
            repo.close()


def install_missions(svc: Any, recs: list[fleet_wire.Recording], fleet: list[tuple[str, fleet_gen.Plan]],
                      keyring: Keyring | None) -> None:
    """Each vehicle's mission, signed as the operator's, through the mission worker's hand-over."""
    from tod_detector.missions import parse_mission

    mission_signer = Signer(keyring, "operator") if keyring is not None else None
    for vid, p in fleet:
        m = fleet_wire.mission_for(recs[p.rec], vid)
        msg = tod_pb2.Mission(header=codec.header(vid, 0, 0.0), mission_id=m.mission_id,
                              geojson=json.dumps(to_geojson(m)))
        payload = msg.SerializeToString() if mission_signer is None else mission_signer.payload(msg, keys.MISSION)
        parsed = parse_mission(Received(keys.MISSION, keys.vehicle_key(vid, keys.MISSION), payload, time.time_ns()))
        svc._on_parsed(parsed)  # the mission worker's hand-over (authenticated there)
    svc.install_missions()


def stream_encoders(vid: str, keyring: Keyring | None, epoch: int) -> tuple[fleet_wire.StreamEncoder,
                                                                      fleet_wire.StreamEncoder]:
    return (fleet_wire.StreamEncoder(vid, keys.TELEMETRY, "tod.v1.Telemetry", keyring, "vehicle", epoch),
            fleet_wire.StreamEncoder(vid, keys.CMD_OPERATOR, "tod.v1.ControlCommand", keyring, "operator", epoch))


def tick_messages(recs: list[fleet_wire.Recording], encoders: list[Any], k: int) -> list[Received]:
    """Tick ``k`` of every vehicle in ``encoders`` (``(vid, plan, telemetry encoder, command encoder)``), its
    telemetry then its command, signed and stamped now (a recording's last sample repeats past its end)."""
    items: list[Received] = []
    for vid, p, tel, cmd in encoders:
        rec = recs[p.rec]
        rk = min(p.offset + k, len(rec) - 1)
        now = time.time_ns()
        items.append(Received(keys.TELEMETRY, keys.vehicle_key(vid, keys.TELEMETRY),
                              tel.encode(rec.telemetry[rk], rec.telemetry_seq[rk], rec.t_sim[rk], now), now))
        items.append(Received(keys.CMD_OPERATOR, keys.vehicle_key(vid, keys.CMD_OPERATOR),
                              cmd.encode(rec.commands[rk], rec.command_seq[rk], rec.t_sim[rk], now), now))
    return items


def run(recs: list[fleet_wire.Recording], keyring: Keyring | None, *, vehicles: int = 200,
        ticks: int = 50) -> dict[str, Any]:
    """Handle ``vehicles`` x ``ticks`` x 2 messages through the detector's per-message path; the figures."""
    epoch = new_epoch()
    with detector_service(keyring, vehicles + 16) as (svc, _repo):
        plans = [fleet_gen.plan(i, vehicles, recs, ticks * fleet_gen.TICK_S, 0) for i in range(vehicles)]
        fleet = [(fleet_gen.vehicle_id(i), p) for i, p in enumerate(plans)]
        install_missions(svc, recs, fleet, keyring)
        encoders = [(vid, p, *stream_encoders(vid, keyring, epoch)) for vid, p in fleet]
        items = [item for k in range(ticks) for item in tick_messages(recs, encoders, k)]
        per_tick = 2 * len(encoders)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        for j, item in enumerate(items):
            svc.handle(item)
            if (j + 1) % per_tick == 0:
                svc.flush()
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        accepted = sum(svc.metrics.messages.labels(stream=s, result="accepted")._value.get()
                       for s in (keys.TELEMETRY, keys.CMD_OPERATOR))
    n = len(items)
    return {"definition": "DetectorService.handle per message + flush per tick, one thread, no transport",
            "vehicles": vehicles, "ticks": ticks, "messages": n, "accepted": int(accepted),
            "cpu_s": round(cpu, 4), "wall_s": round(wall, 4),
            "us_per_msg": round(cpu / n * 1e6, 2) if n else None,
            "msgs_per_cpu_s": round(n / cpu, 1) if cpu > 0 else None}


def replay_detections(recs: list[fleet_wire.Recording], keyring: Keyring | None, *, vehicles: int,
                      seconds: float, attacked: int) -> dict[str, Any]:
    """The attacked vehicles of a ``tod bench fleet`` run (the same plan: recording, offset, attack tick), replayed
    tick by tick through the detector's per-message path with no transport (each tick's telemetry and command,
    then the tick's batched flush): for each, the run tick of the first alert at or after its attack tick and
    ``ticks_after_attack`` (the detection delay in the data, in 100 ms ticks, with nothing else in the way).
    The bench compares it with the tick the real run's alert was raised on."""
    ticks = round(seconds / fleet_gen.TICK_S)
    fleet = [(fleet_gen.vehicle_id(i), fleet_gen.plan(i, vehicles, recs, seconds, attacked))
             for i in fleet_gen.attacked_indices(vehicles, attacked)]
    fleet = [(vid, p) for vid, p in fleet if p.attacked]
    plans = dict(fleet)
    epoch = new_epoch()
    out: dict[str, Any] = {}
    with detector_service(keyring, len(fleet) + 16) as (svc, _repo):
        install_missions(svc, recs, fleet, keyring)
        encoders = [(vid, p, *stream_encoders(vid, keyring, epoch)) for vid, p in fleet]
        earlier: set[str] = set()  # alerts first raised before their vehicle's attack (updates are not detections)
        for k in range(ticks):
            raised: list[Any] = []
            for vid, p, tel, cmd in encoders:
                rec, rk = recs[p.rec], p.offset + k
                if rk >= len(rec):
                    continue
                for stream, enc, body, seq in ((keys.TELEMETRY, tel, rec.telemetry[rk], rec.telemetry_seq[rk]),
                                               (keys.CMD_OPERATOR, cmd, rec.commands[rk], rec.command_seq[rk])):
                    now = time.time_ns()
                    item = Received(stream, keys.vehicle_key(vid, stream), enc.encode(body, seq, rec.t_sim[rk], now),
                                    now)
                    raised += svc.handle(item)
            raised += svc.flush()
            for a in raised:
                p = plans[a.vehicle_id]
                at = recs[p.rec].attack_tick
                attack_k = None if at is None else at - p.offset
                if attack_k is None or k < attack_k:
                    earlier.add(a.id)
                elif a.vehicle_id not in out and a.id not in earlier:
                    out[a.vehicle_id] = {"k": k, "ticks_after_attack": k - attack_k, "kind": str(a.kind)}
    return {"definition": "the attacked vehicles replayed tick by tick through DetectorService.handle + flush, no "
                          "transport", "attacked": len(fleet), "per_vehicle": out}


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
