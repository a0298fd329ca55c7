"""Plant profiles: spread and adverse vans really differ from the nominal model (and from each
other), the road and the weather act on them, sensors carry biases, and all of it is
deterministic by seed; nominal stays the core bit for bit.

Figures (observed at writing): steady-state yaw-rate gain at 10 m/s and 45 deg of steering
wheel across 50 drawn ev1 vans: range ~15 % of the mean, sd ~3.5 % (nominal: 0); brush tyres
on mu 0.4 saturate at ay ~3.8 m/s^2 (mu g = 3.9).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from tod_vehicle_sim.params import FleetParams, G, preset
from tod_vehicle_sim.physics import Controls, FleetState, Road, Signals, add_sensor_noise, pedal_neutral_pct, step
from tod_vehicle_sim.plant import (
    PLANTS,
    PROFILES,
    RATED_PAYLOAD_KG,
    FleetPlant,
    World,
    check_profile,
    draw_vehicle,
    loaded_van,
)

DT = 0.1


def _yaw_gain(profile: str, n: int = 50, v: float = 10.0, sw: float = 45.0) -> np.ndarray:
    """Steady-state yaw rate per rad of steering wheel, speed held, flat road, no sensors."""
    p = FleetParams.from_list([draw_vehicle("ev1", profile, seed).params for seed in range(n)])
    s = FleetState.initial(n, v0=v)
    for _ in range(60):
        s, sig = step(p, s, Controls.constant(n, sw, pedal_neutral_pct(p, s.vx), 0.0), DT)
        s = replace(s, vx=np.full(n, v))
    out: np.ndarray = sig.yaw_rate / math.radians(sw)
    return out


def test_yaw_rate_gain_spreads_across_a_drawn_fleet_and_not_for_nominal() -> None:
    nominal = _yaw_gain("nominal")
    assert np.all(nominal == nominal[0])
    for profile in ("spread", "adverse"):  # adverse draws the same vans (plus its road and noise)
        g = _yaw_gain(profile)
        assert (g.max() - g.min()) / g.mean() > 0.08, profile
        assert g.std() / g.mean() > 0.02, profile
        assert len(np.unique(g)) == g.size
        # the fleet straddles the nominal van, it is not biased away from it
        assert g.min() < nominal[0] < g.max()


def test_the_fleet_distribution_has_the_documented_ranges() -> None:
    nom = preset("ev4")
    draws = [draw_vehicle("ev4", "spread", seed) for seed in range(200)]
    payload = np.array([d.payload_frac for d in draws])
    assert payload.min() < 0.05 and payload.max() > 0.95
    mass = np.array([d.params.mass_kg for d in draws])
    np.testing.assert_allclose(mass, 2000.0 + RATED_PAYLOAD_KG * payload)
    ratio = np.array([d.params.steering_ratio for d in draws]) / nom.steering_ratio
    assert 0.95 <= ratio.min() < 0.96 and 1.04 < ratio.max() <= 1.05
    cf = np.array([d.params.cornering_stiffness_front_npr for d in draws]) / nom.cornering_stiffness_front_npr
    assert cf.min() < 0.85 and cf.max() > 1.15 and cf.min() >= 0.76 and cf.max() <= 1.26
    assert all(d.params.tyre_model == "brush" for d in draws)
    assert all(0.5 <= d.backlash_deg <= 3.0 for d in draws)
    # the half-loaded van is the preset (mass, CG, yaw inertia)
    half = loaded_van(nom, 0.5)
    assert half.mass_kg == pytest.approx(nom.mass_kg) and half.lf_m == pytest.approx(nom.lf_m)
    assert half.yaw_inertia_kgm2 == pytest.approx(nom.yaw_inertia_kgm2)
    assert half.cg_height_m == pytest.approx(nom.cg_height_m)
    assert loaded_van(nom, 1.0).lf_m > nom.lf_m > loaded_van(nom, 0.0).lf_m  # cargo sits behind the CG
    # adverse: the same vans, three times the sensor noise
    adv = draw_vehicle("ev4", "adverse", 7)
    spr = draw_vehicle("ev4", "spread", 7)
    assert adv.params.mass_kg == spr.params.mass_kg
    assert adv.params.noise.yaw_rate_radps == pytest.approx(3.0 * nom.noise.yaw_rate_radps)
    assert draw_vehicle("ev4", "nominal", 7).params == nom


def _circle(road_mu: float, tyre: str) -> float:
    """Peak lateral acceleration of a van driven into a hard turn at 12 m/s."""
    vp = replace(preset("ev1"), tyre_model=tyre)  # type: ignore[arg-type]
    p = FleetParams.from_list([vp])
    s = FleetState.initial(1, v0=12.0)
    road = Road(grade=np.zeros(1), mu=np.full(1, road_mu), wind_x=np.zeros(1), wind_y=np.zeros(1))
    peak = 0.0
    for _ in range(60):
        s, sig = step(p, s, Controls.constant(1, 300.0, pedal_neutral_pct(p, s.vx), 0.0), DT, road)
        peak = max(peak, abs(float(sig.ay[0])))
    return peak


def test_low_friction_saturates_lateral_acceleration_near_mu_g() -> None:
    low = _circle(0.4, "brush")
    assert 0.85 * 0.4 * G < low <= 1.02 * 0.4 * G
    dry = _circle(0.9, "brush")
    assert dry > 1.8 * low
    assert dry < 0.9 * G  # load transfer and load sensitivity cost grip below mu g


def test_linear_range_of_the_brush_tyre_is_the_nominal_tyre() -> None:
    """Small slip: brush tyres (at the reference loads) give the nominal response within 1 %."""
    vps = [preset("ev1"), replace(preset("ev1"), tyre_model="brush")]
    p = FleetParams.from_list(vps)
    s = FleetState.initial(2, v0=10.0)
    for _ in range(50):
        s, sig = step(p, s, Controls.constant(2, 15.0, pedal_neutral_pct(p, s.vx), 0.0), DT)
    assert sig.yaw_rate[1] == pytest.approx(sig.yaw_rate[0], rel=0.01)
    assert sig.yaw_rate[1] != sig.yaw_rate[0]


def _drive_straight(road: Road, ticks: int = 40, v: float = 10.0) -> tuple[FleetState, Signals, float]:
    """Final state and signals, and the mean of (measured ax - dv/dt) over the last second."""
    vp = replace(preset("ev1"), tyre_model="brush")
    p = FleetParams.from_list([vp])
    s = FleetState.initial(1, v0=v)
    gap = []
    for k in range(ticks):
        v_prev = float(s.vx[0])
        s, sig = step(p, s, Controls.constant(1, 0.0, pedal_neutral_pct(p, s.vx), 0.0), DT, road)
        if k >= ticks - 10:
            gap.append(float(sig.ax[0]) - (float(s.vx[0]) - v_prev) / DT)
    return s, sig, float(np.mean(gap))


def _road(grade: float = 0.0, wind_y: float = 0.0, mu: float = 0.9) -> Road:
    return Road(grade=np.full(1, grade), mu=np.full(1, mu), wind_x=np.zeros(1), wind_y=np.full(1, wind_y))


def test_grade_and_crosswind_change_ax_ay_and_the_path() -> None:
    flat_s, flat, flat_gap = _drive_straight(_road())
    assert flat_s.psi[0] == 0.0 and flat.ay[0] == 0.0 and abs(flat_gap) < 0.02
    up_s, up, up_gap = _drive_straight(_road(grade=0.06))
    # a held pedal loses speed uphill; the accelerometer reads the slope on top of dv/dt (g sin theta)
    assert up_s.vx[0] < flat_s.vx[0] - 1.0
    assert up_gap == pytest.approx(G * 0.06 / math.sqrt(1 + 0.06**2), abs=0.03)
    assert up.pitch[0] < -0.05  # nose up
    assert up.az[0] < flat.az[0]
    # a 15 m/s crosswind from the right (blowing to +y, the van heads +x) pushes it left and yaws it
    wind_s, wind, _ = _drive_straight(_road(wind_y=15.0))
    assert wind_s.y[0] > 0.3
    assert abs(wind_s.psi[0]) > 0.005
    assert abs(wind.ay[0]) > 0.05


def test_the_world_is_deterministic_and_has_the_profile_features() -> None:
    xs, ys = np.meshgrid(np.arange(-800.0, 800.0, 4.0), np.arange(-800.0, 800.0, 4.0))
    x, y = xs.ravel(), ys.ravel()
    n = x.size
    w = World(5)
    g = w.grade(x, y, np.zeros(n), np.full(n, 0.06))  # streets along x ...
    g_north = w.grade(x, y, np.full(n, math.pi / 2), np.full(n, 0.06))  # ... and along y
    assert max(np.abs(g).max(), np.abs(g_north).max()) == pytest.approx(0.06)
    assert np.mean(np.abs(g) > 0.03) > 0.2
    np.testing.assert_array_equal(g, World(5).grade(x, y, np.zeros(n), np.full(n, 0.06)))
    assert not np.array_equal(g, World(6).grade(x, y, np.zeros(n), np.full(n, 0.06)))
    patch = w.patch(x, y, np.full(n, PROFILES["adverse"].road.patch_share))
    assert 0.01 < patch.mean() < 0.15
    assert not w.patch(x, y, np.zeros(n)).any()
    strength, _ = w.gust(x, y)
    assert strength.max() > 0.95 and 0.01 < np.mean(strength > 0.5) < 0.2
    # what a vehicle meets is scaled by its profile: nominal vehicles meet a calm, dry, flat road
    specs = [PROFILES["nominal"].road, PROFILES["adverse"].road]
    p = FleetParams.from_list([preset("ev1"), preset("ev1")])
    gusty = np.flatnonzero(strength > 0.9)[0]
    s = FleetState.initial(2, x0=x[gusty], y0=y[gusty])
    road = w.road(p, s, specs)
    assert road.grade[0] == 0.0 and road.wind_x[0] == 0.0 and road.wind_y[0] == 0.0 and road.mu[0] == p.mu[0]
    assert math.hypot(road.wind_x[1], road.wind_y[1]) > 12.0


def test_sensor_bias_shows_in_the_mean_of_a_standstill_signal() -> None:
    n, ticks = 20, 300
    fleets = {}
    for profile in ("nominal", "spread"):
        plant = FleetPlant(np.random.default_rng(3), World(1))
        draws = [draw_vehicle("ev2", profile, seed) for seed in range(n)]
        for d in draws:
            plant.add(d, x0=0.0, y0=0.0, psi0=0.0)
        r = np.zeros((ticks, n))
        sw = np.zeros((ticks, n))
        for k in range(ticks):
            sig = plant.step(Controls.constant(n, 0.0, 0.0, 30.0), DT)
            r[k], sw[k] = sig.yaw_rate, sig.sw_deg_executed
        fleets[profile] = (draws, r.mean(axis=0), sw.mean(axis=0))
    _, r_nom, sw_nom = fleets["nominal"]
    sem = preset("ev2").noise.yaw_rate_radps / math.sqrt(ticks)
    assert np.abs(r_nom).max() < 5 * sem and np.abs(sw_nom).max() < 0.2
    draws, r_spr, sw_spr = fleets["spread"]
    bias = np.array([d.bias[0] for d in draws])
    # the standstill mean is the bias plus the (slow) drift: correlated with the drawn bias, far from 0
    assert np.corrcoef(bias, r_spr)[0, 1] > 0.8
    assert np.abs(r_spr).max() > 20 * sem
    sas = np.array([d.bias[3] for d in draws])
    np.testing.assert_allclose(sw_spr, sas, atol=0.15)


def test_nominal_plant_is_the_core_bit_for_bit() -> None:
    n = 3
    plant = FleetPlant(np.random.default_rng(9), World(4))
    for i, c in enumerate(("ev1", "ev2", "ev4")):
        plant.add(draw_vehicle(c, "nominal", i), x0=10.0 * i, y0=0.0, psi0=0.3, v0=5.0)  # type: ignore[arg-type]
    p = FleetParams.from_list([preset("ev1"), preset("ev2"), preset("ev4")])
    s = FleetState.initial(n, x0=[0.0, 10.0, 20.0], psi0=0.3, v0=5.0)
    rng = np.random.default_rng(9)
    for k in range(30):
        u = Controls.constant(n, [100.0 * math.sin(k / 5), 0.0, -50.0], 30.0, 0.0)
        got = plant.step(u, DT)
        s, sig = step(p, s, u, DT)
        want = add_sensor_noise(p, sig, rng)
        for name in ("yaw_rate", "ay", "ax", "x", "y", "heading", "sw_deg_executed", "vx_mps", "motor_torque_nm"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)


def test_mixed_fleet_leaves_nominal_vehicles_untouched() -> None:
    def run(profiles: list[str]) -> Signals:
        plant = FleetPlant(np.random.default_rng(2), World(8))
        for i, prof in enumerate(profiles):
            plant.add(draw_vehicle("ev4", prof, i), x0=37.0 * i, y0=11.0 * i, psi0=0.1, v0=8.0)
        for k in range(40):
            sig = plant.step(Controls.constant(len(profiles), 60.0 * math.sin(k / 7), 28.0, 0.0), DT)
        return sig

    mixed = run(["nominal", "adverse", "spread"])
    alone = run(["nominal", "nominal", "nominal"])
    # same noise stream (the nominal noise is drawn for the whole fleet), so vehicle 0 is identical
    for name in ("yaw_rate", "ay", "ax", "x", "y", "vx_mps"):
        assert getattr(mixed, name)[0] == getattr(alone, name)[0], name
        assert getattr(mixed, name)[1] != getattr(alone, name)[1], name


def test_draws_and_plants_are_deterministic_by_seed() -> None:
    assert draw_vehicle("ev1", "spread", 42) == draw_vehicle("ev1", "spread", 42)
    assert draw_vehicle("ev1", "spread", 42) != draw_vehicle("ev1", "spread", 43)

    def run(seed: int) -> np.ndarray:
        plant = FleetPlant(np.random.default_rng(seed), World(seed))
        for i in range(4):
            plant.add(draw_vehicle("ev2", "adverse", seed * 10 + i), x0=50.0 * i, y0=0.0, psi0=0.0, v0=10.0)
        out = []
        for k in range(50):
            sig = plant.step(Controls.constant(4, 30.0 * math.sin(k / 4), 25.0, 0.0), DT)
            out.append(np.concatenate([sig.yaw_rate, sig.ay, sig.ax, sig.x]))
        return np.asarray(out)

    np.testing.assert_array_equal(run(1), run(1))
    assert not np.array_equal(run(1), run(2))


def test_bad_profile_names_are_refused() -> None:
    assert PLANTS == ("nominal", "spread", "adverse")
    with pytest.raises(ValueError, match="unknown plant profile"):
        check_profile("wet")
    with pytest.raises(ValueError, match="unknown plant profile"):
        draw_vehicle("ev1", "wet", 0)
    with pytest.raises(ValueError, match="payload_frac"):
        loaded_van(preset("ev1"), 1.5)
    with pytest.raises(ValueError, match="tyre model"):
        FleetParams.from_list([replace(preset("ev1"), tyre_model="slick")])  # type: ignore[arg-type]
