"""The README's benchmark tables, rendered from the committed benchmark JSON (no figure copied by hand).

``python -m tod_lab.bench_report --readme README.md [--bench docs/bench]`` re-renders every
``<!-- bench:<name>:<table> -->`` ... ``<!-- /bench -->`` block of the README:

- ``bench:fleet:runs``: every run of ``docs/bench/fleet.json`` (``tod bench fleet ... --json docs/bench/fleet.json``
  appends one per call), one row each;
- ``bench:throughput:runs``: ``docs/bench/fleet-throughput.json``, the throughput work's before/after series;
- ``bench:console:summary``: ``docs/bench/console.json`` (``tod bench console --json docs/bench/console.json``);
- ``bench:sizing:table``: how many detector cores a fleet needs, from the per-core capacity the newest detector
  measured in ``docs/bench/fleet.json`` (:func:`sizing_markdown`).

``--readme`` may be given more than once (the deploy guide carries the sizing table too).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tod_lab.eval_report import rewrite_readme

#: README block name -> the benchmark JSON under docs/bench/
README_JSON = {"fleet": "fleet.json", "throughput": "fleet-throughput.json", "console": "console.json",
               "sizing": "fleet.json"}
#: Messages per vehicle per second: one Telemetry and one ControlCommand every 100 ms.
MSGS_PER_VEHICLE_S = 20
#: A detector process is planned at this share of its core (headroom for bursts, missions, the API).
PLANNED_UTILISATION = 0.7
#: Fleets the sizing table plans for.
SIZING_FLEETS = (250, 1_000, 2_000, 10_000)


def _n(v: float | None, fmt: str = "{:,.0f}") -> str:
    return "–" if v is None else fmt.format(v)


def _ms(v: float | None) -> str:
    return "–" if v is None else f"{v * 1000:,.0f} ms"


def _measured(run: dict[str, Any]) -> str:
    """The detector a run measured: the commit its label names (a run of an archived tree says so), else the
    working tree's HEAD at the time."""
    label = str(run.get("label", ""))
    m = re.match(r"detector at (\w+)", label)
    if m:
        return m.group(1)
    step = label.split(":", 1)[0]  # "step 1 499319e near matching: ..." (the throughput series)
    return step if ":" in label else str(run.get("detector_source", {}).get("git_head", "?"))


def fleet_rows(doc: dict[str, Any]) -> list[list[str]]:
    rows = []
    for r in doc["runs"]:
        det, ceil, naive = r.get("detector", {}), r.get("ceiling", {}), r.get("naive", {})
        lag, lat = det.get("lag_s", {}), det.get("alerts", {}).get("latency_s", {})
        load = r.get("machine", {}).get("loadavg_before", [None])[0]
        ratio = r.get("ratios", {}).get("detector_capacity_vs_ceiling")
        rows.append([
            _measured(r), f"{r['vehicles']:,}",
            _n(load, "{:.1f}"), f"{_n(det.get('accepted'))} / {_n(det.get('offered'))}", _n(det.get("lost")),
            f"{_ms(lag.get('p50'))} / {_ms(lag.get('p99'))}", _ms(lat.get("p50")),
            _n(det.get("us_per_msg_cpu")), _n(ceil.get("us_per_msg_cpu")), _n(ratio, "{:.2f}"),
            _n(naive.get("us_per_msg")),
        ])
    return rows


def fleet_markdown(doc: dict[str, Any]) -> list[str]:
    header = ["detector at", "vehicles", "load avg", "accepted / offered", "lost", "lag p50 / p99",
              "attack -> alert p50", "detector µs CPU/msg", "ceiling µs CPU/msg", "capacity / ceiling",
              "naive µs/msg"]
    return _md_table(header, fleet_rows(doc))


def console_markdown(doc: dict[str, Any]) -> list[str]:
    fr, sse, err, rs = doc["first_render_s"], doc["sse_alert_latency_ms"], doc["js_errors"], doc["after_restart"]

    def ok(met: bool) -> str:
        return "met" if met else "MISSED"

    rows = [
        [f"first render, {doc['vehicles']} vehicles (median of {len(fr['samples'])} page loads)",
         _n(fr["median"], "{:.2f} s"), f"<= {fr['target']:g} s", ok(fr["met"])],
        [f"SSE alert delivery, stored -> in the page (median of {len(sse['samples'])})",
         _n(sse["median"], "{:.0f} ms"), f"<= {sse['target']:g} ms", ok(sse["met"])],
        ["JavaScript errors", str(err["count"]), "0", ok(err["met"])],
        ["works after a detector restart",
         "not run" if rs["works"] is None else
         (f"yes, live again {rs['reconnect_s']} s after the restart" if rs["works"] else "no"), "yes", ok(rs["met"])],
    ]
    return _md_table(["figure", "measured", "target", ""], rows)


def capacity(doc: dict[str, Any]) -> dict[str, Any]:
    """The per-core capacity the newest measured detector showed: among the runs of the detector the last run
    measured, the one that handled the most messages per CPU second while losing none (its cost per message
    without the overload's extra work), and the largest fleet it kept up with (0 lost)."""
    runs = doc["runs"]
    newest = _measured(runs[-1])
    mine = [r for r in runs if _measured(r) == newest]
    clean = [r for r in mine if r.get("detector", {}).get("lost") == 0] or mine
    best = max(clean, key=lambda r: r["detector"].get("msgs_per_cpu_s") or 0.0)
    kept_up = max((r["vehicles"] for r in mine if r.get("detector", {}).get("lost") == 0), default=None)
    per_cpu_s = float(best["detector"]["msgs_per_cpu_s"])
    return {"detector": newest, "msgs_per_cpu_s": per_cpu_s, "vehicles_per_core": per_cpu_s / MSGS_PER_VEHICLE_S,
            "from_run_vehicles": best["vehicles"], "loadavg": best.get("machine", {}).get("loadavg_before", [None])[0],
            "kept_up_vehicles": kept_up, "ceiling_us_per_msg": best.get("ceiling", {}).get("us_per_msg_cpu"),
            "rss_mb": best["detector"].get("rss_mb")}


def sizing_markdown(doc: dict[str, Any]) -> list[str]:
    """Detector processes (one core each: a process's ingest is one Python thread) for each planned fleet, at
    :data:`PLANNED_UTILISATION` of the measured per-core capacity."""
    cap = capacity(doc)
    per_shard = int(cap["vehicles_per_core"] * PLANNED_UTILISATION)
    rows = []
    for n in SIZING_FLEETS:
        shards = max(1, -(-n // per_shard))
        rows.append([f"{n:,}", f"{n * MSGS_PER_VEHICLE_S:,}", str(shards), f"{-(-n // shards):,}"])
    lines = [f"Measured per-core capacity of the detector at {cap['detector']}: "
             f"{cap['msgs_per_cpu_s']:,.0f} messages per CPU second = {cap['vehicles_per_core']:,.0f} vehicles "
             "at 10 Hz "
             f"(the {cap['from_run_vehicles']:,}-vehicle run, load average {_n(cap['loadavg'], '{:.1f}')}; the largest "
             f"fleet one process kept up with: {_n(cap['kept_up_vehicles'])} vehicles); planned at "
             f"{PLANNED_UTILISATION:.0%} of a core: **{per_shard:,} vehicles per detector shard**.", "",
             *_md_table(["vehicles", "messages/s", "detector shards (1 core each)", "vehicles per shard"], rows)]
    return lines


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header), *("| " + " | ".join(r) + " |" for r in rows)]


README_TABLES: dict[str, dict[str, Callable[[dict[str, Any]], list[str]]]] = {
    "fleet": {"runs": fleet_markdown}, "throughput": {"runs": fleet_markdown}, "console": {"summary": console_markdown},
    "sizing": {"table": sizing_markdown},
}
_BLOCK = re.compile(r"(<!-- bench:(\w+):(\w+) -->\n)(.*?)(<!-- /bench -->)", re.S)


def render_readme(text: str, bench_dir: Path) -> str:
    """``text`` with every bench block re-rendered from ``bench_dir`` (``ValueError`` for an unknown block)."""

    def block(m: re.Match[str]) -> str:
        name, table = m.group(2), m.group(3)
        if table not in README_TABLES.get(name, {}):
            raise ValueError(f"unknown README block bench:{name}:{table}")
        doc = json.loads((bench_dir / README_JSON[name]).read_text(encoding="utf-8"))
        return m.group(1) + "\n".join(README_TABLES[name][table](doc)) + "\n" + m.group(5)

    return _BLOCK.sub(block, text)


def main(argv: list[str] | None = None) -> int:
    """``python -m tod_lab.bench_report --readme README.md [--bench docs/bench]``: re-render the README's tables."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m tod_lab.bench_report", description=main.__doc__)
    p.add_argument("--readme", type=Path, action="append", help="a Markdown file with bench blocks (repeatable; "
                   "default README.md)")
    p.add_argument("--bench", type=Path, default=Path("docs/bench"))
    a = p.parse_args(argv)
    rc = 0
    for path in a.readme or [Path("README.md")]:
        rc = max(rc, rewrite_readme(path, lambda t: render_readme(t, a.bench), _BLOCK,
                                    f"benchmark tables rendered from {a.bench}"))
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
