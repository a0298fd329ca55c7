"""Dynamic driving-context events (pure types; the service maps them to proto messages)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import ClassVar

from tod_operator_sim.grid import Edge, Node, edge_key
from tod_operator_sim.mission import Mission


class ContextKind(StrEnum):
    CLOSURE = "closure"
    DETOUR = "detour"
    EMERGENCY = "emergency"
    WEATHER = "weather"


@dataclass(frozen=True, slots=True)
class RoadClosure:
    """The street between grid nodes ``a`` and ``b`` is closed (both directions)
    from ``t_start_s`` (simulation time) until ``t_end_s`` (``None`` = open-ended).

    ``intersection_id`` names the mission intersection the closure is announced at
    (where the detour begins), so the detector can excuse the changed maneuver there.
    """

    closure_id: str
    a: Node
    b: Node
    t_start_s: float
    t_end_s: float | None = None
    intersection_id: str | None = None
    reason: str = "roadworks"

    kind: ClassVar[ContextKind] = ContextKind.CLOSURE

    def __post_init__(self) -> None:
        if abs(self.a[0] - self.b[0]) + abs(self.a[1] - self.b[1]) != 1:
            raise ValueError("a closure must name two adjacent grid nodes")
        if not math.isfinite(self.t_start_s) or self.t_start_s < 0.0:
            raise ValueError("t_start_s must be finite and >= 0")
        if self.t_end_s is not None and not (math.isfinite(self.t_end_s) and self.t_end_s > self.t_start_s):
            raise ValueError("t_end_s must be finite and after t_start_s")

    @property
    def edge(self) -> Edge:
        return edge_key(self.a, self.b)

    def is_active(self, t_sim: float) -> bool:
        return t_sim >= self.t_start_s and (self.t_end_s is None or t_sim < self.t_end_s)


def closure_after_intersection(
    mission: Mission,
    intersection_id: str,
    t_start_s: float,
    closure_id: str | None = None,
    t_end_s: float | None = None,
) -> RoadClosure:
    """Close the street the mission takes out of ``intersection_id`` (forces a detour there)."""
    it = mission.intersection(intersection_id)
    a = mission.route_nodes[it.route_index]
    b = mission.route_nodes[it.route_index + 1]
    return RoadClosure(
        closure_id=closure_id or f"closure-{intersection_id}",
        a=a,
        b=b,
        t_start_s=t_start_s,
        t_end_s=t_end_s,
        intersection_id=intersection_id,
    )
