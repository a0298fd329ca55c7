"""`python -m tod_lab.ingest_bench`: the in-process ingest cost, and its compiled-against-interpreted comparison."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tod_lab import fleet_wire, ingest_bench


def test_ingest_bench_prints_its_figure_and_the_interpreted_comparison(tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    recs = tmp_path / "recs.pickle"
    fleet_wire.save(fleet_wire.record(1, (("pulse", 90.0, False),), seconds=35.0), recs)
    small = ["--recordings", str(recs), "--vehicles", "6", "--ticks", "3", "--repeats", "1"]
    assert ingest_bench.main([*small, "--json"]) == 0
    figure = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert figure["us_per_msg"] > 0 and figure["runs"] == [figure["us_per_msg"]]

    assert ingest_bench.main([*small, "--against-interpreted", "--rounds", "1"]) == 0
    ab = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(ab["runs"]) == {"other", "this"} and all(len(v) == 1 and v[0] > 0 for v in ab["runs"].values())
    assert ab["ratio"] == round(ab["median"]["this"] / ab["median"]["other"], 3)
