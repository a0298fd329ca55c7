"""Pure, vectorized vehicle physics: ``step(params, state, controls, dt)`` over N vans.

Frames and signs: world ENU metres (x east, y north), heading ``psi`` from east,
counter-clockwise positive; body x forward, y left. LEFT is positive for the steering
wheel, road-wheel angle, yaw rate and ``ay``. Roll is positive right-side-down (what a
left turn produces), pitch positive nose-down (what braking produces), as ISO 8855.

Model, per sub-step (``dt`` is split into sub-steps of at most ``max_substep_s``):

* steering: ``delta_cmd = sw / ratio``, first-order lag with a rate limit and lock;
* drivetrain: a one-pedal accelerator map (zero-torque pedal position rising with
  speed, regeneration below it), each motor's torque-speed envelope (constant torque
  up to base speed, constant power above, taper to zero at max speed), brake blending
  (regeneration first, friction brakes for the rest), ev4 left/right torque vectoring,
  a traction limit ``mu * Fz`` per driven wheel;
* chassis: single-track model. Lateral tire forces are linear in slip (cornering
  stiffness per axle, secant-saturated at ``mu * Fz``) with the slip linearised around
  zero slip at the actual steering angle (``alpha_f ~ cos^2(delta) (tan(delta) -
  (vy + lf r) / vx)``), which equals the textbook ``delta - beta - lf r / v`` for small
  angles and tends exactly to the kinematic model as slip vanishes. Lateral states are
  integrated with the trapezoidal rule (A-stable: fine at 0.02 s even at low speed),
  and blended (smoothstep between ``blend_lo`` and ``blend_hi``) into the kinematic
  single-track model, which alone holds at walking pace and standstill;
* per-wheel speeds from the turn geometry, motor speeds via gear (axle mean for central
  motors behind an open differential);
* roll and pitch as first-order responses to ``ay`` and ``ax``;
* battery: pack power = sum of motor electrical power + auxiliary load, current from
  ``P = (OCV - I R0) I``, terminal voltage ``OCV(SOC) - I R0``, SOC integrates current.

Reported signals are evaluated at the end of the step (the state after it).

Beyond that nominal model (which is what ``step`` computes when ``road`` is None and every
vehicle has ``tyre_model="linear"``, bit for bit as before), two opt-in extensions make the
plant a real van rather than the model a detector would assume:

* ``tyre_model="brush"`` (per vehicle): each wheel carries a brush (Fiala) tyre,
  ``Fy = C s (1 - t + t^2/3)`` with ``t = C |s| / (3 Fmax)`` up to full sliding (``Fmax``
  above), ``s`` the slip of its axle. The wheel load includes the longitudinal and the
  lateral load transfer (``m ay h / track``, split by the roll-stiffness distribution);
  the stiffness and the friction coefficient are load sensitive (degressive), so
  load transfer lowers an axle's grip; combined slip follows the friction ellipse,
  ``Fmax = sqrt((mu Fz)^2 - Fx^2)`` with the wheel's drive/brake force ``Fx``. The
  secant stiffness ``Fy / s`` of each axle then enters the same implicit lateral system.
* ``road`` (per step, per vehicle, see :class:`Road`): road grade along the heading
  (gravity along the slope, normal loads ``cos``, the accelerometer's ``ax`` then is the
  specific force including ``g sin(grade)`` and the reported pitch includes the road's),
  the tyre-road friction coefficient (low-mu patches), and the wind in world axes
  (drag on the relative airspeed; a crosswind side force at a centre of pressure ahead
  of the CG, which also yaws the van).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import numpy.typing as npt

from tod_vehicle_sim.params import NOISE_FIELDS, BoolArray, FleetParams, FloatArray, G

_RADPS_TO_RPM = 60.0 / (2.0 * math.pi)
_V_DYN_MIN = 0.5  # m/s: floor of the speed dividing tire slips (the kinematic model rules below)
_EPS = 1e-9


def _f(a: npt.ArrayLike, n: int) -> FloatArray:
    out = np.broadcast_to(np.asarray(a, dtype=np.float64), (n,))
    return np.array(out, dtype=np.float64)


@dataclass(frozen=True)
class FleetState:
    """Integrated state of N vehicles, arrays (N,)."""

    x: FloatArray  # m, east (CG)
    y: FloatArray  # m, north
    psi: FloatArray  # rad, heading, continuous (not wrapped)
    vx: FloatArray  # m/s, longitudinal body velocity (>= 0: no reverse)
    vy: FloatArray  # m/s, lateral body velocity at the CG
    r: FloatArray  # rad/s, yaw rate
    delta: FloatArray  # rad, road-wheel angle after the actuator
    soc: FloatArray  # 0..1
    roll: FloatArray  # rad
    pitch: FloatArray  # rad
    ax: FloatArray  # m/s^2, last longitudinal specific force (load transfer)
    ay: FloatArray  # m/s^2, last lateral specific force

    @property
    def n(self) -> int:
        return int(self.x.shape[0])

    @classmethod
    def initial(
        cls,
        n: int | None = None,
        *,
        x0: npt.ArrayLike = 0.0,
        y0: npt.ArrayLike = 0.0,
        psi0: npt.ArrayLike = 0.0,
        v0: npt.ArrayLike = 0.0,
        soc0: npt.ArrayLike = 0.9,
    ) -> FleetState:
        """Vehicles driving straight (or standing) at the given poses; scalars broadcast."""
        if n is None:
            sizes = [np.size(a) for a in (x0, y0, psi0, v0, soc0) if np.ndim(a) > 0]
            n = max(sizes) if sizes else 1
        zeros = np.zeros(n)
        return cls(
            x=_f(x0, n),
            y=_f(y0, n),
            psi=_f(psi0, n),
            vx=np.maximum(_f(v0, n), 0.0),
            vy=zeros.copy(),
            r=zeros.copy(),
            delta=zeros.copy(),
            soc=np.clip(_f(soc0, n), 0.0, 1.0),
            roll=zeros.copy(),
            pitch=zeros.copy(),
            ax=zeros.copy(),
            ay=zeros.copy(),
        )

    def take(self, idx: npt.ArrayLike) -> FleetState:
        sel = np.atleast_1d(np.asarray(idx, dtype=np.int64))
        return FleetState(**{f.name: getattr(self, f.name)[sel] for f in fields(self)})

    @classmethod
    def concat(cls, states: list[FleetState]) -> FleetState:
        return cls(**{f.name: np.concatenate([getattr(s, f.name) for s in states]) for f in fields(cls)})


@dataclass(frozen=True)
class Road:
    """What the road and the weather do to N vehicles during one step, arrays (N,).

    ``grade``: slope along the heading (rise over run, uphill positive); ``mu``: tyre-road
    friction coefficient (replaces the vehicles' own ``mu``); ``wind_x``/``wind_y``: wind
    velocity in world axes (m/s, the direction the air moves to).
    """

    grade: FloatArray
    mu: FloatArray
    wind_x: FloatArray
    wind_y: FloatArray

    @classmethod
    def calm(cls, params: FleetParams) -> Road:
        """Flat, dry (each vehicle's own mu), no wind."""
        z = np.zeros(params.n)
        return cls(grade=z, mu=params.mu.copy(), wind_x=z.copy(), wind_y=z.copy())


@dataclass(frozen=True)
class Controls:
    """Operator commands, arrays (N,): steering wheel deg (left +), pedals in percent."""

    sw_deg: FloatArray
    accel_pct: FloatArray
    brake_pct: FloatArray

    @classmethod
    def constant(
        cls,
        n: int,
        sw_deg: npt.ArrayLike = 0.0,
        accel_pct: npt.ArrayLike = 0.0,
        brake_pct: npt.ArrayLike = 0.0,
    ) -> Controls:
        return cls(sw_deg=_f(sw_deg, n), accel_pct=_f(accel_pct, n), brake_pct=_f(brake_pct, n))


@dataclass(frozen=True)
class Signals:
    """What telemetry needs, evaluated at the end of a step. Arrays (N,) or (N, 4)."""

    soc: FloatArray
    battery_voltage_v: FloatArray
    battery_current_a: FloatArray  # positive = discharge
    battery_power_w: FloatArray  # terminal power, positive = discharge
    vx_mps: FloatArray
    vy_mps: FloatArray
    ax: FloatArray  # m/s^2, longitudinal (road plane)
    ay: FloatArray  # m/s^2, lateral (road plane), left +
    az: FloatArray  # m/s^2, vertical specific force in the tilted body frame (~9.81)
    yaw_rate: FloatArray  # rad/s
    roll: FloatArray  # rad, right side down +
    pitch: FloatArray  # rad, nose down +
    heading: FloatArray  # rad, wrapped to (-pi, pi]
    x: FloatArray
    y: FloatArray
    road_wheel_angle_rad: FloatArray
    sw_deg_executed: FloatArray  # steering feedback: road-wheel angle * ratio, deg
    accel_pct: FloatArray  # executed (clamped) pedals
    brake_pct: FloatArray
    motor_speed_rpm: FloatArray  # (N, 4) by motor slot
    motor_torque_nm: FloatArray  # (N, 4)
    motor_power_w: FloatArray  # (N, 4) electrical, positive = consuming
    wheel_speed_radps: FloatArray  # (N, 4) FL, FR, RL, RR
    motor_mask: BoolArray  # (N, 4) active motor slots

    def take(self, idx: npt.ArrayLike) -> Signals:
        sel = np.atleast_1d(np.asarray(idx, dtype=np.int64))
        return Signals(**{f.name: getattr(self, f.name)[sel] for f in fields(self)})


@dataclass
class _Eval:
    """Everything computed from one state and the controls (no integration)."""

    w: FloatArray
    ddelta: FloatArray
    vx_dot: FloatArray
    ax: FloatArray
    ay: FloatArray
    az: FloatArray
    roll_ss: FloatArray
    pitch_ss: FloatArray
    # lateral linear system of the dynamic single-track model: z' = A z + b, z = (vy, r)
    a11: FloatArray
    a12: FloatArray
    a21: FloatArray
    a22: FloatArray
    b1: FloatArray
    b2: FloatArray
    vxe: FloatArray
    wheel_speed: FloatArray
    motor_speed: FloatArray
    motor_torque: FloatArray
    motor_power: FloatArray
    battery_power: FloatArray
    current: FloatArray
    voltage: FloatArray
    road_pitch: FloatArray | None = None  # rad, nose-down positive (downhill), when a road is given


def brush_secant(c: FloatArray, fmax: FloatArray, slip: FloatArray) -> FloatArray:
    """Secant stiffness ``Fy / slip`` of a brush (Fiala) tyre: ``c`` at zero slip, ``fmax / |slip|``
    once the whole contact patch slides (``|slip| >= 3 fmax / c``)."""
    t = c * np.abs(slip) / (3.0 * np.maximum(fmax, _EPS))
    out: FloatArray = np.where(t < 1.0, c * (1.0 - t + t * t / 3.0), c / (3.0 * np.maximum(t, _EPS)))
    return out


def smoothstep(x: FloatArray, lo: FloatArray | float, hi: FloatArray | float) -> FloatArray:
    t = np.clip((x - lo) / (np.asarray(hi) - lo), 0.0, 1.0)
    out: FloatArray = t * t * (3.0 - 2.0 * t)
    return out


def open_circuit_voltage(params: FleetParams, soc: FloatArray) -> FloatArray:
    """Pack OCV(SOC), piecewise linear in each vehicle's table."""
    bp = params.soc_breakpoints
    s = np.clip(soc, bp[0], bp[-1])
    k = np.clip(np.searchsorted(bp, s, side="right") - 1, 0, bp.size - 2)
    t = (s - bp[k]) / (bp[k + 1] - bp[k])
    rows = np.arange(s.shape[0])
    out: FloatArray = params.ocv_table[rows, k] * (1.0 - t) + params.ocv_table[rows, k + 1] * t
    return out


def motor_efficiency(params: FleetParams, torque_nm: FloatArray) -> FloatArray:
    """Efficiency (N, 4) at the given torques: best at full load, worse at part load."""
    load = np.abs(torque_nm) / np.maximum(params.peak_torque, _EPS)
    out: FloatArray = params.eta_peak - params.eta_drop * (1.0 - np.minimum(load, 1.0)) ** 2
    return out


def motor_max_torque(params: FleetParams, motor_speed_radps: FloatArray) -> FloatArray:
    """Drive envelope (N, 4): min(T_peak, P_peak / w), tapering to 0 over the last 5 % of speed."""
    om = np.abs(motor_speed_radps)
    wmax = params.max_speed_radps
    taper = np.clip((wmax - om) / (0.05 * wmax), 0.0, 1.0)
    out: FloatArray = np.minimum(params.peak_torque, params.peak_power / np.maximum(om, 1e-3)) * taper
    return np.where(params.motor_mask, out, 0.0)


def pedal_neutral_pct(params: FleetParams, vx: FloatArray) -> FloatArray:
    """Accelerator position (percent) that gives zero motor torque at speed ``vx``."""
    frac = np.minimum(params.pedal_neutral_ref * np.maximum(vx, 0.0) / params.pedal_neutral_ref_speed,
                      params.pedal_neutral_max)
    out: FloatArray = 100.0 * frac
    return out


def _clamp_controls(params: FleetParams, u: Controls) -> tuple[FloatArray, FloatArray, FloatArray]:
    lock_deg = np.degrees(params.delta_lock) * params.steering_ratio
    return (
        np.clip(np.asarray(u.sw_deg, dtype=np.float64), -lock_deg, lock_deg),
        np.clip(np.asarray(u.accel_pct, dtype=np.float64), 0.0, 100.0),
        np.clip(np.asarray(u.brake_pct, dtype=np.float64), 0.0, 100.0),
    )


def _evaluate(
    p: FleetParams, s: FleetState, sw: FloatArray, acc: FloatArray, brk: FloatArray, h: float,
    road: Road | None = None,
) -> _Eval:
    n = s.n
    m, lf, lr, L = p.mass, p.lf, p.lr, p.wheelbase
    vx, vy, r, delta = s.vx, s.vy, s.r, s.delta
    mu = p.mu if road is None else road.mu
    if road is not None:
        cos_g = 1.0 / np.sqrt(1.0 + road.grade * road.grade)
        sin_g = road.grade * cos_g
        g_n = G * cos_g
    w = smoothstep(vx, p.blend_lo, p.blend_hi)
    vxe = np.maximum(vx, _V_DYN_MIN)

    # steering actuator
    delta_cmd = np.radians(sw) / p.steering_ratio
    ddelta = np.clip((delta_cmd - delta) / p.steer_tau, -p.delta_rate_max, p.delta_rate_max)
    sd, cd = np.sin(delta), np.cos(delta)
    td = sd / cd

    # vertical loads with longitudinal load transfer
    if road is None:
        fz_f = np.maximum(m * (G * lr - s.ax * p.h_cg) / L, 0.0)
        fz_r = np.maximum(m * (G * lf + s.ax * p.h_cg) / L, 0.0)
    else:  # s.ax is the specific force here (it includes g sin(grade))
        fz_f = np.maximum(m * (g_n * lr - s.ax * p.h_cg) / L, 0.0)
        fz_r = np.maximum(m * (g_n * lf + s.ax * p.h_cg) / L, 0.0)
    fz_w = np.stack([fz_f, fz_f, fz_r, fz_r], axis=1) * 0.5

    # wheel kinematics (FL, FR, RL, RR): front wheels roll along their steer angle
    zero, one = np.zeros(n), np.ones(n)
    cos_w = np.stack([cd, cd, one, one], axis=1)
    sin_w = np.stack([sd, sd, zero, zero], axis=1)
    u_w = vx[:, None] - r[:, None] * p.wheel_y
    v_w = vy[:, None] + r[:, None] * p.wheel_x
    wheel_speed = (u_w * cos_w + v_w * sin_w) / p.rw[:, None]
    W = p.motor_to_wheel
    motor_speed = p.gear * np.einsum("nmw,nw->nm", W, wheel_speed)

    # pedal map: brake overrides the accelerator
    braking = brk > 0.5
    ped = np.where(braking, 0.0, acc / 100.0)
    p0 = pedal_neutral_pct(p, vx) / 100.0
    governor = np.clip(p.max_speed - vx, 0.0, 1.0)
    drive_frac = np.where(ped >= p0, (ped - p0) / (1.0 - p0), 0.0) * governor
    lift_decel = np.where(ped < p0, p.coast_regen_decel * (p0 - ped) / np.maximum(p0, _EPS), 0.0)

    # motor envelopes, regeneration and brake blending
    t_max = motor_max_torque(p, motor_speed)
    fade = np.clip((vx - p.regen_fade_lo) / (p.regen_fade_hi - p.regen_fade_lo), 0.0, 1.0)
    om = np.maximum(np.abs(motor_speed), 1e-3)
    t_regen = np.minimum(p.regen_torque, p.regen_power / om) * fade[:, None]
    rw = p.rw[:, None]
    # traction limit per motor (traction control / ABS on regeneration): mu Fz of its wheels
    t_trac = np.einsum("nmw,nw->nm", p.wheel_contact, fz_w) * mu[:, None] * rw / p.gear
    t_regen = np.where(p.motor_mask, np.minimum(t_regen, t_trac), 0.0)
    f_regen_cap_m = t_regen * p.gear / rw
    f_regen_cap = f_regen_cap_m.sum(axis=1)
    f_brake = brk / 100.0 * p.brake_max_decel * m
    f_demand = np.maximum(f_brake, lift_decel * m)
    f_regen = np.minimum(f_demand, f_regen_cap)
    share = f_regen_cap_m / np.maximum(f_regen_cap, _EPS)[:, None]
    f_fric = np.maximum(f_brake - f_regen, 0.0)
    t_cmd = drive_frac[:, None] * t_max - f_regen[:, None] * share * rw / p.gear

    # ev4 torque vectoring: yaw moment demand from steering, as +-dF on right/left wheels
    mz_des = p.tv_gain * delta * w
    dt_tv = (mz_des / (2.0 * p.track))[:, None] * rw / p.gear
    t_cmd = t_cmd + dt_tv * p.tv_side

    # envelope and traction limit per motor
    torque = np.clip(t_cmd, -t_regen, np.minimum(t_max, t_trac))
    torque = np.where(p.motor_mask, torque, 0.0)

    # wheel longitudinal forces -> body forces and yaw moment
    f_w = p.gear[:, :, None] * torque[:, :, None] * W
    f_wheel = f_w.sum(axis=1) / rw
    bf = p.brake_front_share[:, None]
    brake_dist = np.concatenate([np.repeat(bf, 2, axis=1), np.repeat(1.0 - bf, 2, axis=1)], axis=1) * 0.5
    f_wheel = f_wheel - f_fric[:, None] * brake_dist
    fx_long = (f_wheel * cos_w).sum(axis=1)
    fy_long = (f_wheel * sin_w).sum(axis=1)
    mz_long = (p.wheel_x * f_wheel * sin_w - p.wheel_y * f_wheel * cos_w).sum(axis=1)

    # lateral tires: slip linearised around zero slip at the actual steering angle
    cd2 = cd * cd
    alpha_f = cd2 * (td - (vy + lf * r) / vxe)
    alpha_r = -(vy - lr * r) / vxe
    fyf_lin = p.cf * alpha_f
    fyr_lin = p.cr * alpha_r
    cf_eff = p.cf * np.minimum(1.0, mu * fz_f / np.maximum(np.abs(fyf_lin), _EPS))
    cr_eff = p.cr * np.minimum(1.0, mu * fz_r / np.maximum(np.abs(fyr_lin), _EPS))
    if p.any_brush:
        cf_b, cr_b = _brush_axles(p, s, fz_w, f_wheel, mu, alpha_f, alpha_r)
        cf_eff = np.where(p.brush, cf_b, cf_eff)
        cr_eff = np.where(p.brush, cr_b, cr_eff)
    fyf = cf_eff * alpha_f

    # longitudinal: tractive/brake forces, cornering drag, rolling resistance, aero
    if road is None:
        f_roll = p.crr * m * G * np.tanh(vx / 0.2)
        f_aero = 0.5 * p.rho * p.cd_a * vx * vx
        fx = fx_long - w * fyf * sd - f_roll - f_aero
    else:
        cpsi, spsi = np.cos(s.psi), np.sin(s.psi)
        w_bx = road.wind_x * cpsi + road.wind_y * spsi  # wind in body axes
        w_by = -road.wind_x * spsi + road.wind_y * cpsi
        v_air = vx - w_bx
        f_roll = p.crr * m * g_n * np.tanh(vx / 0.2)
        f_aero = 0.5 * p.rho * p.cd_a * v_air * np.abs(v_air)
        fx = fx_long - w * fyf * sd - f_roll - f_aero - m * G * sin_g
        # crosswind side force (the van's own lateral velocity, < 1 m/s, is neglected: a few N)
        f_side = 0.5 * p.rho * p.side_cy * p.side_area * w_by * np.abs(w_by)
    vx_dot = np.maximum(fx / m + vy * r, -vx / h)  # resistive forces stop, never reverse
    ax = vx_dot - vy * r
    if road is not None:
        ax_kin = ax
        ax = ax + G * sin_g  # what an accelerometer measures on the slope

    # dynamic single-track lateral system, linear in z = (vy, r)
    iz = p.iz
    kf = cf_eff * cd2 * cd
    k0 = cf_eff * cd2 * sd  # front lateral force at zero body slip, projected on body y
    a11 = -(kf + cr_eff) / (m * vxe)
    a12 = -(kf * lf - cr_eff * lr) / (m * vxe) - vxe
    a21 = -(kf * lf - cr_eff * lr) / (iz * vxe)
    a22 = -(kf * lf * lf + cr_eff * lr * lr) / (iz * vxe)
    b1 = (fy_long + k0) / m
    b2 = (mz_long + lf * k0) / iz
    if road is not None:
        b1 = b1 + f_side / m
        b2 = b2 + f_side * p.side_cp / iz
    # roll / pitch targets and the vertical specific force in the tilted body frame
    ay = s.ay  # from the integrated motion (see _integrate)
    roll_ss = m * ay * p.roll_arm / p.roll_stiffness
    pitch_ss = -m * ax * p.h_cg / p.pitch_stiffness
    road_pitch = None
    if road is None:
        az = np.cos(s.pitch) * (G * np.cos(s.roll) - ay * np.sin(s.roll)) + ax * np.sin(s.pitch)
    else:
        road_pitch = -np.arctan(road.grade)
        pt = s.pitch + road_pitch
        az = np.cos(pt) * (G * np.cos(s.roll) - ay * np.sin(s.roll)) + ax_kin * np.sin(s.pitch)

    # motor electrical power and the battery equivalent circuit
    p_mech = torque * motor_speed
    eta = motor_efficiency(p, torque)
    p_elec = np.where(p_mech >= 0.0, p_mech / eta, p_mech * eta)
    p_elec = np.where(p.motor_mask, p_elec, 0.0)
    p_batt = p_elec.sum(axis=1) + p.aux_power
    ocv = open_circuit_voltage(p, s.soc)
    disc = np.sqrt(np.maximum(ocv * ocv - 4.0 * p.r0 * p_batt, 0.0))
    current = 2.0 * p_batt / (ocv + disc)
    voltage = ocv - current * p.r0

    return _Eval(
        w=w, ddelta=ddelta, vx_dot=vx_dot, ax=ax, ay=ay, az=az, roll_ss=roll_ss, pitch_ss=pitch_ss,
        a11=a11, a12=a12, a21=a21, a22=a22, b1=b1, b2=b2, vxe=vxe,
        wheel_speed=wheel_speed, motor_speed=motor_speed, motor_torque=torque, motor_power=p_elec,
        battery_power=voltage * current, current=current, voltage=voltage, road_pitch=road_pitch,
    )


def _brush_axles(
    p: FleetParams, s: FleetState, fz_w: FloatArray, f_wheel: FloatArray, mu: FloatArray,
    alpha_f: FloatArray, alpha_r: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Secant cornering stiffness per axle (front, rear) of the brush tyres, see the module doc."""
    dfz = p.mass * s.ay * p.h_cg / p.track  # total lateral load transfer; left turn loads the right
    df, dr = dfz * p.roll_share_front, dfz * (1.0 - p.roll_share_front)
    fz = np.maximum(fz_w + np.stack([-df, df, -dr, dr], axis=1), 0.0)
    rho = fz / p.fz0
    c0 = np.stack([p.cf, p.cf, p.cr, p.cr], axis=1) * 0.5
    c = c0 * rho * np.maximum(1.0 + p.tyre_kc[:, None] * (1.0 - rho), 0.0)
    fmax = mu[:, None] * np.maximum(1.0 - p.tyre_kmu[:, None] * (rho - 1.0), 0.1) * fz
    fy_cap = np.sqrt(np.maximum(fmax * fmax - f_wheel * f_wheel, 0.01 * fmax * fmax))
    slip = np.stack([alpha_f, alpha_f, alpha_r, alpha_r], axis=1)
    k = brush_secant(c, fy_cap, slip)
    return k[:, 0] + k[:, 1], k[:, 2] + k[:, 3]


def _integrate(p: FleetParams, s: FleetState, e: _Eval, h: float) -> FleetState:
    delta = np.clip(s.delta + h * e.ddelta, -p.delta_lock, p.delta_lock)
    vx = np.maximum(s.vx + h * e.vx_dot, 0.0)

    # trapezoidal rule on the dynamic lateral system: (I - k A) z1 = (I + k A) z0 + h b
    k = 0.5 * h
    rhs1 = s.vy + k * (e.a11 * s.vy + e.a12 * s.r) + h * e.b1
    rhs2 = s.r + k * (e.a21 * s.vy + e.a22 * s.r) + h * e.b2
    m11, m22 = 1.0 - k * e.a11, 1.0 - k * e.a22
    det = m11 * m22 - k * k * e.a12 * e.a21
    vy_dyn = (m22 * rhs1 + k * e.a12 * rhs2) / det
    r_dyn = (m11 * rhs2 + k * e.a21 * rhs1) / det
    # blend with the kinematic single-track model at the new speed / steering angle
    w = smoothstep(vx, p.blend_lo, p.blend_hi)
    r_kin = vx * np.tan(delta) / p.wheelbase
    vy = w * vy_dyn + (1.0 - w) * p.lr * r_kin
    r = w * r_dyn + (1.0 - w) * r_kin
    # lateral specific force of the motion actually integrated (dynamic, kinematic or blend)
    ay = vx * r + (vy - s.vy) / h

    # pose, midpoint in velocities and heading
    psi = s.psi + h * 0.5 * (s.r + r)
    psi_m = 0.5 * (s.psi + psi)
    vxm, vym = 0.5 * (s.vx + vx), 0.5 * (s.vy + vy)
    cp, sp = np.cos(psi_m), np.sin(psi_m)
    x = s.x + h * (vxm * cp - vym * sp)
    y = s.y + h * (vxm * sp + vym * cp)

    roll = e.roll_ss + (s.roll - e.roll_ss) * np.exp(-h / p.roll_tau)
    pitch = e.pitch_ss + (s.pitch - e.pitch_ss) * np.exp(-h / p.pitch_tau)
    soc = np.clip(s.soc - e.current * h / (3600.0 * p.capacity_ah), 0.0, 1.0)
    return FleetState(x=x, y=y, psi=psi, vx=vx, vy=vy, r=r, delta=delta, soc=soc,
                      roll=roll, pitch=pitch, ax=e.ax, ay=ay)


def step(
    params: FleetParams, state: FleetState, u: Controls, dt: float, road: Road | None = None
) -> tuple[FleetState, Signals]:
    """Advance N vehicles by ``dt`` seconds (normally 0.1) and report their signals.

    Pure: inputs are not modified, no randomness. Out-of-range controls are clamped
    (steering to +-lock, pedals to 0..100); they must be finite. ``road`` (grade, friction,
    wind over this step) is optional: None is a flat, dry, windless road.
    """
    if not dt > 0.0:
        raise ValueError(f"dt must be > 0, got {dt}")
    sw, acc, brk = _clamp_controls(params, u)
    nsub = max(1, math.ceil(dt / params.max_substep - 1e-9))
    h = dt / nsub
    s = state
    for _ in range(nsub):
        s = _integrate(params, s, _evaluate(params, s, sw, acc, brk, h, road), h)
    e = _evaluate(params, s, sw, acc, brk, h, road)
    s = FleetState(x=s.x, y=s.y, psi=s.psi, vx=s.vx, vy=s.vy, r=s.r, delta=s.delta, soc=s.soc,
                   roll=s.roll, pitch=s.pitch, ax=e.ax, ay=s.ay)
    heading = -np.remainder(-s.psi + math.pi, 2.0 * math.pi) + math.pi  # (-pi, pi]
    sig = Signals(
        soc=s.soc,
        battery_voltage_v=e.voltage,
        battery_current_a=e.current,
        battery_power_w=e.battery_power,
        vx_mps=s.vx,
        vy_mps=s.vy,
        ax=e.ax,
        ay=s.ay,
        az=e.az,
        yaw_rate=s.r,
        roll=s.roll,
        pitch=s.pitch if e.road_pitch is None else s.pitch + e.road_pitch,
        heading=heading,
        x=s.x,
        y=s.y,
        road_wheel_angle_rad=s.delta,
        sw_deg_executed=np.degrees(s.delta) * params.steering_ratio,
        accel_pct=acc,
        brake_pct=brk,
        motor_speed_rpm=e.motor_speed * _RADPS_TO_RPM,
        motor_torque_nm=e.motor_torque,
        motor_power_w=e.motor_power,
        wheel_speed_radps=e.wheel_speed,
        motor_mask=params.motor_mask.copy(),
    )
    return s, sig


def add_sensor_noise(params: FleetParams, sig: Signals, rng: np.random.Generator) -> Signals:
    """Signals with Gaussian sensor noise (std devs from the params); pure except for ``rng``.

    Executed pedal positions are digital echoes and stay exact; masked motor slots stay 0.
    """
    std = params.noise_std
    col = {name: std[:, i] for i, name in enumerate(NOISE_FIELDS)}

    def noisy(a: FloatArray, name: str) -> FloatArray:
        sd = col[name] if a.ndim == 1 else col[name][:, None]
        out: FloatArray = a + rng.standard_normal(a.shape) * sd
        return out

    mask = sig.motor_mask
    voltage = noisy(sig.battery_voltage_v, "voltage_v")
    current = noisy(sig.battery_current_a, "current_a")
    psi = noisy(sig.heading, "heading_rad")
    return Signals(
        soc=np.clip(noisy(sig.soc, "soc"), 0.0, 1.0),
        battery_voltage_v=voltage,
        battery_current_a=current,
        battery_power_w=voltage * current,
        vx_mps=np.maximum(noisy(sig.vx_mps, "velocity_mps"), 0.0),
        vy_mps=noisy(sig.vy_mps, "velocity_mps"),
        ax=noisy(sig.ax, "accel_mps2"),
        ay=noisy(sig.ay, "accel_mps2"),
        az=noisy(sig.az, "accel_mps2"),
        yaw_rate=noisy(sig.yaw_rate, "yaw_rate_radps"),
        roll=noisy(sig.roll, "roll_pitch_rad"),
        pitch=noisy(sig.pitch, "roll_pitch_rad"),
        heading=-np.remainder(-psi + math.pi, 2.0 * math.pi) + math.pi,
        x=noisy(sig.x, "position_m"),
        y=noisy(sig.y, "position_m"),
        road_wheel_angle_rad=sig.road_wheel_angle_rad.copy(),
        sw_deg_executed=noisy(sig.sw_deg_executed, "steering_deg"),
        accel_pct=sig.accel_pct.copy(),
        brake_pct=sig.brake_pct.copy(),
        motor_speed_rpm=np.where(mask, noisy(sig.motor_speed_rpm, "motor_speed_rpm"), 0.0),
        motor_torque_nm=np.where(mask, noisy(sig.motor_torque_nm, "motor_torque_nm"), 0.0),
        motor_power_w=np.where(mask, noisy(sig.motor_power_w, "motor_power_w"), 0.0),
        wheel_speed_radps=noisy(sig.wheel_speed_radps, "wheel_speed_radps"),
        motor_mask=mask.copy(),
    )
