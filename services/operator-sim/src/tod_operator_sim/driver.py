"""A closed-loop remote driver, as a person watching the video feed would drive (pure).

Each call to :meth:`Driver.observe` takes the latest telemetry-derived observation and
returns the next command. The driver

* sees the world late: it acts on the observation ``reaction_delay_s`` old;
* follows the reference path (right lane, corner arcs, U-turn loop) with pure
  pursuit from the rear axle, with a speed-dependent lookahead;
* tracks the target speed of the path (slow for turns, very slow for U-turns,
  stopping at the end) with a feed-forward + PI speed controller on the pedals;
* adds band-limited steering noise and limits the steering-wheel rate;
* re-plans when a road is closed ahead (a legitimate detour rejoining the route at
  the first reachable remaining route node) and after any forced deviation (off the
  planned path by more than ``offpath_m`` or heading down another street): from the
  node the vehicle is heading to, back to the remaining route.

Outputs are always finite, steering within +-540 deg, pedals within 0..100, and the
two pedals are never pressed together.

Driver profiles (:meth:`DriverStyle.for_profile`): ``fixed`` is the historical style
distribution (:meth:`DriverStyle.sample`); ``calm``, ``aggressive`` and ``hesitant`` are
three kinds of operator, each an individual drawn from its own ranges (cruise speed
30-50 km/h overall, steering smoothness = noise and rate limit, reaction delay and
anticipation, pedal vigour); ``drawn`` first draws the kind (calm 40 %, aggressive 30 %,
hesitant 30 %), then the individual, from the same generator.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from tod_common.geo import wrap_angle
from tod_common.maneuver import Maneuver
from tod_operator_sim.context import RoadClosure
from tod_operator_sim.grid import Edge, GridSpec, Node, edge_key
from tod_operator_sim.mission import Mission
from tod_operator_sim.planner import (
    PathGeometry,
    PlanningError,
    ReferencePath,
    SpeedPlan,
    build_reference_path,
    rejoin_route,
)

SW_LOCK_DEG = 540.0

DriverProfile = Literal["fixed", "calm", "aggressive", "hesitant", "drawn"]
DRIVER_PROFILES: tuple[DriverProfile, ...] = get_args(DriverProfile)
#: the kinds ``drawn`` picks from, with their probabilities
DRAWN_KINDS: tuple[tuple[DriverProfile, float], ...] = (("calm", 0.4), ("aggressive", 0.3), ("hesitant", 0.3))

#: per kind: (low, high) of the uniform range of each DriverStyle field that differs
_KIND_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "calm": {
        "reaction_delay_s": (0.25, 0.4), "anticipation": (0.7, 0.9), "lookahead_time_s": (1.4, 1.7),
        "lookahead_min_m": (5.0, 6.5), "cruise_kmh": (30.0, 38.0), "turn_kmh": (12.0, 16.0),
        "uturn_kmh": (6.0, 7.5), "decel_mps2": (1.3, 1.7), "accel_mps2": (0.9, 1.3),
        "steer_noise_deg": (0.3, 1.2), "steer_rate_dps": (300.0, 420.0), "speed_kp": (0.6, 0.85),
    },
    "aggressive": {
        "reaction_delay_s": (0.15, 0.3), "anticipation": (0.7, 0.95), "lookahead_time_s": (1.0, 1.3),
        "lookahead_min_m": (4.0, 5.0), "cruise_kmh": (42.0, 50.0), "turn_kmh": (16.0, 21.0),
        "uturn_kmh": (7.0, 9.0), "decel_mps2": (2.0, 2.8), "accel_mps2": (1.7, 2.4),
        "steer_noise_deg": (1.5, 3.5), "steer_rate_dps": (500.0, 650.0), "speed_kp": (0.9, 1.3),
    },
    "hesitant": {
        "reaction_delay_s": (0.45, 0.7), "anticipation": (0.4, 0.7), "lookahead_time_s": (1.5, 1.9),
        "lookahead_min_m": (5.0, 6.5), "cruise_kmh": (30.0, 36.0), "turn_kmh": (10.0, 14.0),
        "uturn_kmh": (5.0, 7.0), "decel_mps2": (1.2, 1.6), "accel_mps2": (0.7, 1.1),
        "steer_noise_deg": (1.0, 2.5), "steer_rate_dps": (250.0, 350.0), "speed_kp": (0.5, 0.8),
    },
}


def check_driver_profile(profile: str) -> DriverProfile:
    if profile not in DRIVER_PROFILES:
        raise ValueError(f"unknown driver profile {profile!r}; expected one of {', '.join(DRIVER_PROFILES)}")
    return profile


@dataclass(frozen=True, slots=True)
class DriverStyle:
    reaction_delay_s: float = 0.3
    anticipation: float = 0.8  # share of the delay the driver compensates by foresight
    lookahead_time_s: float = 1.4
    lookahead_min_m: float = 5.0
    cruise_kmh: float = 35.0
    turn_kmh: float = 15.0
    uturn_kmh: float = 7.0
    decel_mps2: float = 1.7
    accel_mps2: float = 1.4
    steer_noise_deg: float = 2.0
    steer_rate_dps: float = 450.0
    speed_kp: float = 0.8  # desired accel per m/s of speed error, 1/s
    speed_ki: float = 2.0  # accelerator percent per (m/s * s) of speed error
    accel_pct_per_mps2: float = 12.0
    brake_pct_per_mps2: float = 12.0
    pedal_hold_pct_per_mps: float = 2.3  # accelerator that holds a speed (one-pedal map)
    pedal_hold_max_pct: float = 45.0
    coast_decel_mps2: float = 0.8  # deceleration with the accelerator released
    # the driver's mental model of the vehicle
    wheelbase_m: float = 3.0
    steering_ratio: float = 16.0

    def __post_init__(self) -> None:
        for name in self.__slots__:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"DriverStyle.{name} must be finite and >= 0")
        if not 0.0 <= self.reaction_delay_s <= 2.0:
            raise ValueError("reaction_delay_s must be in [0, 2] s")
        if not 0.0 <= self.anticipation <= 1.0:
            raise ValueError("anticipation must be in [0, 1]")

    @classmethod
    def sample(cls, rng: np.random.Generator) -> DriverStyle:
        """A plausible individual driver."""

        def u(lo: float, hi: float) -> float:
            return float(rng.uniform(lo, hi))

        return cls(
            reaction_delay_s=u(0.2, 0.5),
            anticipation=u(0.6, 0.9),
            lookahead_time_s=u(1.2, 1.6),
            lookahead_min_m=u(4.5, 6.0),
            cruise_kmh=u(30.0, 40.0),
            turn_kmh=u(12.0, 18.0),
            uturn_kmh=u(6.0, 8.0),
            decel_mps2=u(1.5, 2.0),
            accel_mps2=u(1.0, 1.8),
            steer_noise_deg=u(0.5, 3.0),
            steer_rate_dps=u(350.0, 550.0),
            speed_kp=u(0.6, 1.0),
        )

    @classmethod
    def for_profile(cls, profile: str, rng: np.random.Generator) -> DriverStyle:
        """An individual driver of ``profile`` (see the module doc); ``fixed`` is :meth:`sample`."""
        return draw_driver(profile, rng)[1]

    def speed_plan(self) -> SpeedPlan:
        return SpeedPlan(
            cruise_mps=self.cruise_kmh / 3.6,
            turn_mps=self.turn_kmh / 3.6,
            uturn_mps=self.uturn_kmh / 3.6,
            decel_mps2=self.decel_mps2,
            accel_mps2=self.accel_mps2,
        )


def draw_driver(profile: str, rng: np.random.Generator) -> tuple[str, DriverStyle]:
    """(kind, style) of an individual driver of ``profile``; the kind is ``profile`` unless drawn."""
    kind: str = check_driver_profile(profile)
    if kind == "fixed":
        return kind, DriverStyle.sample(rng)
    if kind == "drawn":
        probs = np.asarray([w for _, w in DRAWN_KINDS])
        kind = DRAWN_KINDS[int(rng.choice(len(DRAWN_KINDS), p=probs / probs.sum()))][0]
    ranges = _KIND_RANGES[kind]
    return kind, DriverStyle(**{name: float(rng.uniform(lo, hi)) for name, (lo, hi) in ranges.items()})


@dataclass(frozen=True, slots=True)
class Observation:
    t_sim: float
    x: float
    y: float
    heading: float  # rad, ENU
    speed: float  # m/s


@dataclass(frozen=True, slots=True)
class DriverCommand:
    sw_deg: float
    accel_pct: float
    brake_pct: float


@dataclass(frozen=True, slots=True)
class NextIntersection:
    id: str
    distance_m: float
    expected: Maneuver  # from the mission
    planned: Maneuver  # what the current plan does there (differs after a detour)


@dataclass(frozen=True, slots=True)
class ReplanEvent:
    t_sim: float
    reason: str  # "closure" or "deviation"
    from_node: Node
    nodes: tuple[Node, ...]


class Driver:
    #: Re-plan when the vehicle is this far off the planned path.
    offpath_m = 8.0
    #: ... or this far off and heading away from the path by more than offpath_heading_deg.
    offpath_soft_m = 3.5
    offpath_heading_deg = 60.0
    replan_cooldown_s = 2.0
    #: remaining distance at which the stop at the route end counts as done
    arrive_m = 6.0
    #: weight of a new position fix against the dead-reckoned one (perception smoothing)
    position_gain = 0.25
    #: pulling away: while the van does not move, the driver presses the accelerator further at
    #: this rate (percent per s), up to launch_max_pct over the usual pedal (a hill start)
    launch_rate_pct_s = 15.0
    launch_max_pct = 40.0
    #: stopping at the route end: the brake a driver holds however slowly the van still rolls
    #: (a downhill stop), percent
    stop_brake_pct = 30.0
    #: the speed the driver aims for is the plan's this far ahead at least (m): pulling away it is not 0
    preview_min_m = 2.0

    def __init__(
        self,
        mission: Mission,
        grid: GridSpec | None = None,
        style: DriverStyle | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.mission = mission
        self.grid = grid or mission.grid
        self.style = style or DriverStyle()
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._speed = self.style.speed_plan()
        self._geom = PathGeometry()
        self._route = mission.route_nodes
        self.closed: set[Edge] = set()
        self.replans: list[ReplanEvent] = []
        self.completed = False
        self._buffer: deque[Observation] = deque(maxlen=64)
        self._last_obs: Observation | None = None
        self._prev_seen: Observation | None = None
        self._yaw_rate = 0.0
        self._t_prev: float | None = None
        self._sw = 0.0
        self._noise = 0.0
        self._integ = 0.0
        self._launch = 0.0
        self._last_replan_t = -math.inf
        self.passed_route_index = 0
        self._set_plan(list(self._route), list(range(len(self._route))), v_start=0.0)

    # ------------------------------------------------------------------ plan state

    def _set_plan(self, nodes: list[Node], idx: list[int | None], v_start: float | None) -> None:
        self._plan = nodes
        self._plan_idx = idx
        self.path: ReferencePath = build_reference_path(self.grid, nodes, self._speed, self._geom, v_start=v_start)
        self._s = 0.0
        self._k = 0  # last plan node passed

    @property
    def planned_nodes(self) -> list[Node]:
        """The remaining planned node sequence (starting with the last node passed)."""
        return list(self._plan[self._k :])

    @property
    def progress_s(self) -> float:
        return self._s

    def next_intersection(self) -> NextIntersection | None:
        for k in range(self._k + 1, len(self._plan)):
            ri = self._plan_idx[k]
            if ri is None:
                continue
            it = self.mission.intersection_at_index(ri)
            planned = self.path.maneuvers[k]
            if it is None or planned is None:
                continue
            return NextIntersection(it.id, max(self.path.node_s[k] - self._s, 0.0), it.maneuver, planned)
        return None

    # ------------------------------------------------------------------ context

    def apply_closure(self, closure: RoadClosure) -> bool:
        """Take a road closure into account; True if it changed the plan."""
        return self.close_edge(closure.a, closure.b, closure.t_start_s)

    def close_edge(self, a: Node, b: Node, t_sim: float | None = None) -> bool:
        """Close the street a-b; re-plan if it lies ahead on the plan. True if re-planned."""
        e = edge_key(a, b)
        self.closed.add(e)
        if self.completed:
            return False
        v = self._last_obs.speed if self._last_obs is not None else 0.0
        commit = 5.0 + v * (1.0 + self.style.reaction_delay_s)
        anchor = next(
            (k for k in range(max(self._k, 1), len(self._plan) - 1) if self.path.node_entry_s[k] > self._s + commit),
            None,
        )
        if anchor is None:
            return False
        ahead = {edge_key(p, q) for p, q in zip(self._plan[anchor:-1], self._plan[anchor + 1 :], strict=True)}
        if e not in ahead:
            return False
        ri = self._plan_idx[anchor]
        nxt = ri if ri is not None else self.passed_route_index + 1
        prev = self._plan[anchor - 1]
        t = t_sim if t_sim is not None else (self._t_prev or 0.0)
        return self._replan(prev, self._plan_idx[anchor - 1], self._plan[anchor], nxt, "closure", t)

    def _replan(self, prev: Node, prev_idx: int | None, start: Node, next_index: int, reason: str, t: float) -> bool:
        try:
            nodes, idx = rejoin_route(self.grid, prev, start, self._route, next_index, self.closed)
        except PlanningError:
            return False
        if len(nodes) < 1:
            return False
        v = self._last_obs.speed if self._last_obs is not None else 0.0
        self._set_plan([prev, *nodes], [prev_idx, *idx], v_start=None if v > 1.0 else 0.0)
        self._last_replan_t = t
        self.replans.append(ReplanEvent(t, reason, start, tuple(nodes)))
        if self._last_obs is not None:
            o = self._last_obs
            pr = self.path.project(o.x, o.y, 0.0, self.grid.block_m * 1.5)
            self._s = pr.s
            self._advance()
        return True

    def _advance(self) -> None:
        while self._k + 1 < len(self._plan) and self._s >= self.path.node_s[self._k + 1]:
            self._k += 1
            ri = self._plan_idx[self._k]
            if ri is not None and ri > self.passed_route_index:
                self.passed_route_index = ri

    # ------------------------------------------------------------------ control

    def observe(self, obs: Observation) -> DriverCommand:
        """One control step: the command to send now given the newest observation."""
        if _finite(obs):
            self._buffer.append(self._perceive(obs))
        if not self._buffer:
            return DriverCommand(0.0, 0.0, 30.0)
        t_now = obs.t_sim if math.isfinite(obs.t_sim) else self._buffer[-1].t_sim
        dt = 0.1 if self._t_prev is None else min(max(t_now - self._t_prev, 0.0), 1.0)
        self._t_prev = t_now
        seen = self._buffer[0]
        for o in self._buffer:  # the newest observation at least reaction_delay old
            if o.t_sim <= t_now - self.style.reaction_delay_s + 1e-9:
                seen = o
        while len(self._buffer) > 1 and self._buffer[1].t_sim <= seen.t_sim:
            self._buffer.popleft()
        self._last_obs = seen
        cmd = self._control(self._anticipate(seen, t_now), dt)
        return _safe(cmd)

    def _anticipate(self, seen: Observation, t_now: float) -> Observation:
        """Where the driver expects the car to be now: the late picture moved on by its
        speed and turn rate over the delay (partly: ``style.anticipation``)."""
        prev = self._prev_seen
        if prev is not None and seen.t_sim > prev.t_sim:
            r = wrap_angle(seen.heading - prev.heading) / (seen.t_sim - prev.t_sim)
            self._yaw_rate = 0.5 * self._yaw_rate + 0.5 * min(max(r, -1.5), 1.5)
        self._prev_seen = seen
        tau = min(max(t_now - seen.t_sim, 0.0), 2.0) * self.style.anticipation
        if tau <= 0.0:
            return seen
        v = max(seen.speed, 0.0)
        dh = self._yaw_rate * tau
        h_mid = seen.heading + 0.5 * dh
        return Observation(
            t_now,
            seen.x + v * tau * math.cos(h_mid),
            seen.y + v * tau * math.sin(h_mid),
            wrap_angle(seen.heading + dh),
            seen.speed,
        )

    def _perceive(self, obs: Observation) -> Observation:
        """What the person sees: the video gives a steady picture of where the car is, so
        the jitter of the GPS fix is smoothed (an alpha filter on dead reckoning)."""
        prev = self._buffer[-1] if self._buffer else None
        if prev is None:
            return obs
        dt = obs.t_sim - prev.t_sim
        if not 0.0 < dt <= 1.0:
            return obs
        px = prev.x + prev.speed * dt * math.cos(prev.heading)
        py = prev.y + prev.speed * dt * math.sin(prev.heading)
        if math.hypot(obs.x - px, obs.y - py) > 5.0:  # a jump: believe the measurement
            return obs
        g = self.position_gain
        return Observation(obs.t_sim, px + g * (obs.x - px), py + g * (obs.y - py), obs.heading, obs.speed)

    def _control(self, o: Observation, dt: float) -> DriverCommand:
        st = self.style
        v = max(o.speed, 0.0)
        if self.completed:
            return DriverCommand(self._sw, 0.0, 30.0)
        pr = self.path.project(o.x, o.y, self._s - 5.0, self._s + 25.0 + v * dt)
        self._s = max(pr.s, self._s - 1.0)
        self._advance()

        herr = wrap_angle(o.heading - pr.heading)
        off = abs(pr.cte) > self.offpath_m or (
            abs(pr.cte) > self.offpath_soft_m and abs(herr) > math.radians(self.offpath_heading_deg) and v > 1.0
        )
        can_replan = o.t_sim - self._last_replan_t >= self.replan_cooldown_s
        if off and can_replan and self._replan_from_pose(o):
            pr = self.path.project(o.x, o.y, self._s - 5.0, self._s + 25.0)
            self._s = pr.s

        remaining = self.path.length - self._s
        if remaining < self.arrive_m and v < 0.3:
            self.completed = True
            return DriverCommand(self._sw, 0.0, 30.0)

        # --- steering: pure pursuit from the rear axle
        lr = 0.5 * st.wheelbase_m
        xr, yr = o.x - lr * math.cos(o.heading), o.y - lr * math.sin(o.heading)
        ld = max(st.lookahead_min_m, st.lookahead_time_s * v)
        tx, ty = self.path.point_at(self._s + ld)
        if remaining < ld:  # past the end: aim along the final heading
            h_end = float(self.path.heading[-1])
            tx += (ld - remaining) * math.cos(h_end)
            ty += (ld - remaining) * math.sin(h_end)
        d = max(math.hypot(tx - xr, ty - yr), 1.0)
        alpha = wrap_angle(math.atan2(ty - yr, tx - xr) - o.heading)
        kappa = 2.0 * math.sin(alpha) / d
        sw = math.degrees(math.atan(st.wheelbase_m * kappa)) * st.steering_ratio
        a_n = math.exp(-dt / 0.5) if dt > 0 else 1.0
        self._noise = a_n * self._noise + math.sqrt(max(1.0 - a_n * a_n, 0.0)) * st.steer_noise_deg * float(
            self._rng.standard_normal()
        )
        sw += self._noise
        max_step = st.steer_rate_dps * max(dt, 0.05)
        sw = min(max(sw, self._sw - max_step), self._sw + max_step)
        sw = min(max(sw, -SW_LOCK_DEG), SW_LOCK_DEG)
        self._sw = sw

        # --- speed
        # at least a couple of metres: from standstill the plan's own speed is 0 at the van's position
        preview = max(v * (st.reaction_delay_s + 0.6), self.preview_min_m)
        v_ref = 0.0 if remaining < 4.0 else self.path.v_at(min(self._s + preview, self.path.length - 4.0))
        if abs(pr.cte) > self.offpath_soft_m or abs(herr) > math.radians(45.0):
            v_ref = min(v_ref, self._speed.turn_mps)  # lost: slow down while recovering
        s_ahead = self._s + preview + 3.0
        a_ff = (self.path.v_at(s_ahead) ** 2 - self.path.v_at(self._s + preview) ** 2) / 6.0
        err = v_ref - v
        a_des = st.speed_kp * err + a_ff
        if v_ref <= 0.0:  # stopping at the end / holding at standstill: a firm brake, downhill too
            self._integ = self._launch = 0.0
            brake = st.brake_pct_per_mps2 * (-a_des - 0.5 * st.coast_decel_mps2)
            return DriverCommand(sw, 0.0, max(brake, self.stop_brake_pct))
        # One-pedal feel: the accelerator position that holds a speed rises with speed
        # (learned by the driver, corrected by the integral term); releasing it regenerates.
        hold = min(st.pedal_hold_pct_per_mps * v, st.pedal_hold_max_pct)
        if a_des > -st.coast_decel_mps2:
            if abs(err) < 2.0 and v > 0.5:
                self._integ = min(max(self._integ + st.speed_ki * err * dt, -15.0), 15.0)
            if v < 0.5:  # not moving yet (uphill): press further until it does
                self._launch = min(self._launch + self.launch_rate_pct_s * dt, self.launch_max_pct)
            else:
                self._launch *= math.exp(-dt / 1.0)
            accel = hold + self._integ + self._launch + st.accel_pct_per_mps2 * a_des
            return DriverCommand(sw, max(accel, 0.0), 0.0)
        self._integ *= math.exp(-dt / 3.0)
        self._launch = 0.0
        return DriverCommand(sw, 0.0, st.brake_pct_per_mps2 * (-a_des - 0.5 * st.coast_decel_mps2))

    def _replan_from_pose(self, o: Observation) -> bool:
        prev, nxt = self.grid.heading_to(o.x, o.y, o.heading)
        next_index = self.passed_route_index + 1
        prev_idx: int | None = None
        if next_index < len(self._route) and self._route[next_index] == prev:
            prev_idx = next_index  # just left that route node (wrong way): count it as passed
            self.passed_route_index = next_index
            next_index += 1
        if next_index >= len(self._route):
            next_index = len(self._route) - 1  # at least go to the end
        return self._replan(prev, prev_idx, nxt, next_index, "deviation", o.t_sim)


def _finite(o: Observation) -> bool:
    return all(math.isfinite(v) for v in (o.t_sim, o.x, o.y, o.heading, o.speed))


def _safe(c: DriverCommand) -> DriverCommand:
    sw = c.sw_deg if math.isfinite(c.sw_deg) else 0.0
    acc = c.accel_pct if math.isfinite(c.accel_pct) else 0.0
    brk = c.brake_pct if math.isfinite(c.brake_pct) else 0.0
    acc = min(max(acc, 0.0), 100.0)
    brk = min(max(brk, 0.0), 100.0)
    if acc > 0.0 and brk > 0.0:  # never both pedals
        acc, brk = (acc, 0.0) if acc >= brk else (0.0, brk)
    return DriverCommand(min(max(sw, -SW_LOCK_DEG), SW_LOCK_DEG), acc, brk)
