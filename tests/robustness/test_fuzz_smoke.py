"""``tod bench fuzz`` smoke test: a short seeded run through the real decode + core path (issue 11)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tod_cli.main import main as tod
from tod_detector.fuzz import MUTATIONS, fuzz
from tod_proto import codec


def test_a_short_fuzz_run_has_no_internal_error_and_counts_every_rejection() -> None:
    rep = fuzz(2_000, seed=7)
    assert rep.messages == 2_000
    assert sum(rep.internal_errors.values()) == 0, rep.internal_errors
    assert rep.lockouts == 0
    # every message is accounted for: accepted by the core, or rejected with a bounded reason
    assert sum(rep.accepted.values()) + sum(rep.rejected.values()) == rep.messages
    assert set(rep.rejected) <= {*codec.REASONS, "too_many_vehicles"}
    assert {"malformed", "out_of_range", "bad_vehicle_id", "oversized", "non_finite"} <= set(rep.rejected)
    assert {name for name, _ in MUTATIONS} == set(rep.mutations)
    assert sum(rep.alerts.values()) > 0 and rep.accepted["telemetry"] > 0
    again = fuzz(2_000, seed=7)  # deterministic by seed
    assert (again.rejected, again.accepted, again.alerts) == (rep.rejected, rep.accepted, rep.alerts)


def test_tod_bench_fuzz_prints_and_writes_the_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "fuzz.json"
    assert tod(["bench", "fuzz", "--messages", "500", "--seed", "1", "--json", str(out), "--no-progress"]) == 0
    d = json.loads(out.read_text())
    assert d["messages"] == 500 and d["internal_errors"] == 0 and d["seed"] == 1
    assert sum(d["accepted"].values()) + sum(d["rejected"].values()) == 500
    printed = capsys.readouterr().out
    assert "msg/s" in printed and "internal errors" in printed
