"""`tod bench console` end to end on a tiny fleet: the JSON carries every figure (no timing assertion)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tod_lab import bench_console

pytestmark = pytest.mark.e2e


def test_bench_console_writes_every_figure(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "console.json"
    assert bench_console.main(["--vehicles", "3", "--runs", "1", "--alerts", "1", "--json", str(out)]) == 0
    figs = json.loads(out.read_text())
    assert figs["vehicles"] == 3 and figs["runs"] == 1
    fr, sse = figs["first_render_s"], figs["sse_alert_latency_ms"]
    assert len(fr["samples"]) == 1 and fr["median"] > 0 and fr["target"] == 1.0 and isinstance(fr["met"], bool)
    assert len(sse["samples"]) == 1 and sse["target"] == 500.0 and isinstance(sse["met"], bool)
    assert figs["js_errors"]["count"] == 0 and figs["js_errors"]["met"] is True
    assert figs["after_restart"]["works"] is True and figs["after_restart"]["reconnect_s"] > 0
    text = capsys.readouterr().out
    for line in ("first render", "SSE alert delivery", "JavaScript errors", "works after a detector restart"):
        assert line in text
    assert figs["notes"] == []


def test_bench_console_refuses_bad_arguments() -> None:
    with pytest.raises(SystemExit) as exc:
        bench_console.main(["--vehicles", "0"])
    assert exc.value.code == 2
