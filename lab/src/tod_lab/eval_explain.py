"""Every false alarm of the clean runs, alarm by alarm, with its evidence (the diagnosis aid behind
the adverse figures): ``python -m tod_lab.eval_explain --data data-adverse/ --json out/alarms.json``.

Each stored clean run (held-out maneuvers and soak missions) is replayed through the detector core
exactly as ``tod eval`` replays it (:func:`tod_lab.eval_replay.replay`); every firing alert is one
row: split, drivetrain, sample index, driver profile, decision time, kind, expected/observed and
evidence. It prints the count per kind and the rows; ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from tod_detector.features import CONFIG_FEATURE_SET
from tod_detector.model import AlertStatus
from tod_lab import eval_replay
from tod_lab.dataset import Dataset, DatasetError, load

_DS: dict[str, Dataset] = {}


def explain_one(data: str, split: str, config: str, index: int) -> list[dict[str, Any]]:
    """The firing alerts (first firing of each fingerprint) of one stored clean run."""
    if eval_replay._CALIBRATION is None:
        eval_replay.init_worker(None)
    ds = _DS.get(data) or _DS.setdefault(data, load(data))
    trace = eval_replay.trace_from_dataset(ds, config, split, index)
    fs = CONFIG_FEATURE_SET[config]
    assert eval_replay._CALIBRATION is not None
    events, _, _ = eval_replay.replay(trace, fs, eval_replay._CALIBRATION, eval_replay._CLASSIFIERS[fs])
    rows, seen = [], set()
    for t, a in events:
        if a.status is AlertStatus.FIRING and a.vehicle_id == trace.spec.vehicle_id and a.fingerprint not in seen:
            seen.add(a.fingerprint)
            rows.append({"split": split, "config": config, "index": index,
                         "driver": eval_replay.driver_kind(trace.spec), "t_sim": round(t, 2),
                         "kind": a.kind.value, "intersection_id": a.intersection_id, "expected": a.expected,
                         "observed": a.observed, "evidence": a.evidence})
    return rows


def clean_runs(ds: Dataset, splits: Sequence[str]) -> list[tuple[str, str, int]]:
    return [(s, c, i) for c in ds.configs for s in splits if s in ds.manifest["samples"][c]
            for i in range(len(ds.manifest["samples"][c][s]))]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_lab.eval_explain", description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=Path("data"), help="dataset directory (tod dataset --out ...)")
    p.add_argument("--splits", default="test,soak", help="clean splits to replay (default: test,soak)")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--json", type=Path, help="write the rows here")
    a = p.parse_args(argv)
    try:
        ds = load(a.data)
    except DatasetError as exc:
        print(f"eval_explain: error: {exc}")
        return 2
    runs = clean_runs(ds, [s.strip() for s in a.splits.split(",") if s.strip()])
    rows: list[dict[str, Any]] = []
    args = [(str(a.data), s, c, i) for s, c, i in runs]
    if a.jobs <= 1:
        for x in args:
            rows += explain_one(*x)
    else:
        with ProcessPoolExecutor(a.jobs, mp_context=get_context("spawn")) as pool:
            for found in pool.map(explain_one, *zip(*args, strict=True), chunksize=8):
                rows += found
    print(f"{len(runs)} clean runs, {len(rows)} alarms: {dict(Counter(r['kind'] for r in rows))}")
    for row in rows:
        print(f"{row['split']:5} {row['config']} {row['index']:4} {row['driver']:10} t={row['t_sim']:7.1f} "
              f"{row['kind']:24} {row['intersection_id'] or '-':4} {row['expected'] or '-'} / "
              f"{row['observed'] or '-'} {json.dumps(row['evidence'])[:160]}")
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(rows, indent=1, default=str) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
