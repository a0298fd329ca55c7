"""The README's evaluation tables are the committed eval JSON, rendered: no figure copied by hand."""

from __future__ import annotations

import json
from pathlib import Path

from tod_lab.eval_report import summary_markdown, table5_markdown

ROOT = Path(__file__).resolve().parents[2]


def test_the_readme_evaluation_tables_equal_the_committed_eval_json() -> None:
    rep = json.loads((ROOT / "docs/eval/eval.json").read_text(encoding="utf-8"))
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for table in (table5_markdown(rep), summary_markdown(rep)):
        assert "\n".join(table) in readme, "README table differs from docs/eval/eval.json:\n" + "\n".join(table)


def test_the_committed_report_is_the_one_the_json_renders() -> None:
    rep = json.loads((ROOT / "docs/eval/eval.json").read_text(encoding="utf-8"))
    report = (ROOT / "docs/eval/report.md").read_text(encoding="utf-8")
    assert "\n".join(table5_markdown(rep)) in report and "\n".join(summary_markdown(rep)) in report
    assert rep["rule"]["statement"] in report
