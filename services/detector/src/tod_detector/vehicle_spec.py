"""The detector's nominal spec sheet of each drivetrain configuration of the van.

These are the numbers a fleet operator gets from the manufacturer (geometry,
mass, tyre cornering stiffness, steering system, the ev4 torque-vectoring gain),
written down here on purpose instead of imported from the simulator: the
detector must not depend on ``tod_vehicle_sim``. A test asserts that they equal
the simulator's presets, so a change to one side cannot silently desynchronise
the physics residual detector (:mod:`tod_detector.residual`).

Conventions: body x forward, y left; LEFT positive for steering, yaw rate, ay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

SpecConfig = Literal["ev1", "ev2", "ev4"]


@dataclass(frozen=True, slots=True)
class VehicleSpec:
    config: SpecConfig
    mass_kg: float = 2500.0
    lf_m: float = 1.4  # CG to front axle
    lr_m: float = 1.6  # CG to rear axle
    track_m: float = 1.7
    wheel_radius_m: float = 0.36
    yaw_inertia_kgm2: float = 5500.0
    cornering_stiffness_front_npr: float = 100e3  # per axle, linear range
    cornering_stiffness_rear_npr: float = 130e3
    friction_coeff: float = 0.9  # nominal dry asphalt
    steering_ratio: float = 16.0
    sw_lock_deg: float = 540.0
    steer_tau_s: float = 0.12  # first-order steering actuator lag
    sw_rate_max_degps: float = 800.0  # actuator rate limit, at the steering wheel
    #: ev4 only: torque-vectoring yaw moment demand per rad of road-wheel angle
    tv_gain_nm_per_rad: float = 0.0
    #: the low-speed model is purely kinematic below, purely dynamic above (smoothstep between)
    kinematic_below_mps: float = 1.0
    dynamic_above_mps: float = 3.0

    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    @property
    def understeer_gradient(self) -> float:
        """K in rad per m/s^2: ``delta = L / R + K * ay`` in steady state (small angles)."""
        m, lf, lr = self.mass_kg, self.lf_m, self.lr_m
        return m / self.wheelbase_m * (lr / self.cornering_stiffness_front_npr
                                       - lf / self.cornering_stiffness_rear_npr)

    @property
    def road_wheel_lock_rad(self) -> float:
        return math.radians(self.sw_lock_deg) / self.steering_ratio

    @property
    def road_wheel_rate_max_radps(self) -> float:
        return math.radians(self.sw_rate_max_degps) / self.steering_ratio


SPECS: dict[str, VehicleSpec] = {
    "ev1": VehicleSpec(config="ev1"),
    "ev2": VehicleSpec(config="ev2"),
    "ev4": VehicleSpec(config="ev4", tv_gain_nm_per_rad=10e3),
}


def spec_for(config: str) -> VehicleSpec | None:
    """The spec of a configuration name (``"ev1"`` …), None when unknown."""
    return SPECS.get(config)
