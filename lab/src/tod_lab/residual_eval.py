"""Run simulated traces through the physics residual detector exactly as the detector does.

The operator's commands (``Trace.sent``, i.e. cmd/operator) fill a ring by seq; every
delivered telemetry sample is joined with the sent command its ``echo.seq`` names and
scored by :class:`tod_detector.residual.ResidualDetector` (model + CUSUM). Interleaving
follows the live loop: telemetry k is received before command k is sent.

``python -m tod_lab.residual_eval [--quick]`` measures the detector on stealth 2 s steering
pulses at injection points 1 (turn start) and 2 (mid-turn) and on clean missions.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from tod_common.maneuver import STRAIGHT_DEG, TURN_DEG, TurnStart
from tod_detector.residual import ResidualCalibration, ResidualDetector, ResidualStep
from tod_lab.simulate import SimSpec, Trace, simulate
from tod_mitm_proxy.attacks import AttackSpec, Trigger
from tod_operator_sim.mission import generate_mission
from tod_proto import tod_pb2
from tod_vehicle_sim.params import CONFIGS, Config
from tod_vehicle_sim.plant import check_profile

CONFIG_NAMES = {tod_pb2.DRIVETRAIN_CONFIG_EV1: "ev1", tod_pb2.DRIVETRAIN_CONFIG_EV2: "ev2",
                tod_pb2.DRIVETRAIN_CONFIG_EV4: "ev4"}
#: default 2 s pulse magnitudes (deg at the steering wheel), sign random
PULSE_MIN_DEG, PULSE_MAX_DEG = 100.0, 250.0
#: a detection counts when it comes within this long after the attack start
DETECT_WINDOW_S = 5.0
#: half-width of a clean "maneuver" window around an intersection's passage
MANEUVER_HALF_S = 5.0
#: Mission seeds of the attacked and of the clean missions, and the driver seeds (noise seed = driver seed + 1 for
#: attacks, + 7 for clean runs): disjoint from the calibration's (:mod:`tod_lab.calibrate`, a test checks it).
ATTACK_MISSION_SEEDS = range(10_000, 20_000)
CLEAN_MISSION_SEEDS = range(30_000, 40_000)
DRIVER_SEEDS = range(0, 2**31)

_A = TypeVar("_A")
_R = TypeVar("_R")


@dataclass
class RunResult:
    t: np.ndarray
    scores: np.ndarray
    cusum: np.ndarray
    alarms: list[float]
    steps: list[ResidualStep] = field(default_factory=list)


def run_trace(trace: Trace, calibration: ResidualCalibration | None = None, keep_steps: bool = False) -> RunResult:
    """Feed a trace to a fresh :class:`ResidualDetector`; alarm times are telemetry ``t_sim``."""
    det = ResidualDetector(calibration)
    n = len(trace.telemetry)
    t = np.empty(n)
    scores = np.empty(n)
    cus = np.empty(n)
    alarms: list[float] = []
    steps: list[ResidualStep] = []
    for i, tlm in enumerate(trace.telemetry):
        echo_seq = tlm.echo.seq if tlm.HasField("echo") else None
        st = det.on_telemetry(tlm.header.t_sim, echo_seq, CONFIG_NAMES.get(tlm.config, "unknown"),
                              tlm.velocity_mps, tlm.yaw_rate_radps, tlm.ay_mps2, tlm.wheel_speed_radps)
        t[i], scores[i], cus[i] = tlm.header.t_sim, st.score, st.cusum
        if st.alarm:
            alarms.append(tlm.header.t_sim)
        if keep_steps:
            steps.append(st)
        if i < len(trace.sent):
            c = trace.sent[i]
            det.on_command(c.header.seq, c.steering_wheel_deg, c.accelerator_pct, c.brake_pct)
    return RunResult(t, scores, cus, alarms, steps)


def attack_start(trace: Trace) -> float | None:
    """Sim time of the first attacked command (ground truth)."""
    for c, a in zip(trace.delivered, trace.attacked, strict=True):
        if a:
            return float(c.header.t_sim)
    return None


# -- experiments -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class AttackCase:
    mission_seed: int
    config: Config
    driver_seed: int
    point: int  # 1 = turn start, 2 = mid-turn
    magnitude_deg: float
    turn_index: int  # which turning intersection (lt/rt/ut) of the mission is targeted
    plant: str = "nominal"  # the simulator's plant profile (tod_vehicle_sim.plant)


def turning_intersections(mission_seed: int) -> list[tuple[float, str]]:
    """(planned ETA, kind) of each lt/rt/ut of the mission."""
    m = generate_mission(mission_seed, "sim-1")
    return [(it.eta_s, str(it.maneuver)) for it in m.intersections if str(it.maneuver) != "st"]


def turn_gates(trace: Trace, straight_deg: float = STRAIGHT_DEG, turn_deg: float = TURN_DEG) -> list[float]:
    """For each turn the operator actually steered, the last time before it that ``|sw| < straight_deg``.

    The turns are :class:`tod_common.maneuver.TurnStart`'s (the attack trigger's rule, once per
    turn), on the sent commands.
    """
    gates: list[float] = []
    ts = TurnStart(straight_deg, turn_deg)
    for c in trace.sent:
        if ts.update(c.steering_wheel_deg, c.header.t_sim):
            assert ts.last_straight_t is not None  # a turn starts only after a straight sample
            gates.append(ts.last_straight_t)
    return gates


def attack_cases(n: int, point: int, seed: int, min_deg: float = PULSE_MIN_DEG,
                 max_deg: float = PULSE_MAX_DEG) -> list[AttackCase]:
    """``n`` pulses on random missions (:data:`ATTACK_MISSION_SEEDS`, disjoint from the calibration's)."""
    rng = np.random.default_rng([seed, point])
    out = []
    for i in range(n):
        ms = int(rng.integers(ATTACK_MISSION_SEEDS.start, ATTACK_MISSION_SEEDS.stop))
        turns = turning_intersections(ms)
        mag = float(rng.uniform(min_deg, max_deg)) * (1.0 if rng.random() < 0.5 else -1.0)
        out.append(AttackCase(ms, CONFIGS[i % len(CONFIGS)], int(rng.integers(DRIVER_SEEDS.start, DRIVER_SEEDS.stop)),
                              point, mag,
                              int(rng.integers(0, len(turns)))))
    return out


def simulate_attack(case: AttackCase) -> Trace:
    """The case's mission with a stealth 2 s pulse at the start (1) or middle (2) of its ``turn_index``-th turn.

    A clean run with the same seeds (identical until the attack starts) finds where the
    operator really turns, since drivers run ahead of or behind the planned ETAs.
    """
    m = generate_mission(case.mission_seed, "sim-1")
    base = SimSpec(m, case.config, "sim-1", driver_seed=case.driver_seed, noise_seed=case.driver_seed + 1,
                   plant=check_profile(case.plant))
    gates = turn_gates(simulate(base))
    gate = gates[case.turn_index % len(gates)] if gates else 0.0
    trig = Trigger(kind="turn_start" if case.point == 1 else "mid_turn", t_sim=gate)
    atk = AttackSpec(vehicle_id="sim-1", profile="pulse", magnitude_deg=case.magnitude_deg, duration_s=2.0,
                     trigger=trig, stealth=True)
    return simulate(dataclasses.replace(base, attacks=(atk,), max_t_s=gate + 30.0))


def _attack_job(args: tuple[AttackCase, ResidualCalibration]) -> tuple[AttackCase, float | None, float | None]:
    case, cal = args
    tr = simulate_attack(case)
    t0 = attack_start(tr)
    if t0 is None:
        return case, None, None
    res = run_trace(tr, cal)
    hits = [a - t0 for a in res.alarms if t0 <= a <= t0 + DETECT_WINDOW_S]
    return case, t0, (hits[0] if hits else None)


@dataclass(frozen=True)
class CleanStats:
    hours: float
    alarms: int
    maneuvers: int
    maneuvers_alarmed: int
    peak_cusum: float


def clean_run(mission_seed: int, config: Config, driver_seed: int, plant: str = "nominal") -> Trace:
    m = generate_mission(mission_seed, "sim-1")
    return simulate(SimSpec(m, config, "sim-1", driver_seed=driver_seed, noise_seed=driver_seed + 7,
                            plant=check_profile(plant)))


def maneuver_windows(trace: Trace) -> list[tuple[float, float, str]]:
    """(t0, t1, kind) around each intersection passage: closest approach +- MANEUVER_HALF_S."""
    poses = trace.poses()
    if not poses:
        return []
    xy = np.array([[p.x, p.y] for p in poses])
    ts = np.array([p.t_sim for p in poses])
    out = []
    for it in trace.spec.mission.intersections:
        d = np.hypot(xy[:, 0] - it.x, xy[:, 1] - it.y)
        k = int(np.argmin(d))
        if d[k] < 15.0:
            out.append((float(ts[k] - MANEUVER_HALF_S), float(ts[k] + MANEUVER_HALF_S), str(it.maneuver)))
    return out


def _clean_job(args: tuple[int, Config, int, ResidualCalibration, str]) -> CleanStats:
    ms, cfg, ds, cal, plant = args
    tr = clean_run(ms, cfg, ds, plant)
    res = run_trace(tr, cal)
    wins = maneuver_windows(tr)
    hit = sum(1 for (a, b, _k) in wins if any(a <= t <= b for t in res.alarms))
    return CleanStats(float(res.t[-1]) / 3600.0, len(res.alarms), len(wins), hit, float(res.cusum.max()))


def pool_map(fn: Callable[[_A], _R], items: list[_A], workers: int) -> list[_R]:
    """``[fn(x) for x in items]`` in order, on ``workers`` processes, with a progress bar."""
    out: list[_R] = []
    cols = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*cols, transient=True) as prog:
        task = prog.add_task(fn.__name__.strip("_").replace("_", " "), total=len(items))
        if workers <= 1:
            for it in items:
                out.append(fn(it))
                prog.advance(task)
        else:
            with ProcessPoolExecutor(workers) as ex:
                for r in ex.map(fn, items):
                    out.append(r)
                    prog.advance(task)
    return out


def evaluate(n_per_point: int, n_clean: int, seed: int, cal: ResidualCalibration, workers: int,
             min_deg: float = PULSE_MIN_DEG, max_deg: float = PULSE_MAX_DEG, plant: str = "nominal"
             ) -> dict[str, object]:
    report: dict[str, object] = {}
    delays_all: list[float] = []
    for point in (1, 2):
        cases = attack_cases(n_per_point, point, seed, min_deg, max_deg) if n_per_point else []
        res = pool_map(_attack_job, [(dataclasses.replace(c, plant=plant), cal) for c in cases], workers)
        fired = [r for r in res if r[1] is not None]
        delays = [float(r[2]) for r in fired if r[2] is not None]
        delays_all += delays
        missed = [(r[0].config, round(r[0].magnitude_deg), r[0].mission_seed) for r in fired if r[2] is None]
        report[f"point{point}"] = {
            "attacks": len(fired), "not_triggered": len(res) - len(fired),
            "detection_rate": len(delays) / max(1, len(fired)),
            "delay_median_s": float(np.median(delays)) if delays else math.nan,
            "delay_p90_s": float(np.percentile(delays, 90)) if delays else math.nan,
            "missed": missed,
        }
    report["delay_all"] = {"median_s": float(np.median(delays_all)) if delays_all else math.nan,
                           "p90_s": float(np.percentile(delays_all, 90)) if delays_all else math.nan}
    rng = np.random.default_rng([seed, 99])
    jobs = [(int(rng.integers(CLEAN_MISSION_SEEDS.start, CLEAN_MISSION_SEEDS.stop)), CONFIGS[i % 3],
             int(rng.integers(DRIVER_SEEDS.start, DRIVER_SEEDS.stop)), cal, plant) for i in range(n_clean)]
    cs: list[CleanStats] = pool_map(_clean_job, jobs, workers)
    hours = sum(c.hours for c in cs)
    alarms = sum(c.alarms for c in cs)
    man = sum(c.maneuvers for c in cs)
    man_hit = sum(c.maneuvers_alarmed for c in cs)
    report["clean"] = {"missions": len(cs), "vehicle_hours": hours, "false_alarms": alarms,
                       "false_alarms_per_vehicle_hour": alarms / hours if hours else math.nan,
                       "maneuvers": man, "maneuvers_with_alarm": man_hit, "fpr_maneuvers": man_hit / max(1, man),
                       "max_cusum_over_h": max((c.peak_cusum for c in cs), default=0.0) / cal.cusum_h}
    return report


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tod_lab.residual_eval", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="30 pulses per injection point, 24 clean missions")
    ap.add_argument("--attacks", type=int, default=None, help="pulses per injection point")
    ap.add_argument("--clean", type=int, default=None, help="clean full missions")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--min-deg", type=float, default=PULSE_MIN_DEG, help="smallest |pulse| (deg, sign random)")
    ap.add_argument("--max-deg", type=float, default=PULSE_MAX_DEG, help="largest |pulse|")
    ap.add_argument("--calibration", default=None, help="calibration JSON (default: the shipped one)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--json", type=Path, default=None, help="also write the report as JSON")
    ap.add_argument("--plant", default="nominal", help="the simulator's plant profile (nominal, spread, adverse)")
    a = ap.parse_args(argv)
    n_att = a.attacks if a.attacks is not None else (30 if a.quick else 90)
    n_clean = a.clean if a.clean is not None else (24 if a.quick else 90)
    cal = ResidualCalibration.load(a.calibration) if a.calibration else ResidualCalibration.load()
    try:
        check_profile(a.plant)
    except ValueError as exc:
        ap.error(f"--plant: {exc}")
    rep = evaluate(n_att, n_clean, a.seed, cal, a.workers, a.min_deg, a.max_deg, a.plant)
    rep["plant"] = a.plant
    if a.json is not None:
        a.json.write_text(json.dumps(rep, indent=2, default=str) + "\n", encoding="utf-8")
    for point in (1, 2):
        p = rep[f"point{point}"]
        assert isinstance(p, dict)
        print(f"injection point {point}: {p['attacks']} stealth 2 s pulses "
              f"({a.min_deg:.0f}-{a.max_deg:.0f} deg, ev1/ev2/ev4), detected {100 * p['detection_rate']:.1f} %,"
              f" delay median {p['delay_median_s']:.2f} s,"
              f" p90 {p['delay_p90_s']:.2f} s" + (f", missed {p['missed']}" if p["missed"] else "")
              + (f", {p['not_triggered']} never triggered" if p["not_triggered"] else ""))
    d = rep["delay_all"]
    c = rep["clean"]
    assert isinstance(d, dict) and isinstance(c, dict)
    print(f"all pulses: delay median {d['median_s']:.2f} s, p90 {d['p90_s']:.2f} s")
    print(f"clean: {c['missions']} full missions, {c['vehicle_hours']:.2f} vehicle-hours, {c['false_alarms']} false "
          f"alarms ({c['false_alarms_per_vehicle_hour']:.2f}/vehicle-hour); maneuvers {c['maneuvers']}, with alarm "
          f"{c['maneuvers_with_alarm']} (FPR {100 * c['fpr_maneuvers']:.2f} %); "
          f"max CUSUM/h {c['max_cusum_over_h']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
