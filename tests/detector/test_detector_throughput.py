"""The detector built for throughput (issue 9 item 2): each shortcut gives the answers of the plain path."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from tod_common.geo import GeoOrigin
from tod_detector.reference import NearMatcher, Reference, parse_reference
from tod_detector.route_monitor import RouteMonitor
from tod_operator_sim.mission import generate_mission, to_geojson


def _same(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Bit for bit (NaN equal to NaN)."""
    return all((u == v and math.copysign(1.0, u) == math.copysign(1.0, v)) or (math.isnan(u) and math.isnan(v))
               for u, v in zip(a, b, strict=True))


def _route(points: list[tuple[float, float]]) -> Reference:
    return Reference("m", GeoOrigin(lon=0.0, lat=0.0), np.array(points, dtype=np.float64), ())


coord = st.floats(-500.0, 500.0, allow_nan=False)
grid = st.integers(-4, 4).map(lambda k: 120.0 * k)
routes = st.one_of(
    st.lists(st.tuples(coord, coord), min_size=2, max_size=40),  # anything, loops and zero-length segments too
    st.lists(st.tuples(grid, grid), min_size=2, max_size=60),  # grid streets, often crossing themselves
)
steps = st.lists(st.tuples(st.floats(-30.0, 30.0), st.floats(-30.0, 30.0), st.booleans()), min_size=1, max_size=80)


@settings(max_examples=300, deadline=None)
@given(routes, st.tuples(coord, coord), steps)
def test_near_matching_is_the_full_search(points: list[tuple[float, float]], start: tuple[float, float],
                                          walk: list[tuple[float, float, bool]]) -> None:
    """A random walk (steps up to 30 m, some jumps anywhere) matched near the previous match gives the full
    search's distance and arc length bit for bit at every point."""
    ref = _route(points)
    near = NearMatcher(ref)
    x, y = start
    for dx, dy, jump in walk:
        x, y = (dx * 17.0, dy * 17.0) if jump else (x + dx, y + dy)
        assert _same(near.match(x, y), ref.match(x, y)), (x, y)


def test_near_matching_on_points_exactly_on_vertices_and_ties() -> None:
    """Points on vertices and on the mid-line between two parallel passes of a route (exact ties) get the full
    search's answer, the lowest segment first like argmin; non-finite points too."""
    ref = _route([(0.0, 0.0), (100.0, 0.0), (100.0, 20.0), (0.0, 20.0), (0.0, 0.0), (100.0, 0.0)])
    near = NearMatcher(ref)
    pts = [(float(x), 10.0) for x in range(0, 101, 5)] + [tuple(p) for p in ref.route_xy.tolist()]
    pts += [(50.0, 0.0), (50.0, 1e-9), (math.nan, 0.0), (math.inf, 1.0), (1e12, 0.0), (50.0, 10.0)]
    with np.errstate(invalid="ignore", over="ignore"):  # the full search on inf (never finite wire values)
        for x, y in pts:
            assert _same(near.match(x, y), ref.match(x, y)), (x, y)
    assert near.near_searches > 0 and near.full_searches > 0


def test_near_matching_on_shipped_missions_driven_along_the_route() -> None:
    """Every generated mission driven along its route at 1 m steps with a lateral offset, and off route:
    the same answers, with most samples served without a full search."""
    for seed in (1, 111, 192, 7, 8):
        m = generate_mission(seed, "van-1")
        ref = parse_reference(json.dumps(to_geojson(m)))
        near = NearMatcher(ref)
        xy = ref.route_xy
        for (xa, ya), (xb, yb) in zip(xy[:-1].tolist(), xy[1:].tolist(), strict=True):
            n = max(1, round(math.hypot(xb - xa, yb - ya)))
            for k in range(n):
                x, y = xa + (xb - xa) * k / n + 1.7, ya + (yb - ya) * k / n - 0.9
                assert _same(near.match(x, y), ref.match(x, y)), (seed, x, y)
        assert near.full_searches * 5 < near.near_searches, (near.full_searches, near.near_searches)


class _FullSearch:
    def __init__(self, ref: Reference) -> None:
        self.match = ref.match


def test_route_monitor_with_near_matching_is_the_monitor_with_the_full_search() -> None:
    """The route monitor (which matches near the previous match) ends every sample in the state the full
    search gives it: progress, corridor, excursions, their maximum distance, over a drive with detours."""
    m = generate_mission(111, "van-1")
    ref = parse_reference(json.dumps(to_geojson(m)))
    mon, full = RouteMonitor(ref), RouteMonitor(ref)
    full._matcher = _FullSearch(ref)  # type: ignore[assignment]
    rng = np.random.default_rng(3)
    t = 0.0
    xy = ref.route_xy.tolist()
    for n, ((xa, ya), (xb, yb)) in enumerate(itertools.pairwise(xy)):
        off = (45.0 + 20.0 * rng.standard_normal(), 45.0) if n % 4 == 2 else (0.0, 0.0)
        for k in range(20):
            x, y = xa + (xb - xa) * k / 20 + off[0], ya + (yb - ya) * k / 20 + off[1]
            h = math.atan2(yb - ya, xb - xa)
            assert mon.update(t, x, y, h) == full.update(t, x, y, h)
            assert (mon.progress_m, mon.off_route, mon.excursions, mon.max_off_m) == \
                (full.progress_m, full.off_route, full.excursions, full.max_off_m)
            t += 0.1
    assert mon.excursions > 0 and mon.progress_m > 0.5 * float(ref._cum[-1])
