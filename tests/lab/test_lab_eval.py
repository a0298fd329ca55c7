"""tod eval's machinery: stored samples replay as the simulated wire, the detector core finds the FDI,
the aggregation counts what it should, and the turn-start gate equals the MITM's trigger."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tod_common.maneuver import TurnStart
from tod_detector.physics_stage import ANCHOR_LEAD_S, GATE_M
from tod_lab import dataset, eval_jobs, eval_metrics, eval_replay, evaluate, maneuvers, paper_protocol
from tod_lab.scoring import Rule, poisson_upper
from tod_lab.simulate import simulate
from tod_mitm_proxy.attacks import AttackSpec, Trigger, apply_to_series


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("evaldata")
    dataset.generate(out, seed=5, counts={"lt": 1, "rt": 1, "ut": 1}, configs=["ev4"],
                     test_counts={"lt": 2, "rt": 2, "ut": 2}, attacks_per_set=2, plant="spread", soak_hours=SOAK_H)
    return out


#: four clean soak missions on ev4 (a fleet of four vans in one city)
SOAK_H = 0.15


def test_stored_samples_replay_as_the_simulated_wire(data_dir: Path) -> None:
    ds = dataset.load(data_dir)
    rebuilt = eval_replay.trace_from_dataset(ds, "ev4", "fdi2-stealth", 1)
    sim = simulate(ds.spec("ev4", "fdi2-stealth", 1))
    assert len(rebuilt.telemetry) == len(sim.telemetry)
    assert rebuilt.attacked == sim.attacked and any(sim.attacked)
    for a, b in zip(rebuilt.telemetry, sim.telemetry, strict=True):
        assert (a.header.seq, a.header.t_sim, a.echo.seq, len(a.motors)) == (b.header.seq, b.header.t_sim,
                                                                             b.echo.seq, len(b.motors))
        assert a.yaw_rate_radps == pytest.approx(b.yaw_rate_radps, abs=1e-5)
        assert a.echo.steering_wheel_deg == pytest.approx(b.echo.steering_wheel_deg, abs=1e-3)
        assert a.latitude_deg == pytest.approx(b.latitude_deg, abs=1e-8)
    for a, b in zip(rebuilt.sent, sim.sent, strict=True):
        assert a.steering_wheel_deg == pytest.approx(b.steering_wheel_deg, abs=1e-3)


def test_detector_core_finds_the_stealth_fdi_and_spares_the_clean_twin(data_dir: Path) -> None:
    jobs = [j for j in eval_jobs.default_jobs(dataset.load(data_dir), "ev4", soak_hours=0.0)
            if j.split in ("test", "fdi1-stealth", "fdi2-stealth")]
    results = eval_replay.run(jobs, workers=1, progress=False, data=data_dir)
    attacked = [r for r in results if r.job.kind == "attack"]
    assert attacked and all(r.attack_start is not None and r.attack_end is not None for r in attacked)
    assert all(r.attack_end - r.attack_start == pytest.approx(1.9) for r in attacked)  # type: ignore[operator]
    rule = Rule()
    outs = eval_metrics.outcomes(attacked, "combined", rule)
    assert all(o.detected for o in outs), [r.starts for r in attacked]
    delays = [o.delay_s for o in outs]
    assert min(delays) >= 0.0 and float(np.median(delays)) <= 1.0  # type: ignore[type-var, arg-type]
    clean = [r for r in results if r.job.kind == "clean"]
    assert not [r for r in clean if r.starts.get("combined:D")], [r.starts for r in clean]
    rep = eval_metrics.aggregate(results, "ev4", rule)
    assert rep["adr"]["combined"]["D.1"] == 1.0 and rep["fpr"]["combined"] == 0.0
    assert set(rep["table3"]["D"]) == {"lt", "rt", "ut"}
    comb = rep["detectors"]["combined"]
    assert comb["delay_s"]["n"] == comb["attacked"] == len(attacked) and comb["clean_maneuvers"] == len(clean)
    assert set(rep["detectors"]) == {"paper_rule", "residual", "integrity", "route", "combined"}
    assert comb["false_alarms"] == 0 and comb["false_alarms_per_vehicle_hour_upper95"] > 0.0
    assert "5 s after the last" in rep["rule"]["statement"]


def test_the_detector_windows_match_the_training_windows() -> None:
    assert ANCHOR_LEAD_S == maneuvers.PRE_S and GATE_M == maneuvers.GATE_RADIUS_M


@pytest.mark.parametrize("seed", range(5))
def test_turn_start_equals_the_mitm_trigger(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = [round(0.1 * k, 1) for k in range(400)]
    alpha = list(np.cumsum(rng.normal(0.0, 12.0, size=400)))
    probe = AttackSpec(vehicle_id="v", profile="pulse", magnitude_deg=0.0, trigger=Trigger(kind="turn_start"))
    _, active = apply_to_series(probe, t, alpha)
    ts = TurnStart()
    fired = next((k for k, a in enumerate(alpha) if ts.update(a)), -1)
    assert fired == (active.index(True) if True in active else -1)
    assert not math.isnan(alpha[0])


# --- custom attacks -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("maneuver", ["lt", "rt"])
def test_direction_is_applied_by_the_relay_from_the_turn_it_sees(data_dir: Path, maneuver: str) -> None:
    ds = dataset.load(data_dir)
    recs = ds.manifest["samples"]["ev4"]["test"]
    i = next(k for k, r in enumerate(recs) if r["maneuver"] == maneuver)
    base = ds.spec("ev4", "test", i)
    signs = {}
    for direction in ("with", "oppose", "absolute"):
        atk = AttackSpec(vehicle_id="sim-1", profile="pulse", magnitude_deg=150.0, direction=direction,  # type: ignore[arg-type]
                         trigger=Trigger(kind="turn_start", t_sim=recs[i]["gate_t"]))
        tr = simulate(dataclasses.replace(base, attacks=(atk,)))
        ks = [k for k, a in enumerate(tr.attacked) if a]
        assert len(ks) == 20
        turn = math.copysign(1.0, tr.sent[ks[0]].steering_wheel_deg)
        assert turn == maneuvers.turn_sign(maneuver)  # lt steers left (+), rt right (-) at the turn start
        d = {math.copysign(1.0, tr.delivered[k].steering_wheel_deg - tr.sent[k].steering_wheel_deg) for k in ks}
        assert len(d) == 1
        signs[direction] = d.pop() * turn
    assert signs == {"with": 1.0, "oppose": -1.0, "absolute": maneuvers.turn_sign(maneuver)}


def write_specs(path: Path, specs: list[Any]) -> Path:
    path.write_text(json.dumps(specs), encoding="utf-8")
    return path


def test_custom_attacks_report_every_figure(data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                            ) -> None:
    specs = write_specs(tmp_path / "specs.json", [
        {"profile": "pulse", "magnitude_deg": 200, "direction": "oppose", "trigger": {"kind": "turn_start"},
         "stealth": True},
        {"profile": "bias", "magnitude_deg": 60, "direction": "with", "duration_s": 3,
         "trigger": {"kind": "mid_turn"}, "stealth": True},
    ])
    out, rep_dir = tmp_path / "eval.json", tmp_path / "report"
    rc = evaluate.eval_main(["--data", str(data_dir), "--attacks", str(specs), "--per-attack", "3", "--soak-hours",
                             "0", "--jobs", "1", "--json", str(out), "--report", str(rep_dir)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "Rule: An attacked maneuver counts as detected" in printed and "vehicle-hour" in printed
    rep = json.loads(out.read_text(encoding="utf-8"))
    assert [p["maneuver"] for p in rep["maneuvers"]["ev4"]] == ["lt", "rt", "ut"]  # stratified, N = 3
    assert set(rep["by_maneuver"]) == {"lt", "rt", "ut"}
    assert set(rep["detectors"]) == {"paper_rule", "residual", "integrity", "route", "combined"}
    for d in rep["detectors"].values():
        assert {"adr", "adr_ci95", "delay_s", "fpr", "fpr_ci95", "false_alarms_per_vehicle_hour",
                "false_alarms_per_vehicle_hour_upper95", "exposure_hours"} <= set(d)
        assert d["attacked"] == 6 and d["clean_maneuvers"] == 3 and d["delay_s"].keys() >= {"median", "p90"}
    assert rep["detectors"]["integrity"]["adr"] == 0.0  # stealth blinds it
    first = rep["custom"][0]
    assert first["combined"]["adr"] == 1.0 and first["combined"]["delay_s"]["p90"] <= 2.0
    assert set(first["combined"]["by_maneuver"]) == {"lt", "rt", "ut"}
    assert rep["custom"][1]["attack"]["direction"] == "with"
    assert rep["rule"]["detect_within_s"] == 5.0 and rep["selection"]["maneuvers"] == ["lt", "rt", "ut"]
    assert [r["detect_within_s"] for r in rep["sensitivity"] if r["chosen"]] == [5.0]
    assert rep["detectors"]["combined"]["clean_only"]["hours"] > 0.0
    md = (rep_dir / "report.md").read_text(encoding="utf-8")
    assert "## Scoring rule" in md and "5 s after the last one" in md and "vehicle-hours" in md
    assert "Sensitivity to --detect-within" in md and "5 s (chosen)" in md
    assert "| combined |" in md and "pulse 200 deg oppose 2 s turn_start stealth" in md
    for png in ("detectors.png", "delay.png", "maneuvers.png", "custom_adr.png"):
        assert (rep_dir / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png


def test_a_bad_spec_file_names_the_entry_and_the_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    nowhere = tmp_path / "no-data"
    bad = write_specs(tmp_path / "bad.json", [
        {"profile": "pulse", "magnitude_deg": 100},
        {"profile": "pulse", "trigger": {"kind": "sometime"}},
        "pulse",
        {"profile": "freeze", "direction": "oppose"},
    ])
    assert evaluate.eval_main(["--data", str(nowhere), "--attacks", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "entry 1: field 'trigger.kind'" in err and "entry 2: expected an AttackSpec object" in err
    assert "entry 3: field 'direction'" in err and "entry 0" not in err
    assert not nowhere.exists()  # refused before simulating anything
    (tmp_path / "broken.json").write_text('[{"profile": "pulse",}]', encoding="utf-8")
    assert evaluate.eval_main(["--data", str(nowhere), "--attacks", str(tmp_path / "broken.json")]) == 2
    assert "not JSON" in capsys.readouterr().err
    assert evaluate.eval_main(["--data", str(nowhere), "--attacks", str(write_specs(tmp_path / "e.json", []))]) == 2
    assert evaluate.eval_main(["--data", str(nowhere), "--attacks", str(tmp_path / "missing.json")]) == 2
    with pytest.raises(SystemExit) as ei:
        evaluate.eval_main(["--data", str(nowhere), "--maneuvers", "lt,st"])
    assert ei.value.code == 2
    with pytest.raises(SystemExit) as ei:
        evaluate.eval_main(["--data", str(nowhere), "--detect-within", "-1"])
    assert ei.value.code == 2


def test_too_many_maneuvers_per_attack_is_a_clear_error(data_dir: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    specs = write_specs(tmp_path / "s.json", [{"profile": "pulse", "magnitude_deg": 100}])
    assert evaluate.eval_main(["--data", str(data_dir), "--attacks", str(specs), "--per-attack", "9"]) == 2
    assert "held-out maneuvers, the dataset has 2 usable" in capsys.readouterr().err


# --- soak, plant, protocol ------------------------------------------------------------------------------------


def test_the_soak_is_clean_exposure_per_stage_and_driver_profile(data_dir: Path) -> None:
    ds = dataset.load(data_dir)
    assert ds.manifest["plant"] == "spread" and ds.manifest["soak"]["missions"] == 4
    recs = ds.manifest["samples"]["ev4"]["soak"]
    assert [r["spec"]["driver_seed"] for r in recs] == list(dataset.SOAK_MISSION_SEEDS[:4])
    assert all(r["spec"]["plant"] == "spread" and r["batch"] == 0 for r in recs)
    taken = eval_jobs.soak_jobs(ds, SOAK_H)  # whole missions until the hours are reached
    assert 1 <= len(taken) <= 4 and sum(recs[j.index]["sim_s"] for j in taken) >= SOAK_H * 3600 * 0.98
    assert sum(recs[j.index]["sim_s"] for j in taken[:-1]) < SOAK_H * 3600
    assert eval_jobs.soak_jobs(ds, 0.0) == []
    jobs = eval_jobs.soak_jobs(ds, ds.manifest["soak"]["hours"])
    assert [j.kind for j in jobs] == ["soak"] * 4
    results = eval_replay.run(jobs, workers=1, progress=False, data=data_dir)
    assert all(r.kind == "clean_mission" and r.attack_start is None for r in results)
    assert {r.driver for r in results} <= {"calm", "aggressive", "hesitant"} and {r.plant for r in results} == {
        "spread"}
    rep = eval_metrics.aggregate(results, "ev4")
    hours = sum(r.sim_s for r in results) / 3600.0
    assert rep["clean_mission_hours"] == pytest.approx(hours) == pytest.approx(ds.manifest["soak"]["hours"], abs=1e-3)
    clean = rep["clean"]
    assert set(clean["by_stage"]) == {"route", "time_window", "integrity", "physics"}
    assert sum(d["runs"] for d in clean["by_driver"].values()) == 4
    for fa in clean["by_stage"].values():
        assert fa["hours"] == pytest.approx(hours)
        assert fa["upper95"] == pytest.approx(poisson_upper(fa["false_alarms"]) / hours)
    # every kind's starts are the combined detector's starts, split by kind
    for r in results:
        assert sorted(t for ts in r.kind_starts.values() for t in ts) == r.starts.get("combined:D", [])
    names = [t["target"] for t in eval_metrics.targets(rep, "spread", "closed-loop")]
    assert "combined ADR B.1" in names and "false alarms / v-h upper 95 %, physics" in names
    assert any(n.startswith("false alarms / v-h, driver ") for n in names)
    assert eval_metrics.targets(rep, "nominal", "closed-loop") == []


def test_a_dataset_that_does_not_fit_is_refused_with_exit_2(data_dir: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    assert evaluate.eval_main(["--data", str(data_dir), "--plant", "nominal", "--soak-hours", "0"]) == 2
    assert "simulated with plant 'spread', --plant asks 'nominal'" in capsys.readouterr().err
    assert evaluate.eval_main(["--data", str(data_dir), "--soak-hours", "5"]) == 2
    err = capsys.readouterr().err
    assert "clean soak vehicle-hours, --soak-hours asks 5" in err and "tod dataset --out" in err
    old = tmp_path / "old"
    old.mkdir()
    manifest = json.loads((data_dir / "manifest.json").read_text(encoding="utf-8"))
    (old / "manifest.json").write_text(json.dumps({**manifest, "schema": "tod-maneuver-dataset/1"}), encoding="utf-8")
    assert evaluate.eval_main(["--data", str(old)]) == 2
    err = capsys.readouterr().err
    assert "'tod-maneuver-dataset/1'" in err and dataset.SCHEMA in err and "regenerate" in err
    (old / "manifest.json").write_text("{not json", encoding="utf-8")
    assert evaluate.eval_main(["--data", str(old)]) == 2
    assert "unreadable manifest" in capsys.readouterr().err
    specs = write_specs(tmp_path / "s.json", [{"profile": "pulse", "magnitude_deg": 100}])
    assert evaluate.eval_main(["--data", str(data_dir), "--attacks", str(specs), "--protocol", "paper"]) == 2
    for bad in (["--plant", "icy"], ["--protocol", "open"], ["--soak-hours", "-1"], ["--soak-hours", "nan"]):
        with pytest.raises(SystemExit) as ei:
            evaluate.eval_main(["--data", str(data_dir), *bad])
        assert ei.value.code == 2, bad


def test_the_paper_protocol_scores_the_fdi_sets_open_loop(data_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "paper.json"
    assert evaluate.eval_main(["--data", str(data_dir), "--protocol", "paper", "--soak-hours", "0", "--jobs", "1",
                               "--json", str(out)]) == 0
    rep = json.loads(out.read_text(encoding="utf-8"))
    assert rep["setup"]["protocol"] == "paper" and rep["setup"]["plant"] == "spread"
    assert [t["target"].split(" within")[0] for t in rep["targets"]] == [f"paper rule ADR {s}"
                                                                          for s in eval_metrics.SETS]
    assert rep["samples"]["attack"] == 8 and rep["adr"]["combined"]["D.1"] is not None
    # open loop: the attacked runs' operator commands are the clean twin's recording, untouched
    jobs = [j for j in eval_jobs.default_jobs(dataset.load(data_dir), "ev4", 0.0, "paper") if j.kind == "attack"]
    assert jobs and all(j.open_loop for j in jobs)
    ds = dataset.load(data_dir)
    j = jobs[0]
    twin = int(ds.split("ev4", j.split).arrays["twin"][j.index])
    tr = paper_protocol.open_loop_trace(ds, "ev4", j.split, j.index)
    rec = ds.split("ev4", "test").sample("sent", twin)
    assert [round(c.steering_wheel_deg, 3) for c in tr.sent] == [round(float(v), 3) for v in rec[: len(tr.sent), 0]]
