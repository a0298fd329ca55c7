"""The README's benchmark tables, rendered from the committed benchmark JSON (no figure copied by hand).

``python -m tod_lab.bench_report --readme README.md [--bench docs/bench]`` re-renders every
``<!-- bench:<name>:<table> -->`` ... ``<!-- /bench -->`` block of the README:

- ``bench:fleet:runs``: every run of ``docs/bench/fleet.json`` (``tod bench fleet ... --json docs/bench/fleet.json``
  appends one per call), one row each;
- ``bench:throughput:runs``: ``docs/bench/fleet-throughput.json``, the throughput work's before/after series;
- ``bench:console:summary``: ``docs/bench/console.json`` (``tod bench console --json docs/bench/console.json``);
- ``bench:sizing:table``: how many detector cores a fleet needs, from the per-core capacity the newest detector
  measured in ``docs/bench/fleet.json`` (:func:`sizing_markdown`); ``bench:sizing:targets``: issue 9's targets
  against the same runs, ``memory.json`` and ``fleet-shards.json`` (:func:`targets_markdown`).

``--readme`` may be given more than once (the deploy guide carries the sizing table too).
"""

from __future__ import annotations

import json
import re
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tod_lab.bench_fleet import pct
from tod_lab.eval_report import rewrite_readme

#: README block name -> the benchmark JSON under docs/bench/
README_JSON = {"fleet": "fleet.json", "throughput": "fleet-throughput.json", "console": "console.json",
               "sizing": "fleet.json"}
#: The sizing table's inputs (fleet.json is required, the others are used when present).
SIZING_JSON = ("fleet.json", "memory.json", "fleet-shards.json")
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


def measured_detector(run: dict[str, Any]) -> str:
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
            measured_detector(r), f"{r['vehicles']:,}",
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
    without the overload's extra work), and the largest fleet it handled without loss (and that run's lag)."""
    runs = doc["runs"]
    newest = measured_detector(runs[-1])
    mine = [r for r in runs if measured_detector(r) == newest]
    clean = [r for r in mine if r.get("detector", {}).get("lost") == 0] or mine
    best = max(clean, key=lambda r: r["detector"].get("msgs_per_cpu_s") or 0.0)
    lossless = [r for r in mine if r.get("detector", {}).get("lost") == 0]
    kept_up = max(lossless, key=lambda r: r["vehicles"], default=None)
    per_cpu_s = float(best["detector"]["msgs_per_cpu_s"])
    routed = [(r["detector"]["router_cpu_pct"], r["detector"]["throughput_msgs_s"]) for r in mine
              if r.get("detector", {}).get("router_cpu_pct") and r["detector"].get("throughput_msgs_s")]
    # the router's CPU per message it carried to the detector (the generator's publications in, the detector out)
    router_us = min((pct / 100 / rate * 1e6 for pct, rate in routed), default=None)
    return {"detector": newest, "msgs_per_cpu_s": per_cpu_s, "vehicles_per_core": per_cpu_s / MSGS_PER_VEHICLE_S,
            "from_run_vehicles": best["vehicles"], "loadavg": best.get("machine", {}).get("loadavg_before", [None])[0],
            "kept_up_vehicles": kept_up["vehicles"] if kept_up else None,
            "kept_up_lag_p99_s": kept_up["detector"].get("lag_s", {}).get("p99") if kept_up else None,
            "ceiling_us_per_msg": best.get("ceiling", {}).get("us_per_msg_cpu"),
            "rss_mb": best["detector"].get("rss_mb"), "router_us_per_msg": router_us}


def sizing_markdown(docs: dict[str, dict[str, Any]]) -> list[str]:
    """Detector shards for each planned fleet: one core each (a process's ingest is one Python thread), loaded to
    :data:`PLANNED_UTILISATION` of the measured per-core capacity, plus one spare so that the fleet still fits
    when a shard dies and the others take its vehicles over; memory from ``memory.json``, the takeover from
    ``fleet-shards.json``. ``docs``: the JSON of :data:`SIZING_JSON` by file name."""
    cap = capacity(docs["fleet.json"])
    per_shard = int(cap["vehicles_per_core"] * PLANNED_UTILISATION)
    mem = docs.get("memory.json")
    per_vehicle_mb = mem["per_vehicle_bytes"] / 2**20 if mem else None
    # a real shard's RSS (the fleet run's detector process: Zenoh, the API, the models) less its vehicles' state
    base_mb = (cap["rss_mb"] - cap["from_run_vehicles"] * per_vehicle_mb
               if per_vehicle_mb is not None and cap["rss_mb"] else None)
    rows = []
    for n in SIZING_FLEETS:
        shards = max(1, -(-n // per_shard)) + 1
        per = -(-n // (shards - 1))  # what each carries after one died
        ram = "–" if per_vehicle_mb is None or base_mb is None else f"{base_mb + per * per_vehicle_mb:,.0f} MB"
        rows.append([f"{n:,}", f"{n * MSGS_PER_VEHICLE_S:,}", f"{shards}", f"{-(-n // shards):,} ({per:,})", ram])
    lines = [f"Measured per-core capacity of the detector at {cap['detector']}: "
             f"{cap['msgs_per_cpu_s']:,.0f} messages per CPU second = {cap['vehicles_per_core']:,.0f} vehicles "
             f"at 10 Hz (the {cap['from_run_vehicles']:,}-vehicle run of `fleet.json`, load average "
             f"{_n(cap['loadavg'], '{:.1f}')}; the largest fleet one process handled without loss: "
             f"{_n(cap['kept_up_vehicles'])} vehicles, ingest lag p99 {_ms(cap['kept_up_lag_p99_s'])}). "
             f"Planned at {PLANNED_UTILISATION:.0%} of a core: "
             f"**{per_shard:,} vehicles per detector shard**, plus one spare shard.", ""]
    if cap["router_us_per_msg"] is not None:
        lines += [f"Zenoh router: {cap['router_us_per_msg']:,.1f} µs of CPU per message it delivered "
                  f"(`detector.router_cpu_pct` over the detector's throughput): one core routes "
                  f"~{1e6 / cap['router_us_per_msg'] / MSGS_PER_VEHICLE_S:,.0f} vehicles.", ""]
    if mem:
        lines += [f"Memory (`memory.json`, {mem['vehicles']:,} vehicles tracked with missions and filled rings): "
                  f"{mem['rss_mb']['filled']:,.0f} MB RSS, {mem['per_vehicle_bytes'] / 1024:,.0f} KiB per vehicle; "
                  f"a shard's RSS below is the fleet run's detector ({_n(cap['rss_mb'])} MB with "
                  f"{cap['from_run_vehicles']:,} vehicles) scaled by that.", ""]
    shards_doc = docs.get("fleet-shards.json")
    if shards_doc:
        takeovers = [r["shards"]["takeover"]["takeover_s"] for r in shards_doc["runs"]
                     if r.get("shards", {}).get("takeover", {}).get("takeover_s") is not None
                     and not r["shards"].get("lag_hist_s", {}).get("clipped")]
        lost = sum(r["shards"]["alerts"]["lost"] for r in shards_doc["runs"] if "shards" in r)
        if takeovers:
            takeovers.sort()
            lines += [f"Takeover after a shard is killed with SIGKILL (`fleet-shards.json`, the runs whose survivors' "
                      f"lag stayed below 2.5 s): median {takeovers[len(takeovers) // 2]:.2f} s, "
                      f"{takeovers[0]:.2f}-{takeovers[-1]:.2f} s over {len(takeovers)} runs; stored alerts lost in all "
                      f"{len(shards_doc['runs'])} runs: {lost}.", ""]
    lines += _md_table(["vehicles", "messages/s", "detector shards (1 core each, one spare)",
                        "vehicles per shard (after one died)", "RSS per shard after one died"], rows)
    return lines


def _newest_at(doc: dict[str, Any], n: int) -> dict[str, Any] | None:
    runs = doc["runs"]
    newest = measured_detector(runs[-1])
    return next((r for r in reversed(runs) if measured_detector(r) == newest and r["vehicles"] == n), None)


def targets_markdown(docs: dict[str, dict[str, Any]]) -> list[str]:
    """Issue 9's targets against the newest detector's runs (``fleet.json``), ``memory.json`` and
    ``fleet-shards.json``: one row each, measured and whether it is met."""
    fleet = docs["fleet.json"]
    head = measured_detector(fleet["runs"][-1])
    mine = [r for r in fleet["runs"] if measured_detector(r) == head]
    rows: list[list[str]] = []

    def row(target: str, measured: str, met: bool | None) -> None:
        rows.append([target, measured, "–" if met is None else ("met" if met else "not met")])

    r2k = _newest_at(fleet, 2000)
    if r2k:
        d, c = r2k["detector"], r2k.get("ceiling", {})
        p99 = d.get("lag_s", {}).get("p99")
        row("2,000 vehicles on 2 cores: 0 lost, ingest lag p99 <= 100 ms",
            f"{d['lost']:,} lost of {d['offered']:,} offered ({r2k['generator']['published']:,} of "
            f"{r2k['generator']['nominal']:,} published), p99 {_ms(p99)}; the same run's bare ceiling lost "
            f"{_n(c.get('lost'))}, p99 {_ms(c.get('lag_s', {}).get('p99'))}",
            d["lost"] == 0 and p99 is not None and p99 <= 0.1)
    lossless = [r for r in mine if r["detector"].get("lost") == 0 and r["detector"]["alerts"]["latency_s"].get("p99")]
    split = [r for r in lossless if (r["detector"]["alerts"].get("latency_over_delay_s") or {}).get("p99") is not None]
    if split:  # runs that split each attack's latency at the message its alert was raised on (bench_fleet)
        big = max(split, key=lambda r: r["vehicles"])
        a = big["detector"]["alerts"]
        lat, dd, ov = a["latency_s"], a["detection_delay_s"], a["latency_over_delay_s"]
        row("attack -> alert p99 <= 200 ms above the detection delay",
            f"p50 {_ms(ov['p50'])} / p99 {_ms(ov['p99'])} above it at {big['vehicles']:,} vehicles "
            f"({a['detected']} attacks; detection delay p50 {_ms(dd['p50'])} / p99 {_ms(dd['p99'])}, "
            f"both together p50 {_ms(lat['p50'])} / p99 {_ms(lat['p99'])})", ov["p99"] <= 0.2)
    elif lossless:
        big = max(lossless, key=lambda r: r["vehicles"])
        lat = big["detector"]["alerts"]["latency_s"]
        row("attack -> alert p99 <= 200 ms above the detection delay",
            f"p50 {_ms(lat['p50'])} / p99 {_ms(lat['p99'])} at {big['vehicles']:,} vehicles (detection delay "
            "included)", None)
    ratios = [(r["ratios"].get("detector_capacity_vs_ceiling"), r["ratios"].get("detector_capacity_vs_naive"))
              for r in mine if r.get("ratios")]
    vs_ceiling = [a for a, _ in ratios if a is not None]
    vs_naive = [b for _, b in ratios if b is not None]
    # capacity compares where the detector is saturated and the ceiling is not: below, a lightly loaded detector's
    # fixed costs weigh on each message; above, the ceiling's own losses show the machine oversubscribed
    saturated = [r for r in mine if r.get("ratios", {}).get("detector_capacity_vs_ceiling") is not None
                 and r["detector"].get("lost") and r.get("ceiling", {}).get("lost") == 0]
    if saturated:
        sat = sorted(r["ratios"]["detector_capacity_vs_ceiling"] for r in saturated)
        med = statistics.median(sat)
        sizes = ", ".join(sorted({f"{r['vehicles']:,}" for r in saturated}))
        row(">= 50 % of the same run's bare ceiling (capacity per CPU second)",
            f"median {med:.2f} over the {len(sat)} runs where the detector saturated and the ceiling did not "
            f"({sizes} vehicles: {', '.join(f'{v:.2f}' for v in sat)}); every run {min(vs_ceiling):.2f}-"
            f"{max(vs_ceiling):.2f}", med >= 0.5)
    elif vs_ceiling:
        row(">= 50 % of the same run's bare ceiling (capacity per CPU second)",
            f"{min(vs_ceiling):.2f}-{max(vs_ceiling):.2f}", max(vs_ceiling) >= 0.5)
    if vs_naive:
        row(">= 10x the naive per-message baseline", f"{min(vs_naive):.2f}-{max(vs_naive):.2f}x", max(vs_naive) >= 10)
    r1k = _newest_at(fleet, 1000)
    pooled = [v for r in mine if r["vehicles"] == 1000 for v in r["detector"]["rest_alerts_s"].get("samples") or []]
    if pooled:  # a run's ~40 requests make its p99 its slowest one: the newest detector's runs pooled
        n_runs = sum(1 for r in mine if r["vehicles"] == 1000 and r["detector"]["rest_alerts_s"].get("samples"))
        p50, p99 = pct(pooled, 50), pct(pooled, 99)
        row("REST /api/v1/alerts p99 <= 50 ms while ingesting 1,000 vehicles",
            f"p50 {_ms(p50)} / p99 {_ms(p99)} over {len(pooled)} requests in {n_runs} runs "
            f"(max {_ms(max(pooled))})", p99 is not None and p99 <= 0.05)
    elif r1k:
        rest = r1k["detector"]["rest_alerts_s"]
        row("REST /api/v1/alerts p99 <= 50 ms while ingesting 1,000 vehicles",
            f"p50 {_ms(rest['p50'])} / p99 {_ms(rest['p99'])}", rest["p99"] is not None and rest["p99"] <= 0.05)
    mem = docs.get("memory.json")
    if mem:
        row(f"RSS <= 1 GB with {mem['vehicles']:,} vehicles tracked", f"{mem['rss_mb']['filled']:,.0f} MB",
            mem["rss_mb"]["filled"] <= 1024 and mem["vehicles"] >= 10_000)
    sh = docs.get("fleet-shards.json")
    if sh:
        runs = [r["shards"] for r in sh["runs"] if "shards" in r]
        ok = sorted(x["takeover"]["takeover_s"] for x in runs if x["takeover"].get("takeover_s") is not None
                    and not x.get("lag_hist_s", {}).get("clipped"))
        lost = sum(x["alerts"]["lost"] for x in runs)
        if ok:
            row("2 shards: takeover <= 5 s, 0 alerts lost",
                f"median {ok[len(ok) // 2]:.2f} s ({ok[0]:.2f}-{ok[-1]:.2f} s over the {len(ok)} runs whose "
                f"survivors' lag stayed below 2.5 s); {lost} stored alerts lost in {len(runs)} runs",
                ok[len(ok) // 2] <= 5.0 and lost == 0)
    return [f"Issue 9's targets, measured (detector at {head}; `fleet.json`, `memory.json`, `fleet-shards.json`):",
            "", *_md_table(["target", "measured", ""], rows)]


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header), *("| " + " | ".join(r) + " |" for r in rows)]


README_TABLES: dict[str, dict[str, Callable[[dict[str, Any]], list[str]]]] = {
    "fleet": {"runs": fleet_markdown}, "throughput": {"runs": fleet_markdown}, "console": {"summary": console_markdown},
    "sizing": {"table": sizing_markdown, "targets": targets_markdown},
}
_BLOCK = re.compile(r"(<!-- bench:(\w+):(\w+) -->\n)(.*?)(<!-- /bench -->)", re.S)


def render_readme(text: str, bench_dir: Path) -> str:
    """``text`` with every bench block re-rendered from ``bench_dir`` (``ValueError`` for an unknown block)."""

    def block(m: re.Match[str]) -> str:
        name, table = m.group(2), m.group(3)
        if table not in README_TABLES.get(name, {}):
            raise ValueError(f"unknown README block bench:{name}:{table}")
        if name == "sizing":
            doc: dict[str, Any] = {f: json.loads((bench_dir / f).read_text(encoding="utf-8")) for f in SIZING_JSON
                                   if f == "fleet.json" or (bench_dir / f).exists()}
        else:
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
