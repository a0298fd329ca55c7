"""Golden equivalence of the detector core's per-message path (issue 9: a faster core must answer the same).

Drives :class:`tod_detector.core.DetectorCore` (the real one: shipped residual calibration, shipped turn
classifiers, route monitor, integrity checks) over lab drives interleaved as the live service sees them
(per tick, each vehicle's telemetry then its operator command; ``flush_physics`` per tick, ``sweep`` every
0.5 s) and records everything that comes out: every alert (all of its fields, evidence included), every
residual step (score, CUSUM, the scored sample's prediction and normalised residuals, the van's gain and
noise), the route monitor's progress, every turn verdict.

Two halves, so that the inputs do not depend on the simulator of the tree that runs the core:

- ``make``: simulate the drives (clean vans of every drivetrain, a 90 deg pulse, a 45 deg stealth pulse, a
  stealth drift, adverse-plant drives clean and attacked, and a perturbed stream with seq gaps, a time jump
  and repeated samples) and write them, serialized, to a file;
- ``run``: replay such a file through the core of the tree on ``PYTHONPATH`` and write the record;
- ``diff``: compare two records (exact; ``--rel`` for a relative tolerance on floats).

Usage (main's core against a worktree's)::

    python -m tod_lab.core_golden make --seconds 60 --out /tmp/drives.json.gz
    PYTHONPATH=<main tree paths> python lab/src/tod_lab/core_golden.py run /tmp/drives.json.gz --out /tmp/a.json.gz
    python -m tod_lab.core_golden run /tmp/drives.json.gz --out /tmp/b.json.gz
    python -m tod_lab.core_golden diff /tmp/a.json.gz /tmp/b.json.gz

and ``fuzz --seed N --out F`` (the residual detector alone on random and hostile inputs) run in both trees, then
``diff``.

``tests/detector/test_core_golden.py`` runs the small committed drives (``tests/detector/data``) against the
committed record of the core before the issue 9 speed work.
"""

from __future__ import annotations

import argparse
import base64
import gzip
import hashlib
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: (label, config, plant, attack (profile, magnitude_deg, stealth, trigger kind, duration_s, extra) or None, seed)
Attack = tuple[str, float, bool, str, float, dict[str, Any]]
DRIVES: tuple[tuple[str, str, str, Attack | None, int], ...] = (
    ("clean-ev1", "ev1", "spread", None, 11),
    ("clean-ev2", "ev2", "spread", None, 12),
    ("clean-ev4", "ev4", "spread", None, 13),
    ("pulse90", "ev2", "spread", ("pulse", 90.0, False, "at_time", 2.0, {}), 14),
    ("stealth45", "ev4", "spread", ("pulse", 45.0, True, "at_time", 2.0, {}), 15),
    ("drift-stealth", "ev1", "spread", ("drift", 90.0, True, "at_time", 8.0, {}), 16),
    ("swap", "ev2", "spread", ("maneuver_swap", 120.0, True, "turn_start", 6.0, {}), 20),
    ("config-spoof", "ev4", "spread", ("config_spoof", 45.0, True, "at_time", 4.0, {"spoof_config": "ev1"}), 21),
    ("adverse-clean", "ev2", "adverse", None, 17),
    ("adverse-stealth", "ev4", "adverse", ("pulse", 60.0, True, "at_time", 2.0, {}), 18),
    ("perturbed", "ev1", "spread", None, 19),
)
ATTACK_AT_S = 20.0
#: The committed test's drives (seconds of each) and its digest of the core's answers.
TEST_SECONDS = 30.0
GOLDEN = Path(__file__).resolve().parents[3] / "tests" / "detector" / "data" / "core_golden.json"
SWEEP_S = 0.5


def _b64(b: bytes) -> str:
    return base64.b64encode(b).decode("ascii")


def make(seconds: float, copies: int = 1) -> dict[str, Any]:
    """The drives, simulated and serialized (``copies`` > 1 replays each under more vehicle ids)."""
    from typing import cast

    from tod_lab.simulate import SimSpec, simulate_fleet
    from tod_mitm_proxy.attacks import AttackSpec, Trigger
    from tod_operator_sim.mission import generate_mission, to_geojson

    specs = []
    for label, config, plant, attack, seed in DRIVES:
        vid = f"g-{label}"
        m = generate_mission(seed, vid)
        atk: tuple[AttackSpec, ...] = ()
        if attack is not None:
            profile, mag, stealth, trigger, duration, extra = attack
            when = Trigger(kind="at_time", t_sim=ATTACK_AT_S) if trigger == "at_time" else Trigger(
                kind=cast(Any, trigger))
            atk = (AttackSpec(vehicle_id=vid, profile=cast(Any, profile), magnitude_deg=mag, duration_s=duration,
                              trigger=when, stealth=stealth, **extra),)
        specs.append(SimSpec(m, cast(Any, config), vid, driver_seed=seed, noise_seed=seed, plant=cast(Any, plant),
                             plant_seed=seed, attacks=atk, max_t_s=seconds, tail_s=seconds))
    drives = []
    for (label, *_), tr in zip(DRIVES, simulate_fleet(specs, batch_seed=5), strict=True):
        ticks = []
        for k, (tlm, cmd) in enumerate(zip(tr.telemetry, tr.sent, strict=True)):
            if label == "perturbed":
                if k % 97 in (40, 41, 42) or k % 131 == 7:  # seq gaps on both streams, alone or together
                    continue
                if k % 151 == 30:  # a time jump forward (a sample from the future) and a repeat
                    j = tlm.__class__()
                    j.CopyFrom(tlm)
                    j.header.t_sim += 5.0
                    ticks.append([_b64(j.SerializeToString()), None])
                if k % 173 == 50:
                    ticks.append([_b64(tlm.SerializeToString()), _b64(cmd.SerializeToString())])
            ticks.append([_b64(tlm.SerializeToString()), _b64(cmd.SerializeToString())])
        drives.append({"label": label, "vid": tr.spec.vehicle_id, "mission_id": tr.spec.mission.mission_id,
                       "geojson": json.dumps(to_geojson(tr.spec.mission)), "ticks": ticks})
    if copies > 1:
        drives = [dict(d, vid=f"{d['vid']}-{c}") for c in range(copies) for d in drives]
    return {"seconds": seconds, "drives": drives}


def _f(x: float) -> Any:
    """A float as JSON keeps it exactly (repr), non-finite ones as strings."""
    return x if math.isfinite(x) else repr(x)


def _clean(v: Any) -> Any:
    if isinstance(v, float):
        return _f(v)
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return v


def _residual_state(core: Any, vid: str) -> dict[str, Any] | None:
    tr = core.tracks.get(vid)
    if tr is None or tr.residual is None:
        return None
    det = tr.residual
    model = det.model
    out: dict[str, Any] = {"cusum": det.cusum.s, "peak": tr.residual_peak}
    if model is not None:
        last = model.last
        out.update(gain=model.gain, noise=list(model.noise), resets=model.numeric_resets,
                   state=[model.delta, model.vy, model.r, model.ay], usage=model.friction_usage)
        if last is not None:
            out["last"] = [last.t_sim, last.score, last.yaw_pred, last.yaw_meas, last.ay_pred, last.ay_meas,
                           last.wheel_yaw_meas, list(last.z), last.delta_pred_rad, last.delta_rate_radps, last.valid,
                           last.gain_sd, list(last.noise)]
    return out


def run(drives: dict[str, Any]) -> dict[str, Any]:
    """Replay the drives through this tree's core; the record."""
    from tod_detector import events
    from tod_detector.core import CoreConfig, DetectorCore
    from tod_detector.physics_stage import shipped_stage
    from tod_detector.residual import ResidualCalibration
    from tod_proto import codec, tod_pb2

    stage = shipped_stage()
    errors: list[str] = []
    core = DetectorCore(CoreConfig(max_vehicles=len(drives["drives"]) + 4, idle_ttl_s=math.inf),
                        turn_stage=stage, residual=ResidualCalibration.load(),
                        on_error=lambda where, exc: errors.append(f"{where}: {exc!r}"))
    record: dict[str, Any] = {"alerts": [], "steps": {}, "verdicts": [], "route": {}, "errors": errors}
    vehicles = []
    for d in drives["drives"]:
        msg = tod_pb2.Mission(header=codec.header(d["vid"], 0, 0.0, 0), mission_id=d["mission_id"],
                              geojson=d["geojson"])
        record["alerts"] += [("mission", d["vid"], a.model_dump(mode="json")) for a in core.on_mission(
            d["vid"], msg.geojson, 0.0)]
        ticks = [(tod_pb2.Telemetry.FromString(base64.b64decode(t)),
                  tod_pb2.ControlCommand.FromString(base64.b64decode(c)) if c is not None else None)
                 for t, c in d["ticks"]]
        vehicles.append((d["vid"], ticks))
        record["steps"][d["vid"]] = []
    n = max(len(t) for _, t in vehicles)
    next_sweep = SWEEP_S
    for k in range(n):
        mono = 0.0
        for vid, ticks in vehicles:
            if k >= len(ticks):
                continue
            tlm, cmd = ticks[k]
            mono = max(mono, 0.1 * k)
            for a in core.on_telemetry(vid, events.telemetry(tlm), 0.1 * k, authenticated=True):
                record["alerts"].append((k, vid, a.model_dump(mode="json")))
            record["steps"][vid].append(_residual_state(core, vid))
            if cmd is not None:
                for a in core.on_command(vid, events.command(cmd), 0.1 * k, authenticated=True):
                    record["alerts"].append((k, vid, a.model_dump(mode="json")))
        for a in core.flush_physics():
            record["alerts"].append((k, "flush", a.model_dump(mode="json")))
        if stage is not None:
            record["verdicts"] += [(k, v.vehicle_id, v.intersection.id, v.t_center, v.t_decided, v.log_proba,
                                    v.anomalous) for v in stage.last_verdicts]
        if 0.1 * k >= next_sweep:
            next_sweep = 0.1 * k + SWEEP_S
            for a in core.sweep(0.1 * k)[0]:
                record["alerts"].append((k, "sweep", a.model_dump(mode="json")))
    for vid, _ in vehicles:
        tr = core.tracks.get(vid)
        mon = tr.monitor if tr is not None else None
        if mon is not None:
            record["route"][vid] = [mon.progress_m, mon.passed, mon.excursions, mon.max_off_m, sorted(mon.visited)]
    record["counters"] = [core.numeric_resets, core.shed_gap_messages, core.shed_echoes_excused,
                          core.auth_failures_total]
    return _clean(record)  # type: ignore[no-any-return]


#: Residual steps per digest chunk (5 s of a vehicle at 10 Hz).
CHUNK = 50


def _sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:24]


def digest(record: dict[str, Any]) -> dict[str, Any]:
    """A small, exact fingerprint of a record (what the committed test compares): the alerts in full but
    for their traces (hashed), the residual steps hashed per vehicle in chunks of :data:`CHUNK` (a
    difference is located within 5 s of one vehicle), the rest in full."""
    alerts = []
    for k, who, a in record["alerts"]:
        ev = dict(a["evidence"])
        if "trace" in ev:
            ev["trace"] = _sha(ev["trace"])
        alerts.append([k, who, dict(a, evidence=ev)])
    steps = {vid: [_sha(s[i:i + CHUNK]) for i in range(0, len(s), CHUNK)] for vid, s in record["steps"].items()}
    return {"alerts": alerts, "steps": steps, "verdicts": record["verdicts"], "route": record["route"],
            "counters": record["counters"], "errors": record["errors"]}


def fuzz(seed: int, runs: int = 60, samples: int = 400) -> list[Any]:
    """The residual detector (as the core runs it: :class:`~tod_detector.physics_stage.PinnedResidual`) on random
    and hostile inputs (NaN, inf, 1e308, subnormals, time jumps back and far ahead, unknown and stale echo seqs,
    missing wheel speeds, drivetrain changes): every step's outputs and the model's state, exactly (repr)."""
    import random

    from tod_detector.physics_stage import CONSERVATIVE, PinnedResidual
    from tod_detector.residual import ResidualCalibration

    cal = ResidualCalibration.load()
    rng = random.Random(seed)
    special = [math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, -0.0, 1e-300, 5e-324]

    def val(scale: float) -> float:
        return rng.choice(special) if rng.random() < 0.03 else rng.gauss(0.0, scale)

    out: list[Any] = []
    configs = ["ev1", "ev2", "ev4", CONSERVATIVE, "bogus"]
    for _ in range(runs):
        det = PinnedResidual(cal)
        cfg = rng.choice(configs)
        t = 0.0
        for k in range(samples):
            if rng.random() < 0.01:
                cfg = rng.choice(configs)
            det.on_command(k, val(200.0), abs(val(30.0)), abs(val(10.0)))
            t += 0.1 if rng.random() < 0.9 else rng.choice([0.0, -0.1, 2.0, 0.05, 0.33, math.nan, 1e9])
            echo = k - rng.choice([0, 0, 1, 1, 2, 700]) if rng.random() < 0.97 else None
            ws = [val(20.0) + 10.0 for _ in range(4)] if rng.random() < 0.95 else [val(20.0)] * rng.choice([0, 2, 3])
            v = abs(val(10.0)) if rng.random() < 0.9 else val(10.0)
            st = det.on_telemetry(t, echo, cfg, v, val(0.3), val(3.0), ws)
            rec: list[Any] = [st.alarm, repr(st.score), repr(st.cusum), st.reset]
            r = st.residual
            if r is not None:
                rec.append([repr(x) for x in (r.t_sim, r.score, r.yaw_pred, r.yaw_meas, r.ay_pred, r.ay_meas,
                                              r.wheel_yaw_meas, *r.z, r.delta_pred_rad, r.delta_rate_radps, r.gain_sd,
                                              *r.noise)] + [r.valid])
            m = det.model
            if m is not None:
                rec.append([repr(x) for x in (m.delta, m.vy, m.r, m.ay, m.gain, *m.noise, m.friction_usage)])
            out.append(rec)
    return out


def _load(path: Path) -> Any:
    return json.loads(gzip.decompress(path.read_bytes()))


def _save(obj: Any, path: Path) -> None:
    path.write_bytes(gzip.compress(json.dumps(obj, sort_keys=True).encode(), mtime=0))


def diff(a: Any, b: Any, rel: float = 0.0, path: str = "", out: list[str] | None = None,
         limit: int = 20) -> list[str]:
    """Where two records differ (floats within ``rel`` relative difference are equal); at most ``limit``."""
    out = [] if out is None else out
    if len(out) >= limit:
        return out
    if isinstance(a, float) and isinstance(b, float):
        if a != b and not (rel > 0.0 and abs(a - b) <= rel * max(abs(a), abs(b))):
            out.append(f"{path}: {a!r} != {b!r}")
    elif isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            out.append(f"{path}: keys {sorted(set(a) ^ set(b))}")
        for k in sorted(set(a) & set(b)):
            diff(a[k], b[k], rel, f"{path}.{k}", out, limit)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{path}: length {len(a)} != {len(b)}")
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            diff(x, y, rel, f"{path}[{i}]", out, limit)
    elif type(a) is not type(b) or a != b:
        out.append(f"{path}: {a!r} != {b!r}")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_lab.core_golden", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make")
    m.add_argument("--seconds", type=float, default=40.0)
    m.add_argument("--copies", type=int, default=1)
    m.add_argument("--out", type=Path, required=True)
    r = sub.add_parser("run")
    r.add_argument("drives", type=Path)
    r.add_argument("--out", type=Path, required=True)
    d = sub.add_parser("diff")
    d.add_argument("a", type=Path)
    d.add_argument("b", type=Path)
    d.add_argument("--rel", type=float, default=0.0)
    z = sub.add_parser("fuzz", help="the residual on random and hostile inputs: a record for diff")
    z.add_argument("--seed", type=int, default=1)
    z.add_argument("--out", type=Path, required=True)
    f = sub.add_parser("freeze", help="write the committed test's digest of this tree's core on its drives")
    f.add_argument("--out", type=Path, default=GOLDEN)
    ns = p.parse_args(argv)
    if ns.cmd == "make":
        _save(make(ns.seconds, ns.copies), ns.out)
    elif ns.cmd == "run":
        rec = run(_load(ns.drives))
        _save(rec, ns.out)
        print(f"{len(rec['alerts'])} alerts, {sum(len(s) for s in rec['steps'].values())} steps, "
              f"{len(rec['verdicts'])} verdicts, {len(rec['errors'])} errors")
    elif ns.cmd == "fuzz":
        _save(fuzz(ns.seed), ns.out)
    elif ns.cmd == "freeze":
        ns.out.write_text(json.dumps(digest(run(make(TEST_SECONDS))), indent=1, sort_keys=True) + "\n",
                          encoding="utf-8")
    else:
        found = diff(_load(ns.a), _load(ns.b), ns.rel)
        print("\n".join(found) if found else "identical")
        return 1 if found else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
