"""The figures of ``tod eval``: every result scored by one rule (:mod:`tod_lab.scoring`).

:func:`aggregate` gives the paper's Table 5 per set, the per-detector summary over the B-D
stealth sets (ADR, delays), the clean held-out maneuvers (FPR) and all exposure (false alarms
per vehicle-hour), the false alarms of the clean runs per stage and per driver profile, and the
issue's targets checked against them (:func:`targets`). :func:`aggregate_custom` does the same
for ``--attacks``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

from tod_detector.features import CONFIG_FEATURE_SET
from tod_detector.model import AlertKind
from tod_detector.turn_model import CLASSES
from tod_lab import scoring
from tod_lab.eval_jobs import SET_CONFIG, fs_of_set, spec_label
from tod_lab.eval_replay import DETECTORS, Result
from tod_lab.scoring import Outcome, Rule
from tod_mitm_proxy.attacks import AttackSpec

#: The paper's Table 5 (ADR, fractions) and its LSTM rows of Table 3.
PAPER_ADR = {"A.1": 0.3333, "A.2": 0.30, "B.1": 0.5333, "B.2": 0.50, "C.1": 0.6667, "C.2": 0.3667,
             "D.1": 1.00, "D.2": 0.3333}
PAPER_LSTM_TABLE3 = {
    "lt": {"accuracy": 0.99, "precision": 0.99, "recall": 0.99, "f1": 0.99},
    "rt": {"accuracy": 0.95, "precision": 0.99, "recall": 0.89, "f1": 0.94},
    "ut": {"accuracy": 0.95, "precision": 0.83, "recall": 0.99, "f1": 0.91},
}
SETS = tuple(f"{letter}.{point}" for letter in "ABCD" for point in (1, 2))
#: The detector's stages, by the alert kinds they raise (false alarms are reported per stage).
STAGES: dict[str, frozenset[AlertKind]] = {
    "route": frozenset({AlertKind.ROUTE_WRONG_MANEUVER, AlertKind.ROUTE_OFF_ROUTE}),
    "time_window": frozenset({AlertKind.ROUTE_TIME_WINDOW}),
    "integrity": frozenset({AlertKind.INTEGRITY_COMMAND_MISMATCH, AlertKind.INTEGRITY_STREAM_GAP,
                            AlertKind.INTEGRITY_AUTH_FAILURE, AlertKind.INTEGRITY_UNKNOWN_CONFIG,
                            AlertKind.INTEGRITY_CONFIG_CHANGE}),
    "physics": frozenset({AlertKind.PHYSICS_RESIDUAL, AlertKind.PHYSICS_TURN_SIGNATURE}),
}
#: The paper rule's ADR per set should land within this of the paper's under ``--protocol paper``.
PAPER_TOLERANCE = 0.20
#: Targets by plant profile (closed loop): combined ADR on every set, FPR, false alarms per vehicle-hour
#: (rate, and its 95 % upper bound over at least ``min_clean_hours``), median delay.
TARGETS: dict[str, dict[str, float]] = {
    "spread": {"adr_min": 0.95, "fpr_max": 0.01, "fa_max": 0.1, "fa_upper_max": 0.2, "min_clean_hours": 20.0,
               "delay_max_s": 0.5},
    "adverse": {"adr_min": 0.90, "fa_max": 0.5},
}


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


def _fa(k: int, hours: float) -> dict[str, Any]:
    return {"false_alarms": k, "hours": hours, "per_vehicle_hour": k / hours if hours > 0 else None,
            "upper95": scoring.poisson_upper(k) / hours if hours > 0 else None}


def clean_false_alarms(results: Sequence[Result]) -> dict[str, Any]:
    """False alarms of the clean runs (held-out maneuvers and soak missions): per stage (any alert of its
    kinds) and per driver profile (any alert), each with its exposure and Poisson upper bound."""
    clean = [r for r in results if r.job.kind in ("clean", "soak")]
    hours = sum(r.sim_s for r in clean) / 3600.0
    stages = {name: _fa(sum(len(r.kind_starts.get(k.value, ())) for r in clean for k in kinds), hours)
              for name, kinds in STAGES.items()}
    drivers: dict[str, Any] = {}
    for d in sorted({r.driver for r in clean}):
        rows = [r for r in clean if r.driver == d]
        drivers[d] = {"runs": len(rows),
                      **_fa(sum(len(v) for r in rows for v in r.kind_starts.values()),
                            sum(r.sim_s for r in rows) / 3600.0)}
    by_kind = {k.value: sum(len(r.kind_starts.get(k.value, ())) for r in clean) for k in AlertKind
               if any(r.kind_starts.get(k.value) for r in clean)}
    return {"hours": hours, "runs": len(clean), "by_stage": stages, "by_driver": drivers, "by_kind": by_kind}


def paper_rule_evidence(results: Sequence[Result], a_config: str) -> dict[str, Any]:
    """Why the paper rule fires or not, per set: its turn verdict on the attacked runs and on the clean runs of
    the same drivetrain (share classified as another maneuver, the margin ``max other log P - log P(expected)``
    whose sign is the rule, and runs without a verdict, i.e. whose window was never anchored)."""

    def summary(rs: list[Result], fs: str) -> dict[str, Any]:
        judged = [r for r in rs if fs in r.verdicts]
        margins = [r.verdicts[fs][1] for r in judged]
        flipped = sum(1 for r in judged if r.verdicts[fs][0] != r.job.label)
        return {"runs": len(rs), "no_verdict": len(rs) - len(judged), "classified_other": flipped,
                "margin_median": scoring.quantile(margins, 0.5), "margin_p90": scoring.quantile(margins, 0.9),
                "margin_max": max(margins) if margins else None}

    out: dict[str, Any] = {}
    for letter in "ABCD":
        config, fs = fs_of_set(letter, a_config)
        clean = [r for r in results if r.job.kind == "clean" and r.job.config == config]
        for point in (1, 2):
            split = f"fdi{point}" + ("-stealth" if letter != "A" else "")
            rs = [r for r in results if r.job.kind == "attack" and r.job.config == config and r.job.split == split]
            if rs:
                out[f"{letter}.{point}"] = {"attacked": summary(rs, fs), "clean": summary(clean, fs)}
    return out


def aggregate(results: list[Result], a_config: str, rule: Rule | None = None) -> dict[str, Any]:
    """The paper's test sets scored with ``rule``: Table 5 per set, and per detector over the B-D stealth sets
    (ADR, delays), the clean held-out maneuvers (FPR), and all exposure (false alarms per vehicle-hour)."""
    rule = rule or Rule()
    clean = [r for r in results if r.job.kind == "clean"]
    attacks = [r for r in results if r.job.kind == "attack"]
    soak = [r for r in results if r.job.kind == "soak"]

    adr: dict[str, dict[str, float]] = {f: {} for f in DETECTORS}
    adr_off: dict[str, dict[str, float]] = {f: {} for f in DETECTORS}
    sets: dict[str, dict[str, dict[str, Any]]] = {f: {} for f in DETECTORS}
    for letter in "ABCD":
        config, fs = fs_of_set(letter, a_config)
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
        return {fam: (outcomes([*headline, *clean, *soak], fam, rl), outcomes(other_attacks, fam, rl))
                for fam in DETECTORS}

    detectors = {fam: scoring.summarize(*pair) for fam, pair in score_with(rule).items()}
    auc: dict[str, float | None] = {}
    for fam in DETECTORS:
        pos: list[float] = []
        neg: list[float] = []
        for letter in "BCD":
            config, fs = fs_of_set(letter, a_config)
            pos += [_score(r, fam, fs) for r in attacks if r.job.config == config and r.job.split.endswith("stealth")]
            neg += [_score(r, fam, fs) for r in clean if r.job.config == config]
        auc[fam] = _auc(pos, neg)
    table3 = {}
    for letter in "ABCD":
        config, fs = fs_of_set(letter, a_config)
        table3[letter] = _table3([r for r in clean if r.job.config == config], fs)
    return {
        "rule": rule_json(rule),
        "detectors": detectors,
        "sensitivity": scoring.sensitivity(score_with, rule),
        "adr": {**adr, "stealth_off": adr_off},
        "sets": sets,
        "fpr": {f: d["fpr"] for f, d in detectors.items()},
        "false_alarms_per_vehicle_hour": {f: d["false_alarms_per_vehicle_hour"] for f, d in detectors.items()},
        "fa_upper95_per_vehicle_hour": {f: d["false_alarms_per_vehicle_hour_upper95"] for f, d in detectors.items()},
        "delay_s": {f: d["delay_s"] for f, d in detectors.items()},
        "clean_mission_hours": sum(r.sim_s for r in soak) / 3600.0,
        "clean": clean_false_alarms(results),
        "exposure_hours": detectors["combined"]["exposure_hours"],
        "roc_auc": auc,
        "table3": table3,
        "paper_rule_evidence": paper_rule_evidence(results, a_config),
        "paper": {"adr": PAPER_ADR, "table3_lstm": PAPER_LSTM_TABLE3},
        "samples": {"clean": len(clean), "attack": len(attacks), "missions": len(soak)},
    }


def _check(name: str, value: float | None, bound: float, upper: bool = True) -> dict[str, Any]:
    ok = value is not None and not math.isnan(value) and (value <= bound if upper else value >= bound)
    return {"target": name, "value": value, "bound": bound, "kind": "max" if upper else "min", "ok": bool(ok)}


def targets(rep: dict[str, Any], plant: str, protocol: str) -> list[dict[str, Any]]:
    """The issue's targets for ``plant`` checked against a default-path report (an empty list when there are none).

    Closed loop: combined ADR on every set, FPR, false alarms per vehicle-hour over the clean runs per stage
    and per driver profile (the 95 % upper bound on the stages, whose exposure is all the clean hours; a
    driver profile has about a third of them, so its bound is reported but not held to the target), median
    delay. Under the paper's protocol: the paper rule within :data:`PAPER_TOLERANCE` of the paper per set.
    """
    out: list[dict[str, Any]] = []
    if protocol == "paper":
        for s in SETS:
            v = rep["adr"]["paper_rule"].get(s)
            gap = None if v is None or math.isnan(v) else abs(v - PAPER_ADR[s])
            out.append(_check(f"paper rule ADR {s} within {PAPER_TOLERANCE:.0%} of the paper's {PAPER_ADR[s]:.0%}",
                              gap, PAPER_TOLERANCE))
        return out
    t = TARGETS.get(plant)
    if t is None:
        return out
    for s in SETS:
        out.append(_check(f"combined ADR {s}", rep["adr"]["combined"].get(s), t["adr_min"], upper=False))
    clean = rep["clean"]
    if "fpr_max" in t:
        out.append(_check("combined FPR on clean maneuvers", rep["detectors"]["combined"]["fpr"], t["fpr_max"]))
    if "min_clean_hours" in t:
        out.append(_check("clean vehicle-hours", clean["hours"], t["min_clean_hours"], upper=False))
    for stage, fa in clean["by_stage"].items():
        out.append(_check(f"false alarms / v-h, {stage}", fa["per_vehicle_hour"], t["fa_max"]))
        if "fa_upper_max" in t:
            out.append(_check(f"false alarms / v-h upper 95 %, {stage}", fa["upper95"], t["fa_upper_max"]))
    for driver, fa in clean["by_driver"].items():
        out.append(_check(f"false alarms / v-h, driver {driver}", fa["per_vehicle_hour"], t["fa_max"]))
    if "delay_max_s" in t:
        out.append(_check("combined median delay s", rep["detectors"]["combined"]["delay_s"]["median"],
                          t["delay_max_s"]))
    return out


def aggregate_custom(results: list[Result], specs: list[AttackSpec], rule: Rule | None = None) -> dict[str, Any]:
    """Custom attacks scored with ``rule``: per detector over every custom run (ADR, delays), the clean twins
    (FPR) and all exposure (false alarms per vehicle-hour); per attack and configuration; per maneuver."""
    rule = rule or Rule()
    attacked = [r for r in results if r.job.kind == "custom"]
    clean = [r for r in results if r.job.kind == "clean"]
    soak = [r for r in results if r.job.kind == "soak"]
    configs = sorted({r.job.config for r in results})

    def score_with(rl: Rule) -> dict[str, tuple[list[Outcome], list[Outcome]]]:
        return {fam: (outcomes([*attacked, *clean, *soak], fam, rl), []) for fam in DETECTORS}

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
        "clean": clean_false_alarms(results),
        "exposure_hours": detectors["combined"]["exposure_hours"],
        "samples": {"custom": len(attacked), "clean_twins": len(clean), "missions": len(soak),
                    "attacks": len(specs)},
    }


def _adr_only(outs: list[Outcome]) -> dict[str, Any]:
    s = scoring.summarize(outs)
    return {k: s[k] for k in ("adr", "adr_ci95", "detected", "attacked", "attacks_not_triggered", "delay_s",
                              "false_alarms")}
