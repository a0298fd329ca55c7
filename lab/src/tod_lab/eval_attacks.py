"""The adaptive attacker's benchmark: ``tod eval --adaptive`` (issue 8's targets, measured through the lab).

``tod eval --adaptive`` evaluates the shipped AttackSpec set :data:`ADAPTIVE_FILE` (one spec per
adaptive profile: ``health_spoof``, ``config_spoof``, ``context_forge``, ``replay``, ``drift`` at
30 deg/s, and stealth pulses on the ``accelerator`` and the ``brake``; all stealth on) — or the
``--attacks`` file given with it — on the same held-out maneuvers as ``tod eval --attacks``, once per
authentication mode of the wire (:data:`tod_lab.simulate.AUTH_MODES`): ``insider`` (the MITM holds
the symmetric keys: every command and telemetry sample verifies, only its forged context events do
not) and ``outsider`` (the MITM holds no key: whatever it rewrites fails verification). The clean
twins and the soak are also replayed with authentication ``off`` (the wire before issue 8), the
baseline of "false positives unchanged".

Per profile and mode it reports the ADR (95 % Clopper-Pearson interval) of

- ``combined``: any firing alert of the detector;
- ``physics_ca``: the physics and context-aware stages alone — ``physics.residual``,
  ``physics.turn_signature`` and the route checks (``route.*``). Every integrity check is left out:
  ``integrity.auth_failure`` (authentication), ``integrity.command_mismatch`` / ``stream_gap`` (the
  echo and sequence checks) and ``integrity.unknown_config`` / ``config_change`` (the drivetrain pin,
  reported as ``config``): what is left is what physics and context reveal of an attacker who holds
  the keys;
- ``auth`` (``integrity.auth_failure``), ``config``, and the families of ``tod eval``;

the false positives of the clean twins and the soak per mode (against ``off``), and what
authentication did: forged context events and spoofed health reports delivered, rejected (failed
verification) and alerted (the failure is part of an announced ``integrity.auth_failure``
episode), commands the relay modified that the vehicle refused or executed.

:func:`targets` checks issue 8's targets; the README blocks ``<!-- eval:adaptive:summary -->``,
``<!-- eval:adaptive:clean -->`` and ``<!-- eval:adaptive:targets -->`` (each closed by ``<!-- /eval -->``)
are rendered from the report by ``python -m tod_lab.eval_attacks --json docs/eval/adaptive.json --readme
README.md`` (or :func:`render_readme` from ``docs/eval/``).
"""

from __future__ import annotations

import argparse
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tod_lab.eval_jobs import Job, custom_jobs, spec_label
from tod_lab.eval_metrics import _adr_only, clean_false_alarms, outcomes, rule_json
from tod_lab.eval_replay import DETECTORS, VIEWS, AuthStats, Result, run
from tod_lab.scoring import Rule, summarize
from tod_lab.simulate import AuthMode
from tod_mitm_proxy.attacks import AttackSpec

ADAPTIVE_FILE = Path(__file__).parent / "attacks" / "adaptive.json"
#: The modes the benchmark runs (authentication on), and the baseline of the clean runs' false positives.
MODES: tuple[AuthMode, ...] = ("insider", "outsider")
BASELINE: AuthMode = "off"
#: What is scored per profile (families of tod eval, the views of tod_lab.eval_replay, combined).
SCORED = ("combined", "physics_ca", "auth", "config", *(d for d in DETECTORS if d != "combined"))
#: Issue 8's targets.
COMBINED_ADR_MIN = 0.95
PHYSICS_CA_ADR_MIN = 0.80
#: Insider: the physics and CA stages alone must reach PHYSICS_CA_ADR_MIN on these profiles
#: (``drift`` at >= DRIFT_RATE_MIN_DEG_S).
PHYSICS_TARGET_PROFILES = ("replay", "drift", "health_spoof", "context_forge", "config_spoof")
DRIFT_RATE_MIN_DEG_S = 30.0
#: Where the combined target applies: with authentication on against the MITM it is built to stop, the
#: keyless one (an insider is held to the physics target; its combined ADR is reported).
COMBINED_TARGET_MODES: tuple[AuthMode, ...] = ("outsider",)


def profile_key(spec: AttackSpec) -> str:
    """The profile a spec exercises: its profile, or ``channel <pedal>`` for a pedal attack of a plain profile."""
    if spec.channel != "steering" and spec.profile not in ("health_spoof", "config_spoof", "replay", "context_forge"):
        return f"channel {spec.channel}"
    return spec.profile


def _stats(rows: Sequence[Result]) -> dict[str, int]:
    total = AuthStats()
    for r in rows:
        total.add(r.auth_stats)
    return total.to_json()


def _clean(results: Sequence[Result], rule: Rule) -> dict[str, Any]:
    """The clean twins' and soak's false positives (combined and per family), per the one rule."""
    clean = [r for r in results if r.job.kind in ("clean", "soak")]
    out: dict[str, Any] = {}
    for fam in ("combined", "physics_ca", *(d for d in DETECTORS if d != "combined")):
        s = summarize(outcomes(clean, fam, rule))
        out[fam] = {k: s[k] for k in ("fpr", "fpr_ci95", "clean_maneuvers_alarmed", "clean_maneuvers",
                                      "false_alarms", "exposure_hours", "false_alarms_per_vehicle_hour",
                                      "false_alarms_per_vehicle_hour_upper95")}
    out["by_kind"] = clean_false_alarms(clean)["by_kind"]
    out["runs"] = len(clean)
    return out


def mode_report(results: Sequence[Result], specs: Sequence[AttackSpec], rule: Rule) -> dict[str, Any]:
    """One mode's figures: per profile (pooled over drivetrains, and per drivetrain) and the clean runs."""
    attacked = [r for r in results if r.job.kind == "custom"]
    profiles: list[dict[str, Any]] = []
    for k, spec in enumerate(specs):
        rs = [r for r in attacked if r.job.custom == k]
        row: dict[str, Any] = {"index": k, "profile": profile_key(spec), "label": spec_label(spec),
                               "attack": spec.model_dump(mode="json"), "runs": len(rs),
                               "not_triggered": sum(1 for r in rs if r.attack_start is None),
                               "auth_stats": _stats(rs)}
        for fam in SCORED:
            row[fam] = _adr_only(outcomes(rs, fam, rule))
        row["by_config"] = {c: {fam: _adr_only(outcomes([r for r in rs if r.job.config == c], fam, rule))["adr"]
                                for fam in ("combined", "physics_ca", "auth")}
                            for c in sorted({r.job.config for r in rs})}
        row["alert_kinds"] = _kinds(rs)
        profiles.append(row)
    return {"profiles": profiles, "clean": _clean(results, rule), "auth_stats": _stats(attacked)}


def _kinds(rows: Sequence[Result]) -> dict[str, int]:
    """Runs per alert kind that started an alert inside the scoring window (the evidence of who detected)."""
    out: dict[str, int] = {}
    for r in rows:
        if r.attack_start is None or r.attack_end is None:
            continue
        for kind, ts in r.kind_starts.items():
            if any(r.attack_start <= t <= r.attack_end + 5.0 for t in ts):
                out[kind] = out.get(kind, 0) + 1
    return dict(sorted(out.items()))


def _check(name: str, value: float | None, bound: float, upper: bool = False) -> dict[str, Any]:
    ok = value is not None and not math.isnan(value) and (value <= bound if upper else value >= bound)
    return {"target": name, "value": value, "bound": bound, "kind": "max" if upper else "min", "ok": bool(ok)}


def _drift_fast_enough(spec: dict[str, Any]) -> bool:
    rate = spec.get("max_rate_deg_s")
    return rate is not None and float(rate) >= DRIFT_RATE_MIN_DEG_S


def targets(rep: dict[str, Any]) -> list[dict[str, Any]]:
    """Issue 8's targets checked against an adaptive report (:func:`aggregate`)."""
    out: list[dict[str, Any]] = []
    modes: dict[str, Any] = rep["modes"]
    base = rep["baseline"]["combined"]
    for mode in COMBINED_TARGET_MODES:
        if mode not in modes:
            continue
        for row in modes[mode]["profiles"]:
            out.append(_check(f"{mode}: combined ADR, {row['label']}", row["combined"]["adr"], COMBINED_ADR_MIN))
    for name, m in modes.items():
        c = m["clean"]["combined"]
        out.append(_check(f"{name}: clean false alarms <= auth off ({base['false_alarms']})", c["false_alarms"],
                          base["false_alarms"], upper=True))
        out.append(_check(f"{name}: clean twins alarmed <= auth off ({base['clean_maneuvers_alarmed']})",
                          c["clean_maneuvers_alarmed"], base["clean_maneuvers_alarmed"], upper=True))
    if "insider" in modes:
        for row in modes["insider"]["profiles"]:
            if row["profile"] in PHYSICS_TARGET_PROFILES and (row["profile"] != "drift"
                                                              or _drift_fast_enough(row["attack"])):
                out.append(_check(f"insider: physics and CA stages alone, {row['label']}", row["physics_ca"]["adr"],
                                  PHYSICS_CA_ADR_MIN))
    forged = sum(m["auth_stats"]["forged_context"] for m in modes.values())
    if forged:
        out.append(_check(f"forged context events rejected and alerted ({forged})",
                          sum(m["auth_stats"]["forged_alerted"] for m in modes.values()) / forged, 1.0))
    # health reports without a valid authenticator: the ones an outsider spoofed (an insider's re-signed ones
    # verify; the trust rules then keep them from excusing physics, which the physics target measures)
    unsigned = sum(m["auth_stats"]["health_spoofed"] for name, m in modes.items() if name == "outsider")
    if unsigned:
        out.append(_check(f"spoofed health reports without a valid authenticator rejected and alerted ({unsigned})",
                          sum(m["auth_stats"]["health_alerted"] for name, m in modes.items() if name == "outsider")
                          / unsigned, 1.0))
    return out


def aggregate(by_mode: dict[AuthMode, list[Result]], baseline: list[Result], specs: Sequence[AttackSpec],
              rule: Rule) -> dict[str, Any]:
    rep: dict[str, Any] = {
        "rule": rule_json(rule),
        "definitions": {
            "combined": "any firing alert",
            "physics_ca": "the physics and context-aware stages alone: " + ", ".join(
                sorted(k.value for k in VIEWS["physics_ca"])),
            "auth": "integrity.auth_failure", "config": "integrity.unknown_config, integrity.config_change",
            "rejected": "failed the receiver's verification (not used as data)",
            "alerted": "rejected, and part of an announced integrity.auth_failure episode of the vehicle",
        },
        "modes": {mode: mode_report(rs, specs, rule) for mode, rs in by_mode.items()},
        "baseline": {"auth": str(BASELINE), **_clean(baseline, rule)},
    }
    rep["targets"] = targets(rep)
    return rep


def run_adaptive(ds: Any, specs: list[AttackSpec], *, per_attack: int, maneuvers: Sequence[str], seed: int,
                 soak_hours: float, workers: int, data: Path, rule: Rule,
                 modes: Sequence[AuthMode] = MODES, progress: bool = True,
                 calibration: Path | None = None) -> dict[str, Any]:
    """Every spec on ``per_attack`` held-out maneuvers per drivetrain under each mode, their clean twins and the
    soak under each mode and under ``off``; the report with its targets."""
    jobs = custom_jobs(ds, specs, per_attack, maneuvers, seed, soak_hours)
    by_mode = {mode: run(jobs, workers, progress=progress, data=data, auth=mode, calibration=calibration)
               for mode in modes}
    clean_jobs: list[Job] = [j for j in jobs if j.kind in ("clean", "soak")]
    baseline = run(clean_jobs, workers, progress=progress, data=data, auth=BASELINE, calibration=calibration)
    rep = aggregate(by_mode, baseline, specs, rule)
    rep["selection"] = {"per_attack": per_attack, "maneuvers": list(maneuvers), "seed": seed,
                        "soak_hours": soak_hours}
    return rep


# -- rendering ---------------------------------------------------------------------------------------------------


def _pct(v: float | None) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100.0 * v:.0f}%"


def _ci(d: dict[str, Any]) -> str:
    ci = d.get("adr_ci95")
    return "-" if not ci else f"{100.0 * ci[0]:.0f}-{100.0 * ci[1]:.0f}%"


def _adr(d: dict[str, Any]) -> str:
    return f"{_pct(d['adr'])} ({d['detected']}/{d['attacked']})"


def _share(k: int, n: int) -> str:
    return "-" if n == 0 else f"{k}/{n}"


SUMMARY_COLUMNS = ("profile", "auth", "n", "combined ADR", "combined 95% CI", "physics+CA alone", "physics+CA 95% CI",
                   "auth_failure", "forged context rejected+alerted", "spoofed health rejected+alerted",
                   "commands refused / executed")


def summary_rows(rep: dict[str, Any]) -> list[list[str]]:
    rows: list[list[str]] = []
    for mode, m in rep["modes"].items():
        for p in m["profiles"]:
            a = p["auth_stats"]
            rows.append([p["label"], mode, str(p["runs"] - p["not_triggered"]),
                         _adr(p["combined"]), _ci(p["combined"]), _adr(p["physics_ca"]), _ci(p["physics_ca"]),
                         _pct(p["auth"]["adr"]),
                         _share(a["forged_alerted"], a["forged_context"]),
                         _share(a["health_alerted"], a["health_spoofed"]) if mode == "outsider" else
                         f"verified ({a['health_spoofed']})" if a["health_spoofed"] else "-",
                         f"{a['commands_refused']} / {a['commands_executed']}"])
    return rows


CLEAN_COLUMNS = ("clean runs", "auth", "runs", "vehicle-hours", "twins alarmed", "false alarms", "FA / v-h",
                 "FA / v-h upper 95%")


def clean_rows(rep: dict[str, Any]) -> list[list[str]]:
    out = []
    for mode, c in [(BASELINE, rep["baseline"]), *((k, m["clean"]) for k, m in rep["modes"].items())]:
        d = c["combined"]
        out.append(["twins + soak, combined", mode, str(c["runs"]), f"{d['exposure_hours']:.2f}",
                    f"{d['clean_maneuvers_alarmed']}/{d['clean_maneuvers']}", str(d["false_alarms"]),
                    "-" if d["false_alarms_per_vehicle_hour"] is None else f"{d['false_alarms_per_vehicle_hour']:.3f}",
                    "-" if d["false_alarms_per_vehicle_hour_upper95"] is None
                    else f"{d['false_alarms_per_vehicle_hour_upper95']:.3f}"])
    return out


def _fmt(v: Any) -> str:
    return "-" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v)


def target_rows(rep: dict[str, Any]) -> list[list[str]]:
    return [[t["target"], _fmt(t["value"]), f"{'>=' if t['kind'] == 'min' else '<='} {_fmt(t['bound'])}",
             "pass" if t["ok"] else "FAIL"] for t in rep["targets"]]


def _md(columns: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns),
            *("| " + " | ".join(c.replace("|", "/") for c in r) + " |" for r in rows)]


def summary_markdown(rep: dict[str, Any]) -> list[str]:
    return _md(SUMMARY_COLUMNS, summary_rows(rep))


def clean_markdown(rep: dict[str, Any]) -> list[str]:
    return _md(CLEAN_COLUMNS, clean_rows(rep))


def targets_markdown(rep: dict[str, Any]) -> list[str]:
    return _md(("target", "value", "bound", "result"), target_rows(rep))


#: The README blocks ``<!-- eval:adaptive:<table> -->`` ... ``<!-- /eval -->`` and their renderers (the same
#: marker syntax as :mod:`tod_lab.eval_report`'s), from ``docs/eval/`` + :data:`README_JSON`.
README_JSON = "adaptive.json"
README_TABLES = {"summary": summary_markdown, "clean": clean_markdown, "targets": targets_markdown}
_BLOCK = re.compile(r"(<!-- eval:adaptive:(\w+) -->\n)(.*?)(<!-- /eval -->)", re.S)


def markdown(rep: dict[str, Any]) -> str:
    """The three tables (per profile and mode, clean runs, targets) as markdown."""
    return "\n".join([*summary_markdown(rep), "", *clean_markdown(rep), "", *targets_markdown(rep)])


def readme_block(rep: dict[str, Any], table: str = "summary") -> str:
    """One README block (markers included) rendered from a report."""
    return f"<!-- eval:adaptive:{table} -->\n" + "\n".join(README_TABLES[table](rep)) + "\n<!-- /eval -->"


def render_blocks(text: str, rep: dict[str, Any]) -> str:
    """``text`` with every ``<!-- eval:adaptive:<table> -->`` block re-rendered from ``rep``."""

    def block(m: re.Match[str]) -> str:
        table = m.group(2)
        if table not in README_TABLES:
            raise ValueError(f"unknown README block eval:adaptive:{table}")
        return m.group(1) + "\n".join(README_TABLES[table](rep)) + "\n" + m.group(4)

    return _BLOCK.sub(block, text)


def render_readme(text: str, eval_dir: Path) -> str:
    """``text`` with its adaptive blocks re-rendered from ``eval_dir/adaptive.json`` (unchanged without blocks)."""
    if not _BLOCK.search(text):
        return text
    return render_blocks(text, json.loads((eval_dir / README_JSON).read_text(encoding="utf-8")))


def update_readme(readme: Path, rep: dict[str, Any]) -> bool:
    """Re-render the adaptive blocks of ``readme`` from ``rep``; False when it has none."""
    text = readme.read_text(encoding="utf-8")
    if not _BLOCK.search(text):
        return False
    readme.write_text(render_blocks(text, rep), encoding="utf-8")
    return True


def print_report(rep: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console(width=200)
    for title, cols, rows in (
            ("Adaptive attacker — per profile and authentication mode (stealth on)", SUMMARY_COLUMNS,
             summary_rows(rep)),
            ("Clean twins and soak — false positives per authentication mode", CLEAN_COLUMNS, clean_rows(rep)),
            ("Issue 8 targets", ("target", "value", "bound", "result"), target_rows(rep))):
        t = Table(title=title)
        for c in cols:
            t.add_column(c)
        for r in rows:
            t.add_row(*r)
        con.print(t)
    for mode, m in rep["modes"].items():
        for p in m["profiles"]:
            con.print(f"{mode} {p['label']}: alert kinds in the window (runs): {p['alert_kinds']}")
    con.print(f"Rule: {rep['rule']['statement']}")
    con.print(f"physics_ca = {rep['definitions']['physics_ca']}")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_lab.eval_attacks",
                                description="Render an adaptive-attacker report (tod eval --adaptive --json).")
    p.add_argument("--json", type=Path, required=True, help="the report written by tod eval --adaptive --json")
    p.add_argument("--readme", type=Path,
                   help="re-render its <!-- eval:adaptive:summary|clean|targets --> blocks (else print them)")
    ns = p.parse_args(argv)
    rep = json.loads(ns.json.read_text(encoding="utf-8"))
    if ns.readme is None:
        print("\n\n".join(readme_block(rep, t) for t in README_TABLES))
        return 0
    if not update_readme(ns.readme, rep):
        print(f"{ns.readme}: no <!-- eval:adaptive:... --> block", flush=True)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
