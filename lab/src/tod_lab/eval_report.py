"""``tod eval`` output: console tables, ``report.md`` and its PNG plots, for both evaluation paths.

Everything printed comes from the report dict that ``--json`` writes, so the
console, the markdown and the JSON carry the same figures.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tod_detector.turn_model import CLASSES
from tod_lab.eval_metrics import PAPER_ADR, PAPER_LSTM_TABLE3, outcomes
from tod_lab.eval_replay import DETECTORS, Result
from tod_lab.scoring import FA_UPPER_CONFIDENCE, Rule

DETECTOR_NAMES = {"paper_rule": "paper rule (turn signature)", "residual": "residual", "integrity": "integrity",
                  "route": "route checks", "combined": "combined"}
SUMMARY_COLUMNS = ("detector", "ADR", "ADR 95% CI", "delay median s", "delay p90 s", "FPR clean",
                   "false alarms", "FA / vehicle-hour", f"FA / v-h upper {FA_UPPER_CONFIDENCE:.0%}",
                   f"clean runs only: FA / v-h (upper {FA_UPPER_CONFIDENCE:.0%})")


def _fmt(v: float | None, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _pct(v: float | None) -> str:
    return "-" if v is None or v != v else f"{v:.0%}"


def _ci(ci: list[float] | None) -> str:
    return "-" if ci is None else f"{ci[0]:.0%}-{ci[1]:.0%}"


def summary_rows(rep: dict[str, Any]) -> list[list[str]]:
    rows = []
    for fam in DETECTORS:
        d = rep["detectors"][fam]
        c = d["clean_only"]
        rows.append([DETECTOR_NAMES[fam], f"{_pct(d['adr'])} ({d['detected']}/{d['attacked']})", _ci(d["adr_ci95"]),
                     _fmt(d["delay_s"]["median"]), _fmt(d["delay_s"]["p90"]),
                     f"{_pct(d['fpr'])} ({d['clean_maneuvers_alarmed']}/{d['clean_maneuvers']})",
                     str(d["false_alarms"]), _fmt(d["false_alarms_per_vehicle_hour"]),
                     _fmt(d["false_alarms_per_vehicle_hour_upper95"]),
                     f"{_fmt(c['per_vehicle_hour'])} ({_fmt(c['per_vehicle_hour_upper95'])})"])
    return rows


def sensitivity_rows(rep: dict[str, Any]) -> list[list[str]]:
    rows = []
    for row in rep["sensitivity"]:
        w = f"{row['detect_within_s']:g} s" + (" (chosen)" if row["chosen"] else "")
        rows.append([w, *(f"{_pct(row['detectors'][f]['adr'])} / {row['detectors'][f]['false_alarms']}"
                          for f in DETECTORS)])
    return rows


SENSITIVITY_TITLE = "Sensitivity to --detect-within: ADR / false alarms per detector"


def exposure_text(rep: dict[str, Any]) -> str:
    e = rep["detectors"]["combined"]["exposure"]
    d = rep["detectors"]["combined"]
    names = {"clean_mission": "clean missions", "clean_maneuver": "clean maneuvers",
             "attacked": "attacked runs outside their windows"}
    parts = [f"{names[k]} {v['hours']:.3f} h ({v['runs']} runs, {int(v['false_alarms'])} false alarms of the "
             f"combined detector)" for k, v in e.items() if v["runs"]]
    nt = d["attacks_not_triggered"]
    return (f"Exposure {rep['exposure_hours']:.3f} vehicle-hours: " + ", ".join(parts) + "."
            + (f" {nt} attacked run(s) whose trigger never fired are left out of the ADR." if nt else ""))


CLEAN_COLUMNS = ("clean runs", "vehicle-hours", "false alarms", "FA / vehicle-hour",
                 f"FA / v-h upper {FA_UPPER_CONFIDENCE:.0%}")
CLEAN_TITLE = "False alarms of the clean runs (held-out maneuvers and soak missions), per stage and driver profile"
TARGETS_TITLE = "Targets"


def clean_rows(rep: dict[str, Any]) -> list[list[str]]:
    """Per stage, then per driver profile: hours, false alarms, rate and its upper bound."""
    c = rep["clean"]
    rows = [[f"stage {name}", f"{fa['hours']:.2f}", str(fa["false_alarms"]), _fmt(fa["per_vehicle_hour"], 3),
             _fmt(fa["upper95"], 3)] for name, fa in c["by_stage"].items()]
    rows += [[f"driver {name} ({fa['runs']} runs)", f"{fa['hours']:.2f}", str(fa["false_alarms"]),
              _fmt(fa["per_vehicle_hour"], 3), _fmt(fa["upper95"], 3)] for name, fa in c["by_driver"].items()]
    return rows


def target_rows(rep: dict[str, Any]) -> list[list[str]]:
    def val(v: float | None) -> str:
        return "-" if v is None else f"{v:.3g}"

    return [[t["target"], val(t["value"]), f"{'<=' if t['kind'] == 'max' else '>='} {t['bound']:g}",
             "pass" if t["ok"] else "FAIL"] for t in rep.get("targets", [])]


EVIDENCE_COLUMNS = ("set", "attacked runs", "classified as another maneuver", "margin median (p90, max)",
                    "clean runs", "clean: another maneuver", "clean margin median (p90, max)")
EVIDENCE_TITLE = ("The paper rule's evidence: its turn verdict on the attacked windows and on the clean ones of the "
                  "same drivetrain (margin = max other log P - log P(expected); the rule fires when it is > 0)")


def evidence_rows(rep: dict[str, Any]) -> list[list[str]]:
    def m(e: dict[str, Any]) -> str:
        return f"{_fmt(e['margin_median'], 1)} ({_fmt(e['margin_p90'], 1)}, {_fmt(e['margin_max'], 1)})"

    return [[s, str(e["attacked"]["runs"]), str(e["attacked"]["classified_other"]), m(e["attacked"]),
             str(e["clean"]["runs"]), str(e["clean"]["classified_other"]), m(e["clean"])]
            for s, e in rep.get("paper_rule_evidence", {}).items()]


def evidence_markdown(rep: dict[str, Any]) -> list[str]:
    return _md_table(EVIDENCE_COLUMNS, evidence_rows(rep))


def clean_markdown(rep: dict[str, Any]) -> list[str]:
    return _md_table(CLEAN_COLUMNS, clean_rows(rep))


def targets_markdown(rep: dict[str, Any]) -> list[str]:
    return _md_table(["target", "value", "bound", "result"], target_rows(rep))


def _rich_table(title: str, columns: tuple[str, ...] | list[str], rows: list[list[str]]) -> Any:
    from rich.table import Table

    t = Table(title=title)
    for col in columns:
        t.add_column(col)
    for row in rows:
        t.add_row(*row)
    return t


def _console() -> Any:
    from rich.console import Console

    con = Console()
    if not con.is_terminal:
        con = Console(width=max(con.width, 160))
    return con


def _summary_table(rep: dict[str, Any], title: str) -> Any:
    return _rich_table(title, SUMMARY_COLUMNS, summary_rows(rep))


def _sensitivity_table(rep: dict[str, Any]) -> Any:
    return _rich_table(SENSITIVITY_TITLE, ["detect within", *(DETECTOR_NAMES[f] for f in DETECTORS)],
                       sensitivity_rows(rep))


def print_tables(rep: dict[str, Any]) -> None:
    from rich.table import Table

    con = _console()
    t3 = Table(title="Table 3 — LSTM turn classification on clean held-out maneuvers (paper's LSTM in brackets)")
    for col in ("set", "class", "accuracy", "precision", "recall", "F1", "n"):
        t3.add_column(col)
    for letter, per in rep["table3"].items():
        for c, m in per.items():
            p = PAPER_LSTM_TABLE3[c]
            t3.add_row(letter, c, *(f"{m[k]:.2f} [{p[k]:.2f}]" for k in ("accuracy", "precision", "recall", "f1")),
                       str(int(m["n"])))
    con.print(t3)
    t5 = Table(title=f"Table 5 — anomaly detection rate (ADR) per test set, stealth on for B-D, "
                     f"detection within {rep['rule']['detect_within_s']:g} s of the attack")
    t5.add_column("detector")
    sets = list(PAPER_ADR)
    for s in sets:
        t5.add_column(s)
    t5.add_row("paper (MATLAB)", *(f"{PAPER_ADR[s]:.0%}" for s in sets))
    for fam in DETECTORS:
        t5.add_row(f"ours: {fam}", *(_pct(rep["adr"][fam].get(s)) for s in sets))
    for fam in ("paper_rule", "combined"):
        t5.add_row(f"ours: {fam}, stealth off", *(_pct(rep["adr"]["stealth_off"][fam].get(s)) for s in sets))
    con.print(t5)
    con.print(_summary_table(rep, "Per detector — ADR and delays over the B-D stealth sets, FPR on the clean held-out "
                                  "maneuvers, false alarms over all exposure"))
    con.print(_sensitivity_table(rep))
    con.print(_rich_table(CLEAN_TITLE, CLEAN_COLUMNS, clean_rows(rep)))
    auc = ", ".join(f"{f} {_fmt(rep['roc_auc'][f], 3)}" for f in DETECTORS)
    con.print(f"ROC AUC (run-level scores, B-D stealth vs clean, no time window): {auc}")
    con.print(exposure_text(rep))
    if rep.get("targets"):
        setup = rep.get("setup", {})
        con.print(_rich_table(f"{TARGETS_TITLE} (plant {setup.get('plant')}, protocol {setup.get('protocol')})",
                              ["target", "value", "bound", "result"], target_rows(rep)))
    con.print(f"Rule: {rep['rule']['statement']}")
    con.print(f"samples: {rep['samples']}")


def print_custom(rep: dict[str, Any]) -> None:
    from rich.table import Table

    con = _console()
    t = Table(title="Custom attacks — ADR per attack and configuration (and per maneuver, combined)")
    for col in ("#", "attack", "config", "n", *(DETECTOR_NAMES[f] for f in DETECTORS), "combined lt/rt/ut",
                "delay median / p90 s", "FA outside window"):
        t.add_column(col)
    for row in rep["custom"]:
        c = row["combined"]
        bm = "/".join(_pct(c["by_maneuver"].get(m)) for m in CLASSES)
        t.add_row(str(row["index"]), row["label"], row["config"], str(row["runs"] - row["not_triggered"])
                  + (f" (+{row['not_triggered']} not triggered)" if row["not_triggered"] else ""),
                  *(_pct(row[f]["adr"]) for f in DETECTORS), bm,
                  f"{_fmt(c['delay_s']['median'])} / {_fmt(c['delay_s']['p90'])}", str(c["false_alarms"]))
    con.print(t)
    tm = Table(title="Custom attacks — ADR per maneuver (all attacks pooled)")
    tm.add_column("maneuver")
    for f in DETECTORS:
        tm.add_column(DETECTOR_NAMES[f])
    for m, per in rep["by_maneuver"].items():
        tm.add_row(f"{m} (n={per['combined']['attacked']})", *(_pct(per[f]["adr"]) for f in DETECTORS))
    con.print(tm)
    con.print(_summary_table(rep, "Per detector — all custom attacks pooled, FPR on their clean twins, false alarms "
                                  "over all exposure"))
    con.print(_sensitivity_table(rep))
    con.print(_rich_table(CLEAN_TITLE, CLEAN_COLUMNS, clean_rows(rep)))
    con.print(exposure_text(rep))
    picked = {c: _maneuver_counts(v) for c, v in rep["maneuvers"].items()}
    con.print(f"Maneuvers per attack and configuration: {picked}")
    con.print(f"Rule: {rep['rule']['statement']}")
    con.print(f"samples: {rep['samples']}")


def _maneuver_counts(picks: list[dict[str, Any]]) -> dict[str, int]:
    return {m: sum(1 for p in picks if p["maneuver"] == m) for m in CLASSES}


# -- markdown and plots --------------------------------------------------------------------------------------


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _md_table(header: list[str] | tuple[str, ...], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header), *("| " + " | ".join(r) + " |" for r in rows)]


def _detectors_png(rep: dict[str, Any], path: Path) -> None:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.8))
    x = np.arange(len(DETECTORS))
    d = [rep["detectors"][f] for f in DETECTORS]
    adr = [v["adr"] or 0.0 for v in d]
    lo = [v["adr"] - v["adr_ci95"][0] if v["adr_ci95"] else 0.0 for v in d]
    hi = [v["adr_ci95"][1] - v["adr"] if v["adr_ci95"] else 0.0 for v in d]
    a1.bar(x, adr, yerr=[lo, hi], capsize=4, color="tab:blue")
    a1.set_xticks(x, [DETECTOR_NAMES[f].split(" (")[0] for f in DETECTORS], fontsize=8)
    a1.set_ylim(0, 1.05)
    a1.set_ylabel("ADR (95 % CI)")
    a1.set_title(f"detection within {rep['rule']['detect_within_s']:g} s of the attack")
    fa = [v["false_alarms_per_vehicle_hour"] or 0.0 for v in d]
    up = [v["false_alarms_per_vehicle_hour_upper95"] or 0.0 for v in d]
    a2.bar(x - 0.2, fa, 0.4, label="observed", color="tab:red")
    a2.bar(x + 0.2, up, 0.4, label=f"upper {FA_UPPER_CONFIDENCE:.0%} (one-sided)", color="tab:gray")
    a2.set_xticks(x, [DETECTOR_NAMES[f].split(" (")[0] for f in DETECTORS], fontsize=8)
    a2.set_ylabel("false alarms / vehicle-hour")
    a2.set_title(f"exposure {rep['exposure_hours']:.2f} vehicle-hours")
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _delays_png(delays: dict[str, list[float]], path: Path, title: str) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    names = [f for f in DETECTORS if delays.get(f)]
    if names:
        ax.boxplot([delays[f] for f in names], orientation="horizontal", whis=(0, 100))
        ax.set_yticks(range(1, len(names) + 1), [DETECTOR_NAMES[f].split(" (")[0] for f in names])
    ax.set_xlabel("detection delay after the first attacked command, s")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _run_delays(results: list[Result], rep: dict[str, Any], keep: Any) -> dict[str, list[float]]:
    rule = Rule(rep["rule"]["detect_within_s"])
    rs = [r for r in results if keep(r)]
    return {f: [o.delay_s for o in outcomes(rs, f, rule) if o.delay_s is not None] for f in DETECTORS}


def _rule_section(rep: dict[str, Any]) -> list[str]:
    return ["## Scoring rule", "", rep["rule"]["statement"], "", exposure_text(rep), ""]


def table5_markdown(rep: dict[str, Any]) -> list[str]:
    """Table 5 (ADR per test set, the paper's beside ours) as markdown lines, from the eval JSON."""
    sets = list(PAPER_ADR)
    rows = [["paper", *(f"{PAPER_ADR[s]:.0%}" for s in sets)]]
    rows += [[f"ours: {f}", *(_pct(rep["adr"][f].get(s)) for s in sets)] for f in DETECTORS]
    rows += [[f"ours: {f}, stealth off", *(_pct(rep["adr"]["stealth_off"][f].get(s)) for s in sets)]
             for f in ("paper_rule", "combined")]
    return _md_table(["detector", *sets], rows)


def summary_markdown(rep: dict[str, Any]) -> list[str]:
    """The per-detector table (ADR, CI, delays, FPR, false alarms with their bound) as markdown lines."""
    return _md_table(SUMMARY_COLUMNS, summary_rows(rep))


def write_report(rep: dict[str, Any], out: Path, results: list[Result]) -> None:
    plt = _plt()
    out.mkdir(parents=True, exist_ok=True)
    sets = list(PAPER_ADR)
    x = np.arange(len(sets))
    fig, ax = plt.subplots(figsize=(10, 4))
    bars = [("paper", PAPER_ADR), *((f"ours: {f}", rep["adr"][f]) for f in ("paper_rule", "residual", "combined"))]
    for j, (name, vals) in enumerate(bars):
        ax.bar(x + (j - 1.5) * 0.2, [vals.get(s, 0) or 0 for s in sets], 0.2, label=name)
    ax.set_xticks(x, sets)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("ADR")
    ax.legend(fontsize=8)
    ax.set_title(f"ADR per test set (B-D stealth on), detection within {rep['rule']['detect_within_s']:g} s")
    fig.tight_layout()
    fig.savefig(out / "adr.png", dpi=110)
    plt.close(fig)
    physics = {"ev1", "ev2", "ev4"}
    _delays_png(_run_delays(results, rep, lambda r: r.job.kind == "attack" and r.job.config in physics
                            and r.job.split.endswith("stealth")), out / "delay.png",
                "B-D stealth sets, drivetrain models")
    _detectors_png(rep, out / "detectors.png")
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.5))
    clean = [r for r in results if r.job.kind == "clean"]
    for ax, letter in zip(axes, "ABCD", strict=True):
        rs = [r for r in clean if letter in r.verdicts and r.job.label]
        m = np.zeros((3, 3), dtype=int)
        for r in rs:
            m[CLASSES.index(r.job.label or ""), CLASSES.index(r.verdicts[letter][0])] += 1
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
    lines = ["# PCADS evaluation", "", *_rule_section(rep), "## Table 5 — ADR per test set (B–D stealth on)", ""]
    lines += table5_markdown(rep)
    lines += ["", "![ADR](adr.png)", "", "## Per detector", "",
              "ADR and delays over the B–D stealth sets; FPR on the clean held-out maneuvers (every attacked "
              "maneuver's clean twin among them); false alarms over all exposure.", ""]
    lines += summary_markdown(rep)
    lines += ["", f"{SENSITIVITY_TITLE}:", ""]
    lines += _md_table(["detect within", *(DETECTOR_NAMES[f] for f in DETECTORS)], sensitivity_rows(rep))
    auc = ", ".join(f"{f} {_fmt(rep['roc_auc'][f], 3)}" for f in DETECTORS)
    lines += ["", f"ROC AUC (run-level scores, B–D stealth vs clean, no time window): {auc}.", "",
              "![detectors](detectors.png)", "", "![delay](delay.png)", "", "## Table 3 — turn classification", ""]
    t3 = [[letter, c, *(f"{mm[k]:.2f}" for k in ("accuracy", "precision", "recall", "f1"))]
          for letter, per in rep["table3"].items() for c, mm in per.items()]
    lines += _md_table(["set", "class", "accuracy", "precision", "recall", "F1"], t3)
    lines += ["", "![confusion](confusion.png)", "", f"## {CLEAN_TITLE}", ""]
    lines += clean_markdown(rep)
    if rep.get("paper_rule_evidence"):
        lines += ["", f"## {EVIDENCE_TITLE}", ""]
        lines += evidence_markdown(rep)
    if rep.get("targets"):
        lines += ["", f"## {TARGETS_TITLE}", ""]
        lines += targets_markdown(rep)
    lines += [""]
    (out / "report.md").write_text("\n".join(lines), encoding="utf-8")


def write_custom_report(rep: dict[str, Any], out: Path, results: list[Result]) -> None:
    plt = _plt()
    out.mkdir(parents=True, exist_ok=True)
    _detectors_png(rep, out / "detectors.png")
    _delays_png(_run_delays(results, rep, lambda r: r.job.kind == "custom"), out / "delay.png",
                "custom attacks, drivetrain models")
    rows = rep["custom"]
    m = np.array([[r[f]["adr"] if r[f]["adr"] is not None else np.nan for f in DETECTORS] for r in rows]
                 ).reshape(len(rows), len(DETECTORS))
    fig, ax = plt.subplots(figsize=(12, 0.9 + 0.32 * max(1, len(rows))))
    ax.imshow(m, cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            ax.text(j, i, _pct(m[i, j]), ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(DETECTORS)), [DETECTOR_NAMES[f].split(" (")[0] for f in DETECTORS], fontsize=8)
    ax.set_yticks(range(len(rows)), [f"{r['index']} {r['label']} {r['config']}" for r in rows], fontsize=7)
    ax.set_title("ADR per custom attack")
    fig.tight_layout()
    fig.savefig(out / "custom_adr.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 3.6))
    x = np.arange(len(DETECTORS))
    man = list(rep["by_maneuver"])
    for j, mname in enumerate(man):
        ax.bar(x + (j - (len(man) - 1) / 2) * 0.25, [rep["by_maneuver"][mname][f]["adr"] or 0 for f in DETECTORS],
               0.25, label=f"{mname} (n={rep['by_maneuver'][mname]['combined']['attacked']})")
    ax.set_xticks(x, [DETECTOR_NAMES[f].split(" (")[0] for f in DETECTORS], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("ADR")
    ax.legend(fontsize=8)
    ax.set_title("ADR per maneuver, all custom attacks pooled")
    fig.tight_layout()
    fig.savefig(out / "maneuvers.png", dpi=110)
    plt.close(fig)
    sel = rep.get("selection", {})
    picked = {c: _maneuver_counts(v) for c, v in rep["maneuvers"].items()}
    lines = ["# PCADS evaluation — custom attacks", "", *_rule_section(rep),
             f"{rep['samples']['attacks']} attacks, each on the same held-out maneuvers per configuration, drawn "
             f"stratified over {', '.join(sel.get('maneuvers', CLASSES))} with seed {sel.get('seed', 0)}: {picked}. "
             "Their clean twins give the FPR.", "", "## Per detector", ""]
    lines += summary_markdown(rep)
    lines += ["", f"{SENSITIVITY_TITLE}:", ""]
    lines += _md_table(["detect within", *(DETECTOR_NAMES[f] for f in DETECTORS)], sensitivity_rows(rep))
    lines += ["", "![detectors](detectors.png)", "", "![delay](delay.png)", "", "## Per maneuver", ""]
    lines += _md_table(["maneuver", "n", *(DETECTOR_NAMES[f] for f in DETECTORS)],
                       [[mname, str(per["combined"]["attacked"]), *(_pct(per[f]["adr"]) for f in DETECTORS)]
                        for mname, per in rep["by_maneuver"].items()])
    lines += ["", "![maneuvers](maneuvers.png)", "", "## Per attack and configuration", ""]
    table = []
    for r in rows:
        c = r["combined"]
        table.append([str(r["index"]), r["label"], r["config"], str(r["runs"] - r["not_triggered"]),
                      *(_pct(r[f]["adr"]) for f in DETECTORS),
                      "/".join(_pct(c["by_maneuver"].get(mm)) for mm in CLASSES),
                      f"{_fmt(c['delay_s']['median'])} / {_fmt(c['delay_s']['p90'])}", str(c["false_alarms"])])
    lines += _md_table(["#", "attack", "config", "n", *(DETECTOR_NAMES[f] for f in DETECTORS),
                        "combined lt/rt/ut", "delay median / p90 s (combined)", "FA outside window (combined)"],
                       table)
    lines += ["", "![custom ADR](custom_adr.png)", ""]
    (out / "report.md").write_text("\n".join(lines), encoding="utf-8")


# -- the README's evaluation tables, rendered from the committed JSON ------------------------------------------

#: README block name -> (eval JSON under docs/eval/, table renderer)
README_JSON = {"spread": "eval.json", "paper": "paper.json", "adverse": "adverse.json"}
README_TABLES = {"table5": table5_markdown, "summary": summary_markdown, "clean": clean_markdown,
                 "targets": targets_markdown, "evidence": evidence_markdown}
_BLOCK = re.compile(r"(<!-- eval:(\w+):(\w+) -->\n)(.*?)(<!-- /eval -->)", re.S)


def render_readme(text: str, eval_dir: Path) -> str:
    """``text`` with every ``<!-- eval:<json>:<table> -->`` ... ``<!-- /eval -->`` block re-rendered from
    ``eval_dir/<README_JSON[json]>`` (the README's figures are the committed eval JSON, never copied)."""
    cache: dict[str, dict[str, Any]] = {}

    def block(m: re.Match[str]) -> str:
        name, table = m.group(2), m.group(3)
        if name == "adaptive":  # rendered from adaptive.json by tod_lab.eval_attacks below
            return m.group(0)
        if name not in README_JSON or table not in README_TABLES:
            raise ValueError(f"unknown README block eval:{name}:{table}")
        if name not in cache:
            cache[name] = json.loads((eval_dir / README_JSON[name]).read_text(encoding="utf-8"))
        return m.group(1) + "\n".join(README_TABLES[table](cache[name])) + "\n" + m.group(5)

    from tod_lab import eval_attacks

    return eval_attacks.render_readme(_BLOCK.sub(block, text), eval_dir)


def rewrite_readme(readme: Path, render: Callable[[str], str], block: re.Pattern[str], what: str) -> int:
    """Re-render ``readme``'s generated blocks in place and say how many (the edge of both README renderers)."""
    text = readme.read_text(encoding="utf-8")
    new = render(text)
    if new != text:
        readme.write_text(new, encoding="utf-8")
    print(f"{readme}: {len(block.findall(new))} {what}" + ("" if new != text else " (unchanged)"))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m tod_lab.eval_report --readme README.md [--eval docs/eval]``: re-render the README's tables."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m tod_lab.eval_report", description=main.__doc__)
    p.add_argument("--readme", type=Path, default=Path("README.md"))
    p.add_argument("--eval", type=Path, default=Path("docs/eval"))
    a = p.parse_args(argv)
    return rewrite_readme(a.readme, lambda t: render_readme(t, a.eval), _BLOCK,
                          f"evaluation tables rendered from {a.eval}")


if __name__ == "__main__":
    raise SystemExit(main())
