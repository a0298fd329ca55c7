"""In-process cost of the detector's ingest path per message, in batches as its worker takes them (issue 9).

``DetectorService.handle_batch`` on chunks of ``--batch`` received samples (key parse, decode, SecOC verify,
the core, the vehicle views, the batch's metrics), ``flush`` per tick, authentication on, ``--vehicles``
vehicles replaying the load test's recordings for ``--ticks`` ticks (signed beforehand, missions installed).
No transport: the receive (Zenoh callbacks, inbox) is what ``tod bench fleet`` adds. Prints the median over
``--repeats`` of the CPU microseconds (this thread) per message.

    python -m tod_lab.ingest_bench --recordings /tmp/recs.pickle [--vehicles 500] [--ticks 30] [--batch 128]
    python -m tod_lab.ingest_bench --recordings /tmp/recs.pickle --against /path/to/other/worktree --rounds 5
    python -m tod_lab.ingest_bench --recordings /tmp/recs.pickle --against-interpreted --rounds 5

``--against TREE``: alternating runs of this benchmark with the other tree's packages and this one's
(separate processes), every run and the medians with their ratio (as :mod:`tod_lab.core_bench`).
``--against-interpreted``: the same with this tree's sources as the other (``TOD_NATIVE=0``) and its compiled
modules as this (``TOD_NATIVE=1``, :mod:`tod_common.native`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from tod_lab import fleet_gen, fleet_naive, fleet_wire
from tod_lab.core_bench import PARTS


def once(recs: list[fleet_wire.Recording], vehicles: int, ticks: int, batch: int) -> float:
    """One pass: CPU us per message of ``handle_batch`` (+ ``flush`` per tick)."""
    from tod_common.keyring import generate, parse_keyring
    from tod_common.secoc import new_epoch

    ring = parse_keyring(generate())
    epoch = new_epoch()
    with fleet_naive.detector_service(ring, vehicles + 16) as (svc, _repo):
        fleet = [(fleet_gen.vehicle_id(i), fleet_gen.plan(i, vehicles, recs, ticks * fleet_gen.TICK_S, 0))
                 for i in range(vehicles)]
        fleet_naive.install_missions(svc, recs, fleet, ring)
        enc = [(vid, p, *fleet_naive.stream_encoders(vid, ring, epoch)) for vid, p in fleet]
        per_tick = [fleet_naive.tick_messages(recs, enc, k) for k in range(ticks)]
        c0 = time.thread_time()
        n = 0
        for items in per_tick:
            for j in range(0, len(items), batch):
                svc.handle_batch(items[j:j + batch])
            n += len(items)
            svc.flush()
        cpu = time.thread_time() - c0
    return cpu / n * 1e6


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_lab.ingest_bench", description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--recordings", type=Path, required=True)
    p.add_argument("--vehicles", type=int, default=500)
    p.add_argument("--ticks", type=int, default=30)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", action="store_true")
    p.add_argument("--against", type=Path, help="another worktree whose detector to compare with, same session")
    p.add_argument("--against-interpreted", action="store_true",
                   help="compare this tree's compiled modules with its sources (TOD_NATIVE=1 / 0, tod_common.native)")
    p.add_argument("--rounds", type=int, default=5)
    ns = p.parse_args(argv)
    if not ns.recordings.exists():
        fleet_wire.save(fleet_wire.record(seconds=120.0), ns.recordings)
    if ns.against is not None or ns.against_interpreted:
        this = Path(__file__).resolve().parents[3]
        args = ["--recordings", str(ns.recordings), "--vehicles", str(ns.vehicles), "--ticks", str(ns.ticks),
                "--batch", str(ns.batch), "--repeats", str(ns.repeats), "--json"]
        runs: dict[str, list[float]] = {"other": [], "this": []}
        other = (ns.against or this, {"TOD_NATIVE": "0"} if ns.against_interpreted else {})
        for _ in range(ns.rounds):
            for name, (tree, extra) in (("other", other), ("this", (this, {"TOD_NATIVE": "1"} if ns.against_interpreted
                                                                         else {}))):
                env = dict(os.environ, PYTHONPATH=os.pathsep.join(str(tree / part) for part in PARTS), **extra)
                out = subprocess.run([sys.executable, str(Path(__file__).resolve()), *args], env=env, check=True,
                                     capture_output=True, text=True).stdout
                runs[name].append(json.loads(out.strip().splitlines()[-1])["us_per_msg"])
                print(name, runs[name][-1], flush=True)
        med = {k: statistics.median(v) for k, v in runs.items()}
        print(json.dumps({"median": med, "ratio": round(med["this"] / med["other"], 3), "runs": runs}))
        return 0
    recs = fleet_wire.load(ns.recordings)
    us = [round(once(recs, ns.vehicles, ns.ticks, ns.batch), 2) for _ in range(ns.repeats)]
    median = round(statistics.median(us), 2)
    print(json.dumps({"us_per_msg": median, "runs": us}) if ns.json
          else f"ingest path: median {median} us CPU per message (runs: {us})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
