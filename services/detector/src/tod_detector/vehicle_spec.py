"""The detector's own single-track (bicycle) model of the van: equations, states, parameters.

The physics residual detector (:mod:`tod_detector.residual`) predicts the vehicle's
lateral response to the operator's SENT steering command with this model. Its
parameters are not taken from any simulator: the dynamic ones are IDENTIFIED per
drivetrain configuration from clean logs by ``tod calibrate`` (output-error least
squares with a robust loss, see :mod:`tod_lab.calibrate`) and shipped with their fit
statistics in ``models/residual.json``; only the geometry a tape measure gives (axle
positions, track, tyre radius) and the steering system's lock and rate limit come
from the manufacturer's data sheet (:data:`SPECS`). The detector package never
imports ``tod_vehicle_sim`` (a test checks it).

Conventions: body x forward, y left; LEFT positive for steering, yaw rate, ay. SI units,
except the steering wheel angle (deg).

States (per vehicle)
    ``delta`` road-wheel angle [rad]; ``vy`` lateral velocity of the CoG [m/s];
    ``r`` yaw rate [rad/s].
Inputs (per telemetry sample, held over the sample period)
    ``sw`` the operator's sent steering wheel angle [deg], clamped to +-``sw_lock_deg``;
    ``vx`` the measured speed [m/s], linearly interpolated inside the sample period.
Outputs
    ``r`` [rad/s]; ``ay = vx r + dvy/dt`` [m/s^2]; ``r`` again as seen by the wheel-speed
    differential (a second yaw-rate sensor), see :func:`wheel_yaw`.

Parameters (:class:`SingleTrackParams`; ``m`` mass, ``Iz`` yaw inertia, ``C_f``/``C_r``
axle cornering stiffnesses; only the ratios below are identifiable from these outputs)

=====================  ============  ===========  ==================================================
name                   unit          how          meaning
=====================  ============  ===========  ==================================================
``steering_ratio``     -             identified   ``delta_cmd = sw / steering_ratio`` (effective,
                                                  incl. steering compliance)
``cf_per_mass``        m/s^2/rad     identified   ``C_f / m``
``cr_per_mass``        m/s^2/rad     identified   ``C_r / m``
``iz_per_mass``        m^2           identified   ``Iz / m`` (yaw radius of gyration squared)
``steer_tau_s``        s             identified   first-order steering actuator lag
``wheel_yaw_gain``     -             identified   scale of the wheel-speed yaw rate (effective
                                                  rolling radius / track under load)
``tv_per_mass``        m^2/s^2/rad   identified   ev4 torque-vectoring yaw moment ``M_tv / m`` per
                       (N m/rad/kg)  (ev4 only)   rad of road-wheel angle (0 for ev1/ev2)
``lf_m``, ``lr_m``     m             data sheet   CoG to front / rear axle (``L = lf + lr``)
``track_m``            m             data sheet   track width
``wheel_radius_m``     m             data sheet   nominal tyre radius
``sw_lock_deg``        deg           data sheet   steering wheel lock
``sw_rate_max_degps``  deg/s         data sheet   actuator rate limit, at the steering wheel
``kinematic_below``    m/s           model        purely kinematic below, purely dynamic above
``dynamic_above``                                 ``dynamic_above`` (smoothstep ``w(vx)`` between)
=====================  ============  ===========  ==================================================

Equations, per 20 ms sub-step ``h`` (``delta_cmd = sw / steering_ratio``, ``v = max(vx, 0.5)``,
``kf = C_f cos^3 delta``, ``k0 = C_f cos^2 delta sin delta``: the front slip linearised at
the actual steering angle; all stiffnesses and the moments divided by ``m``)::

    d delta/dt = clip((delta_cmd - delta) / steer_tau_s, +-rate_max)        (then |delta| <= lock)
    d vy/dt    = -(kf + C_r)/(m v) vy + (-(kf lf - C_r lr)/(m v) - v) r + k0/m
    d r/dt     = -(kf lf - C_r lr)/(Iz v) vy - (kf lf^2 + C_r lr^2)/(Iz v) r
                 + (lf k0 + M_tv delta w(vx)) / Iz
    r_kin      = vx tan(delta) / L,     vy_kin = lr r_kin                   (walking pace)
    (vy, r)    = w(vx) (vy, r)_dynamic + (1 - w(vx)) (vy_kin, r_kin)

The dynamic pair is integrated by the trapezoidal rule (A-stable at any speed). Its
steady state is the textbook ``r = v delta / (L + K v^2)`` with the understeer gradient
``K = (lr / (C_f/m) - lf / (C_r/m)) / L`` [rad per m/s^2].

:func:`predict` runs the model over a batch of logs at once (numpy, one row per log and
parameter set): the identification calls it, and a test checks that it equals the
per-sample predictor the detector runs live (:class:`tod_detector.residual.ResidualModel`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

SpecConfig = Literal["ev1", "ev2", "ev4"]
FloatArray = npt.NDArray[np.float64]

#: Integration sub-step of the predictor [s]; lower bound of the dynamic model's speed [m/s].
SUBSTEP_S = 0.02
V_DYN_MIN = 0.5
#: Samples not scored (nor fitted) after the predictor starts or adopts the measured state.
RESYNC_SAMPLES = 5

#: The parameters ``tod calibrate`` identifies (``tv_per_mass`` for ev4 only).
IDENTIFIED: tuple[str, ...] = ("steering_ratio", "cf_per_mass", "cr_per_mass", "iz_per_mass", "steer_tau_s",
                               "wheel_yaw_gain", "tv_per_mass")
UNITS: dict[str, str] = {"steering_ratio": "-", "cf_per_mass": "m/s^2/rad", "cr_per_mass": "m/s^2/rad",
                         "iz_per_mass": "m^2", "steer_tau_s": "s", "wheel_yaw_gain": "-",
                         "tv_per_mass": "m^2/s^2/rad"}


def identified_names(config: str) -> tuple[str, ...]:
    """The identified parameters of a configuration (torque vectoring only exists on ev4)."""
    return IDENTIFIED if config == "ev4" else tuple(n for n in IDENTIFIED if n != "tv_per_mass")


@dataclass(frozen=True, slots=True)
class SingleTrackParams:
    """All parameters of the detector's single-track model of one drivetrain (see the module docstring)."""

    config: str
    steering_ratio: float
    cf_per_mass: float
    cr_per_mass: float
    iz_per_mass: float
    steer_tau_s: float
    wheel_yaw_gain: float = 1.0
    tv_per_mass: float = 0.0
    lf_m: float = 1.4
    lr_m: float = 1.6
    track_m: float = 1.7
    wheel_radius_m: float = 0.36
    sw_lock_deg: float = 540.0
    sw_rate_max_degps: float = 800.0
    kinematic_below_mps: float = 1.0
    dynamic_above_mps: float = 3.0

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "config":
                continue
            v = getattr(self, f.name)
            ok = isinstance(v, int | float) and math.isfinite(v) and (v >= 0.0 if f.name == "tv_per_mass" else v > 0.0)
            if not ok:
                raise ValueError(f"single-track parameter {f.name} must be a finite positive number, got {v!r}")
        if self.dynamic_above_mps <= self.kinematic_below_mps:
            raise ValueError("dynamic_above_mps must be > kinematic_below_mps")

    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    @property
    def understeer_gradient(self) -> float:
        """K in rad per m/s^2: ``delta = L / R + K * ay`` in steady state (small angles)."""
        return (self.lr_m / self.cf_per_mass - self.lf_m / self.cr_per_mass) / self.wheelbase_m

    @property
    def road_wheel_lock_rad(self) -> float:
        return math.radians(self.sw_lock_deg) / self.steering_ratio

    @property
    def road_wheel_rate_max_radps(self) -> float:
        return math.radians(self.sw_rate_max_degps) / self.steering_ratio

    def with_values(self, values: dict[str, float]) -> SingleTrackParams:
        """A copy with some numeric parameters replaced (``config`` is not one of them)."""
        if "config" in values:
            raise ValueError("with_values changes numeric parameters only")
        d = self.to_json()
        d.update(values)
        return SingleTrackParams.from_json(d)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SingleTrackParams:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown single-track parameters: {sorted(unknown)}")
        return cls(**d)


@dataclass(frozen=True, slots=True)
class VehicleSpec:
    """The manufacturer's data sheet of one drivetrain configuration of the van.

    Geometry and the steering system are used as they are; the mass, inertia and tyre
    figures only give the identification its starting point (:meth:`prior`): a real van's
    payload, tyres and compliance differ, so the detector runs on identified values.
    """

    config: SpecConfig
    mass_kg: float = 2500.0
    lf_m: float = 1.4  # CG to front axle
    lr_m: float = 1.6  # CG to rear axle
    track_m: float = 1.7
    wheel_radius_m: float = 0.36
    yaw_inertia_kgm2: float = 5500.0
    cornering_stiffness_front_npr: float = 100e3  # per axle, linear range
    cornering_stiffness_rear_npr: float = 130e3
    steering_ratio: float = 16.0
    sw_lock_deg: float = 540.0
    steer_tau_s: float = 0.12
    sw_rate_max_degps: float = 800.0
    #: ev4 only: torque-vectoring yaw moment demand per rad of road-wheel angle
    tv_gain_nm_per_rad: float = 0.0

    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    def prior(self) -> SingleTrackParams:
        """The data sheet as single-track parameters: the identification's initial guess."""
        m = self.mass_kg
        return SingleTrackParams(
            config=self.config, steering_ratio=self.steering_ratio,
            cf_per_mass=self.cornering_stiffness_front_npr / m, cr_per_mass=self.cornering_stiffness_rear_npr / m,
            iz_per_mass=self.yaw_inertia_kgm2 / m, steer_tau_s=self.steer_tau_s, wheel_yaw_gain=1.0,
            tv_per_mass=self.tv_gain_nm_per_rad / m, lf_m=self.lf_m, lr_m=self.lr_m, track_m=self.track_m,
            wheel_radius_m=self.wheel_radius_m, sw_lock_deg=self.sw_lock_deg,
            sw_rate_max_degps=self.sw_rate_max_degps)


SPECS: dict[str, VehicleSpec] = {
    "ev1": VehicleSpec(config="ev1"),
    "ev2": VehicleSpec(config="ev2"),
    "ev4": VehicleSpec(config="ev4", tv_gain_nm_per_rad=10e3),
}
#: Uncalibrated model (data sheet values) per configuration, for a calibration without identified parameters.
PRIORS: dict[str, SingleTrackParams] = {c: s.prior() for c, s in SPECS.items()}


def spec_for(config: str) -> VehicleSpec | None:
    """The data sheet of a configuration name (``"ev1"`` …), None when unknown."""
    return SPECS.get(config)


# -- batch prediction (identification, validation) ------------------------------------------------------------
@dataclass(frozen=True)
class Prediction:
    """The model's outputs over a batch of logs, arrays (B, T) aligned with the inputs."""

    r: FloatArray
    ay: FloatArray
    delta: FloatArray
    rate: FloatArray  # peak |d delta/dt| during the sample period [rad/s]
    valid: npt.NDArray[np.bool_]  # False while re-synchronising (start, unknown command)


def _smooth(x: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    out: FloatArray = t * t * (3.0 - 2.0 * t)
    return out


def _col(params: Sequence[SingleTrackParams], name: str) -> FloatArray:
    return np.asarray([float(getattr(p, name)) for p in params], dtype=np.float64)


def predict(params: Sequence[SingleTrackParams], t: FloatArray, sw_deg: FloatArray, vx: FloatArray,
            yaw_meas: FloatArray) -> Prediction:
    """Run the model over B logs (one parameter set per row), arrays (B, T), as the live predictor does.

    ``sw_deg`` is the sent steering wheel angle of each sample (NaN: unknown, the last
    known one is held and the sample starts a re-synchronisation); ``yaw_meas`` sets the
    initial yaw rate (the live predictor adopts the measured state at its start). The
    time grid must be gap-free (``0 < dt <= 1 s``) and finite: rows are padded by
    repeating their last sample. Returns the predictions after each sample.
    """
    b, n_t = sw_deg.shape
    ratio, lf, lr = _col(params, "steering_ratio"), _col(params, "lf_m"), _col(params, "lr_m")
    cf, cr, iz = _col(params, "cf_per_mass"), _col(params, "cr_per_mass"), _col(params, "iz_per_mass")
    tau, tv = _col(params, "steer_tau_s"), _col(params, "tv_per_mass")
    lock_sw = _col(params, "sw_lock_deg")
    lock = np.radians(lock_sw) / ratio
    rate_max = np.radians(_col(params, "sw_rate_max_degps")) / ratio
    lo, hi = _col(params, "kinematic_below_mps"), _col(params, "dynamic_above_mps")
    big_l = lf + lr
    out_r, out_ay, out_d, out_rate = (np.zeros((b, n_t)) for _ in range(4))
    known = np.isfinite(sw_deg)
    valid = np.zeros((b, n_t), dtype=np.bool_)
    since = np.zeros(b, dtype=np.int64)  # samples since the last re-synchronisation event
    u = np.full(b, np.nan)
    v_prev = np.zeros(b)
    delta, vy, r, ay = np.zeros(b), np.zeros(b), np.zeros(b), np.zeros(b)
    for k in range(n_t):
        v = np.where(np.isfinite(vx[:, k]), vx[:, k], v_prev)
        v = np.maximum(v, 0.0)
        kn = known[:, k]
        u = np.where(kn, np.radians(np.clip(sw_deg[:, k], -lock_sw, lock_sw)) / np.where(kn, ratio, 1.0), u)
        rate_peak = np.zeros(b)
        if k == 0:
            start = np.ones(b, dtype=np.bool_)
        else:
            start = np.isnan(u)  # nothing known yet: keep adopting the measurement
            dt = t[:, k] - t[:, k - 1]
            nsub = np.maximum(1, np.ceil(dt / SUBSTEP_S - 1e-9)).astype(np.int64)
            h = dt / nsub
            uu = np.where(start, 0.0, u)
            for i in range(int(nsub.max())):
                act = (i < nsub) & ~start
                va = v_prev + (v - v_prev) * i / nsub
                vb = v_prev + (v - v_prev) * (i + 1) / nsub
                dd = np.clip((uu - delta) / tau, -rate_max, rate_max)
                w0 = _smooth(va, lo, hi)
                vxe = np.maximum(va, V_DYN_MIN)
                sd, cd = np.sin(delta), np.cos(delta)
                cd2 = cd * cd
                kf = cf * cd2 * cd
                k0 = cf * cd2 * sd
                a11 = -(kf + cr) / vxe
                a12 = -(kf * lf - cr * lr) / vxe - vxe
                a21 = -(kf * lf - cr * lr) / (iz * vxe)
                a22 = -(kf * lf * lf + cr * lr * lr) / (iz * vxe)
                b1 = k0
                b2 = (lf * k0 + tv * delta * w0) / iz
                hk = 0.5 * h
                rhs1 = vy + hk * (a11 * vy + a12 * r) + h * b1
                rhs2 = r + hk * (a21 * vy + a22 * r) + h * b2
                m11, m22 = 1.0 - hk * a11, 1.0 - hk * a22
                det = m11 * m22 - hk * hk * a12 * a21
                vy_dyn = (m22 * rhs1 + hk * a12 * rhs2) / det
                r_dyn = (m11 * rhs2 + hk * a21 * rhs1) / det
                d_new = np.clip(delta + h * dd, -lock, lock)
                w = _smooth(vb, lo, hi)
                r_kin = vb * np.tan(d_new) / big_l
                vy_new = w * vy_dyn + (1.0 - w) * lr * r_kin
                r_new = w * r_dyn + (1.0 - w) * r_kin
                ay = np.where(act, vb * r_new + (vy_new - vy) / h, ay)
                delta = np.where(act, d_new, delta)
                vy = np.where(act, vy_new, vy)
                r = np.where(act, r_new, r)
                rate_peak = np.where(act, np.maximum(rate_peak, np.abs(dd)), rate_peak)
        if start.any():
            y0 = np.where(np.isfinite(yaw_meas[:, k]), yaw_meas[:, k], 0.0)
            delta = np.where(start & np.isfinite(u), u, delta)
            r = np.where(start, y0, r)
            vy = np.where(start, lr * y0, vy)
        event = start | ~kn
        since = np.where(event, 0, since + 1)
        valid[:, k] = since >= RESYNC_SAMPLES
        out_r[:, k], out_ay[:, k], out_d[:, k], out_rate[:, k] = r, ay, delta, rate_peak
        v_prev = v
    return Prediction(out_r, out_ay, out_d, out_rate, valid)


def wheel_yaw(wheel_speed_radps: FloatArray, delta: FloatArray, params: Sequence[SingleTrackParams]) -> FloatArray:
    """Yaw rate implied by the wheel speed differential (B, T) from wheel speeds (B, T, 4: FL, FR, RL, RR).

    ``r_w = g * ((w_RR - w_RL) + (w_FR - w_FL) / cos delta) / 2 * radius / track``, ``g`` the
    identified ``wheel_yaw_gain`` (``cos delta`` bounded below by 0.3)."""
    g = (_col(params, "wheel_yaw_gain") * _col(params, "wheel_radius_m") / _col(params, "track_m"))[:, None]
    fl, fr, rl, rr = (wheel_speed_radps[..., i] for i in range(4))
    cd = np.maximum(np.cos(delta), 0.3)
    out: FloatArray = 0.5 * ((rr - rl) + (fr - fl) / cd) * g
    return out
