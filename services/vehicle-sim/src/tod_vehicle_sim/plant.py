"""Plant profiles: the van a detector does not know, drawn per vehicle, on a road it does not know.

``nominal`` is the physics core as it always was (the preset of the drivetrain, linear
tyres, flat dry windless road, the preset's Gaussian sensor noise): the CommonRoad oracle
tests and every earlier result keep their meaning, bit for bit.

``spread``: each van is drawn from a fleet distribution by its own seed,

* payload 0-100 % of the rated 1000 kg on a 2000 kg curb van (the nominal van is the
  50 % one): mass, CG position (the cargo sits 1 m ahead of the rear axle), yaw inertia
  (parallel axes) and CG height follow; CG height then +-10 %;
* tyres: brush model with load transfer (see :mod:`tod_vehicle_sim.physics`), cornering
  stiffness +-20 % (one factor for the set, +-5 % per axle), rolling resistance 0.008-0.013;
* steering: ratio +-5 %, backlash 0.5-3 deg of steering-wheel play, wheel alignment
  offset (sd 0.5 deg at the steering wheel), so the van pulls a little;
* sensors: per-vehicle constant biases (gyro sd 0.003 rad/s, accelerometers sd 0.05 m/s^2,
  steering-angle sensor sd 1 deg, speed scale sd 1 % from tyre wear) plus a first-order
  Gauss-Markov drift (gyro 0.002 rad/s, accelerometers 0.03 m/s^2, 300 s) on top of the
  preset noise;
* road: gentle grades (<= 2 %) and light wind (2 m/s mean, gusts to 5 m/s), dry (mu 0.9).

``adverse``: spread plus the bad day: low-friction patches (mu 0.4) on a fifth of the
40 m cells, gusts to 15 m/s (8 m/s mean wind), grades up to 6 %, sensor noise x3.

The road is a deterministic function of position and the world seed (the same city for
every vehicle of a process): the grade is the slope along the heading of a smooth height
field (two plane waves 250-600 m long, each as steep as the profile's maximum, the sum
clipped at that maximum), friction
patches and gust zones are discs inside a hashed grid of cells. What a vehicle feels is
scaled by its own profile, so nominal vehicles in a mixed fleet still drive the nominal
model exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from functools import cached_property
from typing import Literal, get_args

import numpy as np
import numpy.typing as npt

from tod_vehicle_sim.params import Config, FleetParams, FloatArray, SensorNoise, VehicleParams, preset
from tod_vehicle_sim.physics import Controls, FleetState, Road, Signals, add_sensor_noise, step

PlantProfile = Literal["nominal", "spread", "adverse"]
PLANTS: tuple[PlantProfile, ...] = get_args(PlantProfile)

CURB_MASS_KG = 2000.0
RATED_PAYLOAD_KG = 1000.0
_CURB_CG_FROM_FRONT_M = 1.25  # with 500 kg of cargo the CG is the preset's (lf = 1.4 m)
_CARGO_FROM_FRONT_M = 2.0
_CARGO_GYRATION_M = 1.0
_CURB_IZ_KGM2 = 4775.0  # with 500 kg of cargo: the preset's 5500 kg m^2
_CURB_CG_HEIGHT_M = 0.78
_CARGO_CG_HEIGHT_M = 0.88

#: sensor channels with a per-vehicle bias and drift, in this column order
BIAS_CHANNELS: tuple[str, ...] = ("yaw_rate", "ax", "ay", "sw_deg_executed")


@dataclass(frozen=True)
class RoadSpec:
    """How hard the road and the weather are for one profile."""

    grade_max: float = 0.0  # |grade| limit (rise over run)
    mean_wind_mps: float = 0.0
    gust_peak_mps: float = 0.0
    patch_mu: float | None = None  # friction inside low-mu patches (None: no patches)
    patch_share: float = 0.0  # share of the 40 m cells holding a patch


@dataclass(frozen=True)
class ProfileSpec:
    draw: bool  # vehicle drawn from the fleet distribution
    road: RoadSpec
    noise_scale: float = 1.0


PROFILES: dict[PlantProfile, ProfileSpec] = {
    "nominal": ProfileSpec(draw=False, road=RoadSpec()),
    "spread": ProfileSpec(draw=True, road=RoadSpec(grade_max=0.02, mean_wind_mps=2.0, gust_peak_mps=5.0)),
    "adverse": ProfileSpec(draw=True, noise_scale=3.0,
                           road=RoadSpec(grade_max=0.06, mean_wind_mps=8.0, gust_peak_mps=15.0, patch_mu=0.4,
                                         patch_share=0.2)),
}


@dataclass(frozen=True)
class VehicleDraw:
    """One vehicle of a profile: its true parameters and what the physics core does not model."""

    profile: PlantProfile
    params: VehicleParams
    payload_frac: float = 0.5
    backlash_deg: float = 0.0  # steering-wheel play
    align_offset_deg: float = 0.0  # steering-wheel angle at which the road wheels point straight, negated
    bias: tuple[float, ...] = (0.0,) * len(BIAS_CHANNELS)  # constant sensor biases, BIAS_CHANNELS order
    speed_scale: float = 1.0  # reported speed / true speed
    drift_std: tuple[float, ...] = (0.0,) * len(BIAS_CHANNELS)  # Gauss-Markov drift, stationary sd
    drift_tau_s: float = 300.0


def check_profile(profile: str) -> PlantProfile:
    if profile not in PLANTS:
        raise ValueError(f"unknown plant profile {profile!r}; expected one of {', '.join(PLANTS)}")
    return profile


def loaded_van(base: VehicleParams, payload_frac: float) -> VehicleParams:
    """``base`` with ``payload_frac`` (0..1) of the rated payload instead of the preset's 50 %."""
    if not 0.0 <= payload_frac <= 1.0:
        raise ValueError("payload_frac must be in [0, 1]")
    pl = RATED_PAYLOAD_KG * payload_frac
    m = CURB_MASS_KG + pl
    lf = (CURB_MASS_KG * _CURB_CG_FROM_FRONT_M + pl * _CARGO_FROM_FRONT_M) / m
    iz = (_CURB_IZ_KGM2 + CURB_MASS_KG * (lf - _CURB_CG_FROM_FRONT_M) ** 2
          + pl * ((_CARGO_FROM_FRONT_M - lf) ** 2 + _CARGO_GYRATION_M**2))
    h = (CURB_MASS_KG * _CURB_CG_HEIGHT_M + pl * _CARGO_CG_HEIGHT_M) / m
    wb = base.wheelbase_m
    return replace(base, mass_kg=m, lf_m=lf, lr_m=wb - lf, yaw_inertia_kgm2=iz,
                   cg_height_m=h, roll_arm_m=base.roll_arm_m * h / base.cg_height_m)


def draw_vehicle(config: Config, profile: str, seed: int) -> VehicleDraw:
    """The vehicle ``seed`` of the fleet of ``profile`` in drivetrain ``config`` (deterministic)."""
    prof = check_profile(profile)
    spec = PROFILES[prof]
    base = preset(config)
    if not spec.draw:
        return VehicleDraw(prof, base)
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x7A11])

    def u(lo: float, hi: float) -> float:
        return float(rng.uniform(lo, hi))

    payload = u(0.0, 1.0)
    vp = loaded_van(base, payload)
    k_tyre = u(0.8, 1.2)
    h = vp.cg_height_m * u(0.9, 1.1)
    ratio = base.steering_ratio * u(0.95, 1.05)
    noise = SensorNoise(**{f.name: getattr(base.noise, f.name) * spec.noise_scale for f in fields(SensorNoise)})
    vp = replace(
        vp,
        tyre_model="brush",
        cornering_stiffness_front_npr=base.cornering_stiffness_front_npr * k_tyre * u(0.95, 1.05),
        cornering_stiffness_rear_npr=base.cornering_stiffness_rear_npr * k_tyre * u(0.95, 1.05),
        cg_height_m=h,
        roll_arm_m=vp.roll_arm_m * h / vp.cg_height_m,
        steering_ratio=ratio,
        rolling_resistance=u(0.008, 0.013),
        cd_a_m2=base.cd_a_m2 * u(0.95, 1.05),
        noise=noise,
    )
    bias = (float(rng.normal(0.0, 0.003)), float(rng.normal(0.0, 0.05)), float(rng.normal(0.0, 0.05)),
            float(rng.normal(0.0, 1.0)))
    return VehicleDraw(
        prof, vp, payload_frac=payload, backlash_deg=u(0.5, 3.0),
        align_offset_deg=float(np.clip(rng.normal(0.0, 0.5), -1.5, 1.5)), bias=bias,
        speed_scale=1.0 + float(np.clip(rng.normal(0.0, 0.01), -0.03, 0.03)),
        drift_std=(0.002, 0.03, 0.03, 0.0),
    )


# ---------------------------------------------------------------------------------------- the road

_CELL_PATCH_M = 40.0
_CELL_GUST_M = 80.0
_GUST_SHARE = 0.3


def _hash_uniform(seed: int, i: np.ndarray, j: np.ndarray, salt: int) -> FloatArray:
    """Uniform [0, 1) per integer cell (i, j), deterministic in (seed, salt): splitmix64."""
    a = np.atleast_1d(np.asarray(i, dtype=np.int64)).view(np.uint64)
    b = np.atleast_1d(np.asarray(j, dtype=np.int64)).view(np.uint64)
    z = (a * np.uint64(0x9E3779B97F4A7C15)) ^ (b * np.uint64(0xC2B2AE3D27D4EB4F))
    z = z ^ np.uint64((int(seed) * 0x165667B19E3779F9 + salt * 0x27D4EB2F165667C5) & 0xFFFFFFFFFFFFFFFF)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    out: FloatArray = (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)
    return out


@dataclass(frozen=True)
class RoadArrays:
    """RoadSpecs of N vehicles as arrays (N,)."""

    grade_max: FloatArray
    patch_share: FloatArray
    patch_mu: FloatArray  # inf: no patches
    mean_wind: FloatArray
    gust_peak: FloatArray

    @classmethod
    def of(cls, specs: list[RoadSpec]) -> RoadArrays:
        return cls(
            grade_max=np.asarray([s.grade_max for s in specs], dtype=np.float64),
            patch_share=np.asarray([s.patch_share for s in specs], dtype=np.float64),
            patch_mu=np.asarray([s.patch_mu if s.patch_mu is not None else np.inf for s in specs], dtype=np.float64),
            mean_wind=np.asarray([s.mean_wind_mps for s in specs], dtype=np.float64),
            gust_peak=np.asarray([s.gust_peak_mps for s in specs], dtype=np.float64),
        )


@dataclass(frozen=True)
class World:
    """The city's road and weather, a pure function of position (and the seed)."""

    seed: int = 0

    @cached_property
    def _waves(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        rng = np.random.default_rng([int(self.seed) & 0xFFFFFFFF, 0x6AADE])
        lam = rng.uniform(250.0, 600.0, 2)
        ang = rng.uniform(0.0, 2.0 * math.pi, 2)
        k = 2.0 * math.pi / lam
        return k * np.cos(ang), k * np.sin(ang), rng.uniform(0.0, 2.0 * math.pi, 2)

    @cached_property
    def wind_direction(self) -> float:
        """Direction the mean wind blows to (rad, world)."""
        return float(np.random.default_rng([int(self.seed) & 0xFFFFFFFF, 0x817D]).uniform(0.0, 2.0 * math.pi))

    def grade(self, x: FloatArray, y: FloatArray, psi: FloatArray, grade_max: FloatArray) -> FloatArray:
        """Slope along the heading, clipped at +-grade_max (each wave's slope amplitude is grade_max)."""
        kx, ky, ph = self._waves
        arg = x[:, None] * kx + y[:, None] * ky + ph
        # h = sum A sin(k.x + ph) with A |k| = grade_max: dh/ds = sum A cos(arg) (k . e_psi)
        kn = np.hypot(kx, ky)
        proj = (np.cos(psi)[:, None] * kx + np.sin(psi)[:, None] * ky) / kn
        g = grade_max * (np.cos(arg) * proj).sum(axis=1)
        out: FloatArray = np.clip(g, -grade_max, grade_max)
        return out

    def patch(self, x: FloatArray, y: FloatArray, share: FloatArray) -> np.ndarray:
        """True inside a low-friction patch (a 6-15 m disc in a share of the 40 m cells)."""
        i, j = np.floor(x / _CELL_PATCH_M), np.floor(y / _CELL_PATCH_M)
        ii, jj = i.astype(np.int64), j.astype(np.int64)
        has = _hash_uniform(self.seed, ii, jj, 1) < share
        cx = (i + 0.375 + 0.25 * _hash_uniform(self.seed, ii, jj, 2)) * _CELL_PATCH_M
        cy = (j + 0.375 + 0.25 * _hash_uniform(self.seed, ii, jj, 3)) * _CELL_PATCH_M
        rad = 6.0 + 9.0 * _hash_uniform(self.seed, ii, jj, 4)
        return has & (np.hypot(x - cx, y - cy) < rad)

    def gust(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Gust strength 0..1 (a 1-cos bump over a 25-40 m disc in 30 % of the 80 m cells)
        and its direction (rad, world)."""
        i, j = np.floor(x / _CELL_GUST_M), np.floor(y / _CELL_GUST_M)
        ii, jj = i.astype(np.int64), j.astype(np.int64)
        has = _hash_uniform(self.seed, ii, jj, 11) < _GUST_SHARE
        cx, cy = (i + 0.5) * _CELL_GUST_M, (j + 0.5) * _CELL_GUST_M
        rad = 25.0 + 15.0 * _hash_uniform(self.seed, ii, jj, 12)
        d = np.hypot(x - cx, y - cy)
        strength = np.where(has & (d < rad), 0.5 * (1.0 + np.cos(math.pi * np.minimum(d / rad, 1.0))), 0.0)
        strength = strength * (0.6 + 0.4 * _hash_uniform(self.seed, ii, jj, 13))
        direction = self.wind_direction + (_hash_uniform(self.seed, ii, jj, 14) - 0.5) * (math.pi / 3.0)
        return strength, direction

    def road(self, params: FleetParams, state: FleetState, specs: list[RoadSpec] | RoadArrays) -> Road:
        """What each vehicle meets at its current position, scaled by its profile's RoadSpec."""
        x, y, psi = state.x, state.y, state.psi
        ra = specs if isinstance(specs, RoadArrays) else RoadArrays.of(specs)
        gmax, share, pmu, mean, peak = ra.grade_max, ra.patch_share, ra.patch_mu, ra.mean_wind, ra.gust_peak
        grade = self.grade(x, y, psi, gmax)
        mu = np.where(self.patch(x, y, share), np.minimum(params.mu, pmu), params.mu)
        strength, gdir = self.gust(x, y)
        wd = self.wind_direction
        gust = strength * np.maximum(peak - mean, 0.0)
        wx = mean * math.cos(wd) + gust * np.cos(gdir)
        wy = mean * math.sin(wd) + gust * np.sin(gdir)
        return Road(grade=grade, mu=mu, wind_x=wx, wind_y=wy)


# ---------------------------------------------------------------------------------------- the plant


class FleetPlant:
    """N vehicles with their profiles: actuator, physics core on the world's road, sensors.

    ``step(controls, dt)`` is the physics :func:`~tod_vehicle_sim.physics.step` wrapped in
    what the core does not model (steering backlash and misalignment before it; the road
    during it; sensor noise, bias and drift after it). With only nominal vehicles it is
    exactly ``step`` followed by ``add_sensor_noise`` with ``noise_rng``.
    """

    def __init__(self, noise_rng: np.random.Generator, world: World | None = None) -> None:
        self.noise_rng = noise_rng
        self.world = world or World()
        self.draws: list[VehicleDraw] = []
        self.params: FleetParams | None = None
        self.state: FleetState | None = None
        self._column = np.zeros(0)  # steering column position after the backlash, deg
        self._drift = np.zeros((0, len(BIAS_CHANNELS)))
        self._drift_rng = np.random.default_rng([int(world.seed if world else 0) & 0xFFFFFFFF, 0xD21F7])
        self._extended = False

    @property
    def n(self) -> int:
        return len(self.draws)

    def add(self, draw: VehicleDraw, *, x0: float, y0: float, psi0: float, v0: float = 0.0) -> int:
        """Add one vehicle at the given pose; returns its index."""
        return self.extend([draw], x0=x0, y0=y0, psi0=psi0, v0=v0)[0]

    def extend(self, draws: list[VehicleDraw], *, x0: npt.ArrayLike, y0: npt.ArrayLike, psi0: npt.ArrayLike,
               v0: npt.ArrayLike = 0.0) -> list[int]:
        """Add vehicles at the given poses (arrays or scalars); returns their indices."""
        k = len(draws)
        first = self.n
        self.draws.extend(draws)
        self.params = FleetParams.from_list([d.params for d in self.draws])
        new = FleetState.initial(k, x0=x0, y0=y0, psi0=psi0, v0=v0)
        self.state = new if self.state is None else FleetState.concat([self.state, new])
        self._column = np.append(self._column, np.zeros(k))
        self._drift = np.vstack([self._drift, np.zeros((k, len(BIAS_CHANNELS)))])
        self._extended = any(d.profile != "nominal" for d in self.draws)
        self._specs = RoadArrays.of([PROFILES[d.profile].road for d in self.draws])
        self._backlash = np.asarray([d.backlash_deg for d in self.draws])
        self._align = np.asarray([d.align_offset_deg for d in self.draws])
        self._bias = np.asarray([d.bias for d in self.draws])
        self._drift_std = np.asarray([d.drift_std for d in self.draws])
        self._drift_tau = np.asarray([d.drift_tau_s for d in self.draws])
        self._speed_scale = np.asarray([d.speed_scale for d in self.draws])
        return list(range(first, self.n))

    def step(self, u: Controls, dt: float) -> Signals:
        """Advance every vehicle by ``dt`` and return what its sensors report."""
        if self.params is None or self.state is None:
            raise RuntimeError("no vehicle in the plant")
        p = self.params
        if not self._extended:
            self.state, sig = step(p, self.state, u, dt)
            return add_sensor_noise(p, sig, self.noise_rng)
        # steering: play in the column (backlash), then the wheel alignment offset
        sw = np.asarray(u.sw_deg, dtype=np.float64)
        half = 0.5 * self._backlash
        self._column = np.clip(self._column, sw - half, sw + half)
        u_eff = Controls(sw_deg=self._column + self._align, accel_pct=u.accel_pct, brake_pct=u.brake_pct)
        road = self.world.road(p, self.state, self._specs)
        self.state, sig = step(p, self.state, u_eff, dt, road)
        sig = add_sensor_noise(p, sig, self.noise_rng)
        a = np.exp(-dt / self._drift_tau)
        self._drift = self._drift * a[:, None] + self._drift_std * np.sqrt(1.0 - a * a)[:, None] * (
            self._drift_rng.standard_normal(self._drift.shape))
        off = self._bias + self._drift
        return replace(
            sig,
            yaw_rate=sig.yaw_rate + off[:, 0],
            ax=sig.ax + off[:, 1],
            ay=sig.ay + off[:, 2],
            sw_deg_executed=sig.sw_deg_executed - self._align + off[:, 3],
            vx_mps=sig.vx_mps * self._speed_scale,
        )
