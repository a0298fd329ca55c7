"""``tod eval``: the paper's tables reproduced with the detector's own core, and beaten.

Every sample of the maneuver dataset (its clean held-out split and its FDI
splits, see :mod:`tod_lab.dataset`) is re-simulated from its recorded seeds
(physics, driver and the MITM's real relay), and the resulting message stream —
the operator's commands as sent, the telemetry as delivered — is replayed
through :class:`tod_detector.core.DetectorCore` exactly as the live service
feeds it: the CA stage, the integrity checks, the physics residual detector and
the paper's LSTM rule on onnxruntime (:class:`TurnSignatureStage`). Clean full
missions add false-alarm exposure.

Detectors reported (each is a family of the core's alerts; "combined" is any of them):

- ``paper_rule``: ``physics.turn_signature`` — the paper's ``log P(expected) < log P(other)``
  (the turn-signature stage is the paper's rule, so it is one detector);
- ``residual``: ``physics.residual`` — our single-track residual with CUSUM;
- ``integrity``: ``integrity.*`` (command mismatch, stream gaps) — blind to stealth by construction;
- ``route``: ``route.*`` — the CA stage's wrong-maneuver, off-route and time-window checks;
- ``combined``: any firing alert of the detector.

Scoring is :mod:`tod_lab.scoring`, one rule for every path: an attacked run is
detected only by an alert that *starts* between its first attacked command and
``--detect-within`` (5 s) after its last one; every other alert start is a
false alarm (clean runs anywhere, attacked runs outside that window). Test sets
follow the paper: ``A.p`` is the ToD-input model on its drivetrain with the
attack visible (stealth off), ``B.p``/``C.p``/``D.p`` are ev1/ev2/ev4 with the
physics models and stealth ON (echo and steering feedback rewritten); the same
B-D sets with stealth off are reported too; ``p`` is the injection point (1 =
start of the turn, 2 = mid-turn). ``--attacks FILE`` evaluates any list of
AttackSpec instead, on maneuvers drawn stratified across ``--maneuvers``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.features import CONFIG_FEATURE_SET, RAW_FIELDS
from tod_detector.model import AlertKind, AlertStatus, NewAlert
from tod_detector.physics_stage import TurnSignatureStage, TurnVerdict
from tod_detector.residual import ResidualCalibration
from tod_detector.turn_model import CLASSES, TurnClassifier, shipped
from tod_lab import scoring
from tod_lab.dataset import Dataset, generate, load
from tod_lab.maneuvers import spec_from_record
from tod_lab.scoring import Outcome, Rule, Run, RunKind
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
    "integrity": {AlertKind.INTEGRITY_COMMAND_MISMATCH, AlertKind.INTEGRITY_STREAM_GAP},
    "route": {AlertKind.ROUTE_WRONG_MANEUVER, AlertKind.ROUTE_OFF_ROUTE, AlertKind.ROUTE_TIME_WINDOW},
}
DETECTORS = (*FAMILIES, "combined")
SET_CONFIG = {"B": "ev1", "C": "ev2", "D": "ev4"}
#: Clean full missions of ``--missions N`` use seeds 101 .. 100 + N.
FIRST_MISSION_SEED = 101
DEFAULT_MISSIONS = 4
DEFAULT_A_CONFIG = "ev4"
DEFAULT_PER_ATTACK = 30
#: Keys the custom-attack maneuver draw (with ``--seed``).
_PICK_KEY = 12
EXIT_USAGE = 2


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
    #: first and last command the MITM modified (its ground truth); None when nothing was attacked
    attack_start: float | None
    sim_s: float
    attack_end: float | None = None
    #: per feature set: (predicted class, margin = max other log P - log P(expected)) of the turn verdict
    verdicts: dict[str, tuple[str, float]] = field(default_factory=dict)
    #: per "<detector>:<feature set>": start times of its distinct firing alerts (first firing decision
    #: time per fingerprint, simulation clock), sorted
    starts: dict[str, list[float]] = field(default_factory=dict)
    residual_peak: float = 0.0

    @property
    def kind(self) -> RunKind:
        if self.job.kind == "clean":
            return "clean_maneuver"
        if self.job.kind == "mission":
            return "clean_mission"
        return "attacked"

    def run(self, key: str) -> Run:
        """This run as the detector ``key`` (``"<detector>:<feature set>"``) saw it, for :mod:`tod_lab.scoring`."""
        window = None if self.attack_start is None or self.attack_end is None else (self.attack_start,
                                                                                      self.attack_end)
        tags = (("config", self.job.config), ("maneuver", self.job.label or "mission"), ("split", self.job.split))
        return Run(self.kind, tuple(self.starts.get(key, ())), self.sim_s, window, tags)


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


def alert_starts(events: Iterable[tuple[float, NewAlert]], vehicle_id: str) -> dict[str, list[float]]:
    """Per detector family (and ``combined``): the start of each distinct firing alert of ``vehicle_id``.

    An alert starts when it is first raised as firing (the decision time ``t``); later updates of the
    same fingerprint are the same alert.
    """
    seen: dict[str, tuple[float, str | None]] = {}
    for t, a in events:
        if a.status is not AlertStatus.FIRING or a.vehicle_id != vehicle_id or a.fingerprint in seen:
            continue
        seen[a.fingerprint] = (t, _family_of(a.kind))
    out: dict[str, list[float]] = {}
    for t, fam in seen.values():
        for name in ((fam,) if fam else ()) + ("combined",):
            out.setdefault(name, []).append(t)
    return {k: sorted(v) for k, v in out.items()}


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
    attacked = [c.header.t_sim for c, a in zip(trace.sent, trace.attacked, strict=True) if a]
    res = Result(job, attacked[0] if attacked else None, trace.telemetry[-1].header.t_sim,
                 attacked[-1] if attacked else None)
    for fs in job.feature_sets:
        events, verdicts, core = replay(trace, fs, _CALIBRATION, _CLASSIFIERS[fs])
        if verdicts:
            v = verdicts[0]
            exp = str(v.intersection.maneuver)
            margin = max(p for c, p in v.log_proba.items() if c != exp) - v.log_proba[exp]
            res.verdicts[fs] = (v.predicted, float(margin))
        for name, ts in alert_starts(events, spec.vehicle_id).items():
            res.starts[f"{name}:{fs}"] = ts
        tr = core.tracks.get(spec.vehicle_id)
        res.residual_peak = tr.residual_peak if tr is not None else 0.0
    return res


# -- aggregation ---------------------------------------------------------------------------------------------


def outcomes(results: Iterable[Result], detector: str, rule: Rule, fs: str | None = None) -> list[Outcome]:
    """The rule applied to every result, as ``detector`` with feature set ``fs`` (default: the drivetrain's)."""
    return [scoring.score(r.run(f"{detector}:{fs or CONFIG_FEATURE_SET[r.job.config]}"), rule) for r in results]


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


def _score(r: Result, fam: str, fs: str) -> float:
    """A continuous run-level score per detector, 1.0 at its alarm threshold (for ROC AUC; no time window)."""
    paper = math.exp(min(r.verdicts[fs][1], 50.0)) if fs in r.verdicts else 0.0
    if fam == "paper_rule":
        return paper
    if fam == "residual":
        return r.residual_peak
    if fam in ("integrity", "route"):
        return 2.0 if r.starts.get(f"{fam}:{fs}") else 0.0
    return max(paper, r.residual_peak, 2.0 if r.starts.get(f"combined:{fs}") else 0.0)


def rule_json(rule: Rule) -> dict[str, Any]:
    return {"detect_within_s": rule.detect_within_s, "statement": rule.statement(),
            "alert_start": "first firing decision of each alert fingerprint, simulation clock",
            "fa_upper": f"exact one-sided {scoring.FA_UPPER_CONFIDENCE:.0%} Poisson upper limit, "
                        f"0.5*chi2.ppf({scoring.FA_UPPER_CONFIDENCE}, 2k+2)/hours",
            "rate_ci": f"Clopper-Pearson two-sided {scoring.RATE_CONFIDENCE:.0%}"}


def aggregate(results: list[Result], a_config: str, rule: Rule | None = None) -> dict[str, Any]:
    """The paper's test sets scored with ``rule``: Table 5 per set, and per detector over the B-D stealth sets
    (ADR, delays), the clean held-out maneuvers (FPR), and all exposure (false alarms per vehicle-hour)."""
    rule = rule or Rule()
    clean = [r for r in results if r.job.kind == "clean"]
    attacks = [r for r in results if r.job.kind == "attack"]
    missions = [r for r in results if r.job.kind == "mission"]

    def fs_of_set(letter: str) -> tuple[str, str]:
        return (a_config, "A") if letter == "A" else (SET_CONFIG[letter], letter)

    adr: dict[str, dict[str, float]] = {f: {} for f in DETECTORS}
    adr_off: dict[str, dict[str, float]] = {f: {} for f in DETECTORS}
    sets: dict[str, dict[str, dict[str, Any]]] = {f: {} for f in DETECTORS}
    for letter in "ABCD":
        config, fs = fs_of_set(letter)
        for point in (1, 2):
            for stealth, target in ((letter != "A", adr), (False, adr_off)):
                split = f"fdi{point}" + ("-stealth" if stealth else "")
                rs = [r for r in attacks if r.job.config == config and r.job.split == split]
                if not rs or (letter == "A" and target is adr_off):
                    continue
                for fam in DETECTORS:
                    summ = scoring.summarize(outcomes(rs, fam, rule, fs))
                    target[fam][f"{letter}.{point}"] = summ["adr"] if summ["adr"] is not None else math.nan
                    if target is adr:
                        sets[fam][f"{letter}.{point}"] = {k: summ[k] for k in ("adr", "adr_ci95", "detected",
                                                                               "attacked", "attacks_not_triggered",
                                                                               "delay_s")}
    physics = {SET_CONFIG[x] for x in "BCD"}

    def is_headline(r: Result) -> bool:
        return r.job.config in physics and r.job.split.endswith("stealth")

    # every attacked run (stealth on and off) contributes its out-of-window false alarms, but only
    # the Table 5 headline sets (B-D, stealth on) count towards the ADR and the delays
    headline = [r for r in attacks if is_headline(r)]
    other_attacks = [r for r in attacks if not is_headline(r)]
    def score_with(rl: Rule) -> dict[str, tuple[list[Outcome], list[Outcome]]]:
        return {fam: (outcomes([*headline, *clean, *missions], fam, rl), outcomes(other_attacks, fam, rl))
                for fam in DETECTORS}

    detectors = {fam: scoring.summarize(*pair) for fam, pair in score_with(rule).items()}
    auc: dict[str, float | None] = {}
    for fam in DETECTORS:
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
        "rule": rule_json(rule),
        "detectors": detectors,
        "sensitivity": scoring.sensitivity(score_with, rule),
        "adr": {**adr, "stealth_off": adr_off},
        "sets": sets,
        "fpr": {f: d["fpr"] for f, d in detectors.items()},
        "false_alarms_per_vehicle_hour": {f: d["false_alarms_per_vehicle_hour"] for f, d in detectors.items()},
        "delay_s": {f: d["delay_s"] for f, d in detectors.items()},
        "clean_mission_hours": sum(r.sim_s for r in missions) / 3600.0,
        "exposure_hours": detectors["combined"]["exposure_hours"],
        "roc_auc": auc,
        "table3": table3,
        "paper": {"adr": PAPER_ADR, "table3_lstm": PAPER_LSTM_TABLE3},
        "samples": {"clean": len(clean), "attack": len(attacks), "missions": len(missions)},
    }


# -- jobs ----------------------------------------------------------------------------------------------------


def mission_jobs(configs: Iterable[str], n_missions: int) -> list[Job]:
    return [Job("mission", config, "mission", seed, None, None, (CONFIG_FEATURE_SET[config],), mission_seed=seed)
            for config in configs for seed in range(FIRST_MISSION_SEED, FIRST_MISSION_SEED + n_missions)]


def default_jobs(data: Path, a_config: str, n_missions: int) -> list[Job]:
    ds = load(data)
    jobs: list[Job] = []
    for config in ds.configs:
        sets = (CONFIG_FEATURE_SET[config],) + (("A",) if config == a_config else ())
        for split in ("test", "fdi1", "fdi2", "fdi1-stealth", "fdi2-stealth"):
            recs = ds.manifest["samples"][config][split]
            for i, rec in enumerate(recs):
                kind = "clean" if split == "test" else "attack"
                jobs.append(Job(kind, config, split, i, rec["spec"], rec["maneuver"], sets))
    return jobs + mission_jobs(ds.configs, n_missions)


def _usable(rec: dict[str, Any]) -> bool:
    return bool(rec.get("completed")) and rec.get("gate_t") is not None and int(rec.get("win_start", -1)) >= 0


def stratified_pick(records: Sequence[dict[str, Any]], n: int, maneuvers: Sequence[str], seed: int) -> list[int]:
    """``n`` held-out maneuvers (indices into ``records``) spread as evenly as possible over ``maneuvers``.

    Each maneuver gets ``n // len(maneuvers)``, the remainder goes to maneuvers in a seeded random order;
    within a maneuver the samples are drawn without replacement from the usable ones (completed, with a
    turn-start gate and a window). Deterministic in ``seed``; the same on every configuration of a
    dataset (sample ``i`` is the same maneuver on ev1, ev2 and ev4).
    """
    kinds = [m for m in CLASSES if m in maneuvers]
    if not kinds or len(set(maneuvers)) != len(maneuvers) or set(maneuvers) - set(CLASSES):
        raise ValueError(f"maneuvers must be distinct and among {','.join(CLASSES)}, got {','.join(maneuvers)}")
    if n < 1:
        raise ValueError("need at least one maneuver per attack")
    rng = np.random.default_rng([seed, _PICK_KEY])
    base, extra = divmod(n, len(kinds))
    bonus = set(int(i) for i in rng.permutation(len(kinds))[:extra])
    chosen: list[int] = []
    for j, m in enumerate(kinds):
        want = base + (1 if j in bonus else 0)
        pool = [i for i, rec in enumerate(records) if rec["maneuver"] == m and _usable(rec)]
        if want > len(pool):
            raise ValueError(f"{n} maneuvers per attack need {want} {m} held-out maneuvers, the dataset has "
                             f"{len(pool)} usable ones (lower --per-attack or generate more with --test-counts)")
        chosen += [int(i) for i in rng.choice(pool, size=want, replace=False)] if want else []
    return sorted(chosen)


def custom_jobs(data: Path, specs: list[AttackSpec], per_spec: int, maneuvers: Sequence[str] = CLASSES,
                seed: int = 0, n_missions: int = 0) -> list[Job]:
    """Every custom attack on the same ``per_spec`` held-out maneuvers of every configuration (stratified over
    ``maneuvers``), plus those maneuvers' clean twins (FPR) and ``n_missions`` clean missions per configuration."""
    ds = load(data)
    jobs = []
    for config in ds.configs:
        recs = ds.manifest["samples"][config]["test"]
        picks = stratified_pick(recs, per_spec, maneuvers, seed)
        for i in picks:
            jobs.append(Job("clean", config, "test", i, recs[i]["spec"], recs[i]["maneuver"],
                            (CONFIG_FEATURE_SET[config],)))
        for k, atk in enumerate(specs):
            for i in picks:
                rec = recs[i]
                trig = atk.trigger
                if trig.kind in ("turn_start", "mid_turn") and trig.t_sim is None and rec.get("gate_t") is not None:
                    trig = trig.model_copy(update={"t_sim": rec["gate_t"]})
                spec = {**rec["spec"], "attacks": [atk.model_copy(update={"trigger": trig, "id": f"custom-{k}"})
                                                   .model_dump(mode="json")]}
                jobs.append(Job("custom", config, f"custom-{k}", i, spec, rec["maneuver"],
                                (CONFIG_FEATURE_SET[config],), custom=k))
    return jobs + mission_jobs(ds.configs, n_missions)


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
    # as_completed order depends on the workers; the figures must not
    order = {_job_key(j): n for n, j in enumerate(jobs)}
    results.sort(key=lambda r: order[_job_key(r.job)])
    return results


def _job_key(j: Job) -> tuple[str, str, str, int, int, int]:
    return (j.kind, j.config, j.split, j.index, j.mission_seed, j.custom)


# -- custom attacks ------------------------------------------------------------------------------------------


def spec_label(spec: AttackSpec) -> str:
    mag = "" if spec.profile in ("freeze", "custom") else f" {spec.magnitude_deg:g} deg"
    direction = "" if spec.direction == "absolute" else f" {spec.direction}"
    return (f"{spec.profile}{mag}{direction} {spec.duration_s:g} s {spec.trigger.kind}"
            + (" stealth" if spec.stealth else ""))


def aggregate_custom(results: list[Result], specs: list[AttackSpec], rule: Rule | None = None) -> dict[str, Any]:
    """Custom attacks scored with ``rule``: per detector over every custom run (ADR, delays), the clean twins
    (FPR) and all exposure (false alarms per vehicle-hour); per attack and configuration; per maneuver."""
    rule = rule or Rule()
    attacked = [r for r in results if r.job.kind == "custom"]
    clean = [r for r in results if r.job.kind == "clean"]
    missions = [r for r in results if r.job.kind == "mission"]
    configs = sorted({r.job.config for r in results})

    def score_with(rl: Rule) -> dict[str, tuple[list[Outcome], list[Outcome]]]:
        return {fam: (outcomes([*attacked, *clean, *missions], fam, rl), []) for fam in DETECTORS}

    detectors = {fam: scoring.summarize(*pair) for fam, pair in score_with(rule).items()}
    by_maneuver: dict[str, dict[str, Any]] = {}
    for m in CLASSES:
        rows = [r for r in attacked if r.job.label == m]
        if rows:
            by_maneuver[m] = {fam: _adr_only(outcomes(rows, fam, rule)) for fam in DETECTORS}
    per_attack: list[dict[str, Any]] = []
    for k, spec in enumerate(specs):
        for config in configs:
            rs = [r for r in attacked if r.job.custom == k and r.job.config == config]
            if not rs:
                continue
            row: dict[str, Any] = {"index": k, "label": spec_label(spec), "attack": spec.model_dump(mode="json"),
                                   "config": config, "runs": len(rs),
                                   "not_triggered": sum(1 for r in rs if r.attack_start is None)}
            for fam in DETECTORS:
                outs = outcomes(rs, fam, rule)
                row[fam] = _adr_only(outs)
                row[fam]["by_maneuver"] = {m: _adr_only([o for o in outs if o.run.tag("maneuver") == m])["adr"]
                                           for m in CLASSES if any(o.run.tag("maneuver") == m for o in outs)}
            per_attack.append(row)
    return {
        "rule": rule_json(rule),
        "detectors": detectors,
        "sensitivity": scoring.sensitivity(score_with, rule),
        "by_maneuver": by_maneuver,
        "custom": per_attack,
        "maneuvers": {c: [{"index": r.job.index, "maneuver": r.job.label} for r in clean if r.job.config == c]
                      for c in configs},
        "exposure_hours": detectors["combined"]["exposure_hours"],
        "samples": {"custom": len(attacked), "clean_twins": len(clean), "missions": len(missions),
                    "attacks": len(specs)},
    }


def _adr_only(outs: list[Outcome]) -> dict[str, Any]:
    s = scoring.summarize(outs)
    return {k: s[k] for k in ("adr", "adr_ci95", "detected", "attacked", "attacks_not_triggered", "delay_s",
                              "false_alarms")}


class SpecFileError(ValueError):
    """A bad ``--attacks`` file; the message names the entry and the field."""


def load_specs(path: Path) -> list[AttackSpec]:
    """The AttackSpec list of an ``--attacks`` file (``vehicle_id`` may be left out: the evaluation sets it)."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecFileError(f"--attacks {path}: cannot read it: {exc}") from None
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SpecFileError(f"--attacks {path}: not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    if not isinstance(raw, list) or not raw:
        raise SpecFileError(f"--attacks {path}: expected a non-empty JSON list of AttackSpec objects, "
                            f"got {type(raw).__name__ if raw else 'an empty value'}")
    specs = []
    problems: list[str] = []
    for i, entry in enumerate(raw):
        if not isinstance(entry, dict):
            problems.append(f"entry {i}: expected an AttackSpec object, got {type(entry).__name__}")
            continue
        try:
            specs.append(AttackSpec.model_validate({"vehicle_id": "sim-1", **entry}))
        except ValidationError as exc:
            for err in exc.errors():
                loc = ".".join(str(x) for x in err["loc"])
                where = f"field '{loc}'" if loc else "the object"
                problems.append(f"entry {i}: {where}: {err['msg']}")
    if problems:
        head = f"--attacks {path}: {len(problems)} problem(s) (entries count from 0):"
        raise SpecFileError("\n  ".join([head, *problems[:50]]) + ("\n  ..." if len(problems) > 50 else ""))
    return specs


# -- command line --------------------------------------------------------------------------------------------


def _maneuvers(text: str) -> tuple[str, ...]:
    out = tuple(m.strip() for m in text.split(",") if m.strip())
    if not out or len(set(out)) != len(out) or set(out) - set(CLASSES):
        raise argparse.ArgumentTypeError(f"expected distinct maneuvers among {','.join(CLASSES)} (got {text!r})")
    return out


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (math.isfinite(v) and v >= 0.0):
        raise argparse.ArgumentTypeError("must be finite and >= 0")
    return v


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError("must be >= 1")
    return v


def _nonnegative(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError("must be >= 0")
    return v


def eval_main(argv: Sequence[str] | None = None) -> int:
    from tod_lab import eval_report

    p = argparse.ArgumentParser(prog="tod eval", description=__doc__.split("\n\n")[0] if __doc__ else None)
    p.add_argument("--data", type=Path, default=Path("data"), help="dataset directory (tod dataset --out ...)")
    p.add_argument("--json", type=Path, help="write every figure as JSON here")
    p.add_argument("--report", type=Path, help="write report.md and PNG plots into this directory")
    p.add_argument("--attacks", type=Path, help="JSON list of AttackSpec (the MITM's schema) to evaluate instead")
    p.add_argument("--per-attack", type=_positive, default=DEFAULT_PER_ATTACK,
                   help="held-out maneuvers per custom attack and configuration, stratified over --maneuvers")
    p.add_argument("--maneuvers", type=_maneuvers, default=CLASSES,
                   help="maneuvers the custom attacks are drawn from, e.g. lt,rt (default lt,rt,ut)")
    p.add_argument("--detect-within", type=_seconds, default=scoring.DEFAULT_DETECT_WITHIN_S, metavar="S",
                   help="an alert detects an attack only when it starts between the first attacked command and "
                        "S seconds after the last one (default 5)")
    p.add_argument("--jobs", type=_positive, default=2, help="worker processes")
    p.add_argument("--missions", type=_nonnegative, default=DEFAULT_MISSIONS,
                   help="clean full missions per configuration (false-alarm exposure)")
    p.add_argument("--a-config", default=DEFAULT_A_CONFIG, choices=("ev1", "ev2", "ev4"),
                   help="drivetrain of test sets A (the ToD-input model)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the dataset (when --data has to be generated) and of the custom-attack maneuver draw")
    p.add_argument("--resimulate", action="store_true",
                   help="re-simulate every stored sample from its seeds instead of replaying its stored messages")
    ns = p.parse_args(argv)
    rule = Rule(ns.detect_within)
    specs: list[AttackSpec] | None = None
    if ns.attacks is not None:
        try:
            specs = load_specs(ns.attacks)
        except SpecFileError as exc:
            print(f"tod eval: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    t0 = time.perf_counter()
    if not (ns.data / "manifest.json").is_file():
        # the evaluation needs only the held-out and FDI splits; their samples do not depend on the
        # training split, so these are exactly the samples `tod dataset --seed N` would write
        print(f"no dataset at {ns.data}: simulating the evaluation splits (held-out + FDI, seed {ns.seed}) first")
        generate(ns.data, seed=ns.seed, counts={c: 0 for c in CLASSES}, jobs=ns.jobs, progress=True)
    if specs is not None:
        try:
            jobs = custom_jobs(ns.data, specs, ns.per_attack, ns.maneuvers, ns.seed, ns.missions)
        except ValueError as exc:
            print(f"tod eval: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        results = run(jobs, ns.jobs, data=ns.data)
        rep = aggregate_custom(results, specs, rule)
        rep["selection"] = {"per_attack": ns.per_attack, "maneuvers": list(ns.maneuvers), "seed": ns.seed}
        eval_report.print_custom(rep)
    else:
        results = run(default_jobs(ns.data, ns.a_config, ns.missions), ns.jobs, data=ns.data,
                      resimulate=ns.resimulate)
        rep = aggregate(results, ns.a_config, rule)
        eval_report.print_tables(rep)
    rep["wall_s"] = round(time.perf_counter() - t0, 1)
    if ns.json is not None:
        ns.json.parent.mkdir(parents=True, exist_ok=True)
        ns.json.write_text(json.dumps(rep, indent=2, default=str), encoding="utf-8")
    if ns.report is not None:
        if specs is not None:
            eval_report.write_custom_report(rep, ns.report, results)
        else:
            eval_report.write_report(rep, ns.report, results)
        print(f"report: {ns.report / 'report.md'}")
    print(f"eval took {rep['wall_s']:.0f} s")
    return 0
