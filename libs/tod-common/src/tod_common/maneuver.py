"""Maneuver vocabulary and classification from heading change (pure).

A maneuver at an intersection is classified from the net heading change of the
vehicle through the intersection zone. Heading samples are unwrapped, so a
U-turn that crosses +/-180 degrees is measured correctly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum


class Maneuver(StrEnum):
    STRAIGHT = "st"
    LEFT = "lt"
    RIGHT = "rt"
    UTURN = "ut"


#: |heading change| below this is straight; above UTURN_MIN_DEG it is a U-turn.
STRAIGHT_MAX_DEG = 45.0
UTURN_MIN_DEG = 135.0


def classify_heading_change(dpsi_deg: float) -> Maneuver:
    """Classify a net heading change in degrees (left positive, unwrapped)."""
    if not math.isfinite(dpsi_deg):
        raise ValueError("heading change must be finite")
    mag = abs(dpsi_deg)
    if mag < STRAIGHT_MAX_DEG:
        return Maneuver.STRAIGHT
    if mag >= UTURN_MIN_DEG:
        return Maneuver.UTURN
    return Maneuver.LEFT if dpsi_deg > 0 else Maneuver.RIGHT


def net_heading_change_deg(headings_rad: Sequence[float]) -> float:
    """Net change of an unwrapped heading series, in degrees."""
    if len(headings_rad) < 2:
        return 0.0
    total = 0.0
    prev = headings_rad[0]
    for h in headings_rad[1:]:
        d = math.fmod(h - prev + math.pi, 2.0 * math.pi)
        if d < 0.0:
            d += 2.0 * math.pi
        total += d - math.pi
        prev = h
    return math.degrees(total)


@dataclass(frozen=True, slots=True)
class Pose:
    t_sim: float
    x: float
    y: float
    heading: float  # rad, ENU


@dataclass(frozen=True, slots=True)
class IntersectionPassage:
    """What a vehicle did inside one intersection zone."""

    t_enter: float
    t_exit: float
    heading_change_deg: float
    maneuver: Maneuver


#: A passage ends only once the vehicle is this much beyond the zone radius, so GPS
#: noise at the boundary does not split one passage into several.
ZONE_HYSTERESIS_M = 3.0


def passages_through(
    poses: Sequence[Pose], cx: float, cy: float, radius_m: float, hysteresis_m: float = ZONE_HYSTERESIS_M
) -> list[IntersectionPassage]:
    """Every passage of a trajectory through the disc (cx, cy, radius_m).

    A passage starts at the first pose inside the disc and lasts while the poses stay
    within ``radius_m + hysteresis_m``; its maneuver is classified from the heading
    change between the last pose before entering and the first pose after leaving
    (so the whole turn is measured).
    """
    out: list[IntersectionPassage] = []
    r2 = radius_m * radius_m
    out2 = (radius_m + hysteresis_m) ** 2
    i, n = 0, len(poses)
    while i < n:
        p = poses[i]
        if (p.x - cx) ** 2 + (p.y - cy) ** 2 > r2:
            i += 1
            continue
        j = i
        while j + 1 < n and (poses[j + 1].x - cx) ** 2 + (poses[j + 1].y - cy) ** 2 <= out2:
            j += 1
        a = max(i - 1, 0)
        b = min(j + 1, n - 1)
        dpsi = net_heading_change_deg([q.heading for q in poses[a : b + 1]])
        out.append(
            IntersectionPassage(
                t_enter=poses[i].t_sim,
                t_exit=poses[j].t_sim,
                heading_change_deg=dpsi,
                maneuver=classify_heading_change(dpsi),
            )
        )
        i = j + 1
    return out


def approach_passage(
    poses: Sequence[Pose],
    cx: float,
    cy: float,
    radius_m: float,
    approach_heading: float,
    tolerance_deg: float = 60.0,
) -> IntersectionPassage | None:
    """The first passage through the zone entered along ``approach_heading`` (rad).

    This is the vehicle doing the route's maneuver at that intersection; a passage
    entered from another street (a detour or a re-plan rejoining the route) is
    not, and is skipped.
    """
    r2 = radius_m * radius_m
    for p in passages_through(poses, cx, cy, radius_m):
        before = [q for q in poses if q.t_sim < p.t_enter and (q.x - cx) ** 2 + (q.y - cy) ** 2 > r2]
        if not before:
            continue
        q = before[-1]
        d = math.degrees(math.remainder(q.heading - approach_heading, 2.0 * math.pi))
        if abs(d) <= tolerance_deg:
            return p
    return None


class TurnStart:
    """Detects the start of a turn in a steering-wheel series: ``|alpha|`` rises to
    ``turn_deg`` after having been below ``straight_deg`` (the MITM's ``turn_start``
    trigger, the paper's injection point 1, uses the same thresholds)."""

    def __init__(self, straight_deg: float = 20.0, turn_deg: float = 60.0) -> None:
        self.straight_deg, self.turn_deg = straight_deg, turn_deg
        self._was_straight = False

    def update(self, alpha_deg: float) -> bool:
        mag = abs(alpha_deg)
        if mag < self.straight_deg:
            self._was_straight = True
            return False
        return self._was_straight and mag >= self.turn_deg
