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


#: Default thresholds of :class:`TurnStart` (and of the MITM's ``turn_start`` trigger).
STRAIGHT_DEG = 20.0
TURN_DEG = 60.0


class TurnStart:
    """The operator starts a turn: ``|alpha|`` rises to ``>= turn_deg`` after having been
    ``< straight_deg`` (the one rule: the detector's window anchor, the MITM's ``turn_start``
    and ``mid_turn`` triggers (the paper's injection points) and the lab's turn gates).

    Feed it the steering-wheel series sample by sample with :meth:`update`; it returns True
    on the sample at which a turn starts. It fires once per turn: after firing it is
    disarmed until ``|alpha|`` is back below ``straight_deg``, so a series that starts in a
    turn waits for the next one. A NaN sample changes nothing. Pass the sample's time as
    ``t`` to learn, from :attr:`last_straight_t`, when the wheel was last straight (e.g.
    right before the turn).
    """

    __slots__ = ("_armed", "_last_straight_t", "straight_deg", "turn_deg")

    def __init__(self, straight_deg: float = STRAIGHT_DEG, turn_deg: float = TURN_DEG) -> None:
        if not (math.isfinite(straight_deg) and math.isfinite(turn_deg) and 0.0 <= straight_deg < turn_deg):
            raise ValueError(f"need finite 0 <= straight_deg < turn_deg, got {straight_deg!r}, {turn_deg!r}")
        self.straight_deg = straight_deg
        self.turn_deg = turn_deg
        self._armed = False
        self._last_straight_t: float | None = None

    @property
    def armed(self) -> bool:
        """True once a straight sample was seen since the last turn start (the next
        ``|alpha| >= turn_deg`` fires)."""
        return self._armed

    @property
    def last_straight_t(self) -> float | None:
        """The ``t`` given with the last straight sample (``|alpha| < straight_deg``); None
        before any, or when that sample was given without a time."""
        return self._last_straight_t

    def update(self, alpha_deg: float, t: float | None = None) -> bool:
        """Feed the next sample (steering-wheel angle in degrees, optionally its time);
        True iff a turn starts at it."""
        mag = abs(alpha_deg)
        if mag < self.straight_deg:
            self._armed = True
            self._last_straight_t = t
            return False
        if self._armed and mag >= self.turn_deg:
            self._armed = False
            return True
        return False
