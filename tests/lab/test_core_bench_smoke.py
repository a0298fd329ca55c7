"""`python -m tod_lab.core_bench`: the core's in-process cost per message, the hand-over to it included."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tod_lab import core_bench, fleet_wire


def test_core_bench_prints_the_cost_per_telemetry_sample_command_and_tick(tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    recs = tmp_path / "recs.pickle"
    fleet_wire.save(fleet_wire.record(1, (("pulse", 90.0, False),), seconds=35.0), recs)
    assert core_bench.main(["--recordings", str(recs), "--vehicles", "6", "--ticks", "4", "--repeats", "1",
                            "--json"]) == 0
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(figures) == {"telemetry_us", "command_us", "flush_us_per_tick", "per_msg_us"}
    assert figures["telemetry_us"] > figures["command_us"] > 0 and figures["per_msg_us"] > 0
