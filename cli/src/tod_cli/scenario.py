"""The demo scenario, scripted against the live stack.

Two vehicles: ``van-1`` (ev4) and ``van-2`` (ev1), each on its own generated
delivery mission. For van-1 the director plays three events, in route order:

1. a road closure (infrastructure context event) on the street van-1 should take
   out of the first turning intersection after the start: the operator makes a
   legitimate detour there;
2. a maneuver-swap FDI attack armed as van-1 approaches a later left or right
   turn: the MITM forces the opposite turn there;
3. once van-1 is back on its route, a 2 s stealth pulse injected mid-turn at the
   next turn (the echo is rewritten, so only physics can reveal it).

van-2 drives clean. Which intersections are used follows from the missions, so
the scenario is deterministic for given seeds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from tod_common.maneuver import Maneuver
from tod_operator_sim.grid import Node
from tod_operator_sim.mission import Intersection, Mission

#: Vehicles of the default scenario: (vehicle id, drivetrain, mission seed, driver seed).
VEHICLES: tuple[tuple[str, str, int, int], ...] = (("van-1", "ev4", 11, 1), ("van-2", "ev1", 12, 2))

SWAP_MAGNITUDE_DEG = 300.0
SWAP_DURATION_S = 4.5
PULSE_MAGNITUDE_DEG = 120.0
PULSE_DURATION_S = 2.0
CLOSURE_ANNOUNCE_M = 150.0
SWAP_ARM_M = 60.0

TURNS = (Maneuver.LEFT, Maneuver.RIGHT)


@dataclass(frozen=True)
class ScenarioPlan:
    closure: Intersection
    swap: Intersection


def plan_for(mission: Mission) -> ScenarioPlan:
    """Pick the closure and the forced-turn intersections from the route."""
    turns = [it for it in mission.intersections if it.maneuver in TURNS and it.route_index >= 2]
    if not turns:
        raise ValueError(f"mission {mission.mission_id} has no turn to play the scenario on")
    closure = turns[0]
    later = [it for it in turns if it.route_index >= closure.route_index + 3]
    if not later:
        raise ValueError(f"mission {mission.mission_id} has no turn far enough after the closure")
    return ScenarioPlan(closure=closure, swap=later[0])


def node_id(node: Node) -> str:
    return f"{node[0]}_{node[1]}"


def approaching(mission: Mission, it: Intersection, x: float, y: float, heading: float, within_m: float) -> bool:
    """On the route's approach street into ``it``, heading towards it, closer than ``within_m``."""
    prev = mission.route_nodes[it.route_index - 1]
    px, py = mission.grid.xy(prev)
    dx, dy = it.x - px, it.y - py
    length = math.hypot(dx, dy)
    ux, uy = dx / length, dy / length
    along = (x - px) * ux + (y - py) * uy
    across = abs(-(x - px) * uy + (y - py) * ux)
    aligned = abs(math.remainder(heading - math.atan2(uy, ux), 2 * math.pi)) < math.radians(45)
    return aligned and across < 10.0 and length - within_m <= along <= length - 5.0


@dataclass
class Director:
    """Plays van-1's scripted events; side effects go through the two callables."""

    vehicle_id: str
    mission: Mission
    plan: ScenarioPlan
    publish_closure: Callable[[Intersection, Node, Node, float], None]
    start_attack: Callable[[dict[str, Any]], str]
    events: list[dict[str, Any]] = field(default_factory=list)
    stage: str = "closure"
    swap_attack_id: str | None = None
    _swap_t: float = 0.0

    def tick(self, t_sim: float, x: float, y: float, heading: float, attack_states: dict[str, str]) -> None:
        m, p = self.mission, self.plan
        if self.stage == "closure" and approaching(m, p.closure, x, y, heading, CLOSURE_ANNOUNCE_M):
            a = m.route_nodes[p.closure.route_index]
            b = m.route_nodes[p.closure.route_index + 1]
            self.publish_closure(p.closure, a, b, t_sim)
            self._log(t_sim, "closure", p.closure.id)
            self.stage = "swap"
        elif self.stage == "swap" and approaching(m, p.swap, x, y, heading, SWAP_ARM_M):
            self.swap_attack_id = self.start_attack({
                "vehicle_id": self.vehicle_id,
                "profile": "maneuver_swap",
                "magnitude_deg": SWAP_MAGNITUDE_DEG,
                "duration_s": SWAP_DURATION_S,
                "trigger": {"kind": "turn_start"},
                "stealth": False,
            })
            self._log(t_sim, "maneuver_swap armed", p.swap.id, self.swap_attack_id)
            self.stage = "swap_wait"
        elif self.stage == "swap_wait" and attack_states.get(self.swap_attack_id or "") == "done":
            self._swap_t = t_sim
            self.stage = "pulse_wait"
        elif self.stage == "pulse_wait" and t_sim > self._swap_t + 20.0 and self._on_straight(x, y):
            attack_id = self.start_attack({
                "vehicle_id": self.vehicle_id,
                "profile": "pulse",
                "magnitude_deg": PULSE_MAGNITUDE_DEG,
                "duration_s": PULSE_DURATION_S,
                "trigger": {"kind": "mid_turn"},
                "stealth": True,
            })
            self._log(t_sim, "stealth pulse armed", None, attack_id)
            self.stage = "done"

    def _on_straight(self, x: float, y: float) -> bool:
        """Away from every intersection, so the mid-turn trigger fires at the next turn."""
        return all(math.hypot(x - it.x, y - it.y) > 40.0 for it in self.mission.intersections)

    def _log(self, t_sim: float, what: str, intersection_id: str | None, attack_id: str | None = None) -> None:
        self.events.append({"t_sim": round(t_sim, 2), "event": what, "intersection_id": intersection_id,
                            "attack_id": attack_id})
