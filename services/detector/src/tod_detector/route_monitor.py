"""PCADS-CA: the three mechanisms of the paper on one vehicle's delivered telemetry (pure).

1. Incorrect maneuver at intersections: each passage through an intersection
   zone entered along the route's approach street is classified from the net
   heading change (wrap-around safe) and compared with the reference table E.
   A zone left again without the vehicle ever coming within ``GRAZE_M`` of its
   centre was only grazed, not passed: a slow van's GPS fix jittering across the
   zone's edge on the approach (the adverse day's 3x noise is more than the
   hysteresis) entered and "left" it with no heading change, which read as a
   straight passage where the route turns. Such a graze is no passage: the
   intersection is judged when the vehicle really goes through it.
2. Temporal window: the right maneuver at the right place but outside
   [eta - window, eta + window] of mission time.
3. Off-route: map-matched distance to the route beyond the corridor for longer
   than a debounce time (crossing an intersection not on the route leaves the
   corridor too).

This module only *observes*; whether an observation fires or is suppressed is
decided by the caller with the dynamic factors and health.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

from tod_common.maneuver import ZONE_HYSTERESIS_M, Maneuver, classify_heading_change, net_heading_change_deg
from tod_detector.reference import NearMatcher, Reference, RefIntersection

ZONE_RADIUS_M = 25.0
APPROACH_TOLERANCE_DEG = 60.0
CORRIDOR_M = 15.0
OFF_ROUTE_DEBOUNCE_S = 1.0
BACK_ON_ROUTE_S = 2.0
MAX_ZONE_SAMPLES = 3000
#: A zone left without coming closer than this to its centre was grazed, not passed (see the module docstring).
#: Any passage, turns included, comes far closer: a turn cutting the corner on a 15 m arc passes ~6 m from it.
GRAZE_M = 15.0


@dataclass(frozen=True, slots=True)
class ManeuverObservation:
    intersection: RefIntersection
    executed: Maneuver
    heading_change_deg: float
    t_enter: float
    t_center: float  # closest approach to the intersection point
    x: float
    y: float


@dataclass(frozen=True, slots=True)
class OffRouteObservation:
    excursion: int
    t_start: float
    x: float
    y: float
    distance_m: float
    ended_at: float | None  # sim time it came back on route (None while still off)


class Matcher(Protocol):
    """Map matching: ``(distance, arc length)`` of the route point nearest (x, y), as :meth:`Reference.match`
    answers it (:class:`NearMatcher` near the previous match; the reference's full search is the same)."""

    def match(self, x: float, y: float) -> tuple[float, float]: ...


@dataclass
class _Zone:
    centre: tuple[float, float]
    entry_heading: float
    t_enter: float
    headings: list[float] = field(default_factory=list)
    best_d: float = math.inf
    t_center: float = 0.0
    #: False when the vehicle's first sample was already inside: it was never seen entering (a mission that
    #: starts on a node the route passes again later), so the passage is not a maneuver of the route
    entered: bool = True


@dataclass
class RouteMonitor:
    ref: Reference
    visited: set[str] = field(default_factory=set)
    passed: int = 0
    excursions: int = 0
    off_since: float | None = None
    on_since: float | None = None
    off_route: bool = False
    off_start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_off_m: float = 0.0
    progress_m: float = 0.0
    _zone: _Zone | None = None
    _prev: tuple[float, float, float, float] | None = None  # t, x, y, heading
    _by_index: list[RefIntersection] = field(default_factory=list)  # by route_index
    _skipped: int = 0  # how many of ``_by_index`` are visited for good (a prefix)
    _matcher: Matcher = field(init=False, repr=False)  # map matching near the previous match (NearMatcher)
    #: the radius the caller's :meth:`approaching` asks for after each :meth:`update` (None: not known); the
    #: zone lookup then finds both lists in one walk (:meth:`Reference.near_pair`)
    gate_m: float | None = None
    _gated: tuple[float, float, list[RefIntersection]] | None = field(default=None, repr=False)  # x, y, gate list

    def __post_init__(self) -> None:
        self._by_index = sorted(self.ref.intersections, key=lambda it: it.route_index)
        self._matcher = NearMatcher(self.ref)

    def _near(self, x: float, y: float, radius: float) -> list[RefIntersection]:
        """The intersections within ``radius`` of (x, y), in route order (the reference's spatial index)."""
        return self.ref.near(x, y, radius)

    def _zone_at(self, x: float, y: float) -> tuple[float, float] | None:
        """The zone the vehicle is in: entered within the radius, left only beyond radius + hysteresis."""
        z = self._zone
        if z is not None and math.hypot(x - z.centre[0], y - z.centre[1]) <= ZONE_RADIUS_M + ZONE_HYSTERESIS_M:
            return z.centre
        gate = self.gate_m
        if gate is not None and gate >= ZONE_RADIUS_M:
            near, within = self.ref.near_pair(x, y, ZONE_RADIUS_M, gate)
            self._gated = (x, y, within)  # a pure function of (x, y): valid whenever they are the same
        else:
            near = self._near(x, y, ZONE_RADIUS_M)
        return (near[0].x, near[0].y) if near else None

    def approaching(self, x: float, y: float, heading: float, within_m: float) -> RefIntersection | None:
        """The unvisited route intersection the vehicle is driving into along the route's approach street
        (closer than ``within_m``, not yet reached, heading within the approach tolerance); earliest first.

        None while the vehicle is inside an intersection zone: mid-maneuver its heading sweeps through other
        approach headings (a U-turn passes east on its way from south to north), which must not gate the
        intersection the route reaches that node from later."""
        if self._zone is not None:
            return None
        best: RefIntersection | None = None
        g = self._gated
        cands = g[2] if g is not None and g[0] == x and g[1] == y and within_m == self.gate_m else \
            self._near(x, y, within_m)
        for it in cands:
            if it.id in self.visited:
                continue
            ahead = (it.x - x) * math.cos(it.approach_heading) + (it.y - y) * math.sin(it.approach_heading)
            aligned = abs(math.degrees(math.remainder(heading - it.approach_heading, 2 * math.pi)))
            if ahead <= 0.0 or aligned > APPROACH_TOLERANCE_DEG:
                continue
            if best is None or it.route_index < best.route_index:
                best = it
        return best

    def next_intersection(self) -> RefIntersection | None:
        """The first intersection of the route not visited (the REST view of every touched vehicle asks: it stops
        there instead of listing every unvisited one)."""
        visited = self.visited
        for it in self.ref.intersections:
            if it.id not in visited:
                return it
        return None

    def update(self, t: float, x: float, y: float, heading: float
               ) -> tuple[list[ManeuverObservation], list[OffRouteObservation]]:
        maneuvers: list[ManeuverObservation] = []
        off: list[OffRouteObservation] = []
        centre = self._zone_at(x, y)
        z = self._zone
        if z is None and centre is not None:
            h0 = self._prev[3] if self._prev is not None else heading
            t0 = self._prev[0] if self._prev is not None else t
            z = self._zone = _Zone(centre, h0, t0, [h0], entered=self._prev is not None)
        if z is not None:
            if len(z.headings) < MAX_ZONE_SAMPLES:
                z.headings.append(heading)
            d = math.hypot(x - z.centre[0], y - z.centre[1])
            if d < z.best_d:
                z.best_d, z.t_center = d, t
            if centre != z.centre:  # left the zone
                self._zone = None
                obs = self._classify(z, x, y) if z.entered and z.best_d <= GRAZE_M else None
                if obs is not None:
                    maneuvers.append(obs)
        off.extend(self._corridor(t, x, y))
        self._prev = (t, x, y, heading)
        return maneuvers, off

    def _classify(self, z: _Zone, x: float, y: float) -> ManeuverObservation | None:
        dpsi = net_heading_change_deg(z.headings)
        executed = classify_heading_change(dpsi)
        candidates = [
            it for it in self._near(z.centre[0], z.centre[1], 0.0)
            if it.id not in self.visited and (it.x, it.y) == z.centre
            and abs(math.degrees(math.remainder(z.entry_heading - it.approach_heading, 2 * math.pi)))
            <= APPROACH_TOLERANCE_DEG
        ]
        if not candidates:
            return None  # a crossing from another street: a rejoin, not the route's maneuver
        it = min(candidates, key=lambda c: c.route_index)
        # intersections of the route before this one that were never passed are skipped for good
        # (amortised O(1): the skipped ones are a growing prefix in route order)
        while self._skipped < len(self._by_index) and self._by_index[self._skipped].route_index < it.route_index:
            self.visited.add(self._by_index[self._skipped].id)
            self._skipped += 1
        self.visited.add(it.id)
        self.passed += 1
        return ManeuverObservation(it, executed, dpsi, z.t_enter, z.t_center, it.x, it.y)

    def _corridor(self, t: float, x: float, y: float) -> list[OffRouteObservation]:
        dist, s = self._matcher.match(x, y)
        if dist <= CORRIDOR_M:
            self.progress_m = max(self.progress_m, s)
            self.off_since = None
            if self.off_route:
                self.on_since = t if self.on_since is None else self.on_since
                if t - self.on_since >= BACK_ON_ROUTE_S:
                    self.off_route = False
                    self.on_since = None
                    ts, xs, ys = self.off_start
                    return [OffRouteObservation(self.excursions, ts, xs, ys, self.max_off_m, t)]
            return []
        self.on_since = None
        if self.off_route:
            self.max_off_m = max(self.max_off_m, dist)
            return []
        if self.off_since is None:
            self.off_since = t
            self.off_start = (t, x, y)
        if t - self.off_since >= OFF_ROUTE_DEBOUNCE_S:
            self.off_route = True
            self.excursions += 1
            self.max_off_m = dist
            ts, xs, ys = self.off_start
            return [OffRouteObservation(self.excursions, ts, xs, ys, dist, None)]
        return []


def in_window(it: RefIntersection, t: float) -> bool:
    return it.eta_s - it.window_s <= t <= it.eta_s + it.window_s
