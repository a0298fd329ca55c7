"""Parameters of the electric delivery van and their stacked (fleet) form.

Conventions shared by the whole stack: body frame x forward, y left, z up; LEFT is
positive (steering wheel angle, road-wheel angle, yaw rate, lateral acceleration).

Drivetrain configurations and motor slots (columns of every ``(N, 4)`` motor array):

========  ============================================  =============================
config    motors                                        slot order
========  ============================================  =============================
``ev1``   one central motor on the rear axle (open      0 = rear
          differential: equal torque left/right)
``ev2``   two central motors, one per axle (open        0 = front, 1 = rear
          differentials)
``ev4``   four in-wheel motors (gear 1) with left/      0 = front-left, 1 = front-right,
          right torque vectoring                        2 = rear-left, 3 = rear-right
========  ============================================  =============================

Unused slots are masked out (``FleetParams.motor_mask``) and always report zero.
Wheel columns of ``(N, 4)`` wheel arrays are always FL, FR, RL, RR.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Literal, get_args

import numpy as np
import numpy.typing as npt

Config = Literal["ev1", "ev2", "ev4"]
TyreModel = Literal["linear", "brush"]
CONFIGS: tuple[Config, ...] = get_args(Config)
MAX_MOTORS = 4
G = 9.81

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: Lithium-ion (NMC) cell open-circuit voltage vs SOC; a 108s pack gives ~400 V nominal.
_SOC_BREAKPOINTS = (0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.0)
_CELL_OCV_V = (3.00, 3.30, 3.45, 3.55, 3.62, 3.68, 3.74, 3.82, 3.90, 3.98, 4.07, 4.18)
_CELLS_SERIES = 108


@dataclass(frozen=True)
class MotorParams:
    """One traction motor: torque-speed envelope, gear, regeneration, efficiency."""

    peak_torque_nm: float
    peak_power_w: float
    max_speed_rpm: float
    gear_ratio: float
    regen_torque_frac: float = 0.6  # regen torque limit as a fraction of peak torque
    regen_power_w: float = 0.0  # 0 -> same as peak_power_w
    eta_peak: float = 0.95  # efficiency at full load
    eta_drop: float = 0.12  # eta = eta_peak - eta_drop * (1 - |T| / T_peak)**2

    @property
    def base_speed_radps(self) -> float:
        """Corner of the envelope: constant torque below, constant power above."""
        return self.peak_power_w / self.peak_torque_nm


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of the Gaussian noise added by ``physics.add_sensor_noise``."""

    position_m: float = 0.3
    heading_rad: float = 0.003
    yaw_rate_radps: float = 0.002
    accel_mps2: float = 0.05
    velocity_mps: float = 0.03
    roll_pitch_rad: float = 0.001
    voltage_v: float = 0.3
    current_a: float = 0.3
    soc: float = 0.0005
    wheel_speed_radps: float = 0.05
    motor_speed_rpm: float = 2.0
    motor_torque_nm: float = 1.0
    motor_power_w: float = 30.0
    steering_deg: float = 0.3


@dataclass(frozen=True)
class VehicleParams:
    """An electric last-mile delivery van (loaded ~2.5 t, 3.0 m wheelbase)."""

    config: Config = "ev1"
    motors: tuple[MotorParams, ...] = (
        MotorParams(peak_torque_nm=400.0, peak_power_w=135e3, max_speed_rpm=12000.0, gear_ratio=10.0),
    )
    # chassis
    mass_kg: float = 2500.0
    lf_m: float = 1.4  # CG to front axle
    lr_m: float = 1.6  # CG to rear axle
    track_m: float = 1.7
    cg_height_m: float = 0.8
    yaw_inertia_kgm2: float = 5500.0
    # tires (per axle, linear region) and road
    cornering_stiffness_front_npr: float = 100e3
    cornering_stiffness_rear_npr: float = 130e3
    friction_coeff: float = 0.9
    wheel_radius_m: float = 0.36
    # steering
    steering_ratio: float = 16.0
    sw_lock_deg: float = 540.0
    steer_tau_s: float = 0.12  # first-order actuator lag
    sw_rate_max_degps: float = 800.0  # rate limit, at the steering wheel
    # resistances and brakes
    cd_a_m2: float = 1.33  # Cd 0.35 x 3.8 m^2
    air_density_kgpm3: float = 1.2
    rolling_resistance: float = 0.010
    brake_max_decel_mps2: float = 8.0  # at 100 % brake pedal
    brake_front_share: float = 0.6
    # pedal map (one-pedal style): the accelerator position giving zero torque rises with
    # speed, so a held pedal settles at a speed (cruise 30-50 km/h at ~20-35 %).
    pedal_neutral_pct_ref: float = 25.0
    pedal_neutral_ref_speed_mps: float = 11.1
    pedal_neutral_max_pct: float = 45.0
    coast_regen_decel_mps2: float = 0.8  # regen at fully released accelerator
    regen_fade_lo_mps: float = 1.0  # regen fades out below this ...
    regen_fade_hi_mps: float = 3.0  # ... and is fully available above this
    max_speed_mps: float = 25.0  # governor (90 km/h)
    # ev4 torque vectoring: yaw moment demand per rad of road-wheel angle
    tv_gain_nm_per_rad: float = 0.0
    # roll / pitch (first-order responses to ay / ax)
    roll_stiffness_nmprad: float = 170e3
    roll_arm_m: float = 0.6  # CG height above roll axis
    roll_tau_s: float = 0.25
    pitch_stiffness_nmprad: float = 750e3
    pitch_tau_s: float = 0.20
    # battery (equivalent circuit OCV(SOC) - I R0)
    soc_breakpoints: tuple[float, ...] = _SOC_BREAKPOINTS
    ocv_v: tuple[float, ...] = tuple(v * _CELLS_SERIES for v in _CELL_OCV_V)
    capacity_ah: float = 187.5  # 75 kWh at 400 V
    r0_ohm: float = 0.08
    aux_power_w: float = 800.0
    # numerics
    blend_lo_mps: float = 1.0  # purely kinematic single-track below ...
    blend_hi_mps: float = 3.0  # ... purely dynamic above (smoothstep in between)
    max_substep_s: float = 0.02
    # sensor noise (standard deviations)
    noise: SensorNoise = field(default_factory=SensorNoise)
    # tyre model: "linear" (today's: linear in slip, secant-saturated at mu Fz per axle) or
    # "brush" (per-wheel brush/Fiala model, combined slip by the friction ellipse, load-
    # sensitive stiffness and friction, lateral load transfer). See tod_vehicle_sim.physics.
    tyre_model: TyreModel = "linear"
    tyre_ref_load_front_n: float = 2500.0 * G * 1.6 / 3.0 / 2.0  # per wheel, where stiffness = Cf / 2
    tyre_ref_load_rear_n: float = 2500.0 * G * 1.4 / 3.0 / 2.0
    tyre_stiffness_load_sens: float = 0.3  # C_w = C0 (Fz/Fz0) (1 + k (1 - Fz/Fz0))
    tyre_mu_load_sens: float = 0.1  # mu_w = mu (1 - k (Fz/Fz0 - 1))
    roll_stiffness_front_share: float = 0.55  # share of the lateral load transfer on the front axle
    # crosswind: side force 0.5 rho Cy A v_lat |v_lat| at a centre of pressure ahead of the CG
    side_area_m2: float = 7.5
    side_force_coeff: float = 0.9
    side_cp_ahead_m: float = 0.3

    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    @property
    def understeer_gradient(self) -> float:
        """K in rad per m/s^2: delta = L/R + K * ay (steady state, small angles)."""
        m, lf, lr = self.mass_kg, self.lf_m, self.lr_m
        return m / self.wheelbase_m * (
            lr / self.cornering_stiffness_front_npr - lf / self.cornering_stiffness_rear_npr
        )

    @property
    def road_wheel_lock_rad(self) -> float:
        return math.radians(self.sw_lock_deg) / self.steering_ratio

    @property
    def capacity_kwh(self) -> float:
        return self.capacity_ah * float(np.mean(self.ocv_v)) / 1000.0


NOISE_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(SensorNoise))

N_MOTORS: dict[Config, int] = {"ev1": 1, "ev2": 2, "ev4": 4}

#: motor slot -> share of that motor's speed/torque per wheel (FL, FR, RL, RR); rows sum to 1.
_TOPOLOGY: dict[Config, tuple[tuple[float, float, float, float], ...]] = {
    "ev1": ((0.0, 0.0, 0.5, 0.5),),
    "ev2": ((0.5, 0.5, 0.0, 0.0), (0.0, 0.0, 0.5, 0.5)),
    "ev4": ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
}
#: torque-vectoring side sign per ev4 slot: a positive (left) yaw moment takes torque from
#: the left wheels and gives it to the right ones.
_TV_SIDE = (-1.0, 1.0, -1.0, 1.0)


def preset(config: Config) -> VehicleParams:
    """The van in one of its drivetrain configurations (same total peak power ~135-140 kW)."""
    if config == "ev1":
        return VehicleParams()
    if config == "ev2":
        central = MotorParams(peak_torque_nm=200.0, peak_power_w=70e3, max_speed_rpm=12000.0, gear_ratio=10.0)
        return VehicleParams(config="ev2", motors=(central, central))
    if config == "ev4":
        hub = MotorParams(peak_torque_nm=1000.0, peak_power_w=35e3, max_speed_rpm=1500.0, gear_ratio=1.0)
        return VehicleParams(config="ev4", motors=(hub, hub, hub, hub), tv_gain_nm_per_rad=10e3)
    raise ValueError(f"unknown drivetrain config {config!r}; expected one of {CONFIGS}")


def _col(values: list[float]) -> FloatArray:
    return np.asarray(values, dtype=np.float64)


@dataclass(frozen=True)
class FleetParams:
    """``VehicleParams`` of N vehicles stacked into arrays: (N,) or (N, 4) (motor slots or wheels)."""

    configs: tuple[Config, ...]
    mass: FloatArray
    lf: FloatArray
    lr: FloatArray
    track: FloatArray
    h_cg: FloatArray
    iz: FloatArray
    cf: FloatArray
    cr: FloatArray
    mu: FloatArray
    rw: FloatArray
    steering_ratio: FloatArray
    delta_lock: FloatArray  # road-wheel lock, rad
    steer_tau: FloatArray
    delta_rate_max: FloatArray  # road-wheel rate limit, rad/s
    cd_a: FloatArray
    rho: FloatArray
    crr: FloatArray
    brake_max_decel: FloatArray
    brake_front_share: FloatArray
    pedal_neutral_ref: FloatArray  # fraction 0..1
    pedal_neutral_ref_speed: FloatArray
    pedal_neutral_max: FloatArray  # fraction 0..1
    coast_regen_decel: FloatArray
    regen_fade_lo: FloatArray
    regen_fade_hi: FloatArray
    max_speed: FloatArray
    tv_gain: FloatArray
    roll_stiffness: FloatArray
    roll_arm: FloatArray
    roll_tau: FloatArray
    pitch_stiffness: FloatArray
    pitch_tau: FloatArray
    capacity_ah: FloatArray
    r0: FloatArray
    aux_power: FloatArray
    blend_lo: FloatArray
    blend_hi: FloatArray
    soc_breakpoints: FloatArray  # (K,), shared by the fleet
    ocv_table: FloatArray  # (N, K)
    # motors, (N, 4) per slot; masked slots hold harmless values (torque 0, speeds 1)
    motor_mask: BoolArray
    motor_count: npt.NDArray[np.int64]
    peak_torque: FloatArray
    peak_power: FloatArray
    max_speed_radps: FloatArray
    gear: FloatArray
    regen_torque: FloatArray  # regen torque limit, Nm
    regen_power: FloatArray
    eta_peak: FloatArray
    eta_drop: FloatArray
    motor_to_wheel: FloatArray  # (N, 4 motors, 4 wheels), rows sum to 1 for active motors
    wheel_contact: FloatArray  # (N, 4, 4): 1 where the motor drives the wheel
    tv_side: FloatArray  # (N, 4): -1 left / +1 right for vectoring motors, else 0
    wheel_x: FloatArray  # (N, 4) wheel positions in the body frame (FL, FR, RL, RR)
    wheel_y: FloatArray
    noise_std: FloatArray  # (N, len(NOISE_FIELDS)) standard deviations, columns as NOISE_FIELDS
    # brush tyres (only read where ``brush`` is True; see VehicleParams)
    brush: BoolArray
    fz0: FloatArray  # (N, 4) reference wheel loads FL, FR, RL, RR
    tyre_kc: FloatArray
    tyre_kmu: FloatArray
    roll_share_front: FloatArray
    side_area: FloatArray
    side_cy: FloatArray
    side_cp: FloatArray
    max_substep: float

    @property
    def n(self) -> int:
        return len(self.configs)

    @property
    def wheelbase(self) -> FloatArray:
        return self.lf + self.lr

    @property
    def any_brush(self) -> bool:
        return bool(self.brush.any())

    @classmethod
    def from_list(cls, vehicles: list[VehicleParams]) -> FleetParams:
        if not vehicles:
            raise ValueError("a fleet needs at least one vehicle")
        bps = vehicles[0].soc_breakpoints
        for v in vehicles:
            if v.config not in N_MOTORS:
                raise ValueError(f"unknown drivetrain config {v.config!r}")
            if len(v.motors) != N_MOTORS[v.config]:
                raise ValueError(f"{v.config} needs {N_MOTORS[v.config]} motors, got {len(v.motors)}")
            if v.soc_breakpoints != bps or len(v.ocv_v) != len(bps):
                raise ValueError("all vehicles of a fleet must share the same OCV(SOC) breakpoints")
            if v.tyre_model not in ("linear", "brush"):
                raise ValueError(f"unknown tyre model {v.tyre_model!r}")
            if v.max_substep_s <= 0.0 or v.blend_hi_mps <= v.blend_lo_mps:
                raise ValueError("max_substep_s must be > 0 and blend_hi_mps > blend_lo_mps")
        n = len(vehicles)

        def motor_field(name: str, inactive: float) -> FloatArray:
            out = np.full((n, MAX_MOTORS), inactive)
            for i, v in enumerate(vehicles):
                for k, mp in enumerate(v.motors):
                    out[i, k] = float(getattr(mp, name))
            return out

        mask = np.zeros((n, MAX_MOTORS), dtype=np.bool_)
        topo = np.zeros((n, MAX_MOTORS, 4))
        tv_side = np.zeros((n, MAX_MOTORS))
        for i, v in enumerate(vehicles):
            k = N_MOTORS[v.config]
            mask[i, :k] = True
            topo[i, :k, :] = np.asarray(_TOPOLOGY[v.config])
            if v.config == "ev4":
                tv_side[i] = _TV_SIDE
        regen_power = motor_field("regen_power_w", 1.0)
        peak_power = motor_field("peak_power_w", 1.0)
        regen_power = np.where(mask & (regen_power <= 0.0), peak_power, regen_power)
        peak_torque = np.where(mask, motor_field("peak_torque_nm", 0.0), 0.0)
        lf = _col([v.lf_m for v in vehicles])
        lr = _col([v.lr_m for v in vehicles])
        half = _col([v.track_m / 2.0 for v in vehicles])
        return cls(
            configs=tuple(v.config for v in vehicles),
            mass=_col([v.mass_kg for v in vehicles]),
            lf=lf,
            lr=lr,
            track=2.0 * half,
            h_cg=_col([v.cg_height_m for v in vehicles]),
            iz=_col([v.yaw_inertia_kgm2 for v in vehicles]),
            cf=_col([v.cornering_stiffness_front_npr for v in vehicles]),
            cr=_col([v.cornering_stiffness_rear_npr for v in vehicles]),
            mu=_col([v.friction_coeff for v in vehicles]),
            rw=_col([v.wheel_radius_m for v in vehicles]),
            steering_ratio=_col([v.steering_ratio for v in vehicles]),
            delta_lock=_col([v.road_wheel_lock_rad for v in vehicles]),
            steer_tau=_col([v.steer_tau_s for v in vehicles]),
            delta_rate_max=_col([math.radians(v.sw_rate_max_degps) / v.steering_ratio for v in vehicles]),
            cd_a=_col([v.cd_a_m2 for v in vehicles]),
            rho=_col([v.air_density_kgpm3 for v in vehicles]),
            crr=_col([v.rolling_resistance for v in vehicles]),
            brake_max_decel=_col([v.brake_max_decel_mps2 for v in vehicles]),
            brake_front_share=_col([v.brake_front_share for v in vehicles]),
            pedal_neutral_ref=_col([v.pedal_neutral_pct_ref / 100.0 for v in vehicles]),
            pedal_neutral_ref_speed=_col([v.pedal_neutral_ref_speed_mps for v in vehicles]),
            pedal_neutral_max=_col([v.pedal_neutral_max_pct / 100.0 for v in vehicles]),
            coast_regen_decel=_col([v.coast_regen_decel_mps2 for v in vehicles]),
            regen_fade_lo=_col([v.regen_fade_lo_mps for v in vehicles]),
            regen_fade_hi=_col([v.regen_fade_hi_mps for v in vehicles]),
            max_speed=_col([v.max_speed_mps for v in vehicles]),
            tv_gain=_col([v.tv_gain_nm_per_rad if v.config == "ev4" else 0.0 for v in vehicles]),
            roll_stiffness=_col([v.roll_stiffness_nmprad for v in vehicles]),
            roll_arm=_col([v.roll_arm_m for v in vehicles]),
            roll_tau=_col([v.roll_tau_s for v in vehicles]),
            pitch_stiffness=_col([v.pitch_stiffness_nmprad for v in vehicles]),
            pitch_tau=_col([v.pitch_tau_s for v in vehicles]),
            capacity_ah=_col([v.capacity_ah for v in vehicles]),
            r0=_col([v.r0_ohm for v in vehicles]),
            aux_power=_col([v.aux_power_w for v in vehicles]),
            blend_lo=_col([v.blend_lo_mps for v in vehicles]),
            blend_hi=_col([v.blend_hi_mps for v in vehicles]),
            soc_breakpoints=np.asarray(bps, dtype=np.float64),
            ocv_table=np.asarray([v.ocv_v for v in vehicles], dtype=np.float64),
            motor_mask=mask,
            motor_count=np.asarray([N_MOTORS[v.config] for v in vehicles], dtype=np.int64),
            peak_torque=peak_torque,
            peak_power=peak_power,
            max_speed_radps=motor_field("max_speed_rpm", 1.0) * (2.0 * math.pi / 60.0),
            gear=motor_field("gear_ratio", 1.0),
            regen_torque=np.where(mask, motor_field("regen_torque_frac", 0.0), 0.0) * peak_torque,
            regen_power=regen_power,
            eta_peak=motor_field("eta_peak", 1.0),
            eta_drop=motor_field("eta_drop", 0.0),
            motor_to_wheel=topo,
            wheel_contact=(topo > 0.0).astype(np.float64),
            tv_side=tv_side,
            wheel_x=np.stack([lf, lf, -lr, -lr], axis=1),
            wheel_y=np.stack([half, -half, half, -half], axis=1),
            noise_std=np.asarray(
                [[float(getattr(v.noise, f)) for f in NOISE_FIELDS] for v in vehicles], dtype=np.float64
            ),
            brush=np.asarray([v.tyre_model == "brush" for v in vehicles], dtype=np.bool_),
            fz0=np.asarray([[v.tyre_ref_load_front_n] * 2 + [v.tyre_ref_load_rear_n] * 2 for v in vehicles],
                           dtype=np.float64),
            tyre_kc=_col([v.tyre_stiffness_load_sens for v in vehicles]),
            tyre_kmu=_col([v.tyre_mu_load_sens for v in vehicles]),
            roll_share_front=_col([v.roll_stiffness_front_share for v in vehicles]),
            side_area=_col([v.side_area_m2 for v in vehicles]),
            side_cy=_col([v.side_force_coeff for v in vehicles]),
            side_cp=_col([v.side_cp_ahead_m for v in vehicles]),
            max_substep=min(v.max_substep_s for v in vehicles),
        )

    def take(self, idx: npt.ArrayLike) -> FleetParams:
        """The sub-fleet at the given indices (same order)."""
        sel = np.atleast_1d(np.asarray(idx, dtype=np.int64))
        out: dict[str, object] = {}
        for name in self.__dataclass_fields__:
            val = getattr(self, name)
            if name == "configs":
                out[name] = tuple(val[int(i)] for i in sel)
            elif name in ("soc_breakpoints", "max_substep"):
                out[name] = val
            else:
                out[name] = val[sel]
        return FleetParams(**out)  # type: ignore[arg-type]
