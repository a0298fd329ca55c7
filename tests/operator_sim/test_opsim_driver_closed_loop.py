"""The driver in closed loop with the real vehicle physics (ev1, ev2, ev4), observing
noisy telemetry at 10 Hz: it must complete every shipped mission executing the expected
maneuver at every intersection, and recover from closures and forced deviations.

Bounds checked (true, noise-free positions against the driver's reference path):
cross-track error max < 1.5 m and p95 < 0.8 m (observed ~0.8 / ~0.4 m); steering-wheel peaks 100-450 deg in
left/right turns and 300-540 deg (near lock) in U-turns; top speed 25-50 km/h,
speed at turn apex 6-22 km/h.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from tod_common.geo import wrap_angle
from tod_common.maneuver import IntersectionPassage, Maneuver, Pose, passages_through
from tod_lab.simulate import SimSpec, simulate
from tod_operator_sim.cli import load_mission, shipped_mission_paths
from tod_operator_sim.context import closure_after_intersection
from tod_operator_sim.driver import DRIVER_PROFILES, Driver, DriverCommand, DriverStyle, Observation, draw_driver
from tod_operator_sim.mission import Mission, generate_mission
from tod_operator_sim.planner import start_pose
from tod_vehicle_sim.params import Config, FleetParams, preset
from tod_vehicle_sim.physics import Controls, FleetState, add_sensor_noise, step

DT = 0.1
PASSAGE_RADIUS_M = 25.0

# An attacker hook: (t, true pose, speed, driver command) -> command actually delivered.
Override = Callable[[float, Pose, float, DriverCommand], DriverCommand]


@dataclass
class Run:
    mission: Mission
    driver: Driver
    poses: list[Pose] = field(default_factory=list)
    sw: list[float] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    cte: list[float] = field(default_factory=list)
    t_end: float = 0.0

    def passages(self) -> list[tuple[str, Maneuver, IntersectionPassage | None]]:
        """Per mission intersection in route order: its passage (matched in time order)."""
        out: list[tuple[str, Maneuver, IntersectionPassage | None]] = []
        cursor = -1.0
        for it in self.mission.intersections:
            ps = [p for p in passages_through(self.poses, it.x, it.y, PASSAGE_RADIUS_M) if p.t_enter > cursor]
            out.append((it.id, it.maneuver, ps[0] if ps else None))
            if ps:
                cursor = ps[0].t_exit
        return out

    def window(self, a: float, b: float, series: list[float]) -> list[float]:
        return [v for p, v in zip(self.poses, series, strict=True) if a <= p.t_sim <= b]


@dataclass
class Scenario:
    mission: Mission
    config: Config
    seed: int = 0
    style: DriverStyle | None = None
    override: Override | None = None
    events: Callable[[float, Driver], None] | None = None


def drive(scenarios: list[Scenario], t_max: float = 420.0) -> list[Run]:
    """Simulate all scenarios as one vectorized fleet (one physics call per 100 ms tick)."""
    params = FleetParams.from_list([preset(sc.config) for sc in scenarios])
    n = len(scenarios)
    starts = [start_pose(sc.mission.grid, sc.mission.route_nodes) for sc in scenarios]
    state = FleetState.initial(n, x0=[p[0] for p in starts], y0=[p[1] for p in starts], psi0=[p[2] for p in starts])
    rng = np.random.default_rng(sum(sc.seed for sc in scenarios))
    runs = [
        Run(
            sc.mission,
            Driver(sc.mission, sc.mission.grid, sc.style or DriverStyle(), np.random.default_rng(sc.seed)),
        )
        for sc in scenarios
    ]
    obs = [Observation(0.0, x, y, h, 0.0) for x, y, h in starts]
    t = 0.0
    while t < t_max and not all(r.driver.completed for r in runs):
        cmds: list[DriverCommand] = []
        for i, (sc, run) in enumerate(zip(scenarios, runs, strict=True)):
            if sc.events is not None:
                sc.events(t, run.driver)
            cmd = run.driver.observe(obs[i])
            assert all(math.isfinite(v) for v in (cmd.sw_deg, cmd.accel_pct, cmd.brake_pct))
            assert abs(cmd.sw_deg) <= 540.0 and 0.0 <= cmd.accel_pct <= 100.0 and 0.0 <= cmd.brake_pct <= 100.0
            assert cmd.accel_pct == 0.0 or cmd.brake_pct == 0.0
            if sc.override is not None and run.poses:
                cmd = sc.override(t, run.poses[-1], run.speed[-1], cmd)
            cmds.append(cmd)
        u = Controls.constant(n, [c.sw_deg for c in cmds], [c.accel_pct for c in cmds], [c.brake_pct for c in cmds])
        state, sig = step(params, state, u, DT)
        t = round(t + DT, 6)
        noisy = add_sensor_noise(params, sig, rng)
        for i, run in enumerate(runs):
            obs[i] = Observation(
                t, float(noisy.x[i]), float(noisy.y[i]), float(noisy.heading[i]), float(noisy.vx_mps[i])
            )
            if run.driver.completed and run.t_end > 0.0:
                continue
            pose = Pose(t, float(sig.x[i]), float(sig.y[i]), float(sig.heading[i]))
            run.poses.append(pose)
            run.sw.append(float(sig.sw_deg_executed[i]))
            run.speed.append(float(sig.vx_mps[i]))
            s = run.driver.progress_s
            run.cte.append(abs(run.driver.path.project(pose.x, pose.y, s - 15.0, s + 15.0).cte))
            if run.driver.completed:
                run.t_end = t
    for run in runs:
        if not run.driver.completed:
            run.t_end = t
    return runs


MISSIONS = [load_mission(p) for p in shipped_mission_paths()]


CONFIGS: list[Config] = ["ev1", "ev2", "ev4"]


@pytest.fixture(scope="module")
def shipped_runs() -> dict[tuple[str, str], Run]:
    scen = [Scenario(m, c, seed=10 * k + j) for k, m in enumerate(MISSIONS) for j, c in enumerate(CONFIGS)]
    return {(sc.mission.mission_id, sc.config): r for sc, r in zip(scen, drive(scen), strict=True)}


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("mission", MISSIONS, ids=[m.mission_id for m in MISSIONS])
def test_driver_completes_every_shipped_mission(
    mission: Mission, config: Config, shipped_runs: dict[tuple[str, str], Run]
) -> None:
    run = shipped_runs[(mission.mission_id, config)]
    assert run.driver.completed, f"not completed by t={run.t_end}"
    last_eta = mission.intersections[-1].eta_s
    assert run.t_end < last_eta + 60.0
    assert not run.driver.replans  # nothing forced a re-plan
    for iid, expected, passage in run.passages():
        assert passage is not None, f"{iid}: never passed"
        assert passage.maneuver is expected, f"{iid}: expected {expected}, did {passage.maneuver}"
        peak = max(abs(v) for v in run.window(passage.t_enter, passage.t_exit, run.sw))
        apex_v = min(run.window(passage.t_enter, passage.t_exit, run.speed)) * 3.6
        if expected in (Maneuver.LEFT, Maneuver.RIGHT):
            assert 100.0 <= peak <= 450.0, f"{iid}: steering peak {peak:.0f} deg"
            assert 6.0 <= apex_v <= 22.0, f"{iid}: apex speed {apex_v:.1f} km/h"
        elif expected is Maneuver.UTURN:
            assert 300.0 <= peak <= 540.0, f"{iid}: U-turn steering peak {peak:.0f} deg"
            assert apex_v <= 10.0
        else:
            assert peak < 60.0, f"{iid}: straight with steering {peak:.0f} deg"
    cte = np.asarray(run.cte)
    assert cte.max() < 1.5 and float(np.percentile(cte, 95)) < 0.8, (cte.max(), np.percentile(cte, 95))
    vmax = max(run.speed) * 3.6
    assert 25.0 <= vmax <= 50.0
    # stopped at the route end, on its lane
    ex, ey = run.driver.path.point_at(run.driver.path.length)
    assert math.hypot(run.poses[-1].x - ex, run.poses[-1].y - ey) < Driver.arrive_m
    assert run.speed[-1] < 0.3


def test_sampled_driver_styles_complete_missions() -> None:
    seeds = [11, 12, 13, 14]
    styles = [DriverStyle.sample(np.random.default_rng(s)) for s in seeds]
    assert all(0.2 <= st.reaction_delay_s <= 0.5 for st in styles)
    assert len({st.cruise_kmh for st in styles}) == len(seeds)
    configs: list[Config] = ["ev1", "ev2", "ev4", "ev2"]
    runs = drive(
        [Scenario(generate_mission(s), c, seed=s, style=st) for s, c, st in zip(seeds, configs, styles, strict=True)]
    )
    for run in runs:
        assert run.driver.completed, run.mission.mission_id
        assert all(p is not None and p.maneuver is m for _, m, p in run.passages()), run.mission.mission_id
        cte = np.asarray(run.cte)
        assert cte.max() < 3.0


def _on_edge_interior(run: Run, a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Did the vehicle drive along the street a-b (away from its end intersections)?"""
    ax, ay = run.mission.grid.xy(a)
    bx, by = run.mission.grid.xy(b)
    for p in run.poses:
        t = ((p.x - ax) * (bx - ax) + (p.y - ay) * (by - ay)) / run.mission.grid.block_m**2
        if 0.25 < t < 0.75:
            d = abs((p.x - ax) * (by - ay) - (p.y - ay) * (bx - ax)) / run.mission.grid.block_m
            if d < 6.0:
                return True
    return False


def test_road_closure_forces_a_detour_that_rejoins_the_route() -> None:
    mission = MISSIONS[1]
    it = mission.intersections[2]  # close the street the route takes out of the 3rd intersection
    closure = closure_after_intersection(mission, it.id, t_start_s=8.0)
    applied: dict[int, bool] = {}

    def events_for(key: int) -> Callable[[float, Driver], None]:
        def events(t: float, driver: Driver) -> None:
            if key not in applied and closure.is_active(t):
                applied[key] = driver.apply_closure(closure)

        return events

    baseline, *runs = drive(
        [
            Scenario(mission, "ev1", seed=5),
            Scenario(mission, "ev1", seed=5, events=events_for(1)),
            Scenario(mission, "ev4", seed=6, events=events_for(4)),
        ]
    )
    assert _on_edge_interior(baseline, closure.a, closure.b)
    assert applied == {1: True, 4: True}
    for run in runs:
        _check_detour(run, closure.a, closure.b)


def _check_detour(run: Run, a: tuple[int, int], b: tuple[int, int]) -> None:
    mission = run.mission
    assert [e.reason for e in run.driver.replans] == ["closure"]
    assert run.driver.completed
    assert not _on_edge_interior(run, a, b)
    # the detour rejoined the route: every intersection after the rejoin point is done as planned
    rejoin = run.driver.replans[0].nodes
    assert rejoin[-1] == mission.route_nodes[-1]
    res = run.passages()
    assert all(p is not None and p.maneuver is m for _, m, p in res[:2])  # before the closure
    assert all(p is not None and p.maneuver is m for _, m, p in res[-4:])  # after the rejoin
    ex, ey = run.driver.path.point_at(run.driver.path.length)
    assert math.hypot(run.poses[-1].x - ex, run.poses[-1].y - ey) < Driver.arrive_m


@pytest.mark.parametrize("config", ["ev1", "ev4"])
def test_forced_wrong_turn_is_followed_by_a_replan_and_completion(config: Config) -> None:
    mission = MISSIONS[1]
    target = next(it for it in mission.intersections[3:] if it.maneuver in (Maneuver.LEFT, Maneuver.RIGHT))
    k = target.route_index
    a, b = mission.route_nodes[k - 1], mission.route_nodes[k]
    h_in = math.atan2(b[1] - a[1], b[0] - a[0])
    wrong = h_in + (-math.pi / 2 if target.maneuver is Maneuver.LEFT else math.pi / 2)
    attack: dict[str, float] = {}

    def override(t: float, pose: Pose, v: float, cmd: DriverCommand) -> DriverCommand:
        # an attacker steering the opposite way at this intersection for 5 s (maneuver swap)
        near = math.hypot(pose.x - target.x, pose.y - target.y) < 12.0
        if "t0" not in attack and near and t > target.eta_s - 15.0:  # this visit of the node
            attack["t0"] = t
        t0 = attack.get("t0")
        if t0 is not None and t - t0 < 5.0:
            sw = max(-450.0, min(450.0, 500.0 * wrap_angle(wrong - pose.heading)))
            return DriverCommand(sw, cmd.accel_pct, cmd.brake_pct)
        return cmd

    (run,) = drive([Scenario(mission, config, seed=9, override=override)])
    assert "t0" in attack
    res = dict((iid, p) for iid, _, p in run.passages())
    swapped = res[target.id]
    assert swapped is not None and swapped.maneuver is not target.maneuver  # the attack did bite
    assert [e.reason for e in run.driver.replans][:1] == ["deviation"]
    assert run.driver.replans[0].t_sim < attack["t0"] + 10.0
    assert run.driver.completed
    ex, ey = run.driver.path.point_at(run.driver.path.length)
    assert run.driver.path.nodes[-1] == mission.route_nodes[-1]
    assert math.hypot(run.poses[-1].x - ex, run.poses[-1].y - ey) < Driver.arrive_m
    # back on the route: the last intersections are executed as planned
    tail = run.passages()[-3:]
    assert all(p is not None and p.maneuver is m for _, m, p in tail)


def test_driver_never_outputs_nan_and_holds_still_without_data() -> None:
    m = MISSIONS[0]
    d = Driver(m, m.grid, DriverStyle(), np.random.default_rng(0))
    c = d.observe(Observation(0.0, math.nan, 0.0, 0.0, 0.0))
    assert (c.sw_deg, c.accel_pct) == (0.0, 0.0) and c.brake_pct > 0.0
    x, y, h = start_pose(m.grid, m.route_nodes)
    for k in range(50):
        bad = k % 3 == 0
        o = Observation(k * DT, math.inf if bad else x, y, math.nan if bad else h, 1.0)
        c = d.observe(o)
        assert all(math.isfinite(v) for v in (c.sw_deg, c.accel_pct, c.brake_pct))
    # far off the map: still finite, clamped commands
    c = d.observe(Observation(6.0, 1e7, -1e7, 3.0, 30.0))
    assert abs(c.sw_deg) <= 540.0 and 0.0 <= c.accel_pct <= 100.0 and 0.0 <= c.brake_pct <= 100.0
    nxt = Driver(m).next_intersection()
    assert nxt is not None and nxt.id == "I01" and nxt.distance_m > 100.0


def test_driver_profiles_differ_as_documented() -> None:
    def styles(kind: str) -> list[DriverStyle]:
        return [DriverStyle.for_profile(kind, np.random.default_rng(s)) for s in range(40)]

    calm, aggressive, hesitant = styles("calm"), styles("aggressive"), styles("hesitant")
    for group in (calm, aggressive, hesitant):
        assert all(30.0 <= st.cruise_kmh <= 50.0 for st in group)
    assert min(st.cruise_kmh for st in aggressive) > max(st.cruise_kmh for st in calm)
    assert min(st.reaction_delay_s for st in hesitant) > max(st.reaction_delay_s for st in aggressive)
    assert max(st.steer_noise_deg for st in calm) < min(st.steer_noise_deg for st in aggressive)  # smoother
    assert max(st.steer_rate_dps for st in hesitant) < min(st.steer_rate_dps for st in aggressive)
    # fixed is the historical distribution, draw for draw
    assert DriverStyle.for_profile("fixed", np.random.default_rng(5)) == DriverStyle.sample(np.random.default_rng(5))
    # drawn: the kind first (40/30/30), then the individual; deterministic by seed
    kinds = [draw_driver("drawn", np.random.default_rng(s))[0] for s in range(600)]
    shares = {k: kinds.count(k) / len(kinds) for k in ("calm", "aggressive", "hesitant")}
    assert abs(shares["calm"] - 0.4) < 0.07 and abs(shares["aggressive"] - 0.3) < 0.07
    assert abs(shares["hesitant"] - 0.3) < 0.07
    assert draw_driver("drawn", np.random.default_rng(8)) == draw_driver("drawn", np.random.default_rng(8))
    assert DRIVER_PROFILES == ("fixed", "calm", "aggressive", "hesitant", "drawn")
    with pytest.raises(ValueError, match="unknown driver profile"):
        DriverStyle.for_profile("sleepy", np.random.default_rng(0))


@pytest.mark.parametrize(("plant", "seed", "kind"), [("spread", 2, "calm"), ("adverse", 4, "hesitant"),
                                                      ("adverse", 6, "aggressive")])
def test_drawn_drivers_complete_missions_on_drawn_plants(plant: str, seed: int, kind: str) -> None:
    """Closed loop through vehicle-sim's step loop with a spread/adverse van (tod_lab.simulate draws the
    driver per mission from its seed): every maneuver right, mission completed, at the driver's pace."""
    assert draw_driver("drawn", np.random.default_rng(seed))[0] == kind
    m = generate_mission(seed, "sim-1")
    config: Config = CONFIGS[seed % 3]
    tr = simulate(SimSpec(m, config, "sim-1", driver_seed=seed, noise_seed=seed + 7, plant=plant,  # type: ignore[arg-type]
                          max_t_s=600.0))
    assert tr.completed
    poses = tr.poses()
    cursor = -1.0
    for it in m.intersections:
        ps = [p for p in passages_through(poses, it.x, it.y, PASSAGE_RADIUS_M) if p.t_enter > cursor]
        assert ps and ps[0].maneuver is it.maneuver, it.id
        cursor = ps[0].t_exit
    top_kmh = 3.6 * max(x.velocity_mps for x in tr.telemetry)
    assert (top_kmh > 44.0) if kind == "aggressive" else (30.0 < top_kmh < 42.0)
