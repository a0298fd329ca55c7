"""Physics residual detector: its own identified single-track model, predictor, score, CUSUM, calibration file."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from tod_detector.residual import (
    CHANNELS,
    DEFAULT_PATH,
    FRICTION_SIGMA,
    GAIN_BOUNDS,
    GAIN_PRIOR_SD,
    MODEL_VERSION,
    NOISE_MAX,
    RESYNC_SAMPLES,
    ChannelSigma,
    Cusum,
    Observation,
    ResidualCalibration,
    ResidualDetector,
    ResidualModel,
    WindowedChiSquare,
)
from tod_detector.vehicle_spec import PRIORS, UNITS, SingleTrackParams, identified_names, predict, wheel_yaw
from tod_vehicle_sim.params import CONFIGS, FleetParams, preset
from tod_vehicle_sim.physics import Controls, FleetState, add_sensor_noise, step

DT = 0.1
CAL = ResidualCalibration.load()


# -- the detector's own model: identified parameters, batch = live predictor ------------------------------
def test_shipped_calibration_carries_identified_models_with_fit_statistics() -> None:
    assert set(CAL.models) == {"ev1", "ev2", "ev4"}
    idf = CAL.identification
    assert "least_squares" in idf["method"]
    for config, params in CAL.models.items():
        assert params.config == config
        st = idf["configs"][config]
        assert set(st["params"]) == set(identified_names(config))
        for name, d in st["params"].items():
            assert d["value"] == pytest.approx(getattr(params, name))
            assert math.isfinite(d["stderr_run_clustered"]) and 0.0 <= d["stderr_run_clustered"] < 0.2 * d["value"]
            assert d["unit"] == UNITS[name]
        assert st["samples"] > 5000 and st["runs"] >= 3 and st["mission_seeds"] and st["vehicle_ids"]
        assert set(st["residual_rms"]) == set(CHANNELS)
        assert 0.0 < st["residual_rms"]["yaw"] < 0.02  # rad/s
        k = st["understeer_gradient"]
        assert k["value"] == pytest.approx(params.understeer_gradient) and 0.0 < k["stderr_run_clustered"] < 1e-3
    assert CAL.models["ev1"].tv_per_mass == 0.0 and CAL.models["ev4"].tv_per_mass > 0.0


def test_the_detector_runs_the_calibrations_models() -> None:
    det = ResidualDetector(CAL)
    det.on_command(0, 90.0, 10.0, 0.0)
    det.on_telemetry(0.1, 0, "ev2", 8.0, 0.0, 0.0, [22.0] * 4)
    assert det.model is not None and det.model.spec is CAL.models["ev2"]
    # a different identified steering ratio gives a different prediction
    ev2 = CAL.models["ev2"]
    slow = {**CAL.models, "ev2": ev2.with_values({"steering_ratio": 2 * ev2.steering_ratio})}
    other = ResidualDetector(CAL, models=slow)
    for d in (det, other):
        for k in range(1, 30):
            d.on_command(k, 90.0, 10.0, 0.0)
            d.on_telemetry(0.1 + 0.1 * k, k - 1, "ev2", 8.0, 0.0, 0.0, [22.0] * 4)
    assert det.model is not None and other.model is not None
    assert det.model.r == pytest.approx(2 * other.model.r, rel=0.1) and det.model.r > 0.1


def test_batch_prediction_equals_the_live_predictor() -> None:
    obs, _ = drive("ev4", weave, v0=6.0, accel=15.0, seconds=20.0, seed=4)
    obs = [dataclasses.replace(o, sent_sw_deg=None) if k in (0, 57) else o for k, o in enumerate(obs)]
    params = CAL.models["ev4"]
    model = ResidualModel(params, CAL)
    live = []
    for o in obs:
        g = model.gain  # the van's learned gain scales the fleet model's outputs (the batch predictor's)
        model.score_one(o)
        r = model.last
        assert r is not None
        live.append((r.yaw_pred / g, r.ay_pred / g, r.delta_pred_rad, r.delta_rate_radps, r.valid, r.wheel_yaw_meas))
    a = np.array(live)
    t = np.array([[o.t_sim for o in obs]])
    sw = np.array([[math.nan if o.sent_sw_deg is None else o.sent_sw_deg for o in obs]])
    vx, yaw = np.array([[o.velocity_mps for o in obs]]), np.array([[o.yaw_rate_radps for o in obs]])
    pr = predict([params], t, sw, vx, yaw)
    wy = wheel_yaw(np.array([[o.wheel_speed_radps for o in obs]]), pr.delta, [params])
    np.testing.assert_allclose(pr.r[0], a[:, 0], atol=1e-12)
    np.testing.assert_allclose(pr.ay[0], a[:, 1], atol=1e-10)
    np.testing.assert_allclose(pr.delta[0], a[:, 2], atol=1e-12)
    np.testing.assert_allclose(pr.rate[0], a[:, 3], atol=1e-12)
    np.testing.assert_allclose(wy[0], a[:, 5], atol=1e-12)
    assert (pr.valid[0] == a[:, 4].astype(bool)).all() and not pr.valid[0][57:62].any() and pr.valid[0][62]


def test_single_track_params_are_validated() -> None:
    p = PRIORS["ev1"]
    assert SingleTrackParams.from_json(p.to_json()) == p
    for bad in ({"steering_ratio": 0.0}, {"cf_per_mass": math.nan}, {"tv_per_mass": -1.0}, {"iz_per_mass": math.inf}):
        with pytest.raises(ValueError):
            p.with_values(bad)
    with pytest.raises(ValueError):
        SingleTrackParams.from_json({**p.to_json(), "mass_kg": 2500.0})
    assert p.understeer_gradient == pytest.approx(
        (p.lr_m / p.cf_per_mass - p.lf_m / p.cr_per_mass) / p.wheelbase_m)


# -- the predictor against the simulator's physics ------------------------------------------------
def drive(config: str, sw_fn: Callable[[float], float], *, v0: float, accel: float, seconds: float,
          offset_fn: Callable[[float], float] = lambda t: 0.0, seed: int = 0
          ) -> tuple[list[Observation], list[float]]:
    """The simulator's physics driven by ``sw + offset``; observations carry the SENT ``sw`` only."""
    params = FleetParams.from_list([preset(config)])  # type: ignore[list-item]
    state = FleetState.initial(1, v0=v0)
    rng = np.random.default_rng(seed)
    obs: list[Observation] = []
    times: list[float] = []
    for k in range(1, round(seconds / DT) + 1):
        t = round(k * DT, 6)
        sw = sw_fn(t - DT)
        state, sig = step(params, state, Controls.constant(1, sw + offset_fn(t - DT), accel, 0.0), DT)
        sig = add_sensor_noise(params, sig, rng)
        obs.append(Observation(t_sim=t, sent_sw_deg=sw, velocity_mps=float(sig.vx_mps[0]),
                               yaw_rate_radps=float(sig.yaw_rate[0]), ay_mps2=float(sig.ay[0]),
                               wheel_speed_radps=tuple(float(w) for w in sig.wheel_speed_radps[0]), config=config))
        times.append(t)
    return obs, times


def weave(t: float) -> float:
    return 200.0 * math.sin(2.0 * math.pi * t / 6.0) + 60.0 * math.sin(2.0 * math.pi * t / 1.7)


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize(("v0", "accel"), [(8.0, 20.0), (2.0, 4.6)])
def test_model_predicts_yaw_rate_on_clean_physics(config: str, v0: float, accel: float) -> None:
    obs, _ = drive(config, weave, v0=v0, accel=accel, seconds=30.0)
    model = ResidualModel(CAL.models[config], CAL)  # IDENTIFIED parameters vs the simulator's physics
    err, yaw = [], []
    for o in obs:
        model.score_one(o)
        assert model.last is not None
        if model.last.valid:
            err.append(model.last.yaw_meas - model.last.yaw_pred)
            yaw.append(model.last.yaw_meas)
    e = np.asarray(err)
    assert np.abs(yaw).max() > 0.1  # the manoeuvre really turns
    # rad/s; sensor noise alone is 0.002. The shipped model is identified on missions of the `spread` fleet (payload,
    # tyres, brush-tyre nonlinearity), so it is a fleet average, not this nominal van, and missions excite the fast
    # steering dynamics far less than this weave at 8 m/s: RMS ~0.015 there (the simulator's own values: 0.0025),
    # ~0.003 at walking pace
    rms = float(np.sqrt(np.mean(e**2)))
    assert rms < (0.025 if v0 > 5.0 else 0.005)
    assert np.abs(e).max() < (0.05 if v0 > 5.0 else 0.015)


def test_steady_state_is_the_understeer_formula() -> None:
    spec = CAL.models["ev1"]
    model = ResidualModel(spec, CAL)
    v, sw = 12.0, 60.0
    for k in range(200):
        model.score_one(Observation(t_sim=0.1 * k, sent_sw_deg=sw, velocity_mps=v, yaw_rate_radps=0.0, ay_mps2=0.0))
    delta = math.radians(sw) / spec.steering_ratio
    expected = v * delta / (spec.wheelbase_m + spec.understeer_gradient * v * v)
    assert model.r == pytest.approx(expected, rel=0.01)
    assert model.ay == pytest.approx(v * expected, rel=0.01)
    # kinematic at walking pace: r = v tan(delta) / L, even near the lock
    model = ResidualModel(spec, CAL)
    for k in range(100):
        model.score_one(Observation(t_sim=0.1 * k, sent_sw_deg=520.0, velocity_mps=0.8, yaw_rate_radps=0.0,
                                    ay_mps2=0.0))
    kin = 0.8 * math.tan(math.radians(520.0) / spec.steering_ratio) / spec.wheelbase_m
    assert model.r == pytest.approx(kin, rel=1e-6)


@pytest.mark.parametrize("config", CONFIGS)
def test_score_small_on_clean_large_under_attack(config: str) -> None:
    def pulse(t: float) -> float:
        return 150.0 if 15.0 <= t < 17.0 else 0.0

    obs, times = drive(config, weave, v0=6.0, accel=15.0, seconds=25.0, offset_fn=pulse, seed=3)
    model = ResidualModel(CAL.models[config], CAL)
    scores = np.array([model.score_one(o) for o in obs])
    t = np.asarray(times)
    clean = scores[(t > 1.0) & (t < 15.0)]
    attacked = scores[(t > 15.3) & (t <= 17.0)]
    assert clean.mean() < 5.0 and clean.max() < CAL.score_cap
    assert attacked.min() > 2 * CAL.cusum_k
    det = Cusum(CAL.cusum_k, CAL.cusum_h)
    alarm_t = [ti for ti, s in zip(t, scores, strict=True) if det.update(float(s))]
    assert alarm_t and 15.0 < alarm_t[0] <= 15.6


def test_standstill_low_speed_nan_and_unknown_seq_are_finite() -> None:
    model = ResidualModel(CAL.models["ev4"], CAL)
    samples = [
        Observation(0.1, None, 0.0, 0.0, 0.0),  # nothing sent yet
        *(Observation(0.1 * k, 540.0, 0.0, 0.001, 0.02, (0.0, 0.0, 0.0, 0.0)) for k in range(2, 20)),
        Observation(2.0, 540.0, 0.3, 0.05, 0.01, (math.nan, 1.0, 1.0, 1.0)),
        Observation(2.1, math.nan, math.nan, math.nan, math.nan),
        Observation(2.2, None, 0.5, 0.0, 0.0),  # unknown seq: holds the last command, resyncs
        Observation(2.2, 10.0, 0.5, 0.0, 0.0),  # repeated time stamp
        Observation(50.0, 10.0, 0.5, 0.0, 0.0),  # long gap
        Observation(math.nan, 10.0, 0.5, 0.0, 0.0),
    ]
    for o in samples:
        s = model.score_one(o)
        assert math.isfinite(s) and 0.0 <= s <= CAL.score_cap
        assert all(math.isfinite(x) for x in (model.r, model.vy, model.delta, model.ay))
    assert model.last is not None


def test_standstill_at_full_lock_predicts_no_yaw() -> None:
    model = ResidualModel(CAL.models["ev1"], CAL)
    for k in range(1, 30):
        s = model.score_one(Observation(0.1 * k, 540.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0, 0.0)))
        assert s < 1e-6
    assert model.r == 0.0 and model.delta == pytest.approx(CAL.models["ev1"].road_wheel_lock_rad)


def test_unknown_seq_resyncs_before_scoring() -> None:
    model = ResidualModel(CAL.models["ev1"], CAL)
    for k in range(1, 20):
        model.score_one(Observation(0.1 * k, 0.0, 5.0, 0.0, 0.0))
    assert model.last is not None and model.last.valid
    assert model.score_one(Observation(2.0, None, 5.0, 0.5, 3.0)) == 0.0  # huge residual, but seq unknown
    assert model.last is not None and not model.last.valid
    for k in range(RESYNC_SAMPLES - 1):
        assert model.score_one(Observation(2.1 + 0.1 * k, 0.0, 5.0, 0.0, 0.0)) == 0.0
    model.score_one(Observation(2.1 + 0.1 * RESYNC_SAMPLES, 0.0, 5.0, 0.0, 0.0))
    assert model.last.valid


# -- thresholds -----------------------------------------------------------------------------------
def test_cusum_math() -> None:
    c = Cusum(k=2.0, h=5.0)
    path = []
    for x in [1.0, 3.0, 4.0, 0.0, 5.0, 3.0]:
        alarm = c.update(x)
        path.append((c.s, alarm))
    assert path == [(0.0, False), (1.0, False), (3.0, False), (1.0, False), (4.0, False), (5.0, True)]
    c.reset()
    assert c.s == 0.0
    assert not c.update(math.nan) and c.s == 0.0
    with pytest.raises(ValueError):
        Cusum(k=-1.0, h=1.0)
    with pytest.raises(ValueError):
        Cusum(k=1.0, h=0.0)


def test_windowed_chi_square() -> None:
    w = WindowedChiSquare(window=3, threshold=10.0)
    assert [w.update(x) for x in [4.0, 4.0, 1.0, 4.0, 6.0]] == [False, False, False, False, True]
    assert w.total == pytest.approx(11.0)
    w.reset()
    assert w.total == 0.0


def test_detector_joins_telemetry_with_sent_commands_by_seq() -> None:
    det = ResidualDetector(CAL)
    st = det.on_telemetry(0.1, None, "ev2", 5.0, 0.0, 0.0, [13.9] * 4)
    assert not st.alarm and st.residual is not None and not st.residual.valid
    det.on_command(0, 0.0, 10.0, 0.0)
    for k in range(1, 40):
        det.on_command(k, 0.0, 10.0, 0.0)
        st = det.on_telemetry(0.1 + 0.1 * k, k - 1, "ev2", 5.0, 0.0, 0.0, [13.9] * 4)
        assert not st.alarm
    # the vehicle turns hard while the operator sent straight: alarm within a few samples
    alarms = [det.on_telemetry(4.0 + 0.1 * k, 38, "ev2", 5.0, 0.3, 1.5, [13.9] * 4).alarm for k in range(1, 6)]
    assert any(alarms)
    assert ResidualDetector(CAL).on_telemetry(0.1, 0, "unknown", 5.0, 0.3, 1.5, []).residual is None


# -- calibration file -----------------------------------------------------------------------------
def test_calibration_json_round_trip(tmp_path: Path) -> None:
    cal = ResidualCalibration(models={"ev1": PRIORS["ev1"].with_values({"steering_ratio": 17.5})},
                              identification={"method": "test"},
                              sigmas={c: ChannelSigma(0.01 * (i + 1), 0.02, 0.03) for i, c in enumerate(CHANNELS)},
                              score_cap=40.0, cusum_k=12.5, cusum_h=77.0, target_false_alarms_per_hour=0.05,
                              calibrated_on={"runs": 3, "configs": ["ev1"]}, code_version="abc")
    p = tmp_path / "cal.json"
    cal.save(p)
    assert ResidualCalibration.load(p) == cal
    d = json.loads(p.read_text())
    d["bogus"] = 1
    with pytest.raises(ValueError):
        ResidualCalibration.from_json(d)
    del d["bogus"]
    d["cusum_h"] = -1.0
    with pytest.raises(ValueError):
        ResidualCalibration.from_json(d)
    d["cusum_h"] = 77.0
    for bad in ({"model_version": "residual/1"}, {"models": {"ev2": PRIORS["ev1"].to_json()}},
                {"models": {"ev1": {**PRIORS["ev1"].to_json(), "steering_ratio": -16.0}}}):
        with pytest.raises(ValueError):
            ResidualCalibration.from_json({**d, **bad})


def test_shipped_calibration_is_current() -> None:
    assert DEFAULT_PATH.is_file()
    cal = ResidualCalibration.load()
    assert cal.model_version == MODEL_VERSION
    assert cal.cusum_h >= cal.score_cap > cal.cusum_k > 0.0
    on = cal.calibrated_on
    assert set(on["configs"]) == {"ev1", "ev2", "ev4"} and on["vehicle_hours"] > 1.0
    assert on["false_alarms_on_calibration_data"] == 0


# -- numeric guard --------------------------------------------------------------------------------
def test_sigma_of_huge_values_is_no_overflow_error() -> None:
    assert ChannelSigma(0.01, 0.1, 0.05).sigma(1e200, 0.0) == pytest.approx(1e199)  # (0.1 * 1e200) ** 2 raised
    assert ChannelSigma(0.01, 0.1, 0.05).sigma(1e308, 1e308) == pytest.approx(math.hypot(1e307, 5e306))


@pytest.mark.parametrize("bad", [1e200, -1e308, 1e308])
def test_extreme_finite_measurements_never_raise_and_never_leave_a_non_finite_state(bad: float) -> None:
    """Issue 11: a yaw rate of 1e200 raised OverflowError for ~9 s of messages."""
    det = ResidualDetector(CAL)
    for k in range(120):
        det.on_command(k, 20.0, 10.0, 0.0)
        odd = k in (40, 41, 80)
        st = det.on_telemetry(0.1 * (k + 1), k, "ev2", bad if k == 80 else 5.0, bad if odd else 0.1,
                              bad if odd else 0.5, [bad, 13.9, 13.9, 13.9] if odd else [13.9] * 4)
        assert math.isfinite(st.score) and 0.0 <= st.score <= CAL.score_cap and math.isfinite(st.cusum)
        assert det.model is not None
        assert all(math.isfinite(x) for x in (det.model.r, det.model.vy, det.model.delta, det.model.ay))
    # the run goes on scoring after the glitch; a speed of 1e308 overflows the prediction: reset, counted
    assert det.model.last is not None and det.model.last.valid
    assert det.model.numeric_resets == (1 if bad == 1e308 else 0)


def test_a_non_finite_state_resets_the_predictor_and_is_counted() -> None:
    model = ResidualModel(CAL.models["ev1"], CAL)
    for k in range(1, 10):
        model.score_one(Observation(0.1 * k, 10.0, 5.0, 0.0, 0.0))
    model.r = math.inf  # as if an intermediate result overflowed
    assert model.score_one(Observation(1.0, 10.0, 5.0, 0.0, 0.0)) == 0.0
    assert model.numeric_resets == 1 and model.last is None
    assert model.r == 0.0 and math.isfinite(model.score_one(Observation(1.1, 10.0, 5.0, 0.0, 0.0)))


# -- the per-van response gain ------------------------------------------------------------------------------


def _van(obs: list[Observation], factor: float) -> list[Observation]:
    """The same drive on a van whose yaw and lateral response is ``factor`` x the fleet model's."""
    return [dataclasses.replace(o, yaw_rate_radps=o.yaw_rate_radps * factor, ay_mps2=o.ay_mps2 * factor,
                                wheel_speed_radps=()) for o in obs]


@pytest.mark.parametrize("factor", [0.8, 1.15])
def test_a_van_off_the_fleet_model_is_learned_and_stops_scoring(factor: float) -> None:
    obs, times = drive("ev2", weave, v0=6.0, accel=15.0, seconds=120.0, seed=4)
    model = ResidualModel(CAL.models["ev2"], CAL)
    own, fleet = [], []  # |yaw residual| against the learned van and against the fleet model, late in the drive
    for o, ti in zip(_van(obs, factor), times, strict=True):
        g = model.gain
        model.score_one(o)
        r = model.last
        if ti > 60.0 and r is not None and r.valid:
            own.append(abs(r.yaw_meas - r.yaw_pred))
            fleet.append(abs(r.yaw_meas - r.yaw_pred / g))
    assert model.gain == pytest.approx(factor, abs=0.05)
    assert np.mean(own) < 0.5 * np.mean(fleet)  # the learned gain takes the van's bias out of the residual


def test_the_gain_is_bounded_and_learns_nothing_from_samples_no_van_would_give() -> None:
    obs, _ = drive("ev2", weave, v0=6.0, accel=15.0, seconds=60.0, seed=4)
    far = ResidualModel(CAL.models["ev2"], CAL)
    for o in _van(obs, 0.4):  # no van of the fleet answers at 40 %: that is not learned away
        far.score_one(o)
    assert far.gain == 1.0 and GAIN_BOUNDS[0] > 0.4
    edge = ResidualModel(CAL.models["ev2"], CAL)
    for o in _van(obs, 0.72):
        edge.score_one(o)
    assert GAIN_BOUNDS[0] <= edge.gain < 0.8
    model = ResidualModel(CAL.models["ev2"], CAL)
    clean = _van(obs, 1.0)
    for o in clean[:300]:
        model.score_one(o)
    g = model.gain
    attacked = _van(obs[300:], -1.0)  # the van answers the opposite of the command (as under an FDI)
    scores = [model.score_one(o) for o in attacked]
    assert model.gain == g and max(scores) > CAL.cusum_k


def test_the_unknown_gain_widens_the_sigmas_until_the_van_has_turned() -> None:
    obs, _ = drive("ev2", weave, v0=6.0, accel=15.0, seconds=60.0, seed=4)
    model = ResidualModel(CAL.models["ev2"], CAL)
    sds = []
    for o in obs:
        model.score_one(o)
        if model.last is not None and model.last.valid:
            sds.append(model.last.gain_sd)
    prior = CAL.gain_prior_sd
    assert sds[0] == pytest.approx(prior) and max(sds) <= prior
    assert sds[-1] < 0.6 * prior  # a minute of weaving: several intersections' worth of turning


# -- the per-van sensor noise -------------------------------------------------------------------------------


def _noisy(obs: list[Observation], extra: float, seed: int) -> list[Observation]:
    """The same drive with ``extra`` x the yaw floor of white noise added to the yaw rate."""
    rng = np.random.default_rng(seed)
    fl = CAL.sigmas["yaw"].floor
    return [dataclasses.replace(o, yaw_rate_radps=o.yaw_rate_radps + float(rng.normal(0.0, extra * fl)),
                                wheel_speed_radps=()) for o in obs]


def test_a_noisier_van_is_learned_and_unknown_noise_is_taken_as_the_worst() -> None:
    obs, _ = drive("ev2", lambda t: 0.0 if t < 20.0 else weave(t), v0=6.0, accel=15.0, seconds=60.0, seed=5)
    model = ResidualModel(CAL.models["ev2"], CAL)
    first = None
    for o in _noisy(obs, 3.0, 1):
        model.score_one(o)
        if first is None and model.last is not None and model.last.valid:
            first = model.last.noise
    assert first == (NOISE_MAX, NOISE_MAX, NOISE_MAX)  # nothing learned yet: conservative
    assert 2.5 < model.noise[0] < 3.8  # the van's yaw noise: the floor's own ~1 plus 3 x added
    quiet = ResidualModel(CAL.models["ev2"], CAL)
    for o in _noisy(obs, 0.0, 1):
        quiet.score_one(o)
    assert quiet.noise[0] < 1.6


def test_attack_residuals_do_not_inflate_the_noise_level() -> None:
    obs, times = drive("ev2", lambda t: 0.0, v0=6.0, accel=15.0, seconds=40.0, seed=6)
    model = ResidualModel(CAL.models["ev2"], CAL)
    for o, t in zip(obs, times, strict=True):
        if t >= 20.0:  # a steady 0.2 rad/s yaw the command never asked for: every sample far outside the gate
            o = dataclasses.replace(o, yaw_rate_radps=o.yaw_rate_radps + 0.2)
        model.score_one(o)
        if t < 20.0:
            before = model.noise[0]
    assert model.noise[0] == before


# -- the adverse day: noisy speed, low grip, response timing ----------------------------------------------


def test_the_tracked_acceleration_follows_the_van() -> None:
    """The friction usage's longitudinal acceleration: alpha-beta tracked from the measured speed."""
    ramp, _ = drive("ev4", lambda t: 0.0, v0=2.0, accel=40.0, seconds=8.0, seed=1)
    m = ResidualModel(CAL.models["ev4"], CAL)
    for o in ramp:
        m.score_one(o)
    true_a = (ramp[-1].velocity_mps - ramp[-11].velocity_mps) / 1.0
    assert true_a > 0.5 and abs(m._a - true_a) < 0.3 * true_a


def test_grip_usage_widens_the_sigmas_from_the_honest_prediction_only() -> None:
    """Hard traction on a low-friction road breaks the model's linear tyres: the sigmas widen with the friction
    the SENT command and the van's acceleration would use on MU_MIN, bounded by FRICTION_SIGMA; the measured
    (possibly attacked) yaw response moves it only through the van's learned gain, which is bounded."""
    obs, _ = drive("ev1", weave, v0=8.0, accel=90.0, seconds=12.0, seed=2)
    usage: dict[float, list[float]] = {}
    for extra in (0.0, 0.3):  # the same drive, the second with a yaw rate nobody commanded
        m = ResidualModel(CAL.models["ev1"], CAL)
        usage[extra] = []
        for o in obs:
            m.score_one(dataclasses.replace(o, yaw_rate_radps=o.yaw_rate_radps + extra))
            usage[extra].append(m.friction_usage)
    honest, attacked = np.asarray(usage[0.0][20:]), np.asarray(usage[0.3][20:])  # after the start's resync
    assert (attacked <= np.maximum(honest, 0.05) * GAIN_BOUNDS[1] / GAIN_BOUNDS[0]).all()
    assert max(usage[0.0]) > 1.0  # hard acceleration through the weave: beyond an icy road's grip
    calm, _ = drive("ev1", lambda t: 0.0, v0=8.0, accel=15.0, seconds=12.0, seed=2)
    m = ResidualModel(CAL.models["ev1"], CAL)
    for o in calm:
        m.score_one(o)
    assert m.friction_usage < 0.5 and all(f > 0 for f in FRICTION_SIGMA)


def test_a_fast_changing_prediction_widens_the_sigma_for_response_timing() -> None:
    """The same yaw error weighs less while the predicted yaw changes fast (a shift in time of the response
    is then a large error) than in a steady turn."""
    def z_after(sw_fn: Callable[[float], float]) -> float:
        obs, _ = drive("ev4", sw_fn, v0=8.0, accel=15.0, seconds=10.0, seed=3)
        m = ResidualModel(CAL.models["ev4"], CAL)
        for o in obs[:-1]:
            m.score_one(o)
        m.score_one(dataclasses.replace(obs[-1], yaw_rate_radps=obs[-1].yaw_rate_radps + 0.05))
        assert m.last is not None
        return abs(m.last.z[0])
    steady = z_after(lambda t: 60.0)
    swinging = z_after(lambda t: 60.0 + 120.0 * math.sin(2.0 * math.pi * t / 1.5))
    assert swinging < 0.8 * steady


def test_a_first_turn_with_a_yaw_deficit_is_never_learned_as_the_vans_gain() -> None:
    """A slow drift against the operator's steering on a van's first turn is a 25 % yaw deficit, inside
    GAIN_BOUNDS: one turn's worth of turning never sets the gain (GAIN_MIN_EXCITATION), so it stays an error."""
    obs, _ = drive("ev2", lambda t: 350.0 * math.sin(math.pi * min(t, 6.0) / 6.0), v0=5.0, accel=15.0,
                   seconds=6.0, seed=7)
    model = ResidualModel(CAL.models["ev2"], CAL)
    for o in obs:
        model.score_one(dataclasses.replace(o, yaw_rate_radps=0.75 * o.yaw_rate_radps))
    assert model.gain == 1.0 and model.gain_sd == CAL.gain_prior_sd


def test_learning_pauses_while_the_cusum_climbs_towards_an_alarm() -> None:
    det = ResidualDetector(CAL)
    det.on_command(0, 20.0, 10.0, 0.0)
    det.on_telemetry(0.1, 0, "ev2", 5.0, 0.1, 0.5, [13.9] * 4)
    assert det.model is not None and det.model.learning
    det.cusum.s = 0.5 * det.cusum.h
    det.on_command(1, 20.0, 10.0, 0.0)
    det.on_telemetry(0.2, 1, "ev2", 5.0, 0.1, 0.5, [13.9] * 4)
    assert not det.model.learning


# -- the fleet's gain prior, identified by the calibration ------------------------------------------------------


def _drift(t: float, start: float = 1.0, peak: float = 90.0, rate: float = 30.0, duration: float = 6.0) -> float:
    """The adaptive attacker's slow steering drift (tod_mitm_proxy.attacks.drift_offset): up at ``rate`` deg/s
    and back, never above ``peak``."""
    tau = t - start
    return 0.0 if not 0.0 <= tau <= duration else min(peak, rate * tau, rate * (duration - tau))


def _first_turn_alarms(calibration: ResidualCalibration, offset: Callable[[float], float]) -> int:
    """Alarms of a fresh ev1 van's first right turn (250 deg of steering, the driver's closed-loop correction
    included: the operator steers the bias away, so the van follows the turn and the SENT command carries it)."""
    turn = lambda t: -250.0 * math.sin(math.pi * min(t, 7.0) / 7.0)  # noqa: E731
    obs, _ = drive("ev1", lambda t: turn(t) - offset(t), v0=4.0, accel=10.0, seconds=12.0,
                   offset_fn=offset, seed=11)
    det = ResidualDetector(calibration)
    alarms = 0
    for k, o in enumerate(obs):
        det.on_command(k, o.sent_sw_deg or 0.0, 10.0, 0.0)
        alarms += det.on_telemetry(o.t_sim, k, "ev1", o.velocity_mps, o.yaw_rate_radps, o.ay_mps2,
                                   o.wheel_speed_radps).alarm
    return alarms


def test_the_identified_gain_prior_catches_the_slow_drift_the_design_guess_hid() -> None:
    """A 90 deg drift at 30 deg/s against a van's first turn costs it ~15-20 % of its yaw: inside the design
    guess GAIN_PRIOR_SD (0.10, "a less responsive van"), outside the spread the calibration measures on its
    clean fleet (a van's whole-mission gain sits within ~3 % of the model; the prior is twice that)."""
    assert CAL.gain_prior_sd < 0.7 * GAIN_PRIOR_SD
    assert CAL.calibrated_on["gain_prior"]["vans"] >= 30
    guess = dataclasses.replace(CAL, gain_prior_sd=GAIN_PRIOR_SD)
    oppose = lambda t: _drift(t)  # noqa: E731 - the bias opposes a right (negative) turn
    assert _first_turn_alarms(guess, oppose) == 0
    assert _first_turn_alarms(CAL, oppose) >= 1
    assert _first_turn_alarms(CAL, lambda t: 0.0) == 0  # the same turn, clean


def test_the_gain_prior_is_validated_and_defaults_to_the_design_value() -> None:
    d = CAL.to_json()
    assert ResidualCalibration.from_json({k: v for k, v in d.items() if k != "gain_prior_sd"}).gain_prior_sd \
        == GAIN_PRIOR_SD
    for bad in (0.0, -0.1, math.nan, math.inf, 0.9):
        with pytest.raises(ValueError, match="gain_prior_sd"):
            ResidualCalibration.from_json({**d, "gain_prior_sd": bad})
    model = ResidualModel(CAL.models["ev2"], dataclasses.replace(CAL, gain_prior_sd=0.04))
    assert model.gain_sd == 0.04
