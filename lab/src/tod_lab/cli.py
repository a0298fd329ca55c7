"""Entry points of ``tod dataset`` and ``tod train`` (argparse; wired into the ``tod`` CLI)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence

from rich.console import Console

from tod_vehicle_sim.plant import PLANTS


def _counts(text: str) -> dict[str, int]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("expected three counts: LT,RT,UT")
    try:
        vals = [int(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError("counts must be integers") from None
    if any(v < 0 for v in vals):
        raise argparse.ArgumentTypeError("counts must be >= 0")
    return dict(zip(("lt", "rt", "ut"), vals, strict=True))


def _range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError("expected LO,HI in degrees") from None
    if not 0.0 <= lo <= hi:
        raise argparse.ArgumentTypeError("need 0 <= LO <= HI")
    return lo, hi


def _configs(text: str) -> list[str]:
    out = [c.strip() for c in text.split(",") if c.strip()]
    bad = [c for c in out if c not in ("ev1", "ev2", "ev4")]
    if bad or not out:
        raise argparse.ArgumentTypeError(f"configurations must be among ev1,ev2,ev4 (got {text!r})")
    return out


def hours_arg(text: str) -> float:
    """argparse type of ``--soak-hours`` (tod dataset, tod eval): hours in [0, 1000]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected hours, got {text!r}") from None
    if not (v >= 0.0 and v <= 1000.0):
        raise argparse.ArgumentTypeError("must be in [0, 1000]")
    return v


def _default_jobs() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def dataset_main(argv: Sequence[str] | None = None) -> int:
    from tod_lab import dataset

    p = argparse.ArgumentParser(prog="tod dataset", description="Simulate the PCADS-PI maneuver datasets "
                                "(clean train/test, FDI attack sets) in-process, faster than real time.")
    p.add_argument("--out", default="data/", help="output directory (default: data/)")
    p.add_argument("--seed", type=int, default=0, help="master seed (default: 0)")
    p.add_argument("--configs", type=_configs, default=list(dataset.CONFIGS), help="ev1,ev2,ev4 (default: all)")
    p.add_argument("--counts", type=_counts, default=dict(dataset.DEFAULT_COUNTS),
                   help="clean training samples LT,RT,UT (default: 75,78,62 as the real dataset)")
    p.add_argument("--test-counts", type=_counts, default=dict(dataset.DEFAULT_TEST_COUNTS),
                   help="clean held-out samples LT,RT,UT (default: 40,40,40)")
    p.add_argument("--attacks", type=int, default=dataset.ATTACKS_PER_SET,
                   help="attacked maneuvers per configuration and injection point (default: 30)")
    p.add_argument("--magnitude", type=_range, default=dataset.MAGNITUDE_RANGE_DEG,
                   help="|eps| range in degrees, LO,HI (default: 100,250)")
    p.add_argument("--sign", choices=("oppose", "random"), default="oppose",
                   help="sign of eps: oppose the turn (default) or random")
    p.add_argument("--plant", choices=PLANTS, default=dataset.DEFAULT_PLANT,
                   help="plant profile of every van (default: spread, a drawn fleet; nominal: the physics core as is)")
    p.add_argument("--soak-hours", type=hours_arg, default=dataset.DEFAULT_SOAK_HOURS, metavar="H",
                   help="clean full missions, vehicle-hours over all drivetrains (tod eval's false-alarm exposure; "
                        "default: 20)")
    p.add_argument("--jobs", type=int, default=_default_jobs(), help="worker processes (default: min(2, cores))")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    if a.jobs < 1:
        p.error("--jobs must be >= 1")
    if a.seed < 0:
        p.error("--seed must be >= 0")
    if a.attacks < 0:
        p.error("--attacks must be >= 0")
    console = Console(stderr=True)
    t0 = time.perf_counter()
    m = dataset.generate(a.out, a.seed, a.counts, a.configs, test_counts=a.test_counts, attacks_per_set=a.attacks,
                         magnitude_range=a.magnitude, sign=a.sign, plant=a.plant, soak_hours=a.soak_hours,
                         jobs=a.jobs, progress=not a.quiet)
    n = sum(len(v) for c in m["samples"].values() for v in c.values())
    console.print(f"wrote {n} samples ({m['timing']['simulated_s']:.0f} s simulated) to {a.out} "
                  f"in {time.perf_counter() - t0:.1f} s")
    return 0


def train_main(argv: Sequence[str] | None = None) -> int:
    from tod_lab import train
    from tod_lab.dataset import DatasetError

    p = argparse.ArgumentParser(prog="tod train", description="Train the PCADS-PI LSTM turn classifiers "
                                "(feature sets A-D) on clean data and export them to ONNX with model cards.")
    p.add_argument("--data", action="append", default=None, metavar="DIR",
                   help="dataset directory from `tod dataset` (default: data/); repeat it to train on several "
                        "together, e.g. a spread and an adverse one")
    p.add_argument("--out", default="services/detector/src/tod_detector/models/",
                   help="where to write turn-<set>.onnx/.json (default: the detector's package data)")
    p.add_argument("--sets", default="", help="feature sets to train, e.g. A,D (default: every set the data has)")
    p.add_argument("--seed", type=int, default=train.DEFAULTS.seed)
    p.add_argument("--epochs", type=int, default=train.DEFAULTS.epochs)
    p.add_argument("--hidden", type=int, default=train.DEFAULTS.hidden)
    p.add_argument("--layers", type=int, default=train.DEFAULTS.layers)
    p.add_argument("--lr", type=float, default=train.DEFAULTS.lr)
    p.add_argument("--batch", type=int, default=train.DEFAULTS.batch)
    p.add_argument("--threads", type=int, default=train.DEFAULTS.threads, help="torch threads (default: 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    sets = [s.strip() for s in a.sets.split(",") if s.strip()]
    bad = [s for s in sets if s not in train.SET_CONFIGS]
    if bad:
        p.error(f"--sets must be among A,B,C,D (got {a.sets!r})")
    if a.epochs < 1 or a.hidden < 1 or a.layers < 1 or a.batch < 1 or a.threads < 1 or not a.lr > 0:
        p.error("epochs, hidden, layers, batch, threads must be >= 1 and lr > 0")
    params = train.TrainParams(seed=a.seed, epochs=a.epochs, hidden=a.hidden, layers=a.layers, lr=a.lr,
                               batch=a.batch, threads=a.threads)
    console = Console()
    if not console.is_terminal:
        console = Console(width=max(console.width, 110))
    t0 = time.perf_counter()
    try:
        results = train.train_all(a.data or ["data/"], a.out, sets or None, params, progress=not a.quiet,
                                  console=console)
    except DatasetError as exc:
        print(f"tod train: error: {exc}", file=sys.stderr)
        return 2
    console.print(train.table3(results))
    console.print(f"trained {len(results)} models in {time.perf_counter() - t0:.1f} s -> {a.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(dataset_main())
