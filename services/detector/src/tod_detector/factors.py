"""Dynamic driving-context factors and vehicle health: what may excuse a deviation (pure)."""

from __future__ import annotations

import math
from dataclasses import dataclass

MAX_FACTORS_PER_VEHICLE = 256


@dataclass(frozen=True, slots=True)
class Factor:
    event_id: str
    kind: str  # road_closure, detour, emergency_vehicle, weather
    intersection_id: str
    x: float
    y: float
    radius_m: float
    t_start: float
    t_end: float  # math.inf = until cancelled
    description: str

    def covers(self, x: float, y: float, t_sim: float, intersection_id: str | None) -> bool:
        if not self.t_start <= t_sim <= self.t_end:
            return False
        if intersection_id and self.intersection_id and intersection_id == self.intersection_id:
            return True
        return math.hypot(x - self.x, y - self.y) <= self.radius_m


class Factors:
    """The active and past factors of one vehicle (bounded; oldest dropped first)."""

    def __init__(self) -> None:
        self._by_id: dict[str, Factor] = {}

    def add(self, f: Factor) -> None:
        self._by_id.pop(f.event_id, None)
        self._by_id[f.event_id] = f
        while len(self._by_id) > MAX_FACTORS_PER_VEHICLE:
            self._by_id.pop(next(iter(self._by_id)))

    def cancel(self, event_id: str, t_sim: float) -> None:
        f = self._by_id.get(event_id)
        if f is not None and f.t_end > t_sim:
            self._by_id[event_id] = Factor(f.event_id, f.kind, f.intersection_id, f.x, f.y, f.radius_m,
                                           f.t_start, max(t_sim, f.t_start), f.description)

    def excuse(self, x: float, y: float, t_sim: float, intersection_id: str | None) -> Factor | None:
        for f in self._by_id.values():
            if f.covers(x, y, t_sim, intersection_id):
                return f
        return None

    def __len__(self) -> int:
        return len(self._by_id)


def suppression_reason(factor: Factor | None, health: str, faults: list[str]) -> str | None:
    """Why an anomaly is not confirmed, or None when it fires (DESIGN: dynamic alert filtering)."""
    if factor is not None:
        return f"dynamic factor {factor.kind} {factor.event_id} active: {factor.description}".strip()
    if health != "ok":
        return f"vehicle health {health}" + (f" ({', '.join(faults)})" if faults else "")
    return None
