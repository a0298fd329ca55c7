"""Benchmark of one physics tick (dt = 0.1 s) for fleets of mixed ev1/ev2/ev4 vans.

``python -m tod_vehicle_sim.bench [--quick] [--plant nominal|spread|adverse]`` prints median
and p90 wall time per call and the cost per vehicle. ``nominal`` times the bare core
``physics.step``; the other profiles time :meth:`FleetPlant.step` (drawn vans with brush
tyres, the world's road and weather, backlash, sensor noise, bias and drift). Pure
compute: no I/O besides the printed table.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tod_vehicle_sim.params import CONFIGS, FleetParams, preset
from tod_vehicle_sim.physics import Controls, FleetState, step
from tod_vehicle_sim.plant import PLANTS, FleetPlant, World, draw_vehicle

DT = 0.1


def time_step(n: int, repeats: int, warmup: int = 5, plant: str = "nominal") -> list[float]:
    """Wall times (s) of ``repeats`` consecutive step calls for a fleet of n vehicles."""
    if plant != "nominal":
        return _time_plant(n, repeats, warmup, plant)
    fp = FleetParams.from_list([preset(CONFIGS[i % len(CONFIGS)]) for i in range(n)])
    rng = np.random.default_rng(0)
    s = FleetState.initial(n, x0=rng.uniform(-500, 500, n), y0=rng.uniform(-500, 500, n),
                           psi0=rng.uniform(-3.1, 3.1, n), v0=rng.uniform(0.0, 15.0, n))
    u = Controls(rng.uniform(-400.0, 400.0, n), rng.uniform(0.0, 50.0, n), np.zeros(n))
    for _ in range(warmup):
        s, _sig = step(fp, s, u, DT)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        s, _sig = step(fp, s, u, DT)
        times.append(time.perf_counter() - t0)
    return times


def _time_plant(n: int, repeats: int, warmup: int, plant: str) -> list[float]:
    rng = np.random.default_rng(0)
    fleet = FleetPlant(np.random.default_rng(1), World(0))
    fleet.extend([draw_vehicle(CONFIGS[i % len(CONFIGS)], plant, i) for i in range(n)],
                 x0=rng.uniform(-500, 500, n), y0=rng.uniform(-500, 500, n), psi0=rng.uniform(-3.1, 3.1, n),
                 v0=rng.uniform(0.0, 15.0, n))
    u = Controls(rng.uniform(-400.0, 400.0, n), rng.uniform(0.0, 50.0, n), np.zeros(n))
    for _ in range(warmup):
        fleet.step(u, DT)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fleet.step(u, DT)
        times.append(time.perf_counter() - t0)
    return times


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tod_vehicle_sim.bench", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 100, 1000])
    ap.add_argument("--plant", choices=PLANTS, default="nominal",
                    help="nominal: the bare physics core; spread/adverse: the whole plant of that profile")
    args = ap.parse_args(argv)
    print(f"vehicle-sim physics step, dt={DT} s, mixed ev1/ev2/ev4 fleet, plant {args.plant}")
    print(f"{'N':>6} {'repeats':>8} {'median_ms':>10} {'p90_ms':>10} {'us/vehicle':>11} {'x realtime':>11}")
    for n in args.sizes:
        repeats = 200 if n <= 100 else max(20, 100_000 // n)
        if args.quick:
            repeats = 10
        t = np.asarray(time_step(n, repeats, plant=args.plant))
        med, p90 = float(np.median(t)), float(np.percentile(t, 90))
        print(f"{n:>6} {repeats:>8} {med * 1e3:>10.3f} {p90 * 1e3:>10.3f} "
              f"{med / n * 1e6:>11.2f} {DT / med:>11.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
