"""In-process cost of the detector core per message (issue 9): ``DetectorCore.on_telemetry`` / ``on_command``.

The naive baseline's workload (:mod:`tod_lab.fleet_naive`: ``vehicles`` vehicles replaying the load test's
recordings from spread offsets, missions installed, the shipped residual and turn stage, ``flush_physics`` per
tick) on messages decoded beforehand, so that only the core is timed, with the hand-over to it (the conversion to
:mod:`tod_detector.events`; before them, the core read the protobuf message itself). Prints the median over
``--repeats`` of the CPU microseconds per telemetry sample, per command and per tick's flush, and with
``--stages`` the split of ``on_telemetry`` by check (each wrapped in a timer: a little overhead per stage), with
``--naive`` the naive baseline's own figure on the same recordings, with ``--profile F`` a cProfile of one repeat.

    python -m tod_lab.core_bench --recordings /tmp/recs.pickle [--vehicles 200] [--ticks 50] [--repeats 5]
    python -m tod_lab.core_bench --recordings /tmp/recs.pickle --against /path/to/other/worktree --rounds 5

``--against TREE`` compares two trees' cores in the same session: each round runs this benchmark once with
the other tree's packages and once with this one's (separate processes, alternating), and prints every run
and the medians with their ratio.

The recordings file is written on first use (``tod_lab.fleet_wire.record``, 120 s, ~10 s to simulate).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tod_lab import fleet_gen, fleet_wire

STAGES = ("_seq", "_state", "_observe_commands", "_integrity", "_config", "_rejected_auth", "_residual",
          "_record", "_route")


def _messages(recs: list[fleet_wire.Recording], vehicles: int, ticks: int) -> tuple[list[Any], list[Any]]:
    from tod_operator_sim.mission import to_geojson
    from tod_proto import codec, tod_pb2

    missions = []
    per_tick: list[list[tuple[str, Any, Any]]] = [[] for _ in range(ticks)]
    for i in range(vehicles):
        vid = fleet_gen.vehicle_id(i)
        p = fleet_gen.plan(i, vehicles, recs, ticks * fleet_gen.TICK_S, max(1, vehicles // 100))
        rec = recs[p.rec]
        m = fleet_wire.mission_for(rec, vid)
        missions.append((vid, tod_pb2.Mission(header=codec.header(vid, 0, 0.0), mission_id=m.mission_id,
                                              geojson=json.dumps(to_geojson(m)))))
        vf = fleet_wire._ld(2, vid.encode())
        for k in range(ticks):
            rk = min(p.offset + k, len(rec) - 1)
            wall = 1_700_000_000_000_000_000 + int(rec.t_sim[rk] * 1e9)
            tel = tod_pb2.Telemetry.FromString(fleet_wire.header_field(vf, rec.telemetry_seq[rk], rec.t_sim[rk], wall)
                                               + rec.telemetry[rk])
            cmd = tod_pb2.ControlCommand.FromString(fleet_wire.header_field(vf, rec.command_seq[rk], rec.t_sim[rk],
                                                                            wall) + rec.commands[rk])
            per_tick[k].append((vid, tel, cmd))
    return missions, per_tick


def _core() -> Any:
    from tod_detector.core import CoreConfig, DetectorCore
    from tod_detector.physics_stage import shipped_stage
    from tod_detector.residual import ResidualCalibration

    return DetectorCore(CoreConfig(max_vehicles=100_000), turn_stage=shipped_stage(lambda _f: None),
                        residual=ResidualCalibration.load())


def _hand_over() -> tuple[Callable[[Any], Any], Callable[[Any], Any], Callable[[Any], Any]]:
    """What the shell hands the core for a telemetry sample, a command and a mission: the tree's
    ``tod_detector.events`` and the mission's text, or, in a tree from before them (``--against``), the messages."""
    try:
        from tod_detector import events
    except ImportError:
        return (lambda m: m), (lambda m: m), (lambda m: m)
    return events.telemetry, events.command, (lambda m: m.geojson)


def _timed(fn: Callable[..., Any], acc: list[float]) -> Callable[..., Any]:
    clock = time.thread_time

    def wrapped(*args: Any, **kw: Any) -> Any:
        t0 = clock()
        try:
            return fn(*args, **kw)
        finally:
            acc[0] += clock() - t0
            acc[1] += 1

    return wrapped


def once(missions: list[Any], per_tick: list[Any], stages: bool = False) -> dict[str, float]:
    """One pass: CPU us per telemetry sample, per command, per tick's flush (and per stage per sample)."""
    core = _core()
    telemetry, command, mission = _hand_over()
    for vid, msg in missions:
        core.on_mission(vid, mission(msg), 0.0)
    acc: dict[str, list[float]] = {}
    if stages:
        for name in STAGES:
            acc[name] = [0.0, 0]
            setattr(core, name, _timed(getattr(core, name), acc[name]))
        if core.turn_stage is not None:
            acc["turn.on_telemetry"] = [0.0, 0]
            core.turn_stage.on_telemetry = _timed(core.turn_stage.on_telemetry, acc["turn.on_telemetry"])
    clock = time.thread_time
    tt = tc = tf = 0.0
    nt = nc = 0
    for k, items in enumerate(per_tick):
        now = 0.1 * k
        for vid, tel, cmd in items:
            t0 = clock()
            core.on_telemetry(vid, telemetry(tel), now, authenticated=True)
            t1 = clock()
            core.on_command(vid, command(cmd), now, authenticated=True)
            t2 = clock()
            tt += t1 - t0
            tc += t2 - t1
            nt += 1
            nc += 1
        t0 = clock()
        core.flush_physics()
        tf += clock() - t0
    out = {"telemetry_us": tt / nt * 1e6, "command_us": tc / nc * 1e6, "flush_us_per_tick": tf / len(per_tick) * 1e6,
           "per_msg_us": (tt + tc + tf) / (nt + nc) * 1e6}
    for name, (s, n) in acc.items():
        out[f"stage {name} us/sample"] = s / nt * 1e6
        out[f"stage {name} calls/sample"] = n / nt
    return out


#: The source directories of a tree's packages (as ``/work/wt.env`` sets them).
PARTS = ("libs/tod-common/src", "proto/src", "services/mitm-proxy/src", "services/operator-sim/src",
         "services/vehicle-sim/src", "services/detector/src", "lab/src", "cli/src")


def _tree_of_this() -> Path:
    return Path(__file__).resolve().parents[3]


def compare(other: Path, rounds: int, args: list[str]) -> dict[str, Any]:
    """``rounds`` alternating runs of this benchmark against ``other``'s packages and this tree's."""
    runs: dict[str, list[dict[str, float]]] = {"other": [], "this": []}
    for _ in range(rounds):
        for name, tree in (("other", other), ("this", _tree_of_this())):
            env = dict(os.environ, PYTHONPATH=os.pathsep.join(str(tree / p) for p in PARTS))
            out = subprocess.run([sys.executable, str(Path(__file__).resolve()), *args, "--json"], env=env,
                                 check=True, capture_output=True, text=True).stdout
            runs[name].append(json.loads(out.strip().splitlines()[-1]))
            print(name, runs[name][-1], flush=True)
    med = {n: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for n, rs in runs.items()}
    return {"median": med, "ratio": {k: round(med["this"][k] / med["other"][k], 3) for k in med["this"]
                                     if med["other"].get(k)}}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_lab.core_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--recordings", type=Path, required=True)
    p.add_argument("--vehicles", type=int, default=200)
    p.add_argument("--ticks", type=int, default=50)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--stages", action="store_true")
    p.add_argument("--naive", action="store_true")
    p.add_argument("--profile", type=Path)
    p.add_argument("--json", action="store_true")
    p.add_argument("--against", type=Path, help="another worktree whose core to compare with, in the same session")
    p.add_argument("--rounds", type=int, default=5)
    ns = p.parse_args(argv)
    if ns.against is not None:
        if not ns.recordings.exists():
            fleet_wire.save(fleet_wire.record(seconds=120.0), ns.recordings)
        args = ["--recordings", str(ns.recordings), "--vehicles", str(ns.vehicles), "--ticks", str(ns.ticks),
                "--repeats", str(ns.repeats)]
        print(json.dumps(compare(ns.against, ns.rounds, args), indent=1))
        return 0
    if not ns.recordings.exists():
        fleet_wire.save(fleet_wire.record(seconds=120.0), ns.recordings)
    recs = fleet_wire.load(ns.recordings)
    missions, per_tick = _messages(recs, ns.vehicles, ns.ticks)
    if ns.profile is not None:
        import cProfile

        prof = cProfile.Profile()
        prof.enable()
        once(missions, per_tick)
        prof.disable()
        prof.dump_stats(str(ns.profile))
    runs = [once(missions, per_tick, ns.stages) for _ in range(ns.repeats)]
    med = {k: round(statistics.median(r[k] for r in runs), 2) for k in runs[0]}
    if ns.naive:
        from tod_lab import fleet_naive

        med["naive_us_per_msg"] = statistics.median(
            fleet_naive.run(recs, None, vehicles=ns.vehicles, ticks=ns.ticks)["us_per_msg"] for _ in range(3))
    print(json.dumps(med) if ns.json else "\n".join(f"{k:40s} {v}" for k, v in med.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
