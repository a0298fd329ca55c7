"""Powertrain and battery of the van model: envelopes, efficiency, energy books, torque vectoring, noise."""

from __future__ import annotations

import itertools
import math
from dataclasses import fields, replace

import numpy as np
import pytest

from tod_vehicle_sim.params import NOISE_FIELDS, Config, FleetParams, preset
from tod_vehicle_sim.physics import (
    Controls,
    FleetState,
    Signals,
    add_sensor_noise,
    motor_efficiency,
    open_circuit_voltage,
    pedal_neutral_pct,
    step,
)

CONFIGS: tuple[Config, ...] = ("ev1", "ev2", "ev4")
RPM = 60.0 / (2.0 * math.pi)


def drive_cycle(fp: FleetParams, seconds: float = 90.0) -> list[tuple[FleetState, Signals]]:
    """Launch, cruise with turns, coast (regen), brake (blended), relaunch. dt = 0.1 s."""
    n = fp.n
    s = FleetState.initial(n, soc0=0.8)
    out = []
    for k in range(int(seconds / 0.1)):
        t = 0.1 * k
        sw = 250.0 * math.sin(0.3 * t) if 20.0 < t < 50.0 else 0.0
        acc = 70.0 if t < 12.0 else (30.0 if t < 50.0 else (0.0 if t < 70.0 else 45.0))
        brk = 40.0 if 58.0 < t < 66.0 else 0.0
        s, sig = step(fp, s, Controls.constant(n, sw, acc, brk), 0.1)
        out.append((s, sig))
    return out


@pytest.fixture(scope="module")
def cycle() -> tuple[FleetParams, list[tuple[FleetState, Signals]]]:
    fp = FleetParams.from_list([preset(c) for c in CONFIGS])
    return fp, drive_cycle(fp)


def test_battery_equivalent_circuit_identities(
    cycle: tuple[FleetParams, list[tuple[FleetState, Signals]]],
) -> None:
    fp, run = cycle
    for _, sig in run:
        p_motors = sig.motor_power_w.sum(axis=1)
        assert np.allclose(sig.battery_power_w, p_motors + fp.aux_power, rtol=1e-9, atol=1e-6)
        assert np.allclose(sig.battery_power_w, sig.battery_voltage_v * sig.battery_current_a, rtol=1e-12)
        ocv = open_circuit_voltage(fp, sig.soc)
        assert np.allclose(sig.battery_voltage_v, ocv - sig.battery_current_a * fp.r0, rtol=1e-12)
        assert np.all((sig.battery_voltage_v > 300.0) & (sig.battery_voltage_v < 480.0))
    currents = np.array([sig.battery_current_a for _, sig in run])
    assert currents.max() > 150.0 and currents.min() < -20.0  # both traction and regeneration happened


def test_motor_electrical_power_is_mech_over_efficiency(
    cycle: tuple[FleetParams, list[tuple[FleetState, Signals]]],
) -> None:
    fp, run = cycle
    driving = regen = 0
    for _, sig in run:
        p_mech = sig.motor_torque_nm * sig.motor_speed_rpm / RPM
        eta = motor_efficiency(fp, sig.motor_torque_nm)
        expected = np.where(p_mech >= 0.0, p_mech / eta, p_mech * eta)
        assert np.allclose(sig.motor_power_w, np.where(fp.motor_mask, expected, 0.0), rtol=1e-9, atol=1e-6)
        big = np.abs(p_mech) > 2e3
        drv, gen = big & (p_mech > 0), big & (p_mech < 0)
        assert np.all(sig.motor_power_w[drv] > p_mech[drv])  # losses when driving
        assert np.all(-sig.motor_power_w[gen] < -p_mech[gen])  # and when regenerating
        ratio = p_mech[big] / np.where(p_mech[big] > 0, sig.motor_power_w[big], 1.0)
        assert np.all(ratio[p_mech[big] > 0] > 0.82) and np.all(ratio[p_mech[big] > 0] <= 0.95 + 1e-12)
        driving += int(np.sum(big & (p_mech > 0)))
        regen += int(np.sum(big & (p_mech < 0)))
    assert driving > 100 and regen > 50
    assert np.all(run[-1][1].motor_power_w[~fp.motor_mask] == 0.0)


def test_soc_drop_matches_integrated_battery_energy(
    cycle: tuple[FleetParams, list[tuple[FleetState, Signals]]],
) -> None:
    """Charge: trapezoid of the 10 Hz current == SOC drop x Ah (1 %). Energy: the chemical
    energy SOC drop x Ah x OCV == integral of terminal power + I^2 R0 losses (1 %).
    Observed ~0.5 %: the quadrature error of 10 Hz samples across the cycle's pedal steps
    (see test_mechanical_work_balances_kinetic_energy_and_road_losses)."""
    fp, run = cycle
    soc = np.array([0.8 * np.ones(fp.n)] + [s.soc for s, _ in run])
    cur = np.array([np.zeros(fp.n)] + [sig.battery_current_a for _, sig in run])
    p_term = np.array([np.zeros(fp.n)] + [sig.battery_power_w for _, sig in run])
    # the first sample (t=0) is the state before any step: use the first step's values there
    cur[0], p_term[0] = cur[1], p_term[1]
    dt = 0.1
    charge_as = np.trapezoid(cur, dx=dt, axis=0)
    assert np.allclose(charge_as, (soc[0] - soc[-1]) * fp.capacity_ah * 3600.0, rtol=0.01)
    ocv_mid = np.array([open_circuit_voltage(fp, 0.5 * (a + b)) for a, b in itertools.pairwise(soc)])
    e_chem = np.sum(-(np.diff(soc, axis=0)) * fp.capacity_ah * 3600.0 * ocv_mid, axis=0)
    e_term = np.trapezoid(p_term + cur**2 * fp.r0, dx=dt, axis=0)
    assert np.allclose(e_chem, e_term, rtol=0.01)
    assert np.all(e_term > 1e6)  # a real drive (> 0.28 kWh), not a trivially small one


@pytest.mark.parametrize("config", CONFIGS)
def test_mechanical_work_balances_kinetic_energy_and_road_losses(config: Config) -> None:
    """Straight run, no brake: integral of motor mech power == dKE + rolling + aero work (1 %).

    Sampled at 50 Hz (dt = 0.02 s, one sub-step per call): controls are held over a step,
    so every pedal change makes the power jump at the start of the step, where no sample
    is taken; a trapezoid over 10 Hz samples then errs by ~dt/2 x the power swing caused
    by the pedal (~2 kJ, 2 % here), at 50 Hz by 0.4 %."""
    vp = preset(config)
    fp = FleetParams.from_list([vp])
    s = FleetState.initial(1)
    w_mech = [0.0]
    loss = [0.0]
    v = [0.0]
    dt = 0.02
    for k in range(1500):
        acc = float(np.interp(k * dt, [0.0, 14.0, 17.0], [60.0, 60.0, 10.0]))  # 10 % at speed: regen
        s, sig = step(fp, s, Controls.constant(1, 0.0, acc, 0.0), dt)
        w_mech.append(float(np.sum(sig.motor_torque_nm[0] * sig.motor_speed_rpm[0] / RPM)))
        vx = float(s.vx[0])
        f_res = vp.rolling_resistance * vp.mass_kg * 9.81 * math.tanh(vx / 0.2)
        f_res += 0.5 * vp.air_density_kgpm3 * vp.cd_a_m2 * vx * vx
        loss.append(f_res * vx)
        v.append(vx)
    w_mech[0], loss[0] = w_mech[1], loss[1]
    work = np.trapezoid(w_mech, dx=dt) - np.trapezoid(loss, dx=dt)
    dke = 0.5 * vp.mass_kg * v[-1] ** 2
    assert work == pytest.approx(dke, rel=0.01)
    assert min(w_mech) < -5e3  # the regen part was exercised


@pytest.mark.parametrize("config", CONFIGS)
def test_constant_torque_then_constant_power(config: Config) -> None:
    vp = preset(config)
    fp = FleetParams.from_list([vp])
    mot = vp.motors[0]
    w_base, p_peak = mot.base_speed_radps, mot.peak_power_w
    s = FleetState.initial(1)
    below = above = 0
    for k in range(250):
        s, sig = step(fp, s, Controls.constant(1, 0.0, 100.0, 0.0), 0.1)
        if k < 10 or float(s.vx[0]) > vp.max_speed_mps - 1.05:
            continue
        mask = fp.motor_mask[0]
        w = sig.motor_speed_rpm[0][mask] / RPM
        t = sig.motor_torque_nm[0][mask]
        if np.all(w < 0.95 * w_base):
            assert np.allclose(t, mot.peak_torque_nm, rtol=1e-9)
            below += 1
        elif np.all(w > 1.05 * w_base):
            assert np.allclose(t, p_peak / w, rtol=1e-9)  # torque = P_max / omega
            assert np.all(t < mot.peak_torque_nm)
            above += 1
    assert below >= 5 and above >= 20
    assert float(s.vx[0]) == pytest.approx(vp.max_speed_mps, abs=1.0)  # governor


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_ev4_torque_vectoring_favours_the_outer_wheels(sign: float) -> None:
    """In a left turn the right (outer) motors get +dT, the left ones -dT, with
    dT = tv_gain * delta / (2 track) * rw; a right turn mirrors it. ev1/ev2 stay symmetric."""
    fp = FleetParams.from_list([preset("ev4"), preset("ev1"), preset("ev2")])
    s = FleetState.initial(3, v0=8.0)
    for _ in range(40):
        s = replace(s, vx=np.full(3, 8.0))
        u = Controls(np.full(3, sign * 150.0), pedal_neutral_pct(fp, s.vx) + 5.0, np.zeros(3))
        s, sig = step(fp, s, u, 0.1)
    vp = preset("ev4")
    t = sig.motor_torque_nm[0]
    d_t = vp.tv_gain_nm_per_rad * float(sig.road_wheel_angle_rad[0]) / (2 * vp.track_m) * vp.wheel_radius_m
    assert sign * (t[1] - t[0]) == pytest.approx(2 * abs(d_t), rel=1e-6)
    assert sign * (t[3] - t[2]) == pytest.approx(2 * abs(d_t), rel=1e-6)
    assert abs(d_t) > 50.0
    # and it turns the ev4 tighter than the same van with one rear motor
    assert abs(float(sig.yaw_rate[0])) > 1.03 * abs(float(sig.yaw_rate[1]))
    assert sig.motor_torque_nm[1, 1:].tolist() == [0.0, 0.0, 0.0]
    assert sig.motor_torque_nm[2, 0] == pytest.approx(sig.motor_torque_nm[2, 1], rel=1e-9)  # same motors


def test_brake_blending_regen_first_then_friction() -> None:
    """The brake pedal overrides the accelerator; the deceleration demand is
    max(brake % x 8 m/s^2, coast regen 0.8 m/s^2), served by regeneration up to the motor's
    regen limit and by the friction brakes for the rest."""
    vp = preset("ev1")
    fp = FleetParams.from_list([vp] * 2)
    v = 15.0
    s = FleetState.initial(2, v0=v)
    s, sig = step(fp, s, Controls(np.zeros(2), np.full(2, 50.0), np.array([5.0, 80.0])), 0.1)
    vx = sig.vx_mps
    road = vp.rolling_resistance * 9.81 + 0.5 * vp.air_density_kgpm3 * vp.cd_a_m2 * vx**2 / vp.mass_kg
    # light braking: regen alone, at the coast-regen level (0.8 > 0.05 x 8)
    assert float(sig.ax[0]) == pytest.approx(-0.8 - road[0], rel=0.01)
    gear, rw = vp.motors[0].gear_ratio, vp.wheel_radius_m
    assert sig.motor_torque_nm[0, 0] == pytest.approx(-0.8 * vp.mass_kg * rw / gear, rel=1e-9)
    assert sig.battery_current_a[0] < 0.0
    # hard braking: regen at its limit, friction for the rest
    assert float(sig.ax[1]) == pytest.approx(-0.8 * 8.0 - road[1], rel=0.01)
    w = sig.motor_speed_rpm[1, 0] / RPM
    regen_limit = min(vp.motors[0].regen_torque_frac * 400.0, 135e3 / w)  # (or the rear axle's grip)
    assert -regen_limit - 1e-9 <= sig.motor_torque_nm[1, 0] < 0.8 * -regen_limit
    assert sig.battery_current_a[1] < sig.battery_current_a[0] < 0.0


def test_sensor_noise(cycle: tuple[FleetParams, list[tuple[FleetState, Signals]]]) -> None:
    n = 4000
    fp = FleetParams.from_list([preset(c) for c in CONFIGS] * (n // 3) + [preset("ev1")])
    s = FleetState.initial(fp.n, v0=10.0)
    s, sig = step(fp, s, Controls.constant(fp.n, 100.0, 30.0, 0.0), 0.1)
    before = {f.name: getattr(sig, f.name).copy() for f in fields(sig)}
    noisy = add_sensor_noise(fp, sig, np.random.default_rng(1))
    again = add_sensor_noise(fp, sig, np.random.default_rng(1))
    for f in fields(sig):
        assert np.array_equal(getattr(sig, f.name), before[f.name])  # input untouched
        assert np.array_equal(getattr(noisy, f.name), getattr(again, f.name))  # reproducible
    std = dict(zip(NOISE_FIELDS, fp.noise_std[0], strict=True))
    assert np.std(noisy.x - sig.x) == pytest.approx(std["position_m"], rel=0.1)
    assert np.std(noisy.yaw_rate - sig.yaw_rate) == pytest.approx(std["yaw_rate_radps"], rel=0.1)
    assert np.std(noisy.ay - sig.ay) == pytest.approx(std["accel_mps2"], rel=0.1)
    assert np.std(noisy.battery_voltage_v - sig.battery_voltage_v) == pytest.approx(std["voltage_v"], rel=0.1)
    active = fp.motor_mask
    d_t = (noisy.motor_torque_nm - sig.motor_torque_nm)[active]
    assert np.std(d_t) == pytest.approx(std["motor_torque_nm"], rel=0.1)
    assert np.all(noisy.motor_torque_nm[~active] == 0.0) and np.all(noisy.motor_speed_rpm[~active] == 0.0)
    assert np.array_equal(noisy.accel_pct, sig.accel_pct) and np.array_equal(noisy.brake_pct, sig.brake_pct)
    assert np.all((noisy.heading > -math.pi) & (noisy.heading <= math.pi))
