"""Lateral dynamics against TUM's CommonRoad single-track model (``vehicle_dynamics_st``).

Parameter mapping. The oracle's tire force per axle is ``mu * C_S * Fz * alpha`` with
ONE normalised stiffness ``C_S = -p_ky1 / p_dy1`` for both axles (commonroad-vehicle-
models 3.0.2), ``Fz_f = m g lr / L`` at constant speed. Our per-axle stiffnesses map to
``Cf = C_S m g lr / L`` and ``Cr = C_S m g lf / L``; one ``C_S`` therefore forces
``Cf lf = Cr lr``, i.e. a neutral-steer vehicle. So the comparison uses the van with its
rear stiffness set to ``Cf lf / lr`` (mass, lf, lr, Iz, Cf unchanged); the understeering
preset is checked against the understeer-gradient formula in test_vehicle_physics_core.

Remaining model differences, hence the tolerances: we linearise the slip at the actual
steering angle (``cos^2 delta (tan delta - q)`` instead of ``delta - q``, ~1 % at 0.15 rad),
use ``vx`` where the oracle uses the total speed, and hold ``vx`` while the oracle holds
``v``; our steering angle is piecewise constant per 0.02 s sub-step while the oracle's is
piecewise linear. Steady state: yaw rate and lateral acceleration within 1.5 % (relative;
observed <= 0.5 %). Steering ramp: the whole yaw-rate and lateral-acceleration time series
within 4 % of their peak values (observed <= 2.7 %, largest at 5 m/s).
"""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st

from tod_vehicle_sim.params import FleetParams, VehicleParams, preset
from tod_vehicle_sim.physics import Controls, FleetState, Signals, pedal_neutral_pct, step

G = 9.81


def neutral_van() -> VehicleParams:
    vp = preset("ev1")
    return replace(vp, cornering_stiffness_rear_npr=vp.cornering_stiffness_front_npr * vp.lf_m / vp.lr_m)


def oracle_params(vp: VehicleParams) -> Any:
    c_s = vp.cornering_stiffness_front_npr * vp.wheelbase_m / (vp.mass_kg * G * vp.lr_m)
    return SimpleNamespace(
        a=vp.lf_m,
        b=vp.lr_m,
        h_s=vp.cg_height_m,
        m=vp.mass_kg,
        I_z=vp.yaw_inertia_kgm2,
        tire=SimpleNamespace(p_ky1=-c_s, p_dy1=vp.friction_coeff),
        steering=SimpleNamespace(min=-1.2, max=1.2, v_min=-20.0, v_max=20.0),
        longitudinal=SimpleNamespace(v_switch=1e3, a_max=20.0, v_min=0.0, v_max=100.0),
    )


def oracle_run(p: Any, v: float, delta0: float, steer_rates: list[float], interval: float,
               sub: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """RK4 of the oracle; one steering velocity per interval. Returns r and ay after each."""
    x = np.array([0.0, 0.0, delta0, v, 0.0, 0.0, 0.0])
    h = interval / sub
    rs, ays = [], []

    def f(state: np.ndarray, rate: float) -> np.ndarray:
        return np.asarray(vehicle_dynamics_st(list(state), [rate, 0.0], p), dtype=float)

    for rate in steer_rates:
        for _ in range(sub):
            k1 = f(x, rate)
            k2 = f(x + 0.5 * h * k1, rate)
            k3 = f(x + 0.5 * h * k2, rate)
            k4 = f(x + h * k3, rate)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        d = f(x, rate)
        rs.append(x[5])
        ays.append(x[3] * (d[6] + x[5]))
    return np.asarray(rs), np.asarray(ays)


def ours_run(vp: VehicleParams, v: float, sw_deg: list[float], dt: float) -> tuple[list[Signals], np.ndarray]:
    """Our model at constant speed (vx held, accelerator at the zero-torque position)."""
    fp = FleetParams.from_list([vp])
    s = FleetState.initial(1, v0=v)
    sigs: list[Signals] = []
    deltas = [0.0]
    for sw in sw_deg:
        s = replace(s, vx=np.full(1, v))
        s, sig = step(fp, s, Controls.constant(1, sw, pedal_neutral_pct(fp, s.vx), 0.0), dt)
        sigs.append(sig)
        deltas.append(float(s.delta[0]))
    return sigs, np.asarray(deltas)


@pytest.mark.parametrize(
    ("v", "delta"),
    [(5.0, 0.05), (5.0, 0.15), (10.0, 0.03), (10.0, 0.08), (15.0, 0.02), (15.0, 0.04)],
)
def test_steady_cornering_matches_commonroad_st(v: float, delta: float) -> None:
    vp = neutral_van()
    sw = math.degrees(delta) * vp.steering_ratio
    sigs, _ = ours_run(vp, v, [sw] * 60, 0.1)
    r_ours, ay_ours = float(sigs[-1].yaw_rate[0]), float(sigs[-1].ay[0])
    delta_ours = float(sigs[-1].road_wheel_angle_rad[0])
    assert delta_ours == pytest.approx(delta, rel=1e-3)  # actuator settled
    r_ref, ay_ref = oracle_run(oracle_params(vp), v, delta_ours, [0.0] * 60, 0.1)
    assert r_ours == pytest.approx(r_ref[-1], rel=0.015)
    assert ay_ours == pytest.approx(ay_ref[-1], rel=0.015)
    # and both are the neutral-steer / kinematic steady state
    assert r_ref[-1] == pytest.approx(v * delta_ours / vp.wheelbase_m, rel=0.01)


@pytest.mark.parametrize("v", [5.0, 10.0, 15.0])
def test_steering_ramp_transient_matches_commonroad_st(v: float) -> None:
    vp = neutral_van()
    dt = 0.02
    peak_sw = 1.2 * math.degrees(2.0 * vp.wheelbase_m / v**2) * vp.steering_ratio  # ~2.4 m/s^2
    ramp = [peak_sw * min(1.0, k * dt / 1.0) for k in range(1, 151)]  # 1 s ramp, 2 s hold
    sigs, deltas = ours_run(vp, v, ramp, dt)
    rates = list(np.diff(deltas) / dt)
    r_ref, ay_ref = oracle_run(oracle_params(vp), v, 0.0, rates, dt)
    r_ours = np.array([s.yaw_rate[0] for s in sigs])
    ay_ours = np.array([s.ay[0] for s in sigs])
    assert np.max(np.abs(r_ours - r_ref)) <= 0.04 * np.max(np.abs(r_ref))
    assert np.max(np.abs(ay_ours - ay_ref)) <= 0.04 * np.max(np.abs(ay_ref))
    assert np.max(ay_ref) > 1.5  # a real manoeuvre, not a trivially small one
