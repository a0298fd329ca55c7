"""Chassis behaviour of the van model: understeer, kinematic limit, signs, realism, robustness."""

from __future__ import annotations

import math
from dataclasses import fields, replace

import numpy as np
import pytest

from tod_vehicle_sim.params import Config, FleetParams, VehicleParams, preset
from tod_vehicle_sim.physics import Controls, FleetState, Signals, pedal_neutral_pct, step

CONFIGS: tuple[Config, ...] = ("ev1", "ev2", "ev4")


def hold_speed_turn(vp: VehicleParams, v: float, sw: float, steps: int = 60) -> Signals:
    """Constant speed (vx held, accelerator at its zero-torque position), constant steering."""
    fp = FleetParams.from_list([vp])
    s = FleetState.initial(1, v0=v)
    sig = None
    for _ in range(steps):
        s = replace(s, vx=np.full(1, v))
        s, sig = step(fp, s, Controls.constant(1, sw, pedal_neutral_pct(fp, s.vx), 0.0), 0.1)
    assert sig is not None
    return sig


@pytest.mark.parametrize("v", [5.0, 10.0, 15.0, 20.0])
@pytest.mark.parametrize("ay_target", [1.0, 2.5])
def test_steady_state_follows_understeer_gradient(v: float, ay_target: float) -> None:
    """r = v delta / (L + K v^2), K = m/L (lr/Cf - lf/Cr); within 2 % (small-angle formula)."""
    vp = preset("ev1")
    L, K = vp.wheelbase_m, vp.understeer_gradient
    assert K > 0.0  # the van understeers
    delta = L * ay_target / v**2 + K * ay_target
    sig = hold_speed_turn(vp, v, math.degrees(delta) * vp.steering_ratio)
    d = float(sig.road_wheel_angle_rad[0])
    r_formula = v * d / (L + K * v * v)
    assert float(sig.yaw_rate[0]) == pytest.approx(r_formula, rel=0.02)
    assert float(sig.ay[0]) == pytest.approx(v * r_formula, rel=0.02)


@pytest.mark.parametrize("sw", [-540.0, -300.0, 150.0, 450.0, 540.0])
@pytest.mark.parametrize("v", [0.3, 0.8])
def test_kinematic_limit_at_walking_pace(v: float, sw: float) -> None:
    """Below the blend band the yaw rate is the kinematic vx tan(delta) / L (0.5 %)."""
    vp = preset("ev1")
    sig = hold_speed_turn(vp, v, sw, steps=40)
    d, vx = float(sig.road_wheel_angle_rad[0]), float(sig.vx_mps[0])
    assert d == pytest.approx(math.radians(sw) / vp.steering_ratio, rel=1e-3)
    assert float(sig.yaw_rate[0]) == pytest.approx(vx * math.tan(d) / vp.wheelbase_m, rel=0.005)
    assert float(sig.vy_mps[0]) == pytest.approx(vp.lr_m * float(sig.yaw_rate[0]), rel=0.005)


def test_blend_band_is_kinematic_at_the_low_end_and_smooth() -> None:
    """At 450 deg: within 2 % of vx tan(delta)/L up to 2 m/s, and the ratio to it changes
    by < 1 % between speeds 0.25 m/s apart across 0.5-6 m/s (no jump at the blend)."""
    vp = preset("ev1")
    speeds = np.arange(0.5, 6.01, 0.25)
    ratios = []
    for v in speeds:
        sig = hold_speed_turn(vp, float(v), 450.0, steps=40)
        d, vx = float(sig.road_wheel_angle_rad[0]), float(sig.vx_mps[0])
        ratios.append(float(sig.yaw_rate[0]) / (vx * math.tan(d) / vp.wheelbase_m))
    ratios_a = np.asarray(ratios)
    assert np.all(np.abs(ratios_a[speeds <= 2.0] - 1.0) < 0.02)
    assert np.max(np.abs(np.diff(ratios_a))) < 0.01


@pytest.mark.parametrize("v", [4.0, 5.0, 6.0])
@pytest.mark.parametrize("sw", [300.0, 450.0])
def test_large_angle_steady_state_matches_nonlinear_single_track(v: float, sw: float) -> None:
    """At large steering angles the steady state agrees with the exact nonlinear single-
    track model with linear tires: delta = alpha_f + atan(L r / vx - tan(alpha_r)),
    alpha_f = m ay lr / (L Cf cos(delta)), alpha_r = m ay lf / (L Cr); within 1 %."""
    vp = preset("ev1")
    sig = hold_speed_turn(vp, v, sw, steps=60)
    d, vx, r = float(sig.road_wheel_angle_rad[0]), float(sig.vx_mps[0]), float(sig.yaw_rate[0])
    L, m, ay = vp.wheelbase_m, vp.mass_kg, vx * r
    alpha_f = m * ay * vp.lr_m / (L * vp.cornering_stiffness_front_npr * math.cos(d))
    alpha_r = m * ay * vp.lf_m / (L * vp.cornering_stiffness_rear_npr)
    d_pred = alpha_f + math.atan(L * r / vx - math.tan(alpha_r))
    assert d_pred == pytest.approx(d, rel=0.01)


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_sign_conventions(config: Config, sign: float) -> None:
    fp = FleetParams.from_list([preset(config)])
    s = FleetState.initial(1, v0=10.0, psi0=0.0)
    for _ in range(15):
        s, sig = step(fp, s, Controls.constant(1, sign * 90.0, pedal_neutral_pct(fp, s.vx), 0.0), 0.1)
    assert sign * float(sig.yaw_rate[0]) > 0.05
    assert sign * float(sig.ay[0]) > 0.5
    assert sign * float(sig.heading[0]) > 0.05
    assert sign * float(s.y[0]) > 0.5  # heading east, a left turn goes north
    assert sign * float(sig.sw_deg_executed[0]) > 80.0
    assert sign * float(sig.roll[0]) > 0.0  # left turn: right side down (ISO 8855)
    # outer wheels faster: in a left turn the right wheels (FR=1, RR=3) are outer
    ws = sig.wheel_speed_radps[0]
    assert sign * (ws[1] - ws[0]) > 0.0
    assert sign * (ws[3] - ws[2]) > 0.0


def test_wheel_speeds_follow_turn_geometry() -> None:
    vp = preset("ev2")
    sig = hold_speed_turn(vp, 6.0, 300.0)
    vx, vy, r = float(sig.vx_mps[0]), float(sig.vy_mps[0]), float(sig.yaw_rate[0])
    d, t2, rw = float(sig.road_wheel_angle_rad[0]), vp.track_m / 2.0, vp.wheel_radius_m
    ws = sig.wheel_speed_radps[0]
    assert ws[2] == pytest.approx((vx - r * t2) / rw, rel=1e-9)
    assert ws[3] == pytest.approx((vx + r * t2) / rw, rel=1e-9)
    fl = ((vx - r * t2) * math.cos(d) + (vy + r * vp.lf_m) * math.sin(d)) / rw
    assert ws[0] == pytest.approx(fl, rel=1e-9)
    # open differentials: each central motor turns at gear x its axle's mean wheel speed
    gear = vp.motors[0].gear_ratio
    rpm = sig.motor_speed_rpm[0]
    assert rpm[0] == pytest.approx(gear * (ws[0] + ws[1]) / 2 * 60 / (2 * math.pi), rel=1e-9)
    assert rpm[1] == pytest.approx(gear * (ws[2] + ws[3]) / 2 * 60 / (2 * math.pi), rel=1e-9)
    assert rpm[2] == 0.0 and rpm[3] == 0.0


def test_heading_is_wrapped_and_position_follows_a_circle() -> None:
    vp = preset("ev1")
    fp = FleetParams.from_list([vp])
    s = FleetState.initial(1, v0=5.0)
    xs, ys, heads = [], [], []
    for _ in range(400):
        s = replace(s, vx=np.full(1, 5.0))
        s, sig = step(fp, s, Controls.constant(1, 300.0, pedal_neutral_pct(fp, s.vx), 0.0), 0.1)
        xs.append(float(sig.x[0]))
        ys.append(float(sig.y[0]))
        heads.append(float(sig.heading[0]))
    h = np.asarray(heads)
    assert np.all(h > -math.pi) and np.all(h <= math.pi)
    assert float(s.psi[0]) > 4 * math.pi  # state heading is continuous (several laps)
    # steady part lies on a circle of radius v / r
    radius = 5.0 / float(sig.yaw_rate[0])
    x_a, y_a = np.asarray(xs[100:]), np.asarray(ys[100:])
    cx, cy = (x_a.max() + x_a.min()) / 2, (y_a.max() + y_a.min()) / 2
    assert np.allclose(np.hypot(x_a - cx, y_a - cy), radius, rtol=0.01)


def test_intersection_turn_and_u_turn_steering_look_like_real_data() -> None:
    """Corner radius ~8-12 m at 10-20 km/h takes 150-350 deg; a U-turn near lock ~400-540 deg."""
    vp = preset("ev1")
    sws = np.linspace(60.0, 540.0, 97)
    fp = FleetParams.from_list([vp] * sws.size)
    for kmh, radius in ((10.0, 8.0), (15.0, 10.0), (20.0, 12.0)):
        v = kmh / 3.6
        s = FleetState.initial(sws.size, v0=v)
        for _ in range(40):  # one fleet, one steering wheel angle per vehicle, speed held
            s = replace(s, vx=np.full(sws.size, v))
            s, sig = step(fp, s, Controls(sws, pedal_neutral_pct(fp, s.vx), np.zeros(sws.size)), 0.1)
        radii = sig.vx_mps / sig.yaw_rate
        assert np.all(np.diff(radii) < 0.0)
        sw_needed = float(np.interp(radius, radii[::-1], sws[::-1]))
        assert 150.0 <= sw_needed <= 350.0, (kmh, radius, sw_needed)
    # U-turn at 8 km/h at 450 deg: kinematic radius ~5-6 m (fits a 2-lane street + shoulders)
    sig1 = hold_speed_turn(vp, 8.0 / 3.6, 450.0, steps=40)
    assert 4.5 <= float(sig1.vx_mps[0]) / float(sig1.yaw_rate[0]) <= 6.5


@pytest.mark.parametrize("config", CONFIGS)
def test_cruise_speed_reachable_with_moderate_accelerator(config: Config) -> None:
    fp = FleetParams.from_list([preset(config)] * 3)
    s = FleetState.initial(3)
    pedal = np.array([20.0, 30.0, 40.0])
    for _ in range(400):
        s, _sig = step(fp, s, Controls(np.zeros(3), pedal, np.zeros(3)), 0.1)
    kmh = s.vx * 3.6
    assert 25.0 <= kmh[0] <= 35.0
    assert 30.0 <= kmh[1] <= 50.0
    assert 45.0 <= kmh[2] <= 65.0
    assert kmh[0] < kmh[1] < kmh[2]


def test_full_brake_stops_and_holds_without_reversing() -> None:
    fp = FleetParams.from_list([preset(c) for c in CONFIGS])
    s = FleetState.initial(3, v0=15.0)
    t_stop = None
    for k in range(60):
        s, sig = step(fp, s, Controls.constant(3, 0.0, 0.0, 100.0), 0.1)
        assert np.all(s.vx >= 0.0)
        if t_stop is None and np.all(s.vx == 0.0):
            t_stop = 0.1 * (k + 1)
    assert t_stop is not None and 1.7 <= t_stop <= 2.2  # 15 m/s at ~8 m/s^2
    x_hold = s.x.copy()
    for _ in range(10):
        s, sig = step(fp, s, Controls.constant(3, 300.0, 0.0, 100.0), 0.1)
    assert np.array_equal(s.x, x_hold)
    assert np.allclose(sig.ax, 0.0) and np.allclose(sig.ay, 0.0) and np.allclose(sig.yaw_rate, 0.0)
    assert np.allclose(sig.az, 9.81, atol=0.05)


def test_controls_are_clamped() -> None:
    vp = preset("ev4")
    fp = FleetParams.from_list([vp, vp])
    s = FleetState.initial(2, v0=3.0)
    for _ in range(30):
        s, sig = step(fp, s, Controls(np.array([5000.0, -5000.0]), np.array([250.0, -3.0]),
                                      np.array([-10.0, 400.0])), 0.1)
    assert sig.sw_deg_executed[0] == pytest.approx(540.0) and sig.sw_deg_executed[1] == pytest.approx(-540.0)
    assert list(sig.accel_pct) == [100.0, 0.0]
    assert list(sig.brake_pct) == [0.0, 100.0]


def test_steering_actuator_lag_and_rate_limit() -> None:
    vp = preset("ev1")
    fp = FleetParams.from_list([vp])
    s = FleetState.initial(1, v0=5.0)
    s, sig = step(fp, s, Controls.constant(1, 20.0, 0.0, 0.0), 0.1)
    # first-order lag with tau 0.12 s: ~1 - exp(-0.1/0.12) = 57 % of a small step after 0.1 s
    assert 0.5 * 20.0 < float(sig.sw_deg_executed[0]) < 0.65 * 20.0
    s = FleetState.initial(1, v0=5.0)
    s, sig = step(fp, s, Controls.constant(1, 500.0, 0.0, 0.0), 0.1)
    # a large step is rate limited: at most 800 deg/s x 0.1 s
    assert float(sig.sw_deg_executed[0]) == pytest.approx(vp.sw_rate_max_degps * 0.1, rel=1e-6)


def _random_drive(n: int, seed: int) -> list[Controls]:
    rng = np.random.default_rng(seed)
    out = []
    sw = np.zeros(n)
    for k in range(50):
        sw = np.clip(sw + rng.normal(0.0, 60.0, n), -560.0, 560.0)
        acc = np.where(k % 20 < 12, rng.uniform(0.0, 70.0, n), 0.0)
        brk = np.where(k % 20 >= 15, rng.uniform(0.0, 60.0, n), 0.0)
        out.append(Controls(sw, acc, brk))
    return out


def test_fleet_step_equals_each_vehicle_stepped_alone() -> None:
    vps = [preset(c) for c in ("ev1", "ev4", "ev2", "ev4", "ev1", "ev2")]
    vps[4] = replace(vps[4], mass_kg=3100.0, yaw_inertia_kgm2=6800.0)  # a heavier-loaded van
    fp = FleetParams.from_list(vps)
    n = len(vps)
    s = FleetState.initial(x0=np.arange(n) * 10.0, y0=-np.arange(n), psi0=np.linspace(-3, 3, n),
                           v0=np.array([0.0, 3.0, 8.0, 12.0, 1.0, 20.0]), soc0=np.linspace(0.3, 0.95, n))
    singles = [FleetParams.from_list([vp]) for vp in vps]
    s_alone = [s.take(i) for i in range(n)]
    assert fp.take([2]).configs == singles[2].configs
    for u in _random_drive(n, 7):
        s, sig = step(fp, s, u, 0.1)
        for i in range(n):
            ui = Controls(u.sw_deg[i : i + 1], u.accel_pct[i : i + 1], u.brake_pct[i : i + 1])
            s_alone[i], sig_i = step(singles[i], s_alone[i], ui, 0.1)
            for f in fields(Signals):
                a, b = getattr(sig, f.name)[i], getattr(sig_i, f.name)[0]
                assert np.allclose(a, b, rtol=1e-12, atol=1e-12), f.name
    joined = FleetState.concat(s_alone)
    for f in fields(FleetState):
        assert np.allclose(getattr(s, f.name), getattr(joined, f.name), rtol=1e-12, atol=1e-12), f.name


def test_step_is_pure() -> None:
    fp = FleetParams.from_list([preset(c) for c in CONFIGS])
    s = FleetState.initial(3, v0=7.0)
    u = Controls.constant(3, 200.0, 35.0, 0.0)
    before_s = {f.name: getattr(s, f.name).copy() for f in fields(s)}
    before_u = {f.name: getattr(u, f.name).copy() for f in fields(u)}
    s1, _ = step(fp, s, u, 0.1)
    s2, _ = step(fp, s, u, 0.1)
    for f in fields(s):
        assert np.array_equal(getattr(s, f.name), before_s[f.name])
        assert np.array_equal(getattr(s1, f.name), getattr(s2, f.name))
    for f in fields(u):
        assert np.array_equal(getattr(u, f.name), before_u[f.name])


def test_extreme_but_finite_inputs_never_produce_nan() -> None:
    configs = list(CONFIGS) * 4
    n = len(configs)
    fp = FleetParams.from_list([preset(c) for c in configs])
    v0 = np.repeat([0.0, 0.05, 25.0, 40.0], 3)
    s = FleetState.initial(n, v0=v0, soc0=np.repeat([0.0, 1.0, 0.5, 0.01], 3))
    for k in range(150):
        sw = np.where((np.arange(n) + k // 10) % 2 == 0, 1e6, -1e6)  # lock-to-lock slams
        acc = np.where(k < 100, 1e9, 0.0)
        brk = np.where(k % 30 > 25, 1e9, -1e9)
        s, sig = step(fp, s, Controls(sw, acc * np.ones(n), brk * np.ones(n)), 0.1)
        for f in fields(Signals):
            assert np.all(np.isfinite(getattr(sig, f.name))), (k, f.name)
        assert np.all(s.vx >= 0.0) and np.all((s.soc >= 0.0) & (s.soc <= 1.0))
    # zero-speed, zero-input vehicles stay put
    fp1 = FleetParams.from_list([preset("ev4")])
    s = FleetState.initial(1)
    s, sig = step(fp1, s, Controls.constant(1, 0.0, 0.0, 0.0), 0.1)
    assert float(s.x[0]) == 0.0 and float(s.vx[0]) == 0.0
    with pytest.raises(ValueError):
        step(fp1, s, Controls.constant(1), 0.0)
