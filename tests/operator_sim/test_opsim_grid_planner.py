"""Grid helpers, route search with closures, and reference-path geometry."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from tod_common.maneuver import Maneuver
from tod_operator_sim.grid import GridSpec, edge_key, maneuver_at
from tod_operator_sim.planner import (
    PathGeometry,
    PlanningError,
    build_reference_path,
    rejoin_route,
    shortest_path,
    start_pose,
)

G = GridSpec(8, 8, 120.0)


def test_grid_basics() -> None:
    assert G.xy((3, 2)) == (360.0, 240.0)
    assert sorted(G.neighbours((0, 0))) == [(0, 1), (1, 0)]
    assert len(G.neighbours((3, 3))) == 4
    assert len(G.edges()) == 2 * 8 * 7
    assert G.nearest_node(365.0, 170.0) == (3, 1)
    assert G.nearest_node(-500.0, 5000.0) == (0, 7)
    with pytest.raises(ValueError):
        GridSpec(1, 8, 120.0)
    with pytest.raises(ValueError):
        GridSpec(8, 8, float("nan"))


def test_maneuver_at_and_heading_to() -> None:
    assert maneuver_at((0, 0), (1, 0), (2, 0)) is Maneuver.STRAIGHT
    assert maneuver_at((0, 0), (1, 0), (1, 1)) is Maneuver.LEFT  # east then north
    assert maneuver_at((0, 0), (1, 0), (1, -1)) is Maneuver.RIGHT
    assert maneuver_at((0, 0), (1, 0), (0, 0)) is Maneuver.UTURN
    # heading north on the street x=240 between nodes (2,1) and (2,2)
    assert G.heading_to(242.0, 170.0, math.pi / 2) == ((2, 1), (2, 2))
    # 10 m before node (2,2): already committed to it, so the node after it is next
    assert G.heading_to(242.0, 230.0, math.pi / 2) == ((2, 2), (2, 3))
    assert G.heading_to(300.0, 118.0, math.pi) == ((3, 1), (2, 1))


def test_shortest_path_respects_closures_and_avoids_uturns() -> None:
    p = shortest_path(G, (1, 1), (4, 1), prev=(0, 1))
    assert p == [(1, 1), (2, 1), (3, 1), (4, 1)]
    closed = [((2, 1), (3, 1))]
    p = shortest_path(G, (1, 1), (4, 1), prev=(0, 1), closed=closed)
    assert p is not None and p[0] == (1, 1) and p[-1] == (4, 1)
    used = {edge_key(a, b) for a, b in itertools.pairwise(p)}
    assert edge_key((2, 1), (3, 1)) not in used
    # going back west from (1,1) entered from the west would need a U-turn: not taken
    p = shortest_path(G, (1, 1), (0, 1), prev=(0, 1))
    assert p is not None and len(p) > 2 and p[1] != (0, 1)
    # dead end: U-turn allowed because nothing else works
    tiny = GridSpec(2, 2, 120.0)
    p = shortest_path(tiny, (1, 0), (0, 0), prev=(0, 0), closed=[((1, 0), (1, 1))])
    assert p == [(1, 0), (0, 0)]
    # unreachable
    assert shortest_path(tiny, (0, 0), (1, 1), closed=[((0, 0), (1, 0)), ((0, 0), (0, 1))]) is None


def test_rejoin_route_detours_around_closure() -> None:
    route = [(0, 2), (1, 2), (2, 2), (3, 2), (4, 2), (4, 3)]
    nodes, idx = rejoin_route(G, (0, 2), (1, 2), route, 2, closed=[((1, 2), (2, 2))])
    assert nodes[0] == (1, 2) and nodes[-1] == (4, 3)
    pairs = {edge_key(a, b) for a, b in itertools.pairwise(nodes)}
    assert edge_key((1, 2), (2, 2)) not in pairs
    # rejoins at route node 2 (the first reachable remaining one) and then follows the route
    k = idx.index(2)
    assert nodes[k:] == route[2:]
    assert idx[k:] == [2, 3, 4, 5]
    assert all(i is None for i in idx[:k])
    # no U-turn anywhere in the detour
    for a, b, c in zip(nodes, nodes[1:], nodes[2:], strict=False):
        assert maneuver_at(a, b, c) is not Maneuver.UTURN
    with pytest.raises(PlanningError):
        tiny = GridSpec(2, 2, 120.0)
        rejoin_route(tiny, None, (0, 0), [(0, 0), (1, 0), (1, 1)], 1, [((0, 0), (1, 0)), ((0, 0), (0, 1))])


def _dist_to_segment(px: float, py: float, a: tuple[float, float], b: tuple[float, float]) -> float:
    ax, ay = a
    bx, by = b
    den = (bx - ax) ** 2 + (by - ay) ** 2
    t = max(0.0, min(1.0, ((px - ax) * (bx - ax) + (py - ay) * (by - ay)) / den))
    return math.hypot(px - ax - t * (bx - ax), py - ay - t * (by - ay))


def test_reference_path_keeps_right_lane_and_uses_corner_arcs() -> None:
    g = PathGeometry()
    nodes = [(1, 1), (2, 1), (2, 2), (1, 2), (1, 3)]  # east, left (north), left (west), right (north)
    path = build_reference_path(G, nodes, geometry=g)
    assert path.maneuvers == (None, Maneuver.LEFT, Maneuver.LEFT, Maneuver.RIGHT, None)
    x0, y0, h0 = start_pose(G, nodes)
    assert (x0, y0, h0) == (120.0, 118.0, 0.0)  # 2 m right of the eastbound centre-line
    straight = path.curvature == 0.0
    # on the straights the path is exactly lane_offset right of the street it is on
    for i in np.flatnonzero(straight)[::7]:
        h = float(path.heading[i])
        px, py = float(path.x[i]), float(path.y[i])
        d = min(_dist_to_segment(px, py, G.xy(a), G.xy(b)) for a, b in itertools.pairwise(nodes))
        assert d == pytest.approx(g.lane_offset_m, abs=1e-6)
        # right of the centre-line: the centre-line lies to the left (+90 deg) of travel
        cx, cy = px - g.lane_offset_m * math.sin(h), py + g.lane_offset_m * math.cos(h)
        assert min(_dist_to_segment(cx, cy, G.xy(a), G.xy(b)) for a, b in itertools.pairwise(nodes)) == pytest.approx(
            0.0, abs=1e-6
        )
    # corners are arcs of the turn radius: constant |curvature| 1/R, 90 deg each
    turning = ~straight
    assert np.allclose(np.abs(path.curvature[turning]), 1.0 / g.turn_radius_m)
    left = path.curvature > 0
    assert path.s[left].max() - path.s[left].min() == pytest.approx(
        2 * g.turn_radius_m * math.pi / 2 + (120 - 2 * (g.turn_radius_m - g.lane_offset_m)), abs=1.0
    )
    # continuity: no jumps, heading consistent with the direction of travel
    step = np.hypot(np.diff(path.x), np.diff(path.y))
    assert step.max() <= g.ds_m + 1e-9
    # the path ends level with the last node, on its right lane (heading north: x = +2)
    assert (path.x[-1], path.y[-1]) == pytest.approx((122.0, 360.0))
    assert path.v_target[-1] == 0.0 and path.v_target[0] == 0.0


def test_uturn_is_a_tight_loop_at_the_node_and_speed_plan() -> None:
    g = PathGeometry()
    nodes = [(1, 1), (2, 1), (1, 1)]
    path = build_reference_path(G, nodes)
    assert path.maneuvers[1] is Maneuver.UTURN
    loop = path.curvature > 0
    assert np.allclose(path.curvature[loop], 1.0 / g.uturn_radius_m)
    assert 5.0 <= g.uturn_radius_m <= 6.5
    # the loop is centred on the node and stays within the intersection
    cx, cy = G.xy((2, 1))
    r = np.hypot(path.x[loop] - cx, path.y[loop] - cy)
    assert np.allclose(r, g.uturn_radius_m, atol=1e-6)
    # net heading change 180 deg, comes back on the opposite (westbound) lane y = 122
    assert path.y[-1] == pytest.approx(122.0)
    assert path.heading[-1] == pytest.approx(math.pi)
    # speeds: U-turn slow, cruise on the straights, deceleration within comfort
    assert path.v_target[loop].max() <= 8.0 / 3.6 + 1e-9
    assert path.v_target.max() == pytest.approx(35.0 / 3.6)
    v, s = path.v_target, path.s
    dec = -(v[1:] ** 2 - v[:-1] ** 2) / (2 * np.diff(s))
    assert dec.max() <= 2.0 + 1e-6


def test_turn_speed_and_projection() -> None:
    path = build_reference_path(G, [(1, 1), (2, 1), (2, 2)])
    arc = path.curvature != 0
    assert 12 / 3.6 <= path.v_target[arc].max() <= 18 / 3.6
    pr = path.project(180.0, 121.0)
    assert pr.cte == pytest.approx(3.0)  # 3 m left of the lane at y=118
    assert pr.s == pytest.approx(60.0)  # s is measured from the start (120, 118)
    assert path.project(180.0, 115.0).cte == pytest.approx(-3.0)


def test_rejoin_prefers_a_short_way_back_over_a_loop_to_an_earlier_node() -> None:
    """The demo's closure: the street out of I04 is closed; rejoining at I05 would need a loop
    through I06..I08 and back, so the detour rejoins at I06 and follows the route from there."""
    from tod_operator_sim.mission import generate_mission
    from tod_operator_sim.planner import rejoin_route

    m = generate_mission(11, "van-1")
    it = m.intersection("I04")
    a, b = m.route_nodes[it.route_index], m.route_nodes[it.route_index + 1]
    nodes, idx = rejoin_route(m.grid, m.route_nodes[it.route_index - 1], a, m.route_nodes, it.route_index,
                              closed=[(a, b)])
    assert (a, b) not in itertools.pairwise(nodes)
    assert len(nodes) == len(set(nodes)), nodes  # no loop
    assert nodes[-1] == m.route_nodes[-1]
    assert idx[-1] == len(m.route_nodes) - 1


@pytest.mark.parametrize(("x", "y", "heading"), [(-20.0, 360.0, 0.0), (-2.0, 360.0, 0.1), (845.0, 360.0, math.pi),
                                                  (360.0, -10.0, math.pi / 2), (360.0, 850.0, -math.pi / 2)])
def test_heading_to_stays_inside_the_grid_at_its_edge(x: float, y: float, heading: float) -> None:
    g = GridSpec()
    prev, nxt = g.heading_to(x, y, heading)
    assert g.contains(prev) and g.contains(nxt) and g.is_edge(prev, nxt)
