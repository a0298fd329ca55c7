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
    # and a changed figure is caught
    doc = json.loads((bench / "console.json").read_text(encoding="utf-8"))
    doc["js_errors"]["count"] = 7
    for file in bench_report.README_JSON.values():
        (tmp_path / file).write_bytes((bench / file).read_bytes())
    (tmp_path / "console.json").write_text(json.dumps(doc), encoding="utf-8")
    assert bench_report.render_readme(readme, tmp_path) != readme
    with pytest.raises(ValueError, match="unknown README block"):
        bench_report.render_readme("<!-- bench:fleet:nope -->\nx\n<!-- /bench -->", tmp_path)
