"""The route monitor on the adverse day's GPS: a fix jittering across an intersection zone's edge on a slow
approach is no passage (it read as a straight where the route turns: every adverse wrong-maneuver alarm)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tod_detector.reference import parse_reference
from tod_detector.route_monitor import GRAZE_M, ZONE_RADIUS_M, RouteMonitor
from tod_operator_sim.mission import generate_mission, to_geojson


def _turning_intersection(seed: int = 111):  # type: ignore[no-untyped-def]
    m = generate_mission(seed, "van-1")
    it = next(i for i in m.intersections if str(i.maneuver) in ("lt", "rt"))
    return m, it


def _approach_with_jitter(mon: RouteMonitor, m, it, noise_m: float, seed: int) -> list[str]:  # type: ignore[no-untyped-def]
    """A van creeping at 2 m/s along the approach street up to 2 m before the zone's edge, fixes with
    ``noise_m`` of GPS noise (adverse: 3x), then standing there for 5 s; the maneuvers classified."""
    rng = np.random.default_rng(seed)
    k = m.route_nodes.index(it.node)
    (xa, ya), (xb, yb) = m.grid.xy(m.route_nodes[k - 1]), m.grid.xy(it.node)
    L = math.hypot(xb - xa, yb - ya)
    ux, uy = (xb - xa) / L, (yb - ya) / L
    heading = math.atan2(uy, ux)
    seen: list[str] = []
    t = 0.0
    stop = L - ZONE_RADIUS_M + 2.0  # the true position never enters the zone by more than 2 m
    s = L - 60.0
    while t < 32.0:  # 27 s of creeping, then 5 s standing
        s = min(stop, s + 0.2)
        ex, ey = rng.normal(0.0, noise_m, 2)
        obs, _ = mon.update(t, xa + ux * s + ex, ya + uy * s + ey, heading)
        seen += [f"{o.intersection.id}:{o.executed}" for o in obs]
        t += 0.1
    return seen


@pytest.mark.parametrize("seed", range(5))
def test_a_jittering_fix_at_the_zone_edge_is_no_passage(seed: int) -> None:
    m, it = _turning_intersection()
    mon = RouteMonitor(parse_reference(json.dumps(to_geojson(m))))
    assert _approach_with_jitter(mon, m, it, noise_m=2.0, seed=seed) == []
    assert it.id not in mon.visited  # still to be judged when the van really goes through


def test_a_real_turn_is_still_classified() -> None:
    m, it = _turning_intersection()
    mon = RouteMonitor(parse_reference(json.dumps(to_geojson(m))))
    k = m.route_nodes.index(it.node)
    a, b, c = (m.grid.xy(n) for n in m.route_nodes[k - 1:k + 2])
    seen: list[str] = []
    t = 0.0
    for (xa, ya), (xb, yb) in ((a, b), (b, c)):
        h = math.atan2(yb - ya, xb - xa)
        for j in range(100):
            x, y = xa + (xb - xa) * j / 100, ya + (yb - ya) * j / 100
            obs, _ = mon.update(t, x, y, h)
            seen += [f"{o.intersection.id}:{o.executed}" for o in obs]
            t += 0.1
    assert seen == [f"{it.id}:{it.maneuver}"] and GRAZE_M < ZONE_RADIUS_M
