"""Physics residual detector: spec sheet, single-track predictor, score, CUSUM and calibration file."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from tod_detector.residual import (
    CHANNELS,
    DEFAULT_PATH,
    MODEL_VERSION,
    RESYNC_SAMPLES,
    ChannelSigma,
    Cusum,
    Observation,
    ResidualCalibration,
    ResidualDetector,
    ResidualModel,
    WindowedChiSquare,
)
from tod_detector.vehicle_spec import SPECS, VehicleSpec
from tod_vehicle_sim.params import CONFIGS, FleetParams, preset
from tod_vehicle_sim.physics import Controls, FleetState, add_sensor_noise, step

DT = 0.1
CAL = ResidualCalibration.load()


# -- the spec sheet equals the simulator -----------------------------------------------------------
@pytest.mark.parametrize("config", CONFIGS)
def test_vehicle_spec_equals_simulator_preset(config: str) -> None:
    spec, p = SPECS[config], preset(config)  # type: ignore[arg-type]
    assert spec.config == p.config
    same = {f.name for f in fields(VehicleSpec)} - {"config", "kinematic_below_mps", "dynamic_above_mps"}
    for name in same:
        assert getattr(spec, name) == pytest.approx(getattr(p, name), rel=1e-12), name
    assert spec.tv_gain_nm_per_rad == p.tv_gain_nm_per_rad
    assert spec.kinematic_below_mps == p.blend_lo_mps and spec.dynamic_above_mps == p.blend_hi_mps
    assert spec.wheelbase_m == pytest.approx(p.wheelbase_m) == pytest.approx(3.0)
    assert spec.understeer_gradient == pytest.approx(p.understeer_gradient, rel=1e-12)
    assert spec.road_wheel_lock_rad == pytest.approx(p.road_wheel_lock_rad)


def test_detector_modules_do_not_import_the_simulator() -> None:
    code = ("import sys, tod_detector.residual, tod_detector.vehicle_spec; "
            "print(any(m.startswith('tod_vehicle_sim') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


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
    model = ResidualModel(SPECS[config], CAL)
    err, yaw = [], []
    for o in obs:
        model.score_one(o)
        assert model.last is not None
        if model.last.valid:
            err.append(model.last.yaw_meas - model.last.yaw_pred)
            yaw.append(model.last.yaw_meas)
    e = np.asarray(err)
    assert np.abs(yaw).max() > 0.1  # the manoeuvre really turns
    assert np.sqrt(np.mean(e**2)) < 0.005  # rad/s; sensor noise alone is 0.002
    assert np.abs(e).max() < 0.02


def test_steady_state_is_the_understeer_formula() -> None:
    spec = SPECS["ev1"]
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
    assert model.r == pytest.approx(0.8 * math.tan(math.radians(520.0) / 16.0) / 3.0, rel=1e-6)


@pytest.mark.parametrize("config", CONFIGS)
def test_score_small_on_clean_large_under_attack(config: str) -> None:
    def pulse(t: float) -> float:
        return 150.0 if 15.0 <= t < 17.0 else 0.0

    obs, times = drive(config, weave, v0=6.0, accel=15.0, seconds=25.0, offset_fn=pulse, seed=3)
    model = ResidualModel(SPECS[config], CAL)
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
    model = ResidualModel(SPECS["ev4"], CAL)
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
    model = ResidualModel(SPECS["ev1"], CAL)
    for k in range(1, 30):
        s = model.score_one(Observation(0.1 * k, 540.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0, 0.0)))
        assert s < 1e-6
    assert model.r == 0.0 and model.delta == pytest.approx(SPECS["ev1"].road_wheel_lock_rad)


def test_unknown_seq_resyncs_before_scoring() -> None:
    model = ResidualModel(SPECS["ev1"], CAL)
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
    cal = ResidualCalibration(sigmas={c: ChannelSigma(0.01 * (i + 1), 0.02, 0.03) for i, c in enumerate(CHANNELS)},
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
    model = ResidualModel(SPECS["ev1"], CAL)
    for k in range(1, 10):
        model.score_one(Observation(0.1 * k, 10.0, 5.0, 0.0, 0.0))
    model.r = math.inf  # as if an intermediate result overflowed
    assert model.score_one(Observation(1.0, 10.0, 5.0, 0.0, 0.0)) == 0.0
    assert model.numeric_resets == 1 and model.last is None
    assert model.r == 0.0 and math.isfinite(model.score_one(Observation(1.1, 10.0, 5.0, 0.0, 0.0)))
