"""``tod eval``: the paper's tables reproduced with the detector's own core, and beaten.

Every sample of the maneuver dataset (its clean held-out split and its FDI
splits, see :mod:`tod_lab.dataset`) is re-simulated from its recorded seeds
(physics, driver and the MITM's real relay), and the resulting message stream —
the operator's commands as sent, the telemetry as delivered — is replayed
through :class:`tod_detector.core.DetectorCore` exactly as the live service
feeds it: the CA stage, the integrity checks, the physics residual detector and
the paper's LSTM rule on onnxruntime (:class:`TurnSignatureStage`). Clean full
missions give false alarms per vehicle-hour.

Detectors reported (each is a family of the core's alerts; "combined" is any of them):

- ``paper_rule``: ``physics.turn_signature`` — the paper's ``log P(expected) < log P(other)``;
- ``residual``: ``physics.residual`` — our single-track residual with CUSUM;
- ``integrity``: ``integrity.command_mismatch`` — blind to stealth by construction;
- ``combined``: any firing alert of the detector (CA stage included).

A sample is *detected* by a detector when it raises a firing alert at or after
the attack's first modified command; a clean sample raising any firing alert is
a false positive. Test sets follow the paper: ``A.p`` is the ToD-input model on
its drivetrain with the attack visible (stealth off), ``B.p``/``C.p``/``D.p``
are ev1/ev2/ev4 with the physics models and stealth ON (echo and steering
feedback rewritten); the same B-D sets with stealth off are reported too;
``p`` is the injection point (1 = start of the turn, 2 = mid-turn).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.features import CONFIG_FEATURE_SET, RAW_FIELDS
from tod_detector.model import AlertKind, AlertStatus, NewAlert
from tod_detector.physics_stage import TurnSignatureStage, TurnVerdict
from tod_detector.residual import ResidualCalibration
from tod_detector.turn_model import CLASSES, TurnClassifier, shipped
from tod_lab.dataset import Dataset, generate, load
from tod_lab.maneuvers import spec_from_record
from tod_lab.simulate import SimSpec, Trace, simulate
from tod_mitm_proxy.attacks import AttackSpec
from tod_operator_sim.mission import generate_mission, to_geojson
from tod_proto import codec, tod_pb2
from tod_vehicle_sim.telemetry import CONFIG_ENUM
from tod_vehicle_sim.telemetry import MOTOR_POSITIONS as POSITIONS

#: The paper's Table 5 (ADR, fractions) and its LSTM rows of Table 3.
PAPER_ADR = {"A.1": 0.3333, "A.2": 0.30, "B.1": 0.5333, "B.2": 0.50, "C.1": 0.6667, "C.2": 0.3667,
             "D.1": 1.00, "D.2": 0.3333}
PAPER_LSTM_TABLE3 = {
    "lt": {"accuracy": 0.99, "precision": 0.99, "recall": 0.99, "f1": 0.99},
    "rt": {"accuracy": 0.95, "precision": 0.99, "recall": 0.89, "f1": 0.94},
    "ut": {"accuracy": 0.95, "precision": 0.83, "recall": 0.99, "f1": 0.91},
}
FAMILIES = {
    "paper_rule": {AlertKind.PHYSICS_TURN_SIGNATURE},
    "residual": {AlertKind.PHYSICS_RESIDUAL},
    "integrity": {AlertKind.INTEGRITY_COMMAND_MISMATCH},
}
SET_CONFIG = {"B": "ev1", "C": "ev2", "D": "ev4"}
MISSION_SEEDS = (101, 102, 103, 104)
DEFAULT_A_CONFIG = "ev4"


@dataclass(frozen=True)
class Job:
    kind: str  # clean | attack | mission | custom
    config: str
    split: str
    index: int
    spec: dict[str, Any] | None  # a maneuver SimSpec record; None for a full mission
    label: str | None  # the maneuver of a one-turn sample
    feature_sets: tuple[str, ...]
    mission_seed: int = 0
    custom: int = -1  # index into --attacks


@dataclass
class Result:
    job: Job
    attack_start: float | None
    sim_s: float
    #: per feature set: (predicted class, margin = max other log P - log P(expected)) of the turn verdict
    verdicts: dict[str, tuple[str, float]] = field(default_factory=dict)
    #: first firing decision time per detector family (None = never)
    first: dict[str, float | None] = field(default_factory=dict)
    #: firing alerts per family over the whole run (for false alarms per hour)
    firing: dict[str, int] = field(default_factory=dict)
    residual_peak: float = 0.0


_CLASSIFIERS: dict[str, TurnClassifier] = {}
_CALIBRATION: ResidualCalibration | None = None
_DATASET: Dataset | None = None
_RESIMULATE = False


def _init_worker(data: Path | None = None, resimulate: bool = False) -> None:
    global _CALIBRATION, _DATASET, _RESIMULATE
    for fs in ("A", "B", "C", "D"):
        _CLASSIFIERS[fs] = shipped(fs)
    _CALIBRATION = ResidualCalibration.load()
    _DATASET = load(data) if data is not None else None
    _RESIMULATE = resimulate


_MOTORS = {"ev1": 1, "ev2": 2, "ev4": 4}
_RAW = {name: i for i, name in enumerate(RAW_FIELDS)}


def _command(vid: str, seq: int, t: float, wall_ns: int, row: Any) -> tod_pb2.ControlCommand:
    return tod_pb2.ControlCommand(header=codec.header(vid, seq, t, wall_ns), steering_wheel_deg=float(row[0]),
                                  accelerator_pct=float(row[1]), brake_pct=float(row[2]))


def trace_from_dataset(ds: Dataset, config: str, split: str, i: int) -> Trace:
    """The wire messages of a stored sample, rebuilt from its per-tick arrays (no re-simulation).

    Telemetry ``k`` carries the stored fields, the GPS fix of the stored position, and the
    echo of command ``k - 1``; command ``k`` is the operator's as sent, in reply to it —
    exactly what :func:`tod_lab.simulate.simulate` put on the wire (to float32 precision).
    """
    sd = ds.split(config, split)
    spec = ds.spec(config, split, i)
    vid, o = spec.vehicle_id, spec.mission.origin
    raw, xy, t_sim = sd.sample("raw", i), sd.sample("xy", i), sd.sample("t_sim", i)
    sent, delivered, attacked = sd.sample("sent", i), sd.sample("delivered", i), sd.sample("attacked", i)
    positions = [POSITIONS[config][k] for k in range(_MOTORS[config])]
    trace = Trace(spec)
    scalars = [n for n in ("steering_wheel_deg", "accelerator_pct", "brake_pct", "battery_soc", "battery_voltage_v",
                           "battery_current_a", "velocity_mps", "ax_mps2", "ay_mps2", "az_mps2", "yaw_rate_radps",
                           "roll_rad", "pitch_rad", "heading_rad")]
    for k in range(len(t_sim)):
        t = float(t_sim[k])
        wall_ns = round(t * 1e9)
        row = raw[k]
        lon, lat = o.to_lonlat(float(xy[k, 0]), float(xy[k, 1]))
        msg = tod_pb2.Telemetry(header=codec.header(vid, k, t, wall_ns), config=CONFIG_ENUM[config],
                                latitude_deg=lat, longitude_deg=lon, health=tod_pb2.HEALTH_STATUS_OK,
                                wheel_speed_radps=[float(row[_RAW[f"wheel{w}_radps"]]) for w in range(4)],
                                commands_received=k)
        for name in scalars:
            setattr(msg, name, float(row[_RAW[name]]))
        for m, pos in enumerate(positions):
            msg.motors.add(position=pos, speed_rpm=float(row[_RAW[f"m{m}_speed_rpm"]]),
                           torque_nm=float(row[_RAW[f"m{m}_torque_nm"]]), power_w=float(row[_RAW[f"m{m}_power_w"]]))
        if k > 0:
            msg.echo.CopyFrom(tod_pb2.CommandEcho(
                seq=k - 1, steering_wheel_deg=float(row[_RAW["echo_steering_wheel_deg"]]),
                accelerator_pct=float(row[_RAW["echo_accelerator_pct"]]), brake_pct=float(row[_RAW["echo_brake_pct"]])))
        trace.telemetry.append(msg)
        trace.sent.append(_command(vid, k, t, wall_ns, sent[k]))
        trace.delivered.append(_command(vid, k, t, wall_ns, delivered[k]))
        trace.attacked.append(bool(attacked[k]))
    return trace


def _mission_msg(spec: SimSpec) -> tod_pb2.Mission:
    return tod_pb2.Mission(header=codec.header(spec.vehicle_id, 0, 0.0, 0), mission_id=spec.mission.mission_id,
                           geojson=json.dumps(to_geojson(spec.mission)))


def replay(trace: Trace, feature_set: str, calibration: ResidualCalibration, classifier: TurnClassifier
           ) -> tuple[list[tuple[float, NewAlert]], list[TurnVerdict], DetectorCore]:
    """Feed a simulated run to the detector core as the live service does.

    Returns the (decision time, alert) pairs, every turn verdict, and the core.
    """
    spec = trace.spec
    vid = spec.vehicle_id
    stage = TurnSignatureStage({feature_set: classifier}, {spec.config: feature_set})
    core = DetectorCore(CoreConfig(max_vehicles=4, idle_ttl_s=math.inf, stale_after_s=math.inf),
                        turn_stage=stage, residual=calibration)
    core.on_mission(vid, _mission_msg(spec), 0.0)
    events: list[tuple[float, NewAlert]] = []
    verdicts: list[TurnVerdict] = []
    for tlm, sent in zip(trace.telemetry, trace.sent, strict=True):
        t = tlm.header.t_sim
        events += [(t, a) for a in core.on_telemetry(vid, tlm, 0.0)]
        events += [(t, a) for a in core.on_command(vid, sent, 0.0)]
        events += [(t, a) for a in core.flush_physics()]
        verdicts += stage.last_verdicts
        stage.last_verdicts = []
    return events, verdicts, core


def _family_of(kind: AlertKind) -> str | None:
    for fam, kinds in FAMILIES.items():
        if kind in kinds:
            return fam
    return None


def run_job(job: Job) -> Result:
    assert _CALIBRATION is not None
    if job.kind == "mission":
        spec = SimSpec(generate_mission(job.mission_seed, "sim-1"), config=job.config,  # type: ignore[arg-type]
                       driver_seed=job.mission_seed, noise_seed=job.mission_seed + 7)
        trace = simulate(spec)
    elif job.kind in ("clean", "attack") and not _RESIMULATE and _DATASET is not None:
        trace = trace_from_dataset(_DATASET, job.config, job.split, job.index)
        spec = trace.spec
    else:
        assert job.spec is not None
        spec = spec_from_record(job.spec)
        trace = simulate(spec)
    attacked = [t.header.t_sim for t, a in zip(trace.telemetry, trace.attacked, strict=True) if a]
    res = Result(job, attacked[0] if attacked else None, trace.telemetry[-1].header.t_sim)
    start = res.attack_start if res.attack_start is not None else -math.inf
    for fs in job.feature_sets:
        events, verdicts, core = replay(trace, fs, _CALIBRATION, _CLASSIFIERS[fs])
        if verdicts:
            v = verdicts[0]
            exp = str(v.intersection.maneuver)
            margin = max(p for c, p in v.log_proba.items() if c != exp) - v.log_proba[exp]
            res.verdicts[fs] = (v.predicted, float(margin))
        for t, a in events:
            if a.status is not AlertStatus.FIRING:
                continue
            fam = _family_of(a.kind)
            for key in ([f"{fam}:{fs}"] if fam else []) + [f"combined:{fs}"]:
                res.firing[key] = res.firing.get(key, 0) + 1
                if t >= start and res.first.get(key) is None:
                    res.first[key] = t
        tr = core.tracks.get(spec.vehicle_id)
        res.residual_peak = tr.residual_peak if tr is not None else 0.0
    return res


# -- aggregation ---------------------------------------------------------------------------------------------


def _table3(results: Iterable[Result], fs: str) -> dict[str, dict[str, float]]:
    pairs = [(r.job.label, r.verdicts[fs][0]) for r in results if fs in r.verdicts and r.job.label]
    out: dict[str, dict[str, float]] = {}
    n = len(pairs)
    for c in CLASSES:
        tp = sum(1 for y, p in pairs if y == c and p == c)
        fp = sum(1 for y, p in pairs if y != c and p == c)
        fn = sum(1 for y, p in pairs if y == c and p != c)
        tn = n - tp - fp - fn
        prec = tp / (tp + fp) if tp + fp else 0.0
        rec = tp / (tp + fn) if tp + fn else 0.0
        out[c] = {"accuracy": (tp + tn) / n if n else 0.0, "precision": prec, "recall": rec,
                  "f1": 2 * prec * rec / (prec + rec) if prec + rec else 0.0, "n": float(tp + fn)}
    return out


def _auc(pos: Sequence[float], neg: Sequence[float]) -> float | None:
    if not pos or not neg:
        return None
    ranks = 0.0
    for p in pos:
        ranks += sum(1.0 if p > q else 0.5 if p == q else 0.0 for q in neg)
    return ranks / (len(pos) * len(neg))


def _quantile(xs: Sequence[float], q: float) -> float | None:
    if not xs:
        return None
    return float(np.quantile(np.asarray(xs), q))


def _score(r: Result, fam: str, fs: str) -> float:
    """A continuous score per detector, 1.0 at its alarm threshold (for ROC AUC)."""
    paper = math.exp(min(r.verdicts[fs][1], 50.0)) if fs in r.verdicts else 0.0
    if fam == "paper_rule":
        return paper
    if fam == "residual":
        return r.residual_peak
    if fam == "integrity":
        return 2.0 if r.firing.get(f"integrity:{fs}", 0) else 0.0
    return max(paper, r.residual_peak, 2.0 if r.firing.get(f"combined:{fs}", 0) else 0.0)


def aggregate(results: list[Result], a_config: str) -> dict[str, Any]:
    clean = [r for r in results if r.job.kind == "clean"]
    attacks = [r for r in results if r.job.kind == "attack"]
    missions = [r for r in results if r.job.kind == "mission"]

    def fs_of_set(letter: str) -> tuple[str, str]:
        return (a_config, "A") if letter == "A" else (SET_CONFIG[letter], letter)

    def key_for(fam: str, fs: str) -> str:
        return f"{fam}:{fs}"

    adr: dict[str, dict[str, float]] = {f: {} for f in (*FAMILIES, "combined")}
    adr_off: dict[str, dict[str, float]] = {f: {} for f in (*FAMILIES, "combined")}
    delays: dict[str, list[float]] = {f: [] for f in (*FAMILIES, "combined")}
    for letter in "ABCD":
        config, fs = fs_of_set(letter)
        for point in (1, 2):
            for stealth, target in ((letter != "A", adr), (False, adr_off)):
                split = f"fdi{point}" + ("-stealth" if stealth else "")
                rs = [r for r in attacks if r.job.config == config and r.job.split == split]
                if not rs or (letter == "A" and target is adr_off):
                    continue
                for fam in target:
                    key = key_for(fam, fs)
                    hits = [r for r in rs if r.first.get(key) is not None]
                    target[fam][f"{letter}.{point}"] = len(hits) / len(rs)
                    if target is adr:
                        delays[fam] += [t - r.attack_start for r in hits
                                        if r.attack_start is not None and (t := r.first.get(key)) is not None]
    fpr: dict[str, float] = {}
    for fam in (*FAMILIES, "combined"):
        rows = []
        for letter in "BCD":
            config, fs = fs_of_set(letter)
            rows += [bool(r.firing.get(key_for(fam, fs), 0)) for r in clean if r.job.config == config]
        fpr[fam] = sum(rows) / len(rows) if rows else 0.0
    hours = sum(r.sim_s for r in missions) / 3600.0
    fa_hour = {fam: (sum(r.firing.get(key_for(fam, CONFIG_FEATURE_SET[r.job.config]), 0) for r in missions) / hours
                     if hours else None) for fam in (*FAMILIES, "combined")}
    auc: dict[str, float | None] = {}
    for fam in (*FAMILIES, "combined"):
        pos: list[float] = []
        neg: list[float] = []
        for letter in "BCD":
            config, fs = fs_of_set(letter)
            pos += [_score(r, fam, fs) for r in attacks if r.job.config == config and r.job.split.endswith("stealth")]
            neg += [_score(r, fam, fs) for r in clean if r.job.config == config]
        auc[fam] = _auc(pos, neg)
    table3 = {}
    for letter in "ABCD":
        config, fs = fs_of_set(letter)
        table3[letter] = _table3([r for r in clean if r.job.config == config], fs)
    return {
        "adr": {**adr, "stealth_off": adr_off},
        "fpr": fpr,
        "false_alarms_per_vehicle_hour": fa_hour,
        "clean_mission_hours": hours,
        "delay_s": {f: {"median": _quantile(d, 0.5), "p90": _quantile(d, 0.9), "n": len(d)} for f, d in delays.items()},
        "roc_auc": auc,
        "table3": table3,
        "paper": {"adr": PAPER_ADR, "table3_lstm": PAPER_LSTM_TABLE3},
        "samples": {"clean": len(clean), "attack": len(attacks), "missions": len(missions)},
    }


# -- jobs ----------------------------------------------------------------------------------------------------


def default_jobs(data: Path, a_config: str, n_missions: int) -> list[Job]:
    ds = load(data)
    jobs: list[Job] = []
    for config in ds.configs:
        sets = tuple(s for s in ((CONFIG_FEATURE_SET[config]),) if s) + (("A",) if config == a_config else ())
        for split in ("test", "fdi1", "fdi2", "fdi1-stealth", "fdi2-stealth"):
            recs = ds.manifest["samples"][config][split]
            for i, rec in enumerate(recs):
                kind = "clean" if split == "test" else "attack"
                jobs.append(Job(kind, config, split, i, rec["spec"], rec["maneuver"], sets))
        for seed in MISSION_SEEDS[:n_missions]:
            jobs.append(Job("mission", config, "mission", seed, None, None, (CONFIG_FEATURE_SET[config],),
                            mission_seed=seed))
    return jobs


def custom_jobs(data: Path, specs: list[AttackSpec], per_spec: int) -> list[Job]:
    """Each custom attack applied to the first ``per_spec`` clean test maneuvers of every configuration."""
    ds = load(data)
    jobs = []
    for k, atk in enumerate(specs):
        for config in ds.configs:
            for i, rec in enumerate(ds.manifest["samples"][config]["test"][:per_spec]):
                trig = atk.trigger
                if trig.kind in ("turn_start", "mid_turn") and trig.t_sim is None and rec.get("gate_t") is not None:
                    trig = trig.model_copy(update={"t_sim": rec["gate_t"]})
                spec = {**rec["spec"], "attacks": [atk.model_copy(update={"trigger": trig, "id": f"custom-{k}"})
                                                   .model_dump(mode="json")]}
                jobs.append(Job("custom", config, f"custom-{k}", i, spec, rec["maneuver"],
                                (CONFIG_FEATURE_SET[config],), custom=k))
    return jobs


def run(jobs: list[Job], workers: int, progress: bool = True, data: Path | None = None,
        resimulate: bool = False) -> list[Result]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    results: list[Result] = []
    with Progress(TextColumn("[bold]eval"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  disable=not progress) as bar:
        task = bar.add_task("samples", total=len(jobs))
        if workers <= 1:
            _init_worker(data, resimulate)
            for j in jobs:
                results.append(run_job(j))
                bar.advance(task)
        else:
            with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_init_worker,
                                     initargs=(data, resimulate)) as pool:
                futures = [pool.submit(run_job, j) for j in jobs]
                for f in as_completed(futures):
                    results.append(f.result())
                    bar.advance(task)
    return results


# -- output --------------------------------------------------------------------------------------------------


def print_tables(rep: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    t3 = Table(title="Table 3 — LSTM turn classification on clean held-out maneuvers (paper's LSTM in brackets)")
    for col in ("set", "class", "accuracy", "precision", "recall", "F1", "n"):
        t3.add_column(col)
    for letter, per in rep["table3"].items():
        for c, m in per.items():
            p = PAPER_LSTM_TABLE3[c]
            t3.add_row(letter, c, *(f"{m[k]:.2f} [{p[k]:.2f}]" for k in ("accuracy", "precision", "recall", "f1")),
                       str(int(m["n"])))
    con.print(t3)
    t5 = Table(title="Table 5 — anomaly detection rate (ADR) per test set, stealth on for B-D")
    t5.add_column("detector")
    sets = list(PAPER_ADR)
    for s in sets:
        t5.add_column(s)
    t5.add_row("paper (MATLAB)", *(f"{PAPER_ADR[s]:.0%}" for s in sets))
    for fam in ("paper_rule", "residual", "integrity", "combined"):
        t5.add_row(f"ours: {fam}", *(f"{rep['adr'][fam].get(s, float('nan')):.0%}" for s in sets))
    for fam in ("paper_rule", "combined"):
        t5.add_row(f"ours: {fam}, stealth off",
                   *(f"{rep['adr']['stealth_off'][fam][s]:.0%}" if s in rep["adr"]["stealth_off"][fam] else "-"
                     for s in sets))
    con.print(t5)
    t = Table(title="FPR (clean B-D maneuvers), FA per vehicle-hour (clean missions), delays (Table 5 sets), AUC")
    for col in ("detector", "FPR clean maneuvers", "false alarms / vehicle-hour", "delay median s", "delay p90 s",
                "ROC AUC"):
        t.add_column(col)
    for fam in ("paper_rule", "residual", "integrity", "combined"):
        d = rep["delay_s"][fam]
        fa = rep["false_alarms_per_vehicle_hour"][fam]
        auc = rep["roc_auc"][fam]
        t.add_row(fam, f"{rep['fpr'][fam]:.2%}", "-" if fa is None else f"{fa:.2f}",
                  "-" if d["median"] is None else f"{d['median']:.2f}", "-" if d["p90"] is None else f"{d['p90']:.2f}",
                  "-" if auc is None else f"{auc:.3f}")
    con.print(t)
    con.print(f"clean missions: {rep['clean_mission_hours']:.2f} vehicle-hours; samples: {rep['samples']}")


def _fmt(v: float | None, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def write_report(rep: dict[str, Any], out: Path, results: list[Result]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    sets = list(PAPER_ADR)
    x = np.arange(len(sets))
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.bar(x - 0.3, [PAPER_ADR[s] for s in sets], 0.2, label="paper")
    ax.bar(x - 0.1, [rep["adr"]["paper_rule"].get(s, 0) for s in sets], 0.2, label="ours: paper rule")
    ax.bar(x + 0.1, [rep["adr"]["residual"].get(s, 0) for s in sets], 0.2, label="ours: residual")
    ax.bar(x + 0.3, [rep["adr"]["combined"].get(s, 0) for s in sets], 0.2, label="ours: combined")
    ax.set_xticks(x, sets)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("ADR")
    ax.legend(fontsize=8)
    ax.set_title("Anomaly detection rate per test set (B-D stealth on)")
    fig.tight_layout()
    fig.savefig(out / "adr.png", dpi=110)
    plt.close(fig)
    attack_delays = [t - r.attack_start for r in results if r.job.kind == "attack" and r.attack_start is not None
                     and r.job.split.endswith("stealth")
                     and (t := r.first.get(f"combined:{CONFIG_FEATURE_SET[r.job.config]}")) is not None]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.hist(attack_delays, bins=30)
    ax.set_xlabel("detection delay after attack start, s (combined)")
    ax.set_ylabel("samples")
    fig.tight_layout()
    fig.savefig(out / "delay.png", dpi=110)
    plt.close(fig)
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.5))
    clean = [r for r in results if r.job.kind == "clean"]
    for ax, letter in zip(axes, "ABCD", strict=True):
        fs = letter
        rs = [r for r in clean if fs in r.verdicts and r.job.label]
        m = np.zeros((3, 3), dtype=int)
        for r in rs:
            m[CLASSES.index(r.job.label or ""), CLASSES.index(r.verdicts[fs][0])] += 1
        ax.imshow(m, cmap="Blues")
        for i in range(3):
            for j in range(3):
                ax.text(j, i, str(m[i, j]), ha="center", va="center")
        ax.set_xticks(range(3), CLASSES)
        ax.set_yticks(range(3), CLASSES)
        ax.set_title(f"set {letter}")
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
    fig.tight_layout()
    fig.savefig(out / "confusion.png", dpi=110)
    plt.close(fig)
    lines = ["# PCADS evaluation", "", "## Table 5 — ADR per test set (B–D stealth on)", "",
             "| detector | " + " | ".join(sets) + " |", "|---" * (len(sets) + 1) + "|",
             "| paper | " + " | ".join(f"{PAPER_ADR[s]:.0%}" for s in sets) + " |"]
    for fam in ("paper_rule", "residual", "integrity", "combined"):
        lines.append(f"| ours: {fam} | " + " | ".join(f"{rep['adr'][fam].get(s, 0):.0%}" for s in sets) + " |")
    lines += ["", "![ADR](adr.png)", "", "## False positives and delays", "",
              "| detector | FPR | FA / vehicle-hour | delay median s | delay p90 s | ROC AUC |",
              "|---|---|---|---|---|---|"]
    for fam in ("paper_rule", "residual", "integrity", "combined"):
        d = rep["delay_s"][fam]
        cells = [f"{rep['fpr'][fam]:.2%}", _fmt(rep["false_alarms_per_vehicle_hour"][fam]), _fmt(d["median"]),
                 _fmt(d["p90"]), _fmt(rep["roc_auc"][fam], 3)]
        lines.append(f"| {fam} | " + " | ".join(cells) + " |")
    lines += ["", "![delay](delay.png)", "", "## Table 3 — turn classification", "",
              "| set | class | accuracy | precision | recall | F1 |", "|---|---|---|---|---|---|"]
    for letter, per in rep["table3"].items():
        for c, mm in per.items():
            lines.append(f"| {letter} | {c} | {mm['accuracy']:.2f} | {mm['precision']:.2f} | {mm['recall']:.2f} | "
                         f"{mm['f1']:.2f} |")
    lines += ["", "![confusion](confusion.png)", ""]
    (out / "report.md").write_text("\n".join(lines), encoding="utf-8")


def eval_main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tod eval", description=__doc__.split("\n\n")[0] if __doc__ else None)
    p.add_argument("--data", type=Path, default=Path("data"), help="dataset directory (tod dataset --out ...)")
    p.add_argument("--json", type=Path, help="write every figure as JSON here")
    p.add_argument("--report", type=Path, help="write report.md and PNG plots into this directory")
    p.add_argument("--attacks", type=Path, help="JSON list of AttackSpec (the MITM's schema) to evaluate instead")
    p.add_argument("--per-attack", type=int, default=30, help="maneuvers per custom attack and configuration")
    p.add_argument("--jobs", type=int, default=2, help="worker processes")
    p.add_argument("--missions", type=int, default=len(MISSION_SEEDS),
                   help="clean full missions per configuration (false alarms per vehicle-hour)")
    p.add_argument("--a-config", default=DEFAULT_A_CONFIG, choices=("ev1", "ev2", "ev4"),
                   help="drivetrain of test sets A (the ToD-input model)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed, when --data has to be generated")
    p.add_argument("--resimulate", action="store_true",
                   help="re-simulate every stored sample from its seeds instead of replaying its stored messages")
    ns = p.parse_args(argv)
    t0 = time.perf_counter()
    if not (ns.data / "manifest.json").is_file():
        # the evaluation needs only the held-out and FDI splits; their samples do not depend on the
        # training split, so these are exactly the samples `tod dataset --seed N` would write
        print(f"no dataset at {ns.data}: simulating the evaluation splits (held-out + FDI, seed {ns.seed}) first")
        generate(ns.data, seed=ns.seed, counts={c: 0 for c in CLASSES}, jobs=ns.jobs, progress=True)
    if ns.attacks is not None:
        raw = json.loads(ns.attacks.read_text(encoding="utf-8"))
        if not isinstance(raw, list) or not raw:
            p.error("--attacks must hold a non-empty JSON list of AttackSpec objects")
        specs = [AttackSpec.model_validate({"vehicle_id": "sim-1", **a}) for a in raw]
        results = run(custom_jobs(ns.data, specs, ns.per_attack), ns.jobs, data=ns.data)
        rep = aggregate_custom(results, specs)
    else:
        results = run(default_jobs(ns.data, ns.a_config, ns.missions), ns.jobs, data=ns.data,
                      resimulate=ns.resimulate)
        rep = aggregate(results, ns.a_config)
        print_tables(rep)
    rep["wall_s"] = round(time.perf_counter() - t0, 1)
    if ns.json is not None:
        ns.json.parent.mkdir(parents=True, exist_ok=True)
        ns.json.write_text(json.dumps(rep, indent=2, default=str), encoding="utf-8")
    if ns.report is not None and ns.attacks is None:
        write_report(rep, ns.report, results)
    print(f"eval took {rep['wall_s']:.0f} s")
    return 0


def aggregate_custom(results: list[Result], specs: list[AttackSpec]) -> dict[str, Any]:
    from rich.console import Console
    from rich.table import Table

    out: dict[str, Any] = {"custom": []}
    table = Table(title="Custom attacks — detection rate and delay (combined detector)")
    for col in ("#", "attack", "config", "ADR", "ADR residual", "ADR paper rule", "delay median s"):
        table.add_column(col)
    for k, spec in enumerate(specs):
        for config in sorted({r.job.config for r in results}):
            rs = [r for r in results if r.job.custom == k and r.job.config == config and r.attack_start is not None]
            if not rs:
                continue
            fs = CONFIG_FEATURE_SET[config]

            def rate(fam: str, rows: list[Result] = rs, fs: str = fs) -> float:
                return sum(1 for r in rows if r.first.get(f"{fam}:{fs}") is not None) / len(rows)

            d = [t - r.attack_start for r in rs
                 if r.attack_start is not None and (t := r.first.get(f"combined:{fs}")) is not None]
            row = {"attack": spec.model_dump(mode="json"), "config": config, "n": len(rs),
                   "adr_combined": rate("combined"), "adr_residual": rate("residual"),
                   "adr_paper_rule": rate("paper_rule"),
                   "delay_s_median": statistics.median(d) if d else None}
            out["custom"].append(row)
            table.add_row(str(k), f"{spec.profile} {spec.magnitude_deg:g} deg {spec.duration_s:g} s {spec.trigger.kind}"
                      + (" stealth" if spec.stealth else ""), config, f"{row['adr_combined']:.0%}",
                      f"{row['adr_residual']:.0%}", f"{row['adr_paper_rule']:.0%}",
                      "-" if row["delay_s_median"] is None else f"{row['delay_s_median']:.2f}")
    Console().print(table)
    return out


