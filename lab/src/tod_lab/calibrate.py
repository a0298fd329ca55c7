"""Identify the detector's single-track model and calibrate its residual detector on CLEAN missions (``tod calibrate``).

1. Simulate ``--runs`` clean full missions (``generate_mission(seed)``: straights, left,
   right and U-turns near the steering lock, stop-and-go at the start and the end),
   cycling ev1/ev2/ev4, on the calibration's OWN vehicles and seeds (:data:`CAL_VEHICLE_IDS`,
   :data:`CAL_MISSION_SEEDS`, :data:`CAL_DRIVER_SEEDS`), disjoint from every evaluation's
   (:func:`evaluation_sets`; a test checks it).
2. Identify, per drivetrain, the parameters of the detector's single-track model
   (:data:`tod_detector.vehicle_spec.IDENTIFIED`: steering ratio, axle cornering stiffnesses
   and yaw inertia per unit mass, actuator lag, wheel-speed yaw gain, ev4 torque-vectoring
   gain) by output-error least squares: the model is driven by the logged SENT steering and
   the measured speed, exactly as the detector runs it, and the normalised residuals of
   yaw rate, ay and wheel-speed yaw rate are minimised (``scipy.optimize.least_squares``,
   trust region, soft-L1 robust loss, log-parameters, from the data sheet's values). Two
   passes: the channel scales of the second are the robust residual spreads of the first.
   Fit statistics go to the JSON: residual RMS per channel, parameter standard errors from
   the Jacobian (classical, and clustered by run, which allows for the strong correlation
   of successive samples of one run), the parameter correlations, samples, runs, seeds,
   vehicles.
3. Replay each run through :class:`~tod_detector.residual.ResidualModel` with the
   identified parameters and keep the raw residuals of the three channels, with the
   predicted value and actuator rate of each sample.
4. Fit each channel's ``sigma^2 = floor^2 + (gain * predicted)^2 + (rate_gain * rate)^2``
   by iteratively reweighted least squares on the squared residuals (Gaussian ML), then
   bound each term from below by :data:`SIGMA_MARGIN` (model uncertainty of a real van).
5. CUSUM on the capped score: ``k`` is the ``K_QUANTILE`` quantile of the clean scores;
   ``h`` comes from a peaks-over-threshold fit to the clean CUSUM excursion maxima
   (exponential tail above their 90th percentile; the CUSUM ARL is exponential in h),
   solved for the target false-alarm rate per vehicle-hour, and never below
   ``H_MARGIN`` x the largest clean excursion nor below the per-sample cap (so that one
   glitch cannot alarm alone).
6. Write the calibration JSON with the models, what they were identified and calibrated
   on, and what the detector achieves there.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from tod_detector.residual import (
    CHANNELS,
    DEFAULT_PATH,
    GAIN_MIN_YAW_RADPS,
    GAIN_PRIOR_SD,
    MODEL_VERSION,
    ChannelSigma,
    Cusum,
    Observation,
    ResidualCalibration,
    ResidualModel,
)
from tod_detector.vehicle_spec import (
    PRIORS,
    UNITS,
    FloatArray,
    SingleTrackParams,
    identified_names,
    predict,
    wheel_yaw,
)
from tod_lab import residual_eval
from tod_lab.residual_eval import maneuver_windows, pool_map
from tod_lab.simulate import SimSpec, Trace, simulate
from tod_operator_sim.mission import generate_mission
from tod_vehicle_sim.params import CONFIGS, Config
from tod_vehicle_sim.plant import check_profile

SCORE_CAP = 50.0
K_QUANTILE = 0.995
H_MARGIN = 1.5
TARGET_FA_PER_HOUR = 0.1  # one false alarm per 10 vehicle-hours
TAIL_QUANTILE = 0.90
#: Model-uncertainty margins: lower bounds on the fitted sigma terms (a real van is not the
#: identified model). Sized in the earlier spec-sheet version on a +20 % mass/inertia, -15 %
#: cornering stiffness van (residuals grew mainly with the actuator rate); on the ``spread``
#: fleet the fitted floors exceed these by themselves; the gains and rate gains still come
#: from these bounds.
SIGMA_MARGIN: dict[str, ChannelSigma] = {
    "yaw": ChannelSigma(floor=0.002, gain=0.03, rate_gain=0.03),
    "ay": ChannelSigma(floor=0.05, gain=0.06, rate_gain=0.3),
    "wheel": ChannelSigma(floor=0.01, gain=0.03, rate_gain=0.03),
}

#: The fleet's gain prior (``ResidualCalibration.gain_prior_sd``): this many times the RMS deviation from 1 of
#: the calibration vans' whole-mission yaw gains against the identified model (one figure per van, over its
#: turning samples), never below GAIN_PRIOR_FLOOR. Measured on the spread fleet: RMS ~0.025 (the design guess
#: it replaces was 0.10).
GAIN_PRIOR_MARGIN = 2.0
GAIN_PRIOR_FLOOR = 0.03

# -- calibration's own vehicles and seeds (disjoint from evaluation) -------------------------------------------
#: Mission seeds of the calibration (``generate_mission``); evaluation uses the soak's 101-9,999,
#: 10,000-19,999 and 30,000-39,999.
CAL_MISSION_SEEDS = range(50_000, 60_000)
#: Driver-style seeds (the sensor-noise seed is the driver seed + 7): above 2**32, while every evaluation and
#: dataset seed is drawn below 2**31 (+ 7).
CAL_DRIVER_SEEDS = range(2**32, 2**32 + 2**31)
NOISE_SEED_OFFSET = 7
#: Vehicle ids of the calibration fleet (evaluation's vehicles are ``sim-1``).
CAL_VEHICLE_IDS: tuple[str, ...] = tuple(f"cal-{i:02d}" for i in range(12))
#: Plant profile the calibration simulates by default (``--plant``): the fleet distribution, as ``tod eval``'s default
#: (a model identified on the nominal van alone raised ~46 false alarms per vehicle-hour on ``spread`` vans).
DEFAULT_PLANT = "spread"
#: Identification: iterations per pass, robust loss scale (in channel sigmas), finite-difference step (log).
FIT_MAX_NFEV = 30
FIT_F_SCALE = 3.0
FIT_FD_STEP = 1e-4


def evaluation_sets() -> dict[str, list[range]]:
    """The seed sets evaluation draws from, read from the evaluating modules.

    ``tod eval``'s clean soak (:mod:`tod_lab.dataset`) runs full missions with seeds from
    ``SOAK_MISSION_SEEDS``, driver seed = mission seed and noise (and plant) seed + ``SOAK_NOISE_OFFSET``;
    the dataset's one-turn samples (:func:`tod_lab.maneuvers.maneuver_spec`) draw their driver and noise
    seeds in ``[0, 2**31 - 1)`` (their missions are built from grid nodes, not mission seeds);
    ``python -m tod_lab.residual_eval`` draws attack and clean mission seeds from its
    ``ATTACK_MISSION_SEEDS`` / ``CLEAN_MISSION_SEEDS``, driver seeds from ``DRIVER_SEEDS``, noise
    seeds + 1 (attacks) or + 7 (clean).
    """
    from tod_lab import dataset

    soak = dataset.SOAK_MISSION_SEEDS
    off = dataset.SOAK_NOISE_OFFSET
    ds = residual_eval.DRIVER_SEEDS
    return {
        "mission_seeds": [soak, residual_eval.ATTACK_MISSION_SEEDS, residual_eval.CLEAN_MISSION_SEEDS],
        "driver_seeds": [soak, range(0, 2**31 - 1), ds],
        "noise_seeds": [range(soak.start + off, soak.stop + off), range(0, 2**31 - 1),
                        range(ds.start + 1, ds.stop + 7)],
    }


def evaluation_vehicle_ids() -> set[str]:
    """Vehicle ids evaluation simulates (:mod:`tod_lab.maneuvers`, :mod:`tod_lab.residual_eval`, ``tod eval``)."""
    from tod_lab import maneuvers

    return {maneuvers.VEHICLE_ID, "sim-1"}


def calibration_sets() -> dict[str, list[range]]:
    return {"mission_seeds": [CAL_MISSION_SEEDS], "driver_seeds": [CAL_DRIVER_SEEDS],
            "noise_seeds": [range(CAL_DRIVER_SEEDS.start + NOISE_SEED_OFFSET,
                                  CAL_DRIVER_SEEDS.stop + NOISE_SEED_OFFSET)]}


# -- clean logs ----------------------------------------------------------------------------------------------
@dataclass
class LogArrays:
    """One clean run as the detector sees it: sent steering joined by ``echo.seq``, measured response."""

    t: FloatArray
    sw: FloatArray  # sent steering wheel angle of the executed command (NaN: unknown)
    vx: FloatArray
    yaw: FloatArray
    ay: FloatArray
    wheels: FloatArray  # (n, 4) FL, FR, RL, RR (NaN rows when absent)


def log_arrays(trace: Trace) -> LogArrays:
    sent: dict[int, float] = {}
    n = len(trace.telemetry)
    t, sw, vx, yaw, ay = (np.empty(n) for _ in range(5))
    wheels = np.full((n, 4), np.nan)
    for i, tlm in enumerate(trace.telemetry):  # telemetry k is received before command k is sent
        s = sent.get(tlm.echo.seq) if tlm.HasField("echo") else None
        t[i], sw[i] = tlm.header.t_sim, math.nan if s is None else s
        vx[i], yaw[i], ay[i] = tlm.velocity_mps, tlm.yaw_rate_radps, tlm.ay_mps2
        if len(tlm.wheel_speed_radps) == 4:
            wheels[i] = tuple(tlm.wheel_speed_radps)
        if i < len(trace.sent):
            c = trace.sent[i]
            sent[c.header.seq] = c.steering_wheel_deg
    return LogArrays(t, sw, vx, yaw, ay, wheels)


@dataclass
class RunData:
    """Raw residual material of one clean run (valid samples only, in time order)."""

    mission_seed: int
    config: str
    driver_seed: int
    t: np.ndarray
    meas: np.ndarray  # (n, 3): yaw, ay, wheel yaw
    pred: np.ndarray  # (n, 3)
    rate: np.ndarray  # (n,)
    windows: list[tuple[float, float, str]]
    hours: float
    vehicle_id: str = "cal-00"
    log: LogArrays | None = None
    #: (n,): the predictor's relative gain uncertainty per sample (tod_detector.residual.GAIN_PRIOR_SD)
    gain_sd: np.ndarray | None = None
    #: (n, 3): the van's learned noise level per channel and sample (x the floor; tod_detector.residual.NOISE_MAX)
    noise: np.ndarray | None = None
    #: (n,): the van's learned response gain the prediction was scaled by (``pred / gain`` is the model's own)
    gain: np.ndarray | None = None


def sim_spec(mission_seed: int, config: Config, driver_seed: int, vehicle_id: str,
             plant: str = DEFAULT_PLANT) -> SimSpec:
    """The clean calibration run on the simulator's plant profile ``plant`` (ValueError when unknown)."""
    m = generate_mission(mission_seed, vehicle_id)
    # the plant draw of a van (spread/adverse) is seeded by the noise seed: calibration's own as well
    return SimSpec(m, config, vehicle_id, driver_seed=driver_seed, noise_seed=driver_seed + NOISE_SEED_OFFSET,
                   plant=check_profile(plant))


def simulate_log(mission_seed: int, config: Config, driver_seed: int, vehicle_id: str,
                 plant: str = DEFAULT_PLANT) -> RunData:
    """Simulate one clean run; the residual material is filled in later by :func:`residuals_of`."""
    tr = simulate(sim_spec(mission_seed, config, driver_seed, vehicle_id, plant))
    empty = np.empty((0, 3))
    return RunData(mission_seed, config, driver_seed, np.empty(0), empty, empty, np.empty(0), maneuver_windows(tr),
                   float(tr.telemetry[-1].header.t_sim) / 3600.0, vehicle_id, log_arrays(tr))


def _simulate_job(args: tuple[int, Config, int, str, str]) -> RunData:
    return simulate_log(*args)


def residuals_of(run: RunData, params: SingleTrackParams, calibration: ResidualCalibration | None = None) -> RunData:
    """The run replayed through the detector's live predictor with ``params`` (valid samples); ``calibration``
    supplies the gain prior (default: ``GAIN_PRIOR_SD``)."""
    lg = run.log
    assert lg is not None
    model = ResidualModel(params, calibration)
    rows: list[tuple[float, ...]] = []
    for i in range(lg.t.shape[0]):
        sw = float(lg.sw[i])
        obs = Observation(t_sim=float(lg.t[i]), sent_sw_deg=None if math.isnan(sw) else sw,
                          velocity_mps=float(lg.vx[i]), yaw_rate_radps=float(lg.yaw[i]), ay_mps2=float(lg.ay[i]),
                          wheel_speed_radps=tuple(float(w) for w in lg.wheels[i]) if np.isfinite(lg.wheels[i]).all()
                          else (), config=run.config)
        model.score_one(obs)
        r = model.last
        if r is not None and r.valid:
            rows.append((r.t_sim, r.yaw_meas, r.ay_meas, r.wheel_yaw_meas, r.yaw_pred, r.ay_pred, r.yaw_pred,
                         r.delta_rate_radps, r.gain_sd, *r.noise, model.gain))
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 13)
    return dataclasses.replace(run, t=a[:, 0], meas=a[:, 1:4], pred=a[:, 4:7], rate=a[:, 7], gain_sd=a[:, 8],
                               noise=a[:, 9:12], gain=a[:, 12])


def run_gain(run: RunData) -> float | None:
    """The van's whole-mission yaw gain against the model: ``sum(r_meas r_model) / sum(r_model^2)`` over its
    turning samples (``|r_model| >= GAIN_MIN_YAW_RADPS``; ``r_model`` is the prediction before the learned gain);
    None without enough turning (under 1 s at 0.1 rad/s)."""
    g = run.gain if run.gain is not None else np.ones(run.t.shape[0])
    raw = run.pred[:, 0] / g
    meas = run.meas[:, 0]
    m = np.isfinite(raw) & np.isfinite(meas) & (np.abs(raw) >= GAIN_MIN_YAW_RADPS)
    den = float(np.sum(raw[m] ** 2))
    if den < 0.1**2 * 10:
        return None
    return float(np.sum(meas[m] * raw[m])) / den


def fleet_gain_prior(runs: Sequence[RunData]) -> tuple[float, dict[str, Any]]:
    """The gain prior (relative sd) and how it was measured: GAIN_PRIOR_MARGIN x the RMS deviation from 1 of the
    vans' whole-mission gains (:func:`run_gain`), at least GAIN_PRIOR_FLOOR."""
    by: dict[str, list[float]] = {}
    for r in runs:
        g = run_gain(r)
        if g is not None:
            by.setdefault(r.config, []).append(g)
    allg = np.asarray([g for v in by.values() for g in v], dtype=np.float64)
    if allg.size < 3:
        return GAIN_PRIOR_SD, {"vans": int(allg.size), "note": "too few turning vans: the design value"}
    rms = float(np.sqrt(np.mean((allg - 1.0) ** 2)))
    prior = max(GAIN_PRIOR_FLOOR, GAIN_PRIOR_MARGIN * rms)
    info = {"vans": int(allg.size), "rms_dev": round(rms, 5), "margin": GAIN_PRIOR_MARGIN, "floor": GAIN_PRIOR_FLOOR,
            "min": round(float(allg.min()), 4), "max": round(float(allg.max()), 4),
            "by_config": {c: {"vans": len(v), "mean": round(float(np.mean(v)), 4), "sd": round(float(np.std(v)), 4)}
                          for c, v in sorted(by.items())},
            "method": "gain_prior_sd = max(floor, margin x RMS(g - 1)), g = one van's whole-mission yaw gain "
                      "against the identified model over its turning samples"}
    return prior, info


# -- identification ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Stack:
    """Runs of one configuration padded to one length (padding repeats the last sample, masked out)."""

    t: FloatArray
    sw: FloatArray
    vx: FloatArray
    yaw: FloatArray
    ay: FloatArray
    wheels: FloatArray  # (R, T, 4)
    real: np.ndarray  # (R, T) bool, False on padding


def _stack(logs: Sequence[LogArrays]) -> _Stack:
    n = max(lg.t.shape[0] for lg in logs)
    r = len(logs)
    t, sw, vx, yaw, ay = (np.empty((r, n)) for _ in range(5))
    wheels = np.empty((r, n, 4))
    real = np.zeros((r, n), dtype=np.bool_)
    for i, lg in enumerate(logs):
        m = lg.t.shape[0]
        pad = n - m
        dt = float(lg.t[-1] - lg.t[-2]) if m > 1 else 0.1
        t[i] = np.concatenate([lg.t, lg.t[-1] + dt * np.arange(1, pad + 1)])
        last_sw = lg.sw[np.isfinite(lg.sw)][-1:] if np.isfinite(lg.sw).any() else np.array([0.0])
        sw[i] = np.concatenate([lg.sw, np.repeat(last_sw, pad)])
        for dst, src in ((vx, lg.vx), (yaw, lg.yaw), (ay, lg.ay)):
            dst[i] = np.concatenate([src, np.repeat(src[-1:], pad)])
        wheels[i] = np.concatenate([lg.wheels, np.repeat(lg.wheels[-1:], pad, axis=0)])
        real[i, :m] = True
    return _Stack(t, sw, vx, yaw, ay, wheels, real)


def _channel_errors(st: _Stack, params: Sequence[SingleTrackParams]) -> tuple[FloatArray, np.ndarray]:
    """Raw errors (B, T, 3) of yaw, ay and wheel yaw for the parameter sets (B = len(params), a multiple of R)."""
    reps = len(params) // st.t.shape[0]

    def rep(a: FloatArray) -> FloatArray:
        out: FloatArray = np.tile(a, (reps, 1) if a.ndim == 2 else (reps, 1, 1))
        return out

    pr = predict(params, rep(st.t), rep(st.sw), rep(st.vx), rep(st.yaw))
    wy = wheel_yaw(rep(st.wheels), pr.delta, params)
    e = np.stack([rep(st.yaw) - pr.r, rep(st.ay) - pr.ay, wy - pr.r], axis=-1)
    ok = pr.valid & np.tile(st.real, (reps, 1))
    return e, ok


@dataclass
class Identified:
    params: SingleTrackParams
    stats: dict[str, Any]


def identify(logs: Sequence[LogArrays], prior: SingleTrackParams, max_nfev: int = FIT_MAX_NFEV,
             progress: Callable[[str], None] | None = None) -> Identified:
    """Output-error robust least squares of the identified parameters of ``prior.config`` on clean logs."""
    t0 = time.monotonic()
    names = identified_names(prior.config)
    st = _stack(logs)
    n_runs, n_t = st.t.shape
    x0 = np.log(np.array([getattr(prior, nm) for nm in names]))
    p = len(names)

    def params_at(x: FloatArray) -> SingleTrackParams:
        return prior.with_values({nm: float(v) for nm, v in zip(names, np.exp(x), strict=True)})

    mask_cache: dict[str, np.ndarray] = {}
    cache: dict[bytes, tuple[FloatArray, FloatArray]] = {}
    scale = np.ones(3)
    evals = [0]

    def evaluate(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        key = x.tobytes() + scale.tobytes()
        if key in cache:
            return cache[key]
        sets = [params_at(x)] * n_runs
        for j in range(p):
            xj = x.copy()
            xj[j] += FIT_FD_STEP
            sets += [params_at(xj)] * n_runs
        e, ok = _channel_errors(st, sets)
        evals[0] += 1
        if "m" not in mask_cache:  # the valid samples do not depend on the parameters
            okb = ok[:n_runs] & np.isfinite(e[:n_runs]).all(axis=-1)
            mask_cache["m"] = okb
        m = mask_cache["m"]
        z = e / scale
        f0 = z[:n_runs][m].reshape(-1)
        jac = np.stack([(z[(j + 1) * n_runs:(j + 2) * n_runs][m].reshape(-1) - f0) / FIT_FD_STEP
                        for j in range(p)], axis=1)
        f0 = np.nan_to_num(f0, nan=0.0, posinf=1e6, neginf=-1e6)
        jac = np.nan_to_num(jac, nan=0.0, posinf=0.0, neginf=0.0)
        cache.clear()
        cache[key] = (f0, jac)
        return f0, jac

    def fun(x: FloatArray) -> FloatArray:
        return evaluate(x)[0]

    def jac_fn(x: FloatArray) -> FloatArray:
        return evaluate(x)[1]

    # pass 1: channel scales from the prior's residuals (robust), pass 2 from pass 1's
    x = x0
    passes = []
    for k in range(2):
        e, _ok = _channel_errors(st, [params_at(x)] * n_runs)
        m = mask_cache.get("m")
        if m is None:
            m = _ok & np.isfinite(e).all(axis=-1)
            mask_cache["m"] = m
        em = e[m]
        scale = np.maximum(1.4826 * np.median(np.abs(em - np.median(em, axis=0)), axis=0), 1e-4)
        cache.clear()
        res = least_squares(fun, x, jac=jac_fn, loss="soft_l1", f_scale=FIT_F_SCALE, method="trf",
                            max_nfev=max_nfev, x_scale=1.0)
        x = res.x
        passes.append({"nfev": int(res.nfev), "status": int(res.status), "cost": float(res.cost),
                       "scales": [float(v) for v in scale]})
        if progress is not None:
            progress(f"{prior.config}: pass {k + 1} cost {res.cost:.4g} after {res.nfev} evaluations")
    f, jac = evaluate(x)
    fitted = params_at(x)
    # statistics: robust weights of the soft-L1 loss, classical and run-clustered (sandwich) covariances
    zz = (f / FIT_F_SCALE) ** 2
    wts = 1.0 / np.sqrt(1.0 + zz)
    jw = jac * np.sqrt(wts)[:, None]
    fw = f * np.sqrt(wts)
    n = f.shape[0]
    hess = jw.T @ jw
    hinv = np.linalg.pinv(hess)
    s2 = float(fw @ fw) / max(1, n - p)
    cov_cls = s2 * hinv
    m = mask_cache["m"]
    run_of = np.repeat(np.arange(n_runs)[:, None], n_t, axis=1)[m]
    run_idx = np.repeat(run_of, 3)
    meat = np.zeros((p, p))
    for r in range(n_runs):
        g = jw[run_idx == r].T @ fw[run_idx == r]
        meat += np.outer(g, g)
    cov_cl = hinv @ meat @ hinv * (n_runs / max(1, n_runs - 1))
    val = np.exp(x)
    se_cls = val * np.sqrt(np.maximum(np.diag(cov_cls), 0.0))
    se_cl = val * np.sqrt(np.maximum(np.diag(cov_cl), 0.0))
    d = np.sqrt(np.maximum(np.diag(cov_cl), 1e-300))
    corr = cov_cl / np.outer(d, d)
    # derived: the understeer gradient (what steady cornering identifies best), delta method on the clustered cov
    def k_of(xv: FloatArray) -> float:
        return params_at(xv).understeer_gradient

    grad = np.array([(k_of(x + FIT_FD_STEP * np.eye(p)[j]) - k_of(x)) / FIT_FD_STEP for j in range(p)])
    k_se = float(math.sqrt(max(float(grad @ cov_cl @ grad), 0.0)))
    e, _ = _channel_errors(st, [fitted] * n_runs)
    em = e[m]
    rms = np.sqrt(np.mean(em**2, axis=0))
    e0, _ = _channel_errors(st, [prior] * n_runs)
    rms0 = np.sqrt(np.mean(e0[m] ** 2, axis=0))
    stats = {
        "params": {nm: {"value": float(v), "unit": UNITS[nm], "stderr_jacobian": float(a), "stderr_run_clustered":
                        float(b), "prior": float(getattr(prior, nm))}
                   for nm, v, a, b in zip(names, val, se_cls, se_cl, strict=True)},
        "understeer_gradient": {"value": fitted.understeer_gradient, "unit": "rad/(m/s^2)",
                                "stderr_run_clustered": k_se, "prior": prior.understeer_gradient},
        "correlation_run_clustered": {nm: [round(float(c), 3) for c in row] for nm, row in zip(names, corr,
                                                                                               strict=True)},
        "residual_rms": {ch: float(v) for ch, v in zip(CHANNELS, rms, strict=True)},
        "residual_rms_prior": {ch: float(v) for ch, v in zip(CHANNELS, rms0, strict=True)},
        "samples": int(m.sum()), "runs": n_runs, "passes": passes, "model_evaluations": evals[0],
        "seconds": round(time.monotonic() - t0, 1),
    }
    return Identified(fitted, stats)


def fit_sigma(e: np.ndarray, p: np.ndarray, rate: np.ndarray, iters: int = 8) -> ChannelSigma:
    """Gaussian ML of ``var = a + b p^2 + c rate^2`` (a, b, c >= 0) by IRLS on ``e^2``."""
    ok = np.isfinite(e) & np.isfinite(p)
    e2, x = e[ok] ** 2, np.stack([np.ones(ok.sum()), p[ok] ** 2, rate[ok] ** 2], axis=1)
    coef = np.array([max(float(np.mean(e2)), 1e-12), 0.0, 0.0])
    for _ in range(iters):
        var = np.maximum(x @ coef, 1e-12)
        wts = 1.0 / var  # sqrt of the 1 / (2 var^2) weights of e^2
        sol, *_ = np.linalg.lstsq(x * wts[:, None], e2 * wts, rcond=None)
        coef = np.maximum(sol, 0.0)
        coef[0] = max(coef[0], 1e-12)
    a, b, c = (math.sqrt(float(v)) for v in coef)
    return ChannelSigma(floor=a, gain=b, rate_gain=c)


def scores_of(run: RunData, sigmas: dict[str, ChannelSigma], cap: float) -> np.ndarray:
    total = np.zeros(run.t.shape[0])
    for i, ch in enumerate(CHANNELS):
        s = sigmas[ch]
        u = run.gain_sd if run.gain_sd is not None else 0.0
        noise = run.noise[:, i] if run.noise is not None else 1.0
        sig = np.sqrt((noise * s.floor) ** 2 + (s.gain * run.pred[:, i]) ** 2 + (s.rate_gain * run.rate) ** 2
                      + (u * run.pred[:, i]) ** 2)
        z = (run.meas[:, i] - run.pred[:, i]) / sig
        total += np.where(np.isfinite(z), z * z, 0.0)
    out: np.ndarray = np.minimum(total, cap)
    return out


def cusum_path(scores: np.ndarray, k: float) -> np.ndarray:
    s, out = 0.0, np.empty_like(scores)
    for i, x in enumerate(scores):
        s = max(0.0, s + float(x) - k)
        out[i] = s
    return out


def excursion_peaks(path: np.ndarray) -> list[float]:
    peaks, cur = [], 0.0
    for v in path:
        if v > 0.0:
            cur = max(cur, float(v))
        elif cur > 0.0:
            peaks.append(cur)
            cur = 0.0
    if cur > 0.0:
        peaks.append(cur)
    return peaks


def choose_h(peaks: list[float], hours: float, target_per_hour: float, floor: float) -> tuple[float, dict[str, float]]:
    arr = np.sort(np.asarray(peaks, dtype=np.float64))
    if arr.size < 20:
        h = max(floor, H_MARGIN * float(arr.max(initial=0.0)))
        return h, {"tail_h": math.nan, "max_peak": float(arr.max(initial=0.0))}
    u = float(np.quantile(arr, TAIL_QUANTILE))
    over = arr[arr > u] - u
    beta = float(over.mean()) if over.size else 1.0
    rate_u = over.size / hours  # excursions per hour exceeding u
    tail_h = u + beta * math.log(max(rate_u / target_per_hour, 1.0))
    max_peak = float(arr[-1])
    h = max(tail_h, H_MARGIN * max_peak, floor)
    return h, {"tail_u": u, "tail_beta": beta, "tail_rate_per_hour": rate_u, "tail_h": tail_h, "max_peak": max_peak}


def alarms_with_reset(scores: np.ndarray, t: np.ndarray, k: float, h: float) -> list[float]:
    c = Cusum(k, h)
    out = []
    for x, ti in zip(scores, t, strict=True):
        if c.update(float(x)):
            out.append(float(ti))
            c.reset()
    return out


def code_version() -> str:
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True, timeout=10,
                             cwd=Path(__file__).parent, check=False)
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def calibrate(runs: list[RunData], target_per_hour: float = TARGET_FA_PER_HOUR, cap: float = SCORE_CAP,
              seed: int | None = None, margin: dict[str, ChannelSigma] | None = None,
              models: dict[str, SingleTrackParams] | None = None,
              identification: dict[str, Any] | None = None, gain_prior_sd: float = GAIN_PRIOR_SD,
              gain_prior: dict[str, Any] | None = None) -> ResidualCalibration:
    """Sigmas and CUSUM from runs whose residuals were computed with ``models`` (:func:`residuals_of`)."""
    margin = SIGMA_MARGIN if margin is None else margin
    meas = np.concatenate([r.meas for r in runs])
    pred = np.concatenate([r.pred for r in runs])
    rate = np.concatenate([r.rate for r in runs])
    fitted = {ch: fit_sigma(meas[:, i] - pred[:, i], pred[:, i], rate) for i, ch in enumerate(CHANNELS)}
    sigmas = {ch: ChannelSigma(max(f.floor, margin[ch].floor), max(f.gain, margin[ch].gain),
                               max(f.rate_gain, margin[ch].rate_gain)) for ch, f in fitted.items()}
    per_run = [scores_of(r, sigmas, cap) for r in runs]
    all_scores = np.concatenate(per_run)
    k = float(np.quantile(all_scores, K_QUANTILE))
    hours = sum(r.hours for r in runs)
    peaks = [p for s in per_run for p in excursion_peaks(cusum_path(s, k))]
    h, tail = choose_h(peaks, hours, target_per_hour, floor=cap)
    alarms = 0
    man = man_hit = 0
    for r, s in zip(runs, per_run, strict=True):
        al = alarms_with_reset(s, r.t, k, h)
        alarms += len(al)
        man += len(r.windows)
        man_hit += sum(1 for (a, b, _kind) in r.windows if any(a <= x <= b for x in al))
    kinds: dict[str, int] = {}
    for r in runs:
        for *_ab, kind in r.windows:
            kinds[kind] = kinds.get(kind, 0) + 1
    on = {
        "runs": len(runs), "configs": sorted({r.config for r in runs}), "vehicle_hours": round(hours, 3),
        "samples": int(all_scores.size), "maneuvers": kinds, "seed": seed,
        "mission_seeds": [r.mission_seed for r in runs], "driver_seeds": [r.driver_seed for r in runs],
        "vehicle_ids": sorted({r.vehicle_id for r in runs}),
        "method": (f"sigma: Gaussian ML (IRLS); k: q{K_QUANTILE} of clean scores; h: exponential tail above "
                   f"q{TAIL_QUANTILE} of clean CUSUM excursion peaks for the target rate, >= {H_MARGIN} x max peak "
                   "and >= the score cap"),
        "tail": {kk: round(v, 4) for kk, v in tail.items()},
        "sigmas_fitted": {ch: [round(f.floor, 6), round(f.gain, 6), round(f.rate_gain, 6)] for ch, f in fitted.items()},
        "sigma_margin": {ch: [m.floor, m.gain, m.rate_gain] for ch, m in margin.items()},
        "score_mean": round(float(all_scores.mean()), 4),
        "false_alarms_on_calibration_data": alarms, "maneuver_windows": man,
        "maneuvers_with_alarm_on_calibration_data": man_hit,
        "gain_prior": {"gain_prior_sd": round(gain_prior_sd, 5), **(gain_prior or {})},
    }
    return ResidualCalibration(models=dict(PRIORS if models is None else models),
                               identification=identification or {}, sigmas=sigmas, score_cap=cap, cusum_k=k,
                               cusum_h=h, target_false_alarms_per_hour=target_per_hour,
                               gain_prior_sd=gain_prior_sd, calibrated_on=on,
                               model_version=MODEL_VERSION, code_version=code_version())


def calibration_jobs(n: int, seed: int, plant: str = DEFAULT_PLANT) -> list[tuple[int, Config, int, str, str]]:
    """``n`` clean runs cycling ev1/ev2/ev4 on the calibration's own missions, drivers and vehicles."""
    rng = np.random.default_rng(seed)
    return [(int(rng.integers(CAL_MISSION_SEEDS.start, CAL_MISSION_SEEDS.stop)), CONFIGS[i % len(CONFIGS)],
             int(rng.integers(CAL_DRIVER_SEEDS.start, CAL_DRIVER_SEEDS.stop)),
             CAL_VEHICLE_IDS[i % len(CAL_VEHICLE_IDS)], plant) for i in range(n)]


def simulate_runs(n: int, seed: int, workers: int, plant: str = DEFAULT_PLANT) -> list[RunData]:
    return pool_map(_simulate_job, calibration_jobs(n, seed, plant), workers)


def identify_fleet(runs: Sequence[RunData], fit_runs: int, max_nfev: int = FIT_MAX_NFEV,
                   progress: Callable[[str], None] | None = None) -> tuple[dict[str, SingleTrackParams],
                                                                              dict[str, Any]]:
    """Identified model per configuration, on (at most) the first ``fit_runs`` runs of each."""
    models: dict[str, SingleTrackParams] = {}
    per: dict[str, Any] = {}
    for cfg in CONFIGS:
        mine = [r for r in runs if r.config == cfg][:fit_runs]
        if not mine:
            continue
        logs = [r.log for r in mine if r.log is not None]
        idf = identify(logs, PRIORS[cfg], max_nfev=max_nfev, progress=progress)
        models[cfg] = idf.params
        per[cfg] = {**idf.stats, "mission_seeds": [r.mission_seed for r in mine],
                    "driver_seeds": [r.driver_seed for r in mine], "vehicle_ids": sorted({r.vehicle_id for r in mine})}
    info = {
        "method": ("output-error least squares (scipy.optimize.least_squares, trf, soft_l1 loss f_scale="
                   f"{FIT_F_SCALE} channel sigmas, log-parameters, forward-difference Jacobian step {FIT_FD_STEP}) "
                   "of the normalised yaw-rate, ay and wheel-speed yaw-rate residuals of the detector's own "
                   "single-track model driven by the SENT steering and the measured speed; two passes, the "
                   "channel scales of the second being the robust (MAD) residual spreads of the first; initial "
                   "values: the data sheet (tod_detector.vehicle_spec.SPECS)"),
        "identified": {cfg: list(identified_names(cfg)) for cfg in models},
        "fixed_from_data_sheet": ["lf_m", "lr_m", "track_m", "wheel_radius_m", "sw_lock_deg", "sw_rate_max_degps"],
        "configs": per,
    }
    return models, info


def calibrate_main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tod calibrate", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_PATH, help="calibration JSON to write")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--runs", type=int, default=60, help="clean full missions (cycling ev1/ev2/ev4)")
    ap.add_argument("--fit-runs", type=int, default=20,
                    help="runs per drivetrain the model identification uses (the first ones; all runs calibrate "
                         "the sigmas and the CUSUM)")
    ap.add_argument("--fit-max-evals", type=int, default=FIT_MAX_NFEV,
                    help="model evaluations per identification pass")
    ap.add_argument("--plant", default=DEFAULT_PLANT,
                    help="the simulator's plant profile of the clean runs (nominal, spread, adverse)")
    ap.add_argument("--target-fa-per-hour", type=float, default=TARGET_FA_PER_HOUR)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    a = ap.parse_args(argv)
    if a.runs < 3:
        ap.error("--runs must be >= 3")
    if a.fit_runs < 1 or a.fit_max_evals < 1:
        ap.error("--fit-runs and --fit-max-evals must be >= 1")
    try:
        sim_spec(CAL_MISSION_SEEDS.start, "ev1", CAL_DRIVER_SEEDS.start, CAL_VEHICLE_IDS[0], a.plant)
    except (ValueError, KeyError) as exc:
        ap.error(f"--plant: {exc}")
    runs = simulate_runs(a.runs, a.seed, a.workers, a.plant)
    models, info = identify_fleet(runs, a.fit_runs, a.fit_max_evals, progress=print)
    info["plant"] = a.plant
    # two passes: the fleet's gain prior is measured on the first (whole-mission gains do not depend on it),
    # the sigmas and the CUSUM are fitted on residuals computed with it
    prior, prior_info = fleet_gain_prior([residuals_of(r, models[r.config]) for r in runs])
    runs = [residuals_of(r, models[r.config], ResidualCalibration(gain_prior_sd=prior)) for r in runs]
    cal = calibrate(runs, a.target_fa_per_hour, seed=a.seed, models=models, identification=info,
                    gain_prior_sd=prior, gain_prior=prior_info)
    cal.calibrated_on["plant"] = a.plant
    cal.save(a.out)
    on = cal.calibrated_on
    print(f"wrote {a.out}: k={cal.cusum_k:.2f} h={cal.cusum_h:.1f} cap={cal.score_cap:.0f} "
          f"(target {cal.target_false_alarms_per_hour:g} false alarms/vehicle-hour) on {on['runs']} clean runs, "
          f"{on['vehicle_hours']} vehicle-hours; false alarms there: {on['false_alarms_on_calibration_data']}, "
          f"maneuvers with an alarm: {on['maneuvers_with_alarm_on_calibration_data']}/{on['maneuver_windows']}")
    for cfg, st in info["configs"].items():
        ps = ", ".join(f"{nm}={d['value']:.4g}+-{d['stderr_run_clustered']:.2g}" for nm, d in st["params"].items())
        rms = ", ".join(f"{ch} {v:.4g}" for ch, v in st["residual_rms"].items())
        ku = st["understeer_gradient"]
        print(f"  model[{cfg}]: {ps}; K={ku['value']:.4g}+-{ku['stderr_run_clustered']:.2g}; residual RMS {rms} "
              f"({st['samples']} samples, {st['runs']} runs, "
              f"{st['seconds']} s)")
    gp = on["gain_prior"]
    print(f"  gain prior sd {cal.gain_prior_sd:.4g} ({gp.get('margin')} x RMS {gp.get('rms_dev')} of {gp.get('vans')} "
          f"vans' whole-mission yaw gains, min {gp.get('min')}, max {gp.get('max')})")
    for ch, s in cal.sigmas.items():
        print(f"  sigma[{ch}] = sqrt({s.floor:.4g}^2 + ({s.gain:.4g} pred)^2 + ({s.rate_gain:.4g} rate)^2)")
    return 0


if __name__ == "__main__":
    sys.exit(calibrate_main())
