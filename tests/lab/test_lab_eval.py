"""tod eval's machinery: stored samples replay as the simulated wire, the detector core finds the FDI,
the aggregation counts what it should, and the turn-start gate equals the MITM's trigger."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tod_common.maneuver import TurnStart
from tod_detector.physics_stage import ANCHOR_LEAD_S, GATE_M
from tod_lab import dataset, evaluate, maneuvers
from tod_lab.simulate import simulate
from tod_mitm_proxy.attacks import AttackSpec, Trigger, apply_to_series


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("evaldata")
    dataset.generate(out, seed=5, counts={"lt": 1, "rt": 1, "ut": 1}, configs=["ev4"],
                     test_counts={"lt": 2, "rt": 2, "ut": 2}, attacks_per_set=2)
    return out


def test_stored_samples_replay_as_the_simulated_wire(data_dir: Path) -> None:
    ds = dataset.load(data_dir)
    rebuilt = evaluate.trace_from_dataset(ds, "ev4", "fdi2-stealth", 1)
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
    jobs = [j for j in evaluate.default_jobs(data_dir, "ev4", n_missions=0)
            if j.split in ("test", "fdi1-stealth", "fdi2-stealth")]
    results = evaluate.run(jobs, workers=1, progress=False, data=data_dir)
    attacked = [r for r in results if r.job.kind == "attack"]
    assert attacked and all(r.attack_start is not None for r in attacked)
    assert all(r.first.get("combined:D") is not None for r in attacked), [r.first for r in attacked]
    delays = [r.first["combined:D"] - r.attack_start for r in attacked]  # type: ignore[operator]
    assert min(delays) >= 0.0 and float(np.median(delays)) <= 1.0
    clean = [r for r in results if r.job.kind == "clean"]
    assert not [r for r in clean if r.firing.get("combined:D")], [r.firing for r in clean]
    rep = evaluate.aggregate(results, "ev4")
    assert rep["adr"]["combined"]["D.1"] == 1.0 and rep["fpr"]["combined"] == 0.0
    assert set(rep["table3"]["D"]) == {"lt", "rt", "ut"}
    assert rep["delay_s"]["combined"]["n"] == len(attacked)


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
