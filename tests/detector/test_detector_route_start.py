"""A mission may start on a node its route passes again later: leaving the start is not that maneuver."""

from __future__ import annotations

import itertools
import json
import math

from tod_detector.reference import parse_reference
from tod_detector.route_monitor import RouteMonitor
from tod_operator_sim.mission import generate_mission, to_geojson


def _drive(mon: RouteMonitor, pts: list[tuple[float, float]], t0: float = 0.0, step_m: float = 1.0) -> list[str]:
    """Drive straight segments through ``pts`` at 10 m/s; the ids of the classified passages."""
    seen: list[str] = []
    t = t0
    for (xa, ya), (xb, yb) in itertools.pairwise(pts):
        n = max(1, round(math.hypot(xb - xa, yb - ya) / step_m))
        heading = math.atan2(yb - ya, xb - xa)
        for k in range(n):
            x, y = xa + (xb - xa) * k / n, ya + (yb - ya) * k / n
            obs, _ = mon.update(t, x, y, heading)
            seen += [f"{o.intersection.id}:{o.executed}" for o in obs]
            t += step_m / 10.0
    return seen


def test_leaving_the_start_node_is_not_the_later_intersection_there() -> None:
    m = generate_mission(111, "van-1")  # starts on node (6, 6), which is I10 (a left turn) later on
    start = m.route_nodes[0]
    later = next(it for it in m.intersections if it.node == start)
    mon = RouteMonitor(parse_reference(json.dumps(to_geojson(m))))
    first_leg = [m.grid.xy(m.route_nodes[0]), m.grid.xy(m.route_nodes[1])]
    assert _drive(mon, first_leg) == []  # nothing classified, nothing skipped
    assert later.id not in mon.visited and mon.visited == set()
    # the first intersection is then judged as usual
    rest = [m.grid.xy(n) for n in m.route_nodes[1:3]]
    assert _drive(mon, rest, t0=20.0)[0].startswith(f"{m.intersections[0].id}:")


def test_no_gate_opens_inside_an_intersection_zone() -> None:
    """Mission 192 U-turns at (7, 2) (I06, arriving southbound) and reaches (7, 2) again eastbound at the end
    (I12): heading east mid-U-turn must not gate I12."""
    m = generate_mission(192, "van-1")
    i06 = next(it for it in m.intersections if it.id == "I06")
    i12 = next(it for it in m.intersections if it.id == "I12")
    assert i06.node == i12.node and str(i06.maneuver) == "ut"
    mon = RouteMonitor(parse_reference(json.dumps(to_geojson(m))))
    x, y = m.grid.xy(i06.node)
    mon.update(0.0, x, y + 60.0, -math.pi / 2)  # approaching I06 southbound, outside the zone
    assert mon.approaching(x, y + 60.0, -math.pi / 2, 80.0) is not None
    mon.update(1.0, x, y + 5.0, -math.pi / 2)  # in the zone
    assert mon.approaching(x - 6.0, y - 3.0, 0.0, 40.0) is None  # heading east mid-U-turn
    # leaving the zone the same kind of pose, eastbound west of the node, gates I12 as it should
    fresh = RouteMonitor(parse_reference(json.dumps(to_geojson(m))))
    fresh.update(0.0, x - 35.0, y, 0.0)
    got = fresh.approaching(x - 35.0, y, 0.0, 40.0)
    assert got is not None and got.id == "I12"
