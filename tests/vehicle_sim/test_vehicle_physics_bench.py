"""The physics benchmark runs and prints one row per fleet size."""

from __future__ import annotations

import pytest

from tod_vehicle_sim import bench


def test_bench_quick_smoke(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench.main(["--quick", "--sizes", "1", "7"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4
    rows = [line.split() for line in lines[2:]]
    assert [r[0] for r in rows] == ["1", "7"]
    assert all(float(r[2]) > 0.0 for r in rows)
