"""The one detection rule of ``tod eval`` and the figures it yields (pure: no simulation, no I/O).

Every evaluation path (the paper's test sets and custom ``--attacks``) scores
its runs here, so the rule is written once:

- An *alert starts* when the detector first raises it as firing: the simulation
  time of the message that made the detector raise it (its decision time, not
  the possibly earlier ``starts_at_sim`` of its evidence). Alerts are told apart
  by fingerprint, so an alert raised before the attack and updated during it
  did not start during it.
- An attacked run is *detected* when an alert of the detector starts in
  ``[t_first, t_last + W]``: ``t_first``/``t_last`` are the first and last
  commands the MITM modified (its own ground truth), ``W`` is
  ``--detect-within`` (5 s by default). Nothing before ``t_first`` ever counts
  as a detection; the delay is the first such start minus ``t_first``.
- Every other alert start is a *false alarm*: anywhere in a clean run (a clean
  twin, a clean maneuver, a clean mission), and outside the window in an
  attacked run. Its exposure is the run's simulated time minus the window.

Figures per detector: ADR (detected / attacked runs whose attack fired) with a
Clopper-Pearson 95 % interval; delay median and p90 (linear interpolation);
FPR = clean maneuvers with at least one false alarm / clean maneuvers, with its
interval; false alarms per vehicle-hour over all exposure, with the exact
one-sided 95 % Poisson upper limit ``0.5 * chi2.ppf(0.95, 2k + 2) / hours``
(for ``k = 0`` that is 3.0 / hours, the "rule of three").
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy.stats import beta, chi2

DEFAULT_DETECT_WITHIN_S = 5.0
#: One-sided confidence of the false-alarm upper limit.
FA_UPPER_CONFIDENCE = 0.95
#: Two-sided confidence of the ADR and FPR intervals.
RATE_CONFIDENCE = 0.95

RunKind = Literal["attacked", "clean_maneuver", "clean_mission"]
RUN_KINDS: tuple[RunKind, ...] = ("attacked", "clean_maneuver", "clean_mission")


@dataclass(frozen=True)
class Rule:
    detect_within_s: float = DEFAULT_DETECT_WITHIN_S

    def __post_init__(self) -> None:
        if not (math.isfinite(self.detect_within_s) and self.detect_within_s >= 0.0):
            raise ValueError("detect_within_s must be finite and >= 0")

    def statement(self) -> str:
        w = f"{self.detect_within_s:g}"
        return (f"An attacked maneuver counts as detected by a detector only when one of its firing alerts for that "
                f"vehicle starts (is first raised, on the simulation clock) between the first attacked command and "
                f"{w} s after the last one; the delay is that start minus the first attacked command. Every other "
                f"alert start is a false alarm: anywhere on a clean twin, clean maneuver or clean mission, and "
                f"outside that window on an attacked run. Alerts are counted once per fingerprint. Attacks whose "
                f"trigger never fired are reported and left out of the ADR. ADR and FPR carry Clopper-Pearson 95 % "
                f"intervals; false alarms per vehicle-hour carry the exact one-sided 95 % Poisson upper limit "
                f"0.5*chi2.ppf(0.95, 2k+2)/hours over all exposure (clean runs plus attacked runs outside the "
                f"window).")


@dataclass(frozen=True)
class Run:
    """One run seen by one detector."""

    kind: RunKind
    #: start times (s, simulation clock) of the detector's distinct firing alerts
    starts: tuple[float, ...]
    #: simulated duration of the run, s (its exposure)
    duration_s: float
    #: first and last attacked command (attacked runs whose attack fired), else None
    attack: tuple[float, float] | None = None
    #: free-form grouping labels (spec, config, maneuver, ...)
    tags: tuple[tuple[str, str], ...] = ()

    def tag(self, name: str) -> str | None:
        return dict(self.tags).get(name)


@dataclass(frozen=True)
class Outcome:
    run: Run
    detected: bool
    delay_s: float | None
    false_alarms: int
    exposure_s: float


def score(run: Run, rule: Rule) -> Outcome:
    """Apply the rule to one run."""
    if run.attack is None:  # a clean run, or an attack whose trigger never fired: all of it is exposure
        return Outcome(run, False, None, len(run.starts), run.duration_s)
    lo, last = run.attack
    hi = last + rule.detect_within_s
    inside = sorted(s for s in run.starts if lo <= s <= hi)
    window = max(0.0, min(hi, run.duration_s) - lo)
    return Outcome(run, bool(inside), round(inside[0] - lo, 6) if inside else None, len(run.starts) - len(inside),
                   max(0.0, run.duration_s - window))


def clopper_pearson(k: int, n: int, confidence: float = RATE_CONFIDENCE) -> tuple[float, float] | None:
    """Exact two-sided binomial interval of ``k / n`` (None when ``n == 0``)."""
    if n <= 0:
        return None
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2.0, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1.0 - a / 2.0, k + 1, n - k))
    return lo, hi


def poisson_upper(k: int, confidence: float = FA_UPPER_CONFIDENCE) -> float:
    """Exact one-sided upper limit of a Poisson mean after observing ``k`` events."""
    return 0.5 * float(chi2.ppf(confidence, 2 * k + 2))


def quantile(xs: Sequence[float], q: float) -> float | None:
    return float(np.quantile(np.asarray(xs, dtype=float), q)) if xs else None


def _rate(k: int, n: int) -> dict[str, Any]:
    ci = clopper_pearson(k, n)
    return {"k": k, "n": n, "rate": (k / n) if n else None, "ci95": list(ci) if ci else None}


def summarize(outcomes: Iterable[Outcome], extra_exposure: Iterable[Outcome] = ()) -> dict[str, Any]:
    """ADR, delays, FPR and false alarms per vehicle-hour of one detector over ``outcomes``.

    ``extra_exposure`` only adds false alarms and exposure (e.g. attacked runs outside the sets whose
    ADR is reported: their alerts outside the window are false alarms all the same).
    """
    outs = list(outcomes)
    extra = list(extra_exposure)
    attacked = [o for o in outs if o.run.kind == "attacked" and o.run.attack is not None]
    not_fired = [o for o in outs if o.run.kind == "attacked" and o.run.attack is None]
    maneuvers = [o for o in outs if o.run.kind == "clean_maneuver"]
    delays = [o.delay_s for o in attacked if o.delay_s is not None]
    exposure: dict[str, dict[str, float]] = {}
    for kind in RUN_KINDS:
        rows = [o for o in (*outs, *extra) if o.run.kind == kind]
        exposure[kind] = {"runs": len(rows), "false_alarms": sum(o.false_alarms for o in rows),
                          "hours": sum(o.exposure_s for o in rows) / 3600.0}
    k = sum(o.false_alarms for o in (*outs, *extra))
    hours = sum(o.exposure_s for o in (*outs, *extra)) / 3600.0
    k_clean = sum(exposure[c]["false_alarms"] for c in ("clean_maneuver", "clean_mission"))
    h_clean = sum(exposure[c]["hours"] for c in ("clean_maneuver", "clean_mission"))
    adr = _rate(sum(1 for o in attacked if o.detected), len(attacked))
    fpr = _rate(sum(1 for o in maneuvers if o.false_alarms), len(maneuvers))
    return {
        "adr": adr["rate"], "adr_ci95": adr["ci95"], "detected": adr["k"], "attacked": adr["n"],
        "attacks_not_triggered": len(not_fired),
        "delay_s": {"median": quantile(delays, 0.5), "p90": quantile(delays, 0.9), "n": len(delays)},
        "fpr": fpr["rate"], "fpr_ci95": fpr["ci95"], "clean_maneuvers_alarmed": fpr["k"], "clean_maneuvers": fpr["n"],
        "false_alarms": k, "exposure_hours": hours,
        "false_alarms_per_vehicle_hour": (k / hours) if hours > 0 else None,
        "false_alarms_per_vehicle_hour_upper95": (poisson_upper(k) / hours) if hours > 0 else None,
        "exposure": exposure,
        # the classic figure: clean runs only (attacked runs' alerts outside their windows left out)
        "clean_only": {"false_alarms": int(k_clean), "hours": h_clean,
                       "per_vehicle_hour": (k_clean / h_clean) if h_clean > 0 else None,
                       "per_vehicle_hour_upper95": (poisson_upper(int(k_clean)) / h_clean) if h_clean > 0 else None},
    }


#: ``--detect-within`` values of the sensitivity table (the chosen one is added).
SENSITIVITY_S = (1.0, 2.0, 5.0, 10.0, 20.0)


def sensitivity(score_with: Callable[[Rule], dict[str, tuple[list[Outcome], list[Outcome]]]], chosen: Rule
                ) -> list[dict[str, Any]]:
    """ADR and false alarms per detector under other windows. ``score_with(rule)`` gives, per detector, the
    ``(outcomes, extra_exposure)`` of :func:`summarize` under ``rule``."""
    rows = []
    for w in sorted({*SENSITIVITY_S, chosen.detect_within_s}):
        per = {}
        for fam, (outs, extra) in score_with(Rule(w)).items():
            s = summarize(outs, extra)
            per[fam] = {"adr": s["adr"], "false_alarms": s["false_alarms"],
                        "false_alarms_per_vehicle_hour": s["false_alarms_per_vehicle_hour"]}
        rows.append({"detect_within_s": w, "chosen": w == chosen.detect_within_s, "detectors": per})
    return rows
