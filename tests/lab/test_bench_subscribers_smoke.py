"""Smoke test of ``python -m tod_lab.bench_subscribers`` (a benchmark: figures printed, never judged by time)."""

from __future__ import annotations

import re

import pytest

from tod_lab import bench_subscribers


def test_bench_subscribers_prints_a_figure_per_mode(capsys: pytest.CaptureFixture[str]) -> None:
    modes = ["wild", "wild+pubs-apart", "wild+puts"]
    assert bench_subscribers.main(["--vehicles", "20", "--messages", "400", "--rounds", "1",
                                   "--modes", ",".join(modes)]) == 0
    out = capsys.readouterr().out
    rows = re.findall(r"round 1 (\S+)\s+\d+ subscribers: received (\d+)/400, ([\d.]+) us CPU per sample", out)
    assert [m for m, _, _ in rows] == modes, out
    assert all(int(n) > 0 and float(us) > 0.0 for _, n, us in rows), out


def test_bench_subscribers_refuses_an_unknown_mode() -> None:
    with pytest.raises(SystemExit):
        bench_subscribers.main(["--modes", "wild,nonsense"])
