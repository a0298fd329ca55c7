"""python -m tod_lab.eval_explain: every alarm of stored runs, as tod eval counts them, with its evidence."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tod_detector.features import CONFIG_FEATURE_SET
from tod_lab import dataset, eval_explain, eval_replay


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("explain")
    dataset.generate(out, seed=21, counts={"lt": 0, "rt": 0, "ut": 0}, configs=["ev4"],
                     test_counts={"lt": 1, "rt": 0, "ut": 0}, attacks_per_set=1, plant="spread")
    return out


def test_the_rows_are_the_alert_starts_tod_eval_counts(data_dir: Path) -> None:
    ds = dataset.load(data_dir)
    eval_replay.init_worker(None)
    for split in ("fdi1-stealth", "test"):
        rows = eval_explain.explain_one(str(data_dir), split, "ev4", 0)
        trace = eval_replay.trace_from_dataset(ds, "ev4", split, 0)
        events, _, _ = eval_replay.replay(trace, CONFIG_FEATURE_SET["ev4"], eval_replay._CALIBRATION,  # type: ignore[arg-type]
                                          eval_replay._CLASSIFIERS["D"])
        starts = eval_replay.kind_starts(events, trace.spec.vehicle_id)
        assert sorted((r["kind"], r["t_sim"]) for r in rows) == sorted(
            (k, round(t, 2)) for k, ts in starts.items() for t in ts)
        if split == "fdi1-stealth":  # the stealth pulse: the residual fires inside the attack
            attacked = [c.header.t_sim for c, a in zip(trace.sent, trace.attacked, strict=True) if a]
            hits = [r for r in rows if r["kind"] == "physics.residual"]
            assert hits and attacked[0] <= hits[0]["t_sim"] <= attacked[-1] + 5.0
            assert "peak_score" in hits[0]["evidence"] and hits[0]["driver"] in ("calm", "aggressive", "hesitant")


def test_the_command_writes_every_row_and_refuses_a_missing_dataset(data_dir: Path, tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "alarms.json"
    assert eval_explain.main(["--data", str(data_dir), "--splits", "test,fdi1-stealth", "--jobs", "1",
                              "--json", str(out)]) == 0
    rows = json.loads(out.read_text(encoding="utf-8"))
    assert any(r["kind"] == "physics.residual" and r["split"] == "fdi1-stealth" for r in rows)
    assert f"{len(rows)} alarms" in capsys.readouterr().out
    assert eval_explain.main(["--data", str(tmp_path / "nothing")]) == 2
