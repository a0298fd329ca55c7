"""Physics residual detector (pure): the operator's SENT command through the single-track model.

Why: a stealth man-in-the-middle rewrites the command echo and the steering
feedback, so the cyber integrity check sees nothing. It cannot rewrite physics
without also faking yaw rate, lateral acceleration and wheel speeds coherently;
this module predicts those from what the operator really sent and scores how far
the vehicle's measured response is from the prediction.

Model: the detector's own single-track model, :mod:`tod_detector.vehicle_spec` (equations,
states, inputs and parameters with their units there), with the parameters IDENTIFIED per
drivetrain from clean logs by ``tod calibrate`` and shipped in the calibration file
(:attr:`ResidualCalibration.models`, with the fit statistics in
:attr:`ResidualCalibration.identification`). Per vehicle, advanced once per telemetry
sample in sub-steps of 20 ms:

* the command the vehicle reports executing is identified by ``echo.seq`` (the seq
  is genuine even under stealth, only the values are rewritten); its *sent*
  steering wheel angle, from a ring of the operator's commands, drives the model
  at the *measured* speed (linearly interpolated inside the sample period);
* predicted outputs: yaw rate ``r``, lateral acceleration ``ay = vx r + dvy/dt`` and
  the yaw rate seen by the left/right wheel speed differential (rear axle; ``cos delta``
  on the front axle, scaled by the identified ``wheel_yaw_gain``), a second yaw-rate sensor.

Per-van response gain (``learn`` inside :meth:`ResidualModel.score_one`): the parameters are the
fleet's, but each van has its own payload, tyres and steering (the plant profile ``spread`` draws
cornering stiffness +-20 %, payload 0-100 %), so its steady yaw response can sit 20-30 % off the
fleet model for a whole mission. A least-squares gain ``g = sum(r_meas r_pred) / sum(r_pred^2)``
over the van's own turning samples (``|r_pred| >= GAIN_MIN_YAW_RADPS``, exponentially forgotten with
a time constant of ``GAIN_TAU_S`` turning seconds) scales the predicted yaw rate, lateral
acceleration and wheel yaw, bounded to ``GAIN_BOUNDS`` and used once ``GAIN_MIN_EXCITATION`` of
turning is seen. Until then the van's gain is unknown: the prediction carries the fleet's spread
``prior`` (:attr:`ResidualCalibration.gain_prior_sd`) as an extra relative uncertainty in every channel's sigma,
shrinking as the estimate gathers excitation (``gain_sd = prior / sqrt(1 + excitation / GAIN_MIN_EXCITATION)``
once the estimate is used, ``prior`` before). The prior is IDENTIFIED by ``tod calibrate``: the spread across the
calibration's clean vans of each van's whole-mission yaw gain against the identified model, times a margin
(``tod_lab.calibrate.GAIN_PRIOR_MARGIN``). Measured, it is far narrower than the plant's parameter spread
suggests (cornering stiffness +-20 % moves the yaw response only through the understeer term, small at urban
speeds): on the spread fleet one van's gain sits within ~2.5 % of the model (sd over vans), and 0.10, the
design guess it replaces, let a slow steering drift that costs a van 15-20 % of its yaw on its first turn hide
as a "less responsive van". ``GAIN_PRIOR_SD`` stays the value of a calibration that does not state one and of
the conservative default model (an unknown drivetrain).
It learns only from samples whose measured/predicted yaw ratio is itself a plausible van
(inside ``GAIN_BOUNDS``): an attacked sample (the vehicle answers another command) mostly is not,
and a 2 s pulse moves the estimate by far less than its time constant allows. What a slow drift
attack can do against it is bounded by ``GAIN_BOUNDS``.

Per-van sensor noise: the calibrated floors are one fleet's sensors in one weather; each van's
own noise level per channel (``ResidualModel.noise``, x the floor, between 1 and ``NOISE_MAX``)
is learned from the samples where the floor dominates the sigma (standing, straights), with a
robust gate so an attack's residuals do not inflate it, and is taken as ``NOISE_MAX`` until
``NOISE_MIN_S`` of such samples are seen.

The adverse day (``adverse`` plant: 3x sensor noise, mu 0.4 patches, gusts) adds three things the
fleet model cannot know, answered from the honest side only: the sigmas widen with the grip the SENT
command and the van's acceleration (alpha-beta tracked from its speed) would use on a low-friction road
(``MU_MIN``, ``FRICTION_SIGMA``: combined slip breaks the linear tyres), and with the rate of change of
the prediction (``TIMING_S``: latency jitter and actuator backlash shift the response in time). Neither
is computed from the measured (possibly attacked) yaw or lateral response.

Score: ``sum_c (e_c / sigma_c)^2`` over the three channels, where the sigmas grow
with the size of the predicted response and with the actuator rate (model error
scales with excitation); the calibration stores them. The score is capped so one
glitch cannot raise an alarm alone. The thresholding is a separate object:
:class:`Cusum` (one-sided, on the score) or :class:`WindowedChiSquare`.

Unknown seqs (the operator stream not seen yet, or lost) hold the last known
command and score 0 for a few samples; standstill and low speed are NaN-free
(the dynamic model is evaluated at ``max(v, 0.5)`` and blended out below 3 m/s).

Numeric guard: whatever the inputs (the codec bounds them, but the model does
not rely on it), an arithmetic error or a non-finite state or score resets the
predictor (as a time jump does), scores 0 and is counted in
:attr:`ResidualModel.numeric_resets`; nothing raises and no NaN propagates.
"""

from __future__ import annotations

import json
import math
from array import array
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from tod_detector.vehicle_spec import PRIORS, V_DYN_MIN, SingleTrackParams
from tod_detector.vehicle_spec import RESYNC_SAMPLES as RESYNC_SAMPLES  # re-exported
from tod_detector.vehicle_spec import SUBSTEP_S as SUBSTEP_S

#: Bumped whenever the model or the score changes in a way that invalidates a calibration.
MODEL_VERSION = "residual/7"
#: Per-van response gain (see the module docstring).
#: A van's gain (payload, tyres, steering) holds for a mission: forgotten over ~10 min of driving.
GAIN_TAU_S = 600.0
GAIN_MIN_YAW_RADPS = 0.04
#: sum r_pred^2 dt before the learned gain is used: ~90 s of turning at 0.1 rad/s, ~10 s at 0.3 (several
#: intersections). A van's first turn alone never sets its gain: a slow drift attack on that turn would
#: otherwise be learned as the van's own response (a -90 deg bias against 350 deg of steering is a 25 %
#: yaw deficit, inside GAIN_BOUNDS).
GAIN_MIN_EXCITATION = 0.04**2 * 30 * 30
#: Learning (gain and noise) pauses while the CUSUM is above this share of its threshold: residuals that are
#: on their way to an alarm are not the van's own.
LEARN_FREEZE_FRAC = 0.3
GAIN_BOUNDS = (0.7, 1.3)
#: Relative spread of the steady yaw gain across the fleet before a van's own gain is learned, when the
#: calibration does not identify it (:attr:`ResidualCalibration.gain_prior_sd`), and for the conservative
#: default model of an unknown drivetrain: the design guess from the plant's parameter spread (cornering
#: stiffness +-20 %, steering ratio +-5 %, payload 0-100 %, CoG height +-10 %), ~4x what is measured.
GAIN_PRIOR_SD = 0.10
GAIN_PRIOR_SD_MAX = 0.5
#: Per-van sensor noise: each channel's floor is scaled by the van's own noise level, learned from the
#: samples where the floor dominates its sigma (at standstill, on straights), robustly (only residuals
#: within NOISE_GATE of the current level), over NOISE_TAU_S of such samples; never below the calibrated
#: floor and at most NOISE_MAX times it. Until NOISE_MIN_S of such samples are seen (the first seconds of
#: a van, usually standing at its start) the level is unknown and taken as NOISE_MAX: conservative.
NOISE_TAU_S = 30.0
NOISE_GATE = 4.0
NOISE_MAX = 4.0
NOISE_MIN_S = 3.0  # seconds of floor-dominated samples before the estimate is used
#: The van's longitudinal acceleration (for the friction usage below) is tracked from the measured speed by
#: an alpha-beta filter; the model itself is driven by the measured speed as it is.
SPEED_ALPHA = 0.35
SPEED_BETA = 0.06
ACCEL_MAX_MPS2 = 10.0
#: Friction usage: where the honest command's predicted lateral acceleration and the van's own
#: longitudinal acceleration together use much of the grip of a low-friction road (MU_MIN, the worst the
#: detector is designed for: a wet or icy patch), the linear tyres of the model no longer hold (combined
#: slip: traction on ice lets the rear step out). Each channel's sigma then gains
#: ``FRICTION_SIGMA[c] * smoothstep(usage, FRICTION_USAGE_LO, 1)``, with
#: ``usage = hypot(a_long, ay_pred) / (MU_MIN g)``. It is computed from the operator's SENT command and the
#: measured speed's rate, never from the attacked response, and bounded.
MU_MIN = 0.4
G_MPS2 = 9.81
FRICTION_USAGE_LO = 0.5
_USAGE_SPAN = 1.0 - FRICTION_USAGE_LO
FRICTION_SIGMA = (0.04, 0.5, 0.06)  # yaw rad/s, ay m/s^2, wheel yaw rad/s
_FS0, _FS1, _FS2 = FRICTION_SIGMA
_MU_G = MU_MIN * G_MPS2
#: Timing: latency jitter, actuator dead-band and backlash shift a van's response in time against the
#: model's by up to ~0.1 s; the prediction's sensitivity to such a shift is its own rate of change, so each
#: channel's sigma gains ``TIMING_S * |d pred / dt|`` (the honest prediction's rate: an attack cannot raise it).
TIMING_S = 0.12
_EPS = 1e-9
#: A gap in telemetry longer than this re-initialises the predictor from the measurement.
MAX_GAP_S = 1.0
DEFAULT_PATH = Path(__file__).parent / "models" / "residual.json"
CHANNELS = ("yaw", "ay", "wheel")


def smoothstep(x: float, lo: float, hi: float) -> float:
    t = min(1.0, max(0.0, (x - lo) / (hi - lo)))
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True, slots=True)
class Observation:
    """One telemetry sample joined with the operator command it reports executing.

    ``sent_*`` are None when ``echo.seq`` was not found among the sent commands.
    ``wheel_speed_radps`` is FL, FR, RL, RR (may be empty: the channel is skipped).
    """

    t_sim: float
    sent_sw_deg: float | None
    velocity_mps: float
    yaw_rate_radps: float
    ay_mps2: float
    wheel_speed_radps: tuple[float, ...] = ()
    sent_accel_pct: float | None = None
    sent_brake_pct: float | None = None
    config: str = "ev1"


@dataclass(frozen=True, slots=True)
class ChannelSigma:
    """``sigma = sqrt(floor^2 + (gain * |predicted|)^2 + (rate_gain * |d delta/dt|)^2)``.

    ``predicted`` is the channel's predicted value (yaw rate for the wheel channel);
    ``d delta/dt`` is the predicted road-wheel rate in rad/s (actuator transients are
    where the nominal model is least exact).
    """

    floor: float
    gain: float = 0.0
    rate_gain: float = 0.0

    def sigma(self, predicted: float, delta_rate: float, noise: float = 1.0) -> float:
        """``noise`` scales the floor (the sensor noise): the van's own, learned online (1 = calibrated)."""
        # hypot: no OverflowError (``x ** 2`` raises for |x| > ~1e154), inf at worst
        return math.hypot(noise * self.floor, self.gain * predicted, self.rate_gain * delta_rate)


def _default_sigmas() -> dict[str, ChannelSigma]:
    return {"yaw": ChannelSigma(0.01, 0.1, 0.05), "ay": ChannelSigma(0.1, 0.1, 0.5),
            "wheel": ChannelSigma(0.02, 0.1, 0.05)}


@dataclass(frozen=True)
class ResidualCalibration:
    """Everything the residual detector needs (JSON file): the identified model per drivetrain, sigmas, CUSUM."""

    #: the single-track parameters per configuration (identified by ``tod calibrate``; default: data sheet priors)
    models: dict[str, SingleTrackParams] = field(default_factory=lambda: dict(PRIORS))
    #: how the models were identified: method, runs/seeds/vehicles used, per-configuration fit statistics
    identification: dict[str, Any] = field(default_factory=dict)
    sigmas: dict[str, ChannelSigma] = field(default_factory=_default_sigmas)
    #: per-sample score cap (one sample alone cannot exceed it)
    score_cap: float = 50.0
    #: CUSUM reference value (allowance per sample) and decision threshold
    cusum_k: float = 3.0
    cusum_h: float = 60.0
    #: the design false-alarm rate the threshold was chosen for
    target_false_alarms_per_hour: float = 0.1
    #: the fleet's spread of a van's yaw response gain against the model (relative sd, identified by
    #: ``tod calibrate`` with its margin): the gain uncertainty until the van's own gain is learned
    gain_prior_sd: float = GAIN_PRIOR_SD
    #: what the numbers were estimated on (configs, seeds, hours, per-maneuver FPR …)
    calibrated_on: dict[str, Any] = field(default_factory=dict)
    model_version: str = MODEL_VERSION
    code_version: str = "unknown"

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["sigmas"] = {k: asdict(v) for k, v in self.sigmas.items()}
        d["models"] = {k: v.to_json() for k, v in self.models.items()}
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ResidualCalibration:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown calibration fields: {sorted(unknown)}")
        kw = dict(d)
        sig = kw.get("sigmas", {})
        if set(sig) != set(CHANNELS):
            raise ValueError(f"calibration sigmas must be exactly {CHANNELS}, got {sorted(sig)}")
        kw["sigmas"] = {k: ChannelSigma(**v) for k, v in sig.items()}
        if "models" in kw:
            models = {k: SingleTrackParams.from_json(v) for k, v in kw["models"].items()}
            for k, p in models.items():
                if p.config != k:
                    raise ValueError(f"calibration model {k!r} is labelled {p.config!r}")
            kw["models"] = models
        if kw.get("model_version", MODEL_VERSION) != MODEL_VERSION:
            raise ValueError(f"calibration is for model {kw['model_version']!r}, this detector runs {MODEL_VERSION!r}: "
                             "re-run `tod calibrate`")
        cal = cls(**kw)
        for name in ("score_cap", "cusum_k", "cusum_h"):
            v = getattr(cal, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"calibration {name} must be a positive finite number, got {v!r}")
        g = cal.gain_prior_sd
        if not (isinstance(g, int | float) and math.isfinite(g) and 0.0 < g <= GAIN_PRIOR_SD_MAX):
            raise ValueError(f"calibration gain_prior_sd must be in (0, {GAIN_PRIOR_SD_MAX:g}], got {g!r}")
        return cal

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=2, sort_keys=True) + "\n", encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path = DEFAULT_PATH) -> ResidualCalibration:
        return cls.from_json(json.loads(Path(path).read_text(encoding="utf-8")))


@dataclass(frozen=True, slots=True)
class Residual:
    """The last scored sample: measured, predicted, normalized residuals, score."""

    t_sim: float
    score: float
    yaw_pred: float
    yaw_meas: float
    ay_pred: float
    ay_meas: float
    wheel_yaw_meas: float  # yaw rate implied by the wheel speed differential (nan if absent)
    z: tuple[float, float, float]  # normalized residuals (yaw, ay, wheel); 0 where skipped
    delta_pred_rad: float
    delta_rate_radps: float  # peak predicted road-wheel rate during the sample period
    valid: bool  # False while re-synchronising (unknown seq, gap, start)
    gain_sd: float = 0.0  # relative uncertainty of the van's response gain in the sigmas (gain_prior_sd)
    noise: tuple[float, float, float] = (1.0, 1.0, 1.0)  # the van's noise level per channel (x the floor)


class ResidualModel:
    """Per-vehicle predictor and scorer. Call :meth:`score_one` once per telemetry sample, in order."""

    def __init__(self, params: SingleTrackParams, calibration: ResidualCalibration | None = None) -> None:
        self.spec = params
        self.cal = calibration or ResidualCalibration()
        self._sig = [self.cal.sigmas[c] for c in CHANNELS]
        self._sigk = tuple((sg.floor, sg.gain, sg.rate_gain) for sg in self._sig)
        p = params
        # the model's loop invariants (the same floats the per-sub-step arithmetic computed each time)
        self._k = (p.lf_m, p.lr_m, p.iz_per_mass, p.cf_per_mass, p.cr_per_mass, p.tv_per_mass, p.steer_tau_s,
                   p.road_wheel_lock_rad, p.road_wheel_rate_max_radps, p.kinematic_below_mps,
                   p.dynamic_above_mps - p.kinematic_below_mps, p.wheelbase_m, p.cr_per_mass * p.lr_m,
                   p.cr_per_mass * p.lr_m * p.lr_m)
        self.last: Residual | None = None
        #: Times the numeric guard reset the predictor (arithmetic error or non-finite state/score).
        self.numeric_resets = 0
        #: Whether this sample may teach the van's gain and noise (the detector pauses it, LEARN_FREEZE_FRAC).
        self.learning = True
        self.reset()
        self.reset_gain()

    def reset_gain(self) -> None:
        """Forget the van's learned response gain (a new vehicle, a new drivetrain)."""
        self._g_num = 0.0  # sum r_meas r_pred dt, forgotten with GAIN_TAU_S
        self._g_den = 0.0  # sum r_pred^2 dt
        self.gain = 1.0
        self._n_sum = [0.0, 0.0, 0.0]  # sum (residual / floor)^2 dt per channel, forgotten with NOISE_TAU_S
        self._n_w = [0.0, 0.0, 0.0]  # sum dt
        self.noise = [NOISE_MAX, NOISE_MAX, NOISE_MAX]

    def _learn_noise(self, i: int, e: float, floor: float, sigma: float, dt: float) -> None:
        if not (math.isfinite(e) and 0.0 < dt <= MAX_GAP_S and floor > 0.0):
            return
        if self.noise[i] * floor < 0.7 * sigma:  # the model-error terms dominate: not a noise sample
            return
        x = e / floor
        if abs(x) > NOISE_GATE * self.noise[i]:
            return
        keep = math.exp(-dt / NOISE_TAU_S)
        self._n_sum[i] = keep * self._n_sum[i] + x * x * dt
        self._n_w[i] = keep * self._n_w[i] + dt
        if self._n_w[i] >= NOISE_MIN_S:
            self.noise[i] = min(NOISE_MAX, max(1.0, math.sqrt(self._n_sum[i] / self._n_w[i])))

    @property
    def gain_sd(self) -> float:
        """Relative uncertainty of the learned gain: the fleet's spread until the van has turned enough."""
        prior = self.cal.gain_prior_sd
        if self._g_den < GAIN_MIN_EXCITATION:  # the estimate is not used yet: the whole fleet's spread
            return prior
        return prior / math.sqrt(1.0 + self._g_den / GAIN_MIN_EXCITATION)

    def _learn_gain(self, r_meas: float, r_pred: float, dt: float) -> None:
        lo, hi = GAIN_BOUNDS
        if not (math.isfinite(r_meas) and abs(r_pred) >= GAIN_MIN_YAW_RADPS and 0.0 < dt <= MAX_GAP_S
                and lo <= r_meas / r_pred <= hi):
            return
        keep = math.exp(-dt / GAIN_TAU_S)
        self._g_num = keep * self._g_num + r_meas * r_pred * dt
        self._g_den = keep * self._g_den + r_pred * r_pred * dt
        if self._g_den >= GAIN_MIN_EXCITATION:
            self.gain = min(hi, max(lo, self._g_num / self._g_den))

    def reset(self) -> None:
        self._t: float | None = None
        self._v = 0.0
        self._vt = 0.0  # tracked speed, m/s (the tracker's own state)
        self._a = 0.0  # tracked longitudinal acceleration, m/s^2
        self.friction_usage = 0.0
        self._grip = 0.0  # the friction term's weight on the last scored sample
        self._pred_prev: tuple[float, float, float] | None = None
        self._t_prev_pred = math.nan
        self._u_rad: float | None = None  # last known commanded road-wheel angle
        self.delta = 0.0
        self.vy = 0.0
        self.r = 0.0
        self.ay = 0.0
        self._resync = RESYNC_SAMPLES

    # -- prediction ----------------------------------------------------------------------------------
    def _advance(self, u: float, v0: float, v1: float, dt: float) -> float:
        """Advance the prediction by ``dt`` in sub-steps of at most SUBSTEP_S (the speed interpolated linearly
        from ``v0`` to ``v1``); returns the peak |d delta/dt|."""
        n = max(1, math.ceil(dt / SUBSTEP_S - 1e-9))
        return self._advance_n(u, v0, v1, dt / n, n)

    def _advance_n(self, u: float, v0: float, v1: float, h: float, n: int) -> float:
        # Per sub-step: the steering actuator (first order, rate limited), the dynamic single-track model in
        # trapezoidal (implicit) form, blended with the kinematic one at low speed; ay = vx r + dvy/dt. The
        # float operations are those of the original per-sub-step method in the same order (the golden test
        # pins them): only loop-invariant products are hoisted and repeated subexpressions computed once (each is
        # the same float).
        lf, lr, iz, cf, cr, tv, tau, lock, rate, kb, span, wb, crlr, crlr2 = self._k
        delta, vy, r, ay = self.delta, self.vy, self.r, self.ay
        sin, cos, tan, fabs, vmin = math.sin, math.cos, math.tan, abs, V_DYN_MIN
        k = 0.5 * h
        kk = k * k
        dv = v1 - v0
        vx1 = v0 + dv * 0 / n
        t = (vx1 - kb) / span
        t = t if t > 0.0 else 0.0  # min(1, max(0, t)) in its order (NaN -> 0)
        t = t if t < 1.0 else 1.0
        w = t * t * (3.0 - 2.0 * t)
        peak = 0.0
        for i in range(n):
            vx0, w0 = vx1, w
            vx1 = v0 + dv * (i + 1) / n
            ddelta = (u - delta) / tau
            ddelta = ddelta if ddelta > -rate else -rate
            ddelta = ddelta if ddelta < rate else rate
            vxe = vx0 if not vx0 < vmin else vmin
            sd, cd = sin(delta), cos(delta)
            cfc = cf * (cd * cd)
            kf = cfc * cd
            k0 = cfc * sd
            kflf = kf * lf
            izv = iz * vxe
            nd = -(kflf - crlr)
            a11 = -(kf + cr) / vxe
            a12 = nd / vxe - vxe
            a21 = nd / izv
            a22 = -(kflf * lf + crlr2) / izv
            b2 = (lf * k0 + tv * delta * w0) / iz
            rhs1 = vy + k * (a11 * vy + a12 * r) + h * k0
            rhs2 = r + k * (a21 * vy + a22 * r) + h * b2
            m11, m22 = 1.0 - k * a11, 1.0 - k * a22
            det = m11 * m22 - kk * a12 * a21
            vy_dyn = (m22 * rhs1 + k * a12 * rhs2) / det
            r_dyn = (m11 * rhs2 + k * a21 * rhs1) / det
            delta = delta + h * ddelta
            delta = delta if delta > -lock else -lock
            delta = delta if delta < lock else lock
            t = (vx1 - kb) / span
            t = t if t > 0.0 else 0.0
            t = t if t < 1.0 else 1.0
            w = t * t * (3.0 - 2.0 * t)
            r_kin = vx1 * tan(delta) / wb
            omw = 1.0 - w
            vy_new = w * vy_dyn + omw * lr * r_kin
            r = w * r_dyn + omw * r_kin
            ay = vx1 * r + (vy_new - vy) / h
            vy = vy_new
            a = fabs(ddelta)
            if a > peak:
                peak = a
        self.delta, self.vy, self.r, self.ay = delta, vy, r, ay
        return peak

    # -- scoring -------------------------------------------------------------------------------------
    def score_one(self, obs: Observation) -> float:
        """Advance the prediction to ``obs.t_sim`` and return the capped chi-square-like score (>= 0, finite).

        Never raises for any float inputs: see the numeric guard in the module docstring."""
        return self.score_values(obs.t_sim, obs.sent_sw_deg, obs.velocity_mps, obs.yaw_rate_radps, obs.ay_mps2,
                                 obs.wheel_speed_radps)

    def score_values(self, t_sim: float, sent_sw_deg: float | None, velocity_mps: float, yaw_rate_radps: float,
                     ay_mps2: float, wheel_speed_radps: Sequence[float] = ()) -> float:
        """:meth:`score_one` of the :class:`Observation` of these values (without building it)."""
        try:
            score = self._score_one(t_sim, sent_sw_deg, velocity_mps, yaw_rate_radps, ay_mps2, wheel_speed_radps)
        except (ArithmeticError, ValueError):
            score = math.nan
        isfinite = math.isfinite
        if isfinite(score) and isfinite(self.delta) and isfinite(self.vy) and isfinite(self.r) and isfinite(self.ay):
            return score
        self.numeric_resets += 1
        self.reset()
        self.last = None
        return 0.0

    def _score_one(self, t_sim: float, sent_sw: float | None, v_in: float, yaw: float, ay_meas: float,
                   ws: Sequence[float]) -> float:
        s = self.spec
        isfinite = math.isfinite
        v_meas = v_in if isfinite(v_in) else self._v
        if sent_sw is not None and isfinite(sent_sw):
            sw = min(s.sw_lock_deg, max(-s.sw_lock_deg, sent_sw))
            self._u_rad = math.radians(sw) / s.steering_ratio
        else:
            self._resync = RESYNC_SAMPLES
        dt = t_sim - self._t if self._t is not None else math.nan
        fresh = isfinite(dt) and 0.0 < dt <= MAX_GAP_S
        # the alpha-beta tracker of the speed and its rate (_vt, _a); a start or a gap adopts the measurement
        if fresh:
            pred = self._vt + self._a * dt
            e = v_meas - pred
            self._a = min(ACCEL_MAX_MPS2, max(-ACCEL_MAX_MPS2, self._a + SPEED_BETA * e / dt))
            self._vt = max(0.0, pred + SPEED_ALPHA * e)
        else:
            self._vt, self._a = max(0.0, v_meas), 0.0
        v = max(0.0, v_meas)
        u_rad = self._u_rad
        if not fresh or u_rad is None:
            # start, time jump or nothing known yet: adopt the measured state, wait a few samples
            if u_rad is not None:
                self.delta = u_rad
            self.r = yaw if isfinite(yaw) else 0.0
            self.vy = s.lr_m * self.r
            self._resync = RESYNC_SAMPLES
            rate = 0.0
        else:
            rate = self._advance(u_rad, self._v, v, dt)
        if isfinite(t_sim):
            self._t = t_sim
        self._v = v
        # the score: the three channels' normalised residuals (the operations of the per-channel loop, unrolled)
        wheel_yaw = math.nan
        if len(ws) == 4:
            fl, fr, rl, rr = ws
            if isfinite(fl) and isfinite(fr) and isfinite(rl) and isfinite(rr):
                cd = max(math.cos(self.delta), 0.3)
                wheel_yaw = 0.5 * ((rr - rl) + (fr - fl) / cd) * s.wheel_yaw_gain * s.wheel_radius_m / s.track_m
        g, u = self.gain, self.gain_sd
        p0, p1 = g * self.r, g * self.ay
        usage = self.friction_usage = math.hypot(self._a, p1) / _MU_G
        x = (usage - FRICTION_USAGE_LO) / _USAGE_SPAN  # smoothstep(usage, FRICTION_USAGE_LO, 1), its operations
        x = x if x > 0.0 else 0.0
        x = x if x < 1.0 else 1.0
        grip = self._grip = x * x * (3.0 - 2.0 * x)
        dtp = t_sim - self._t_prev_pred
        prev = self._pred_prev if isfinite(dtp) and 0.0 < dtp <= MAX_GAP_S else None
        if prev is None:
            q0 = q1 = q2 = 0.0
        else:
            q0, q1, q2 = abs(p0 - prev[0]) / dtp, abs(p1 - prev[1]) / dtp, abs(p0 - prev[2]) / dtp
        self._pred_prev, self._t_prev_pred = (p0, p1, p0), t_sim
        hypot = math.hypot
        n0, n1, n2 = self.noise
        (f0, g0, c0), (f1, g1, c1), (f2, g2, c2) = self._sigk
        z0 = z1 = z2 = 0.0
        total = 0.0
        if isfinite(yaw):
            sigma = hypot(hypot(n0 * f0, g0 * p0, c0 * rate), u * p0, grip * _FS0, TIMING_S * q0)
            z0 = (yaw - p0) / (_EPS if sigma < _EPS else sigma)
            total += z0 * z0
        if isfinite(ay_meas):
            sigma = hypot(hypot(n1 * f1, g1 * p1, c1 * rate), u * p1, grip * _FS1, TIMING_S * q1)
            z1 = (ay_meas - p1) / (_EPS if sigma < _EPS else sigma)
            total += z1 * z1
        if isfinite(wheel_yaw):
            sigma = hypot(hypot(n2 * f2, g2 * p0, c2 * rate), u * p0, grip * _FS2, TIMING_S * q2)
            z2 = (wheel_yaw - p0) / (_EPS if sigma < _EPS else sigma)
            total += z2 * z2
        valid = self._resync <= 0
        if not valid:
            self._resync -= 1
            total = 0.0
        score = min(total, self.cal.score_cap)  # inf -> the cap; NaN stays NaN (the guard resets)
        self.last = Residual(t_sim, score, p0, yaw, p1, ay_meas, wheel_yaw, (z0, z1, z2), self.delta, rate, valid,
                             u, (n0, n1, n2))
        if valid and self.learning:
            self._learn_gain(yaw, self.r, dt)
            gsd, noise = self.gain_sd, self.noise
            self._learn_noise(0, yaw - p0, f0, hypot(hypot(noise[0] * f0, g0 * p0, c0 * rate), gsd * p0,
                                                     grip * _FS0), dt)
            self._learn_noise(1, ay_meas - p1, f1, hypot(hypot(noise[1] * f1, g1 * p1, c1 * rate), gsd * p1,
                                                         grip * _FS1), dt)
            self._learn_noise(2, wheel_yaw - p0, f2, hypot(hypot(noise[2] * f2, g2 * p0, c2 * rate), gsd * p0,
                                                           grip * _FS2), dt)
        return score


class Cusum:
    """One-sided CUSUM on a non-negative score: ``S = max(0, S + x - k)``, alarm when ``S >= h``."""

    def __init__(self, k: float, h: float) -> None:
        if not (k >= 0.0 and h > 0.0 and math.isfinite(k) and math.isfinite(h)):
            raise ValueError("CUSUM needs k >= 0 and h > 0, finite")
        self.k, self.h = k, h
        self.s = 0.0

    def update(self, score: float) -> bool:
        x = score if math.isfinite(score) else 0.0
        self.s = max(0.0, self.s + x - self.k)
        return self.s >= self.h

    def reset(self) -> None:
        self.s = 0.0


class WindowedChiSquare:
    """Alarm when the sum of the last ``window`` scores reaches ``threshold``."""

    def __init__(self, window: int, threshold: float) -> None:
        if window < 1 or not threshold > 0.0:
            raise ValueError("window must be >= 1 and threshold > 0")
        self.window, self.threshold = window, threshold
        self._buf: list[float] = []
        self.total = 0.0

    def update(self, score: float) -> bool:
        x = score if math.isfinite(score) else 0.0
        self._buf.append(x)
        self.total += x
        if len(self._buf) > self.window:
            self.total -= self._buf.pop(0)
        return self.total >= self.threshold

    def reset(self) -> None:
        self._buf.clear()
        self.total = 0.0


@dataclass(frozen=True, slots=True)
class SentCommand:
    sw_deg: float
    accel_pct: float
    brake_pct: float


#: The largest seq a :class:`SentRing` holds (the header's ``seq`` is a uint64).
SEQ_MAX = 2**64 - 1


class SentRing:
    """The operator's recent commands by seq: the last ``size`` distinct seqs by most recent insertion (adding a
    seq again replaces its command and makes it the newest; the oldest are evicted).

    Compact (issue 9: 10,000 vehicles hold two rings each within the 1 GB budget): flat typed arrays in
    insertion order, 33 bytes an entry (the seq, the three values, a live flag), instead of an ``OrderedDict``
    of command objects (~250 bytes an entry, ~125 KiB a full ring). An entry is appended at the end; a re-added
    seq's older entry is marked dead; beyond ``size`` live entries the oldest are marked dead from the front;
    when the arrays are full the entries still in the window move to the front (one C ``memmove``; the dead
    ones are dropped only when the window is all there is). A lookup tries the slot a consecutive seq stream
    puts it in, then searches the window (the arrays' C ``index``). Exactly the ``OrderedDict`` it replaces
    (pinned by a property test), for seqs in 0..:data:`SEQ_MAX`. Adding the newest entry again is a no-op (as
    for the ``OrderedDict``), so two checks fed the same commands share one ring.
    """

    __slots__ = ("_alive", "_cap", "_end", "_live", "_max", "_seq", "_start", "_val", "size")

    def __init__(self, size: int = 512) -> None:
        if size < 1:
            raise ValueError("size must be >= 1")
        self.size = size
        self._cap = size + max(8, size // 8)
        self._seq = array("Q", bytes(8 * self._cap))
        self._val = array("d", bytes(24 * self._cap))
        self._alive = bytearray(self._cap)
        self._start = 0  # window [start, end): every live entry is in it, oldest first
        self._end = 0
        self._live = 0
        self._max = -1  # >= every seq in the window (a seq above it is not held: no search)

    def _find(self, seq: int) -> int:
        """The slot of ``seq``'s live entry, or -1."""
        end, seqs, alive = self._end, self._seq, self._alive
        if end == 0 or not 0 <= seq <= self._max:
            return -1
        i = end - 1 - (seqs[end - 1] - seq)  # where a stream of consecutive seqs put it
        if self._start <= i < end and seqs[i] == seq and alive[i]:
            return i
        i = self._start
        while True:
            try:
                i = seqs.index(seq, i, end)
            except ValueError:
                return -1
            if alive[i]:
                return i
            i += 1

    def _make_room(self) -> None:
        s, e = self._start, self._end
        if s == 0:  # the window fills the arrays (re-added seqs left dead entries): keep the live ones only
            keep = [i for i in range(e) if self._alive[i]]
            for j, i in enumerate(keep):
                self._seq[j] = self._seq[i]
                self._val[3 * j:3 * j + 3] = self._val[3 * i:3 * i + 3]
            n = len(keep)
            self._alive[:] = bytes(n * [1] + (self._cap - n) * [0])
        else:
            n = e - s
            self._seq[:n] = self._seq[s:e]
            self._val[:3 * n] = self._val[3 * s:3 * e]
            self._alive[:n] = self._alive[s:e]
            self._alive[n:] = bytes(self._cap - n)
        self._start, self._end = 0, n
        self._max = max(self._seq[:n]) if n else -1

    def add(self, seq: int, sw_deg: float, accel_pct: float, brake_pct: float) -> None:
        if not 0 <= seq <= SEQ_MAX:
            raise ValueError("seq must be a uint64")
        alive, e, v = self._alive, self._end, self._val
        if e and self._seq[e - 1] == seq and alive[e - 1] and v[3 * e - 3] == sw_deg and v[3 * e - 2] == accel_pct \
                and v[3 * e - 1] == brake_pct:
            return  # the newest entry again (a ring shared by two checks): nothing changes
        old = self._find(seq)
        if old >= 0:
            alive[old] = 0
            self._live -= 1
        if self._end == self._cap:
            self._make_room()
        e = self._end
        self._seq[e] = seq
        v[3 * e] = sw_deg
        v[3 * e + 1] = accel_pct
        v[3 * e + 2] = brake_pct
        alive[e] = 1
        self._max = max(self._max, seq)
        self._end = e + 1
        self._live += 1
        s = self._start
        while self._live > self.size:
            if alive[s]:
                alive[s] = 0
                self._live -= 1
            s += 1
        while s < self._end and not alive[s]:
            s += 1
        self._start = s

    def get(self, seq: int) -> SentCommand | None:
        i = self._find(seq)
        if i < 0:
            return None
        v = self._val
        return SentCommand(v[3 * i], v[3 * i + 1], v[3 * i + 2])

    def sw_deg(self, seq: int) -> float | None:
        """``get(seq).sw_deg`` without building the command (the residual and the trace read only it)."""
        i = self._find(seq)
        return self._val[3 * i] if i >= 0 else None

    def __len__(self) -> int:
        return self._live


@dataclass(frozen=True, slots=True)
class ResidualStep:
    alarm: bool
    score: float
    cusum: float
    residual: Residual | None
    reset: bool = False  # the numeric guard reset the predictor on this sample


class ResidualDetector:
    """One vehicle's residual detection as the detector runs it: ring + model + CUSUM.

    ``on_command`` for every operator command (cmd/operator); ``on_telemetry`` for
    every delivered telemetry sample. After an alarm the CUSUM restarts from 0.
    A configuration change (or an unknown one, which disables scoring) rebuilds the model.
    """

    def __init__(self, calibration: ResidualCalibration | None = None,
                 models: dict[str, SingleTrackParams] | None = None) -> None:
        self.cal = calibration or ResidualCalibration()
        self.models = models if models is not None else self.cal.models
        self.sent = SentRing()
        self.cusum = Cusum(self.cal.cusum_k, self.cal.cusum_h)
        self.model: ResidualModel | None = None
        self._config: str | None = None

    def on_command(self, seq: int, sw_deg: float, accel_pct: float, brake_pct: float) -> None:
        self.sent.add(seq, sw_deg, accel_pct, brake_pct)

    def _model_for(self, config: str) -> ResidualModel | None:
        """The model a change to ``config`` builds (None: no model for it, scoring off)."""
        spec = self.models.get(config)
        return ResidualModel(spec, self.cal) if spec is not None else None

    def on_telemetry(self, t_sim: float, echo_seq: int | None, config: str, velocity_mps: float,
                     yaw_rate_radps: float, ay_mps2: float, wheel_speed_radps: Sequence[float]) -> ResidualStep:
        if config != self._config:
            self.model = self._model_for(config)
            self._config = config
            self.cusum.reset()
        if self.model is None:
            return ResidualStep(False, 0.0, 0.0, None)
        model, cusum = self.model, self.cusum
        sent_sw = self.sent.sw_deg(echo_seq) if echo_seq is not None else None
        resets = model.numeric_resets
        model.learning = cusum.s < LEARN_FREEZE_FRAC * cusum.h
        # the Observation's values, without building it (its command pedals and config are not scored)
        score = model.score_values(t_sim, sent_sw, velocity_mps, yaw_rate_radps, ay_mps2, wheel_speed_radps)
        alarm = cusum.update(score)
        s = cusum.s
        if alarm:
            cusum.reset()
        return ResidualStep(alarm, score, s, model.last, model.numeric_resets != resets)
