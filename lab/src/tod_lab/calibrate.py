"""Calibrate the physics residual detector on CLEAN simulated missions only (``tod calibrate``).

1. Simulate ``--runs`` clean full missions (``generate_mission(seed)``: straights, left,
   right and U-turns near the steering lock, stop-and-go at the start and the end),
   cycling ev1/ev2/ev4, with random mission, driver-style and sensor-noise seeds.
2. Replay each through :class:`~tod_detector.residual.ResidualModel` (the predictor does
   not depend on the calibration) and keep the raw residuals of yaw rate, ay and the
   wheel-speed yaw rate, with the predicted value and actuator rate of each sample.
3. Fit each channel's ``sigma^2 = floor^2 + (gain * predicted)^2 + (rate_gain * rate)^2``
   by iteratively reweighted least squares on the squared residuals (Gaussian ML), then
   bound each term from below by :data:`SIGMA_MARGIN` (model uncertainty of a real van).
4. CUSUM on the capped score: ``k`` is the ``K_QUANTILE`` quantile of the clean scores;
   ``h`` comes from a peaks-over-threshold fit to the clean CUSUM excursion maxima
   (exponential tail above their 90th percentile; the CUSUM ARL is exponential in h),
   solved for the target false-alarm rate per vehicle-hour, and never below
   ``H_MARGIN`` x the largest clean excursion nor below the per-sample cap (so that one
   glitch cannot alarm alone).
5. Write the calibration JSON with what it was calibrated on and what it achieves there.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tod_detector.residual import (
    CHANNELS,
    DEFAULT_PATH,
    MODEL_VERSION,
    ChannelSigma,
    Cusum,
    ResidualCalibration,
)
from tod_lab.residual_eval import maneuver_windows, pool_map, run_trace
from tod_lab.simulate import SimSpec, simulate
from tod_operator_sim.mission import generate_mission
from tod_vehicle_sim.params import CONFIGS, Config

SCORE_CAP = 50.0
K_QUANTILE = 0.995
H_MARGIN = 1.5
TARGET_FA_PER_HOUR = 0.1  # one false alarm per 10 vehicle-hours
TAIL_QUANTILE = 0.90
#: Model-uncertainty margins: lower bounds on the fitted sigma terms. The simulated fleet
#: matches the spec sheet exactly, real vans do not (load, tyres): a +20 % mass/inertia,
#: -15 % cornering stiffness van raised ~14 false alarms per vehicle-hour with the bare
#: fit, its residuals growing mainly with the actuator rate (transients). These bounds
#: are sized from that experiment (fitted rate_gain 0.018 yaw, 0.2 ay).
SIGMA_MARGIN: dict[str, ChannelSigma] = {
    "yaw": ChannelSigma(floor=0.002, gain=0.03, rate_gain=0.03),
    "ay": ChannelSigma(floor=0.05, gain=0.06, rate_gain=0.3),
    "wheel": ChannelSigma(floor=0.01, gain=0.03, rate_gain=0.03),
}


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


def replay(mission_seed: int, config: Config, driver_seed: int) -> RunData:
    m = generate_mission(mission_seed, "sim-1")
    tr = simulate(SimSpec(m, config, "sim-1", driver_seed=driver_seed, noise_seed=driver_seed + 7))
    res = run_trace(tr, keep_steps=True)
    rs = [st.residual for st in res.steps if st.residual is not None and st.residual.valid]
    return RunData(
        mission_seed, config, driver_seed, np.array([r.t_sim for r in rs]),
        np.array([(r.yaw_meas, r.ay_meas, r.wheel_yaw_meas) for r in rs]),
        np.array([(r.yaw_pred, r.ay_pred, r.yaw_pred) for r in rs]),
        np.array([r.delta_rate_radps for r in rs]), maneuver_windows(tr),
        float(tr.telemetry[-1].header.t_sim) / 3600.0)


def _replay_job(args: tuple[int, Config, int]) -> RunData:
    return replay(*args)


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
        sig = np.sqrt(s.floor**2 + (s.gain * run.pred[:, i]) ** 2 + (s.rate_gain * run.rate) ** 2)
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
              seed: int | None = None, margin: dict[str, ChannelSigma] | None = None) -> ResidualCalibration:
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
        "method": (f"sigma: Gaussian ML (IRLS); k: q{K_QUANTILE} of clean scores; h: exponential tail above "
                   f"q{TAIL_QUANTILE} of clean CUSUM excursion peaks for the target rate, >= {H_MARGIN} x max peak "
                   "and >= the score cap"),
        "tail": {kk: round(v, 4) for kk, v in tail.items()},
        "sigmas_fitted": {ch: [round(f.floor, 6), round(f.gain, 6), round(f.rate_gain, 6)] for ch, f in fitted.items()},
        "sigma_margin": {ch: [m.floor, m.gain, m.rate_gain] for ch, m in margin.items()},
        "score_mean": round(float(all_scores.mean()), 4),
        "false_alarms_on_calibration_data": alarms, "maneuver_windows": man,
        "maneuvers_with_alarm_on_calibration_data": man_hit,
    }
    return ResidualCalibration(sigmas=sigmas, score_cap=cap, cusum_k=k, cusum_h=h,
                               target_false_alarms_per_hour=target_per_hour, calibrated_on=on,
                               model_version=MODEL_VERSION, code_version=code_version())


def simulate_runs(n: int, seed: int, workers: int) -> list[RunData]:
    rng = np.random.default_rng(seed)
    jobs: list[tuple[int, Config, int]] = [
        (int(rng.integers(0, 10_000)), CONFIGS[i % len(CONFIGS)], int(rng.integers(0, 2**31))) for i in range(n)]
    return pool_map(_replay_job, jobs, workers)


def calibrate_main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tod calibrate", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_PATH, help="calibration JSON to write")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--runs", type=int, default=60, help="clean full missions (cycling ev1/ev2/ev4)")
    ap.add_argument("--target-fa-per-hour", type=float, default=TARGET_FA_PER_HOUR)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    a = ap.parse_args(argv)
    if a.runs < 3:
        ap.error("--runs must be >= 3")
    runs = simulate_runs(a.runs, a.seed, a.workers)
    cal = calibrate(runs, a.target_fa_per_hour, seed=a.seed)
    cal.save(a.out)
    on = cal.calibrated_on
    print(f"wrote {a.out}: k={cal.cusum_k:.2f} h={cal.cusum_h:.1f} cap={cal.score_cap:.0f} "
          f"(target {cal.target_false_alarms_per_hour:g} false alarms/vehicle-hour) on {on['runs']} clean runs, "
          f"{on['vehicle_hours']} vehicle-hours; false alarms there: {on['false_alarms_on_calibration_data']}, "
          f"maneuvers with an alarm: {on['maneuvers_with_alarm_on_calibration_data']}/{on['maneuver_windows']}")
    for ch, s in cal.sigmas.items():
        print(f"  sigma[{ch}] = sqrt({s.floor:.4g}^2 + ({s.gain:.4g} pred)^2 + ({s.rate_gain:.4g} rate)^2)")
    return 0


if __name__ == "__main__":
    sys.exit(calibrate_main())
