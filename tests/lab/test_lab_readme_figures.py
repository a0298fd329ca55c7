"""The README's evaluation tables are the committed eval JSON, rendered: no figure copied by hand."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tod_lab import eval_attacks
from tod_lab.eval_report import README_JSON, render_readme, summary_markdown, table5_markdown

ROOT = Path(__file__).resolve().parents[2]
EVAL = ROOT / "docs/eval"


def test_the_readme_evaluation_tables_equal_the_committed_eval_json() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for name in README_JSON:
        assert f"<!-- eval:{name}:" in readme, f"the README shows no table of docs/eval/{README_JSON[name]}"
    # `python -m tod_lab.eval_report --readme README.md` re-renders them; it must change nothing
    assert render_readme(readme, EVAL) == readme, "README tables differ from docs/eval/*.json: re-render them"


def test_a_drifted_table_is_caught(tmp_path: Path) -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    rep = json.loads((EVAL / "eval.json").read_text(encoding="utf-8"))
    rep["adr"]["combined"]["B.1"] = 0.123
    for file in (*README_JSON.values(), eval_attacks.README_JSON):
        (tmp_path / file).write_bytes((EVAL / file).read_bytes())
    (tmp_path / "eval.json").write_text(json.dumps(rep), encoding="utf-8")
    assert render_readme(readme, tmp_path) != readme
    with pytest.raises(ValueError, match="unknown README block"):
        render_readme("<!-- eval:spread:nope -->\nx\n<!-- /eval -->", tmp_path)


@pytest.mark.parametrize("name", list(README_JSON))
def test_the_committed_reports_are_the_ones_the_json_renders(name: str) -> None:
    rep = json.loads((EVAL / README_JSON[name]).read_text(encoding="utf-8"))
    report = (EVAL / name / "report.md").read_text(encoding="utf-8")
    assert "\n".join(table5_markdown(rep)) in report and "\n".join(summary_markdown(rep)) in report
    assert rep["rule"]["statement"] in report


def test_the_readme_benchmark_tables_equal_the_committed_bench_json(tmp_path: Path) -> None:
    from tod_lab import bench_report

    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    bench = ROOT / "docs/bench"
    for name, tables in bench_report.README_TABLES.items():
        for table in tables:
            assert f"<!-- bench:{name}:{table} -->" in readme, f"the README shows no bench:{name}:{table}"
    # `python -m tod_lab.bench_report --readme README.md` re-renders them; it must change nothing
    assert bench_report.render_readme(readme, bench) == readme, "README tables differ from docs/bench: re-render"
    deploy = (ROOT / "deploy/README.md").read_text(encoding="utf-8")
    assert "<!-- bench:sizing:table -->" in deploy, "the deploy guide shows no sizing table"
    assert bench_report.render_readme(deploy, bench) == deploy, "deploy/README.md's sizing differs: re-render"
    fleet_md = (bench / "fleet.md").read_text(encoding="utf-8")
    assert "<!-- bench:sizing:targets -->" in fleet_md, "docs/bench/fleet.md shows no target table"
    assert bench_report.render_readme(fleet_md, bench) == fleet_md, "docs/bench/fleet.md's targets differ: re-render"
    # and a changed figure is caught
    doc = json.loads((bench / "console.json").read_text(encoding="utf-8"))
    doc["js_errors"]["count"] = 7
    for file in bench_report.README_JSON.values():
        (tmp_path / file).write_bytes((bench / file).read_bytes())
    (tmp_path / "console.json").write_text(json.dumps(doc), encoding="utf-8")
    assert bench_report.render_readme(readme, tmp_path) != readme
    with pytest.raises(ValueError, match="unknown README block"):
        bench_report.render_readme("<!-- bench:fleet:nope -->\nx\n<!-- /bench -->", tmp_path)


def test_sizing_plans_from_the_newest_detectors_best_clean_run() -> None:
    from tod_lab import bench_report

    def run(head: str, n: int, per_cpu_s: float, lost: int) -> dict[str, object]:
        return {"label": "", "vehicles": n, "detector_source": {"git_head": head},
                "detector": {"msgs_per_cpu_s": per_cpu_s, "lost": lost, "rss_mb": 300.0},
                "machine": {"loadavg_before": [1.0]}}

    doc = {"runs": [run("old", 250, 99_000.0, 0), run("new", 250, 4_000.0, 0), run("new", 500, 9_000.0, 5),
                    run("new", 400, 5_000.0, 0)]}
    cap = bench_report.capacity(doc)
    # the old detector's figure and the lossy run's inflated one are not the capacity
    assert cap["detector"] == "new" and cap["msgs_per_cpu_s"] == 5_000.0 and cap["kept_up_vehicles"] == 400
    text = "\n".join(bench_report.sizing_markdown({"fleet.json": doc}))
    # 5,000 msg/CPU-s = 250 vehicles per core, 175 at 70 %: 2,000 vehicles need 12 shards and a spare
    assert "**175 vehicles per detector shard**" in text and "| 2,000 | 40,000 | 13 | 154 (167) | – |" in text
    mem = {"vehicles": 10, "per_vehicle_bytes": 2**20, "rss_mb": {"setup": 100.0, "filled": 110.0}}
    text = "\n".join(bench_report.sizing_markdown({"fleet.json": doc, "memory.json": mem}))
    # the 400-vehicle run's 300 MB less 400 x 1 MiB of state, plus 167 vehicles x 1 MiB
    assert "| 2,000 | 40,000 | 13 | 154 (167) | 67 MB |" in text


def test_the_targets_table_says_met_only_when_the_figure_meets_the_target() -> None:
    from tod_lab import bench_report

    root = ROOT / "docs/bench"
    docs = {f: json.loads((root / f).read_text(encoding="utf-8")) for f in bench_report.SIZING_JSON}
    base = "\n".join(bench_report.targets_markdown(docs))
    assert "| RSS <= 1 GB with 10,000 vehicles tracked |" in base
    mem = dict(docs["memory.json"], rss_mb={**docs["memory.json"]["rss_mb"], "filled": 1500.0})
    worse = "\n".join(bench_report.targets_markdown({**docs, "memory.json": mem}))
    assert "| RSS <= 1 GB with 10,000 vehicles tracked | 1,500 MB | not met |" in worse


def test_the_attack_target_row_uses_the_latency_above_the_detection_delay_when_measured() -> None:
    import copy

    from tod_lab import bench_report

    root = ROOT / "docs/bench"
    docs = {f: json.loads((root / f).read_text(encoding="utf-8")) for f in bench_report.SIZING_JSON}
    fleet = copy.deepcopy(docs["fleet.json"])
    last = fleet["runs"][-1]
    last["detector"]["lost"] = 0
    last["detector"]["alerts"]["latency_s"] = {"p50": 0.2, "p99": 0.45, "max": 0.45}
    for r in fleet["runs"]:  # runs without the split: the wall latency, the delay included, no verdict
        for k in ("detection_delay_s", "latency_over_delay_s"):
            r["detector"].get("alerts", {}).pop(k, None)
    old = "\n".join(bench_report.targets_markdown({**docs, "fleet.json": fleet}))
    assert "| attack -> alert p99 <= 200 ms above the detection delay |" in old
    assert "(detection delay included) | – |" in old
    last["detector"]["alerts"].update(
        detected=4, latency_s={"p50": 0.2, "p99": 0.45, "max": 0.45},
        detection_delay_s={"p50": 0.15, "p99": 0.3, "max": 0.3},
        latency_over_delay_s={"p50": 0.05, "p99": 0.15, "max": 0.15})

    def attack_row(doc: dict[str, object]) -> str:
        text = "\n".join(bench_report.targets_markdown({**docs, "fleet.json": doc}))
        (line,) = [ln for ln in text.splitlines() if ln.startswith("| attack -> alert")]
        return line

    met = attack_row(fleet)
    assert f"p50 50 ms / p99 150 ms above it at {last['vehicles']:,} vehicles (4 attacks; detection delay p50 " \
           "150 ms / p99 300 ms, both together p50 200 ms / p99 450 ms) | met |" in met, met
    last["detector"]["alerts"]["latency_over_delay_s"]["p99"] = 0.25
    assert attack_row(fleet).endswith("| not met |")


def test_the_rest_target_pools_the_requests_of_the_newest_detectors_1000_vehicle_runs() -> None:
    import copy

    from tod_lab import bench_report

    root = ROOT / "docs/bench"
    docs = {f: json.loads((root / f).read_text(encoding="utf-8")) for f in bench_report.SIZING_JSON}
    fleet = copy.deepcopy(docs["fleet.json"])
    run = copy.deepcopy(fleet["runs"][-1])
    run.update(vehicles=1000, label="detector at abc1234")

    def rest_row(*samples: list[float]) -> str:
        runs = []
        for s in samples:
            r = copy.deepcopy(run)
            r["detector"]["rest_alerts_s"] = {"p50": 0.0, "p99": 0.0, "max": 0.0, "requests": len(s), "errors": 0,
                                              "samples": s}
            runs.append(r)
        text = "\n".join(bench_report.targets_markdown({**docs, "fleet.json": {"runs": [*fleet["runs"], *runs]}}))
        (line,) = [ln for ln in text.splitlines() if ln.startswith("| REST /api/v1/alerts")]
        return line

    fast = [0.01] * 99
    # one slow request in 200: the pooled p99 stays below the target (a single run's p99 would be its slowest)
    line = rest_row([*fast, 0.3], [*fast, 0.02])
    assert "over 200 requests in 2 runs (max 300 ms) | met |" in line, line
    assert rest_row([*fast, 0.3], [0.2] * 100).endswith("| not met |")
