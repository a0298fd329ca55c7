"""Physics residual detector on the live loop: stealth pulses are caught, clean missions stay quiet."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from tod_detector.integrity import CommandIntegrity
from tod_detector.residual import GAIN_PRIOR_SD, ResidualCalibration
from tod_detector.vehicle_spec import PRIORS
from tod_lab.calibrate import (
    CAL_DRIVER_SEEDS,
    CAL_MISSION_SEEDS,
    CAL_VEHICLE_IDS,
    GAIN_PRIOR_FLOOR,
    GAIN_PRIOR_MARGIN,
    LogArrays,
    RunData,
    calibrate_main,
    calibration_jobs,
    calibration_sets,
    evaluation_sets,
    evaluation_vehicle_ids,
    fleet_gain_prior,
    identify,
    run_gain,
)
from tod_lab.residual_eval import AttackCase, attack_cases, attack_start, clean_run, run_trace, simulate_attack
from tod_lab.residual_eval import main as residual_eval_main
from tod_lab.simulate import Trace
from tod_vehicle_sim.params import Config, FleetParams, preset
from tod_vehicle_sim.physics import Controls, FleetState, add_sensor_noise, step

CAL = ResidualCalibration.load()


def integrity_episodes(trace: Trace) -> int:
    """Run the detector's command-integrity check over a trace, as the detector does."""
    ci = CommandIntegrity()
    opened = 0
    for i, tlm in enumerate(trace.telemetry):
        if tlm.HasField("echo"):
            e = tlm.echo
            ep = ci.on_echo(tlm.header.t_sim, e.seq, e.steering_wheel_deg, e.accelerator_pct, e.brake_pct)
            opened += ep is not None
        c = trace.sent[i]
        ci.on_sent(c.header.seq, c.steering_wheel_deg, c.accelerator_pct, c.brake_pct)
    return opened


@pytest.mark.parametrize(("config", "point", "magnitude"), [("ev1", 2, 120.0), ("ev4", 2, -200.0),
                                                             ("ev2", 1, 160.0)])
def test_stealth_pulse_is_detected_within_one_second(config: str, point: int, magnitude: float) -> None:
    case = AttackCase(mission_seed=4242, config=config, driver_seed=11, point=point,  # type: ignore[arg-type]
                      magnitude_deg=magnitude, turn_index=1)
    tr = simulate_attack(case)
    t0 = attack_start(tr)
    assert t0 is not None, "the attack never triggered"
    assert sum(tr.attacked) == 20  # 2 s at 10 Hz

    # the stealth rewrite really happened: echo == sent while the executed command differed
    sent = {c.header.seq: c for c in tr.sent}
    delivered = {c.header.seq: c for c in tr.delivered}
    attacked_seqs = {c.header.seq for c, a in zip(tr.delivered, tr.attacked, strict=True) if a}
    echoed = [m for m in tr.telemetry if m.HasField("echo") and m.echo.seq in attacked_seqs]
    assert len(echoed) == 20
    for m in echoed:
        s, d = sent[m.echo.seq], delivered[m.echo.seq]
        assert m.echo.steering_wheel_deg == s.steering_wheel_deg
        assert abs(d.steering_wheel_deg - s.steering_wheel_deg) > 50.0
    assert integrity_episodes(tr) == 0  # the cyber check cannot see it

    res = run_trace(tr, CAL)
    before = [a for a in res.alarms if a < t0]
    after = [a for a in res.alarms if a >= t0]
    assert not before
    assert after and after[0] - t0 <= 1.0


@pytest.mark.parametrize(("config", "mission_seed", "driver_seed"), [("ev1", 501, 5), ("ev4", 502, 6)])
def test_no_alarm_on_a_clean_full_mission(config: str, mission_seed: int, driver_seed: int) -> None:
    tr = clean_run(mission_seed, config, driver_seed)  # type: ignore[arg-type]
    assert tr.completed
    assert {str(i.maneuver) for i in tr.spec.mission.intersections} >= {"lt", "rt", "ut"}
    assert integrity_episodes(tr) == 0
    res = run_trace(tr, CAL)
    assert res.alarms == []
    assert res.cusum.max() < 0.8 * CAL.cusum_h


# -- calibration and evaluation are disjoint; the identification recovers a known plant -----------------------
def _overlap(a: list[range], b: list[range]) -> list[tuple[range, range]]:
    return [(x, y) for x in a for y in b if max(x.start, y.start) < min(x.stop, y.stop)]


def test_calibration_and_evaluation_use_disjoint_vehicles_and_seeds() -> None:
    cal, ev = calibration_sets(), evaluation_sets()
    assert set(cal) == set(ev) == {"mission_seeds", "driver_seeds", "noise_seeds"}
    for key in cal:
        assert _overlap(cal[key], ev[key]) == [], key
    # every seed combination mixes too: a calibration driver seed is never an evaluation noise seed, and so on
    assert _overlap([r for v in cal.values() for r in v if r is not cal["mission_seeds"][0]],
                    [r for k, v in ev.items() if k != "mission_seeds" for r in v]) == []
    assert not set(CAL_VEHICLE_IDS) & evaluation_vehicle_ids()
    # the jobs really draw from the calibration's sets, and the shipped calibration was made of them
    for ms, _cfg, ds, vid, _plant in calibration_jobs(30, seed=3):
        assert ms in CAL_MISSION_SEEDS and ds in CAL_DRIVER_SEEDS and vid in CAL_VEHICLE_IDS
    on = CAL.calibrated_on
    assert all(s in CAL_MISSION_SEEDS for s in on["mission_seeds"])
    assert all(s in CAL_DRIVER_SEEDS for s in on["driver_seeds"])
    assert set(on["vehicle_ids"]) <= set(CAL_VEHICLE_IDS)
    for st in CAL.identification["configs"].values():
        assert all(s in CAL_MISSION_SEEDS for s in st["mission_seeds"])
        assert set(st["vehicle_ids"]) <= set(CAL_VEHICLE_IDS)
    # and evaluation draws from its own (residual_eval's attack and clean missions)
    assert all(c.mission_seed not in CAL_MISSION_SEEDS and c.driver_seed not in CAL_DRIVER_SEEDS
               for c in attack_cases(20, 1, seed=5))


def _weave_log(config: Config, v0: float, accel: float, seconds: float, seed: int) -> LogArrays:
    """The simulator's clean physics driven by a steering weave, logged as the detector sees it."""
    params = FleetParams.from_list([preset(config)])
    state = FleetState.initial(1, v0=v0)
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(1, round(seconds / 0.1) + 1):
        t = round(0.1 * k, 6)
        sw = 200.0 * math.sin(2.0 * math.pi * t / 6.0 + seed) + 60.0 * math.sin(2.0 * math.pi * t / 1.7)
        state, sig = step(params, state, Controls.constant(1, sw, accel, 0.0), 0.1)
        sig = add_sensor_noise(params, sig, rng)
        rows.append((t, sw if k > 1 else math.nan, float(sig.vx_mps[0]), float(sig.yaw_rate[0]), float(sig.ay[0]),
                     *(float(w) for w in sig.wheel_speed_radps[0])))
    a = np.asarray(rows)
    return LogArrays(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5:9])


def test_identification_recovers_the_plant_from_a_wrong_start() -> None:
    """From a data sheet 20-40 % off, the fit finds the (nominal, linear-tyre) plant within a few standard errors."""
    config: Config = "ev4"
    logs = [_weave_log(config, 8.0, 20.0, 40.0, 1), _weave_log(config, 3.0, 8.0, 40.0, 2),
            _weave_log(config, 6.0, 14.0, 40.0, 3)]
    wrong = PRIORS[config].with_values({"steering_ratio": 19.0, "cf_per_mass": 30.0, "cr_per_mass": 70.0,
                                        "iz_per_mass": 3.0, "steer_tau_s": 0.2, "wheel_yaw_gain": 0.9,
                                        "tv_per_mass": 2.0})
    idf = identify(logs, wrong)
    p = preset(config)
    truth = {"steering_ratio": p.steering_ratio, "cf_per_mass": p.cornering_stiffness_front_npr / p.mass_kg,
             "cr_per_mass": p.cornering_stiffness_rear_npr / p.mass_kg, "iz_per_mass": p.yaw_inertia_kgm2 / p.mass_kg,
             "steer_tau_s": p.steer_tau_s, "wheel_yaw_gain": 1.0, "tv_per_mass": p.tv_gain_nm_per_rad / p.mass_kg}
    st = idf.stats
    for name, true in truth.items():
        d = st["params"][name]
        assert abs(d["value"] - true) <= max(4.0 * d["stderr_run_clustered"], 0.01 * true), (name, d, true)
        assert d["prior"] == getattr(wrong, name)
    assert abs(st["params"]["steering_ratio"]["value"] - 16.0) < 0.5
    # the residuals shrink to the sensor noise (yaw 0.002 rad/s, ay 0.05 m/s^2), far below the wrong start's
    assert st["residual_rms"]["yaw"] < 0.004 < 0.02 < st["residual_rms_prior"]["yaw"]
    assert st["residual_rms"]["ay"] < 0.08 and st["samples"] > 3 * 350


@pytest.mark.parametrize("main", [calibrate_main, residual_eval_main])
def test_an_unknown_plant_profile_is_a_clear_usage_error(main: Callable[[list[str]], int],
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--plant", "moon"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--plant" in err and "'moon'" in err and "spread" in err


def _gain_run(config: str, gain: float, learned: float = 1.0, turning: bool = True) -> RunData:
    """A van whose measured yaw is ``gain`` x the model's, predicted with a learned gain ``learned``."""
    t = np.arange(0.0, 60.0, 0.1)
    r_model = 0.3 * np.sin(2.0 * np.pi * t / 12.0) if turning else np.full_like(t, 0.01)
    meas = np.stack([gain * r_model, np.zeros_like(t), gain * r_model], axis=1)
    pred = np.stack([learned * r_model, np.zeros_like(t), learned * r_model], axis=1)
    return RunData(0, config, 0, t, meas, pred, np.zeros_like(t), [], 60.0 / 3600, gain=np.full_like(t, learned))


def test_the_gain_prior_is_measured_on_the_vans_whole_mission_gains() -> None:
    # the van's own gain against the MODEL, whatever gain the predictor had learned on the way
    assert run_gain(_gain_run("ev1", 0.9, learned=0.95)) == pytest.approx(0.9)
    assert run_gain(_gain_run("ev1", 0.9, turning=False)) is None  # no turning: nothing to measure
    gains = [0.96, 1.04, 0.98, 1.02, 1.0, 0.97]
    prior, info = fleet_gain_prior([_gain_run(("ev1", "ev2", "ev4")[i % 3], g) for i, g in enumerate(gains)])
    rms = math.sqrt(np.mean((np.asarray(gains) - 1.0) ** 2))
    assert prior == pytest.approx(GAIN_PRIOR_MARGIN * rms) and info["vans"] == 6
    assert info["by_config"]["ev1"]["vans"] == 2
    tight, _ = fleet_gain_prior([_gain_run("ev2", 1.0 + 0.001 * i) for i in range(5)])
    assert tight == GAIN_PRIOR_FLOOR  # never narrower than the floor
    few, why = fleet_gain_prior([_gain_run("ev2", 0.9), _gain_run("ev2", 1.0, turning=False)])
    assert few == GAIN_PRIOR_SD and why["vans"] == 1  # too few turning vans: the design value


def test_the_shipped_gain_prior_is_the_calibrations_own_measurement() -> None:
    gp = CAL.calibrated_on["gain_prior"]
    assert CAL.gain_prior_sd == pytest.approx(max(GAIN_PRIOR_FLOOR, GAIN_PRIOR_MARGIN * gp["rms_dev"]), rel=1e-3)
    assert gp["vans"] == CAL.calibrated_on["runs"]
