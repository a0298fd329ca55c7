"""Missions: a delivery route on the city grid with its intersection reference table (pure).

A mission is exchanged as a GeoJSON FeatureCollection (RFC 7946, [lon, lat]):

* one ``LineString`` feature, the route centre-line, whose ``properties`` hold
  ``kind: "route"``, ``schema``, ``mission_id``, ``vehicle_id``, ``origin``
  (``{lon, lat}``), ``grid`` (``{nx, ny, block_m}``) and ``route_nodes`` (``[[i, j], ...]``);
* one ``Point`` feature per intersection with ``kind: "intersection"``, ``id``,
  ``node``, ``route_index``, ``maneuver`` (st/lt/rt/ut), ``eta_s`` and ``window_s``.

The route nodes are authoritative: :func:`from_geojson` rebuilds coordinates from
them and checks the transmitted geometry and maneuvers against them, so a mission
received over the network is either consistent or rejected with a ``ValueError``.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tod_common.geo import DEFAULT_ORIGIN, GeoOrigin
from tod_common.maneuver import Maneuver
from tod_operator_sim.grid import GridSpec, Node, direction, edge_key, maneuver_at
from tod_operator_sim.planner import PathGeometry, SpeedPlan, build_reference_path
from tod_proto.limits import MISSION_MAX_FEATURES, MISSION_MAX_ROUTE_POINTS

SCHEMA = "tod-mission/1"
MAX_FEATURES = MISSION_MAX_FEATURES
MAX_ROUTE_NODES = MISSION_MAX_ROUTE_POINTS  # one route coordinate per node
#: Tolerance between transmitted coordinates and the ones implied by the route nodes.
COORD_TOLERANCE_M = 1.0

VEHICLE_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
MISSION_ID_RE = re.compile(r"^[A-Za-z0-9_.:-]{1,128}$")
INTERSECTION_ID_RE = re.compile(r"^I[0-9]{2,5}$")

#: The operator centre's driving envelope: the fastest and the slowest plan its drivers follow (the extremes
#: of the driver profiles of :mod:`tod_operator_sim.driver`; a test keeps them covering every profile).
FLEET_FAST = SpeedPlan(cruise_mps=50.0 / 3.6, turn_mps=21.0 / 3.6, uturn_mps=9.0 / 3.6, decel_mps2=2.8,
                       accel_mps2=2.4)
FLEET_SLOW = SpeedPlan(cruise_mps=30.0 / 3.6, turn_mps=10.0 / 3.6, uturn_mps=5.0 / 3.6, decel_mps2=1.2,
                       accel_mps2=0.7)
#: A time window spans the envelope's arrivals widened by this fraction (reaction times, imperfect speed
#: control) and is never narrower than MIN_WINDOW_S on either side.
WINDOW_MARGIN = 0.15
MIN_WINDOW_S = 20.0


@dataclass(frozen=True, slots=True)
class Intersection:
    id: str
    node: Node
    x: float
    y: float
    maneuver: Maneuver
    eta_s: float
    window_s: float
    route_index: int  # position of ``node`` in ``Mission.route_nodes``


@dataclass(frozen=True, slots=True)
class Mission:
    mission_id: str
    vehicle_id: str
    origin: GeoOrigin
    grid: GridSpec
    route_nodes: tuple[Node, ...]
    route: tuple[tuple[float, float], ...]  # centre-line polyline, local ENU metres
    intersections: tuple[Intersection, ...]

    def intersection(self, intersection_id: str) -> Intersection:
        for it in self.intersections:
            if it.id == intersection_id:
                return it
        raise KeyError(intersection_id)

    def intersection_at_index(self, route_index: int) -> Intersection | None:
        for it in self.intersections:
            if it.route_index == route_index:
                return it
        return None


def intersection_id(k: int) -> str:
    return f"I{k:02d}"


def build_mission(
    mission_id: str,
    vehicle_id: str,
    route_nodes: Sequence[Node],
    grid: GridSpec | None = None,
    origin: GeoOrigin = DEFAULT_ORIGIN,
) -> Mission:
    """A mission along ``route_nodes`` with every interior node as an intersection.

    Each intersection's time window spans the arrival of the fleet's fastest and slowest plausible
    driver (:data:`FLEET_FAST`, :data:`FLEET_SLOW`, a vehicle starting at rest), widened by
    :data:`WINDOW_MARGIN`: ``eta_s`` is its centre and ``window_s`` its half-width (at least
    :data:`MIN_WINDOW_S`).
    """
    grid = grid or GridSpec()
    nodes = tuple(route_nodes)
    _check_route(grid, nodes)
    geometry = PathGeometry()
    fast = build_reference_path(grid, nodes, FLEET_FAST, geometry)
    slow = build_reference_path(grid, nodes, FLEET_SLOW, geometry)
    its: list[Intersection] = []
    for k in range(1, len(nodes) - 1):
        lo = (1.0 - WINDOW_MARGIN) * fast.travel_time_to(fast.node_s[k])
        hi = (1.0 + WINDOW_MARGIN) * slow.travel_time_to(slow.node_s[k])
        eta, half = 0.5 * (lo + hi), max(MIN_WINDOW_S, 0.5 * (hi - lo))
        x, y = grid.xy(nodes[k])
        its.append(
            Intersection(
                id=intersection_id(k),
                node=nodes[k],
                x=x,
                y=y,
                maneuver=maneuver_at(nodes[k - 1], nodes[k], nodes[k + 1]),
                eta_s=round(eta, 1),
                window_s=round(half, 1),
                route_index=k,
            )
        )
    return Mission(
        mission_id=_check_id(mission_id, MISSION_ID_RE, "mission_id"),
        vehicle_id=_check_id(vehicle_id, VEHICLE_ID_RE, "vehicle_id"),
        origin=origin,
        grid=grid,
        route_nodes=nodes,
        route=tuple(grid.xy(n) for n in nodes),
        intersections=tuple(its),
    )


def _check_route(grid: GridSpec, nodes: Sequence[Node]) -> None:
    if len(nodes) < 2:
        raise ValueError("route needs at least 2 nodes")
    if len(nodes) > MAX_ROUTE_NODES:
        raise ValueError(f"route has more than {MAX_ROUTE_NODES} nodes")
    for k, n in enumerate(nodes):
        if not grid.contains(n):
            raise ValueError(f"route node {k} {list(n)} is outside the {grid.nx}x{grid.ny} grid")
    for k in range(len(nodes) - 1):
        if not grid.is_edge(nodes[k], nodes[k + 1]):
            raise ValueError(f"route nodes {k} and {k + 1} ({list(nodes[k])} -> {list(nodes[k + 1])}) are not adjacent")


def _check_id(v: object, rx: re.Pattern[str], name: str) -> str:
    if not isinstance(v, str) or not rx.fullmatch(v):
        raise ValueError(f"{name} must match {rx.pattern}, got {v!r:.80}")
    return v


# --------------------------------------------------------------------------- generator

_MIX = (Maneuver.STRAIGHT, Maneuver.LEFT, Maneuver.RIGHT)
_MIX_P = (0.4, 0.3, 0.3)


def generate_mission(
    seed: int,
    vehicle_id: str = "veh-1",
    grid: GridSpec | None = None,
    origin: GeoOrigin = DEFAULT_ORIGIN,
    n_intersections: int | None = None,
    mission_id: str | None = None,
) -> Mission:
    """A deterministic delivery route for ``seed``.

    8-12 intersections (unless ``n_intersections`` is given) with a mix of straight,
    left and right (at least two of each) and exactly one U-turn in the middle third;
    every street is used once, except the one driven back after the U-turn, and
    there are never three same-way turns in a row (that would circle a block). About
    1.1-1.6 km, i.e. 2.5-4 minutes at city speeds.
    """
    grid = grid or GridSpec()
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError("seed must be a non-negative integer")
    rng = np.random.default_rng(seed)
    n_int = int(rng.integers(8, 13)) if n_intersections is None else n_intersections
    if not 4 <= n_int <= 200:
        raise ValueError("n_intersections must be in [4, 200]")
    for _attempt in range(10_000):
        nodes = _random_route(grid, rng, n_int)
        if nodes is not None:
            return build_mission(mission_id or f"mission-{seed:04d}", vehicle_id, nodes, grid, origin)
    raise ValueError("could not generate a route on this grid; use a larger grid")


def _random_route(grid: GridSpec, rng: np.random.Generator, n_int: int) -> list[Node] | None:
    start: Node = (int(rng.integers(0, grid.nx)), int(rng.integers(0, grid.ny)))
    first = grid.neighbours(start)
    nxt = first[int(rng.integers(0, len(first)))]
    nodes = [start, nxt]
    used = {edge_key(start, nxt)}
    lo = max(1, n_int // 3)
    u_at = int(rng.integers(lo, max(lo + 1, n_int - n_int // 3)))  # 0-based intersection
    mans: list[Maneuver] = []
    for k in range(n_int):
        prev, cur = nodes[-2], nodes[-1]
        d = direction(prev, cur)
        if k == u_at:
            choice = [Maneuver.UTURN]
        else:
            order = rng.choice(3, size=3, replace=False, p=_MIX_P)
            choice = [_MIX[int(i)] for i in order]
        step: Node | None = None
        for m in choice:
            if m is Maneuver.UTURN:
                cand: Node = prev
            elif m is Maneuver.STRAIGHT:
                cand = (cur[0] + d[0], cur[1] + d[1])
            elif m is Maneuver.LEFT:
                cand = (cur[0] - d[1], cur[1] + d[0])
            else:
                cand = (cur[0] + d[1], cur[1] - d[0])
            if not grid.contains(cand):
                continue
            if m is not Maneuver.UTURN and edge_key(cur, cand) in used:
                continue
            if m in (Maneuver.LEFT, Maneuver.RIGHT) and mans[-2:] == [m, m]:
                continue  # three same-way turns in a row just circle a block
            step = cand
            mans.append(m)
            break
        if step is None:
            return None
        used.add(edge_key(cur, step))
        nodes.append(step)
    counts = {m: mans.count(m) for m in Maneuver}
    if min(counts[Maneuver.STRAIGHT], counts[Maneuver.LEFT], counts[Maneuver.RIGHT]) < 2:
        return None
    return nodes


# --------------------------------------------------------------------------- GeoJSON


def _r(v: float) -> float:
    return round(v, 8)


def to_geojson(mission: Mission) -> dict[str, Any]:
    o = mission.origin
    coords = [list(map(_r, o.to_lonlat(x, y))) for x, y in mission.route]
    route_feature = {
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": coords},
        "properties": {
            "kind": "route",
            "schema": SCHEMA,
            "mission_id": mission.mission_id,
            "vehicle_id": mission.vehicle_id,
            "origin": {"lon": o.lon, "lat": o.lat},
            "grid": {"nx": mission.grid.nx, "ny": mission.grid.ny, "block_m": mission.grid.block_m},
            "route_nodes": [list(n) for n in mission.route_nodes],
        },
    }
    feats: list[dict[str, Any]] = [route_feature]
    for it in mission.intersections:
        feats.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": list(map(_r, o.to_lonlat(it.x, it.y)))},
                "properties": {
                    "kind": "intersection",
                    "id": it.id,
                    "node": list(it.node),
                    "route_index": it.route_index,
                    "maneuver": it.maneuver.value,
                    "eta_s": it.eta_s,
                    "window_s": it.window_s,
                },
            }
        )
    return {
        "type": "FeatureCollection",
        "properties": {"mission_id": mission.mission_id, "vehicle_id": mission.vehicle_id},
        "features": feats,
    }


def _get(d: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise ValueError(f"{where}: missing field {key!r}")
    return d[key]


def _obj(v: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise ValueError(f"{where} must be an object")
    return v


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"{where} must be a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise ValueError(f"{where} must be finite, got {v!r}")
    return f


def _int(v: Any, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{where} must be an integer")
    return v


def _lonlat(v: Any, where: str) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) not in (2, 3):
        raise ValueError(f"{where} must be a [lon, lat] position")
    lon, lat = _num(v[0], f"{where} longitude"), _num(v[1], f"{where} latitude")
    if not -180.0 <= lon <= 180.0:
        raise ValueError(f"{where}: longitude {lon} out of range [-180, 180]")
    if not -90.0 <= lat <= 90.0:
        raise ValueError(f"{where}: latitude {lat} out of range [-90, 90]")
    return lon, lat


def _node(v: Any, where: str) -> Node:
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise ValueError(f"{where} must be an [i, j] node")
    return (_int(v[0], f"{where}[0]"), _int(v[1], f"{where}[1]"))


def from_geojson(doc: Any) -> Mission:
    """Parse and validate a mission FeatureCollection; ``ValueError`` if malformed."""
    d = _obj(doc, "mission")
    if d.get("type") != "FeatureCollection":
        raise ValueError("mission: type must be 'FeatureCollection'")
    feats = _get(d, "features", "mission")
    if not isinstance(feats, list):
        raise ValueError("mission: features must be a list")
    if len(feats) > MAX_FEATURES:
        raise ValueError(f"mission: too many features ({len(feats)} > {MAX_FEATURES})")
    routes: list[Mapping[str, Any]] = []
    points: list[tuple[int, Mapping[str, Any]]] = []
    for k, f in enumerate(feats):
        fo = _obj(f, f"feature {k}")
        if fo.get("type") != "Feature":
            raise ValueError(f"feature {k}: type must be 'Feature'")
        geom = _obj(_get(fo, "geometry", f"feature {k}"), f"feature {k} geometry")
        gt = geom.get("type")
        if gt == "LineString":
            routes.append(fo)
        elif gt == "Point":
            points.append((k, fo))
        else:
            raise ValueError(f"feature {k}: geometry type must be LineString or Point, got {gt!r}")
    if len(routes) != 1:
        raise ValueError(f"mission: expected exactly one LineString route, got {len(routes)}")

    rf = routes[0]
    rp = _obj(_get(rf, "properties", "route feature"), "route properties")
    schema = rp.get("schema", SCHEMA)
    if schema != SCHEMA:
        raise ValueError(f"route properties: unsupported schema {schema!r} (expected {SCHEMA!r})")
    mission_id = _check_id(_get(rp, "mission_id", "route properties"), MISSION_ID_RE, "mission_id")
    vehicle_id = _check_id(_get(rp, "vehicle_id", "route properties"), VEHICLE_ID_RE, "vehicle_id")
    og = _obj(_get(rp, "origin", "route properties"), "origin")
    olon, olat = _lonlat([_get(og, "lon", "origin"), _get(og, "lat", "origin")], "origin")
    if abs(olat) > 85.0:
        raise ValueError("origin: latitude beyond +-85 degrees is not supported")
    origin = GeoOrigin(lon=olon, lat=olat)
    gd = _obj(_get(rp, "grid", "route properties"), "grid")
    grid = GridSpec(
        nx=_int(_get(gd, "nx", "grid"), "grid nx"),
        ny=_int(_get(gd, "ny", "grid"), "grid ny"),
        block_m=_num(_get(gd, "block_m", "grid"), "grid block_m"),
    )
    raw_nodes = _get(rp, "route_nodes", "route properties")
    if not isinstance(raw_nodes, list):
        raise ValueError("route_nodes must be a list")
    if len(raw_nodes) > MAX_ROUTE_NODES:
        raise ValueError(f"route_nodes: more than {MAX_ROUTE_NODES} nodes")
    nodes = tuple(_node(n, f"route_nodes[{k}]") for k, n in enumerate(raw_nodes))
    _check_route(grid, nodes)

    coords = _obj(rf["geometry"], "route geometry").get("coordinates")
    if not isinstance(coords, list):
        raise ValueError("route geometry: coordinates must be a list")
    if len(coords) != len(nodes):
        raise ValueError(f"route geometry: {len(coords)} positions but {len(nodes)} route nodes")
    for k, (c, n) in enumerate(zip(coords, nodes, strict=True)):
        _near(origin, _lonlat(c, f"route position {k}"), grid.xy(n), f"route position {k}")

    its: list[Intersection] = []
    seen: set[str] = set()
    last_index = 0
    last_eta = -math.inf
    for k, f in points:
        where = f"feature {k}"
        p = _obj(_get(f, "properties", where), f"{where} properties")
        iid = _get(p, "id", where)
        if not isinstance(iid, str) or not INTERSECTION_ID_RE.fullmatch(iid):
            raise ValueError(f"{where}: id must match {INTERSECTION_ID_RE.pattern}, got {iid!r:.40}")
        where = f"intersection {iid}"
        if iid in seen:
            raise ValueError(f"{where}: duplicate id")
        seen.add(iid)
        node = _node(_get(p, "node", where), f"{where} node")
        ri = _int(_get(p, "route_index", where), f"{where} route_index")
        if not 0 < ri < len(nodes) - 1:
            raise ValueError(f"{where}: route_index {ri} is not an interior route position")
        if ri <= last_index:
            raise ValueError(f"{where}: intersections must be in route order")
        last_index = ri
        if nodes[ri] != node:
            raise ValueError(f"{where}: node {list(node)} is not route node {ri} {list(nodes[ri])}")
        raw_m = _get(p, "maneuver", where)
        try:
            man = Maneuver(raw_m)
        except ValueError:
            raise ValueError(f"{where}: maneuver must be one of st, lt, rt, ut, got {raw_m!r:.20}") from None
        geo_m = maneuver_at(nodes[ri - 1], nodes[ri], nodes[ri + 1])
        if man is not geo_m:
            raise ValueError(f"{where}: maneuver {man.value!r} contradicts the route ({geo_m.value!r})")
        eta = _num(_get(p, "eta_s", where), f"{where} eta_s")
        win = _num(_get(p, "window_s", where), f"{where} window_s")
        if eta < 0.0 or eta > 1e6:
            raise ValueError(f"{where}: eta_s must be in [0, 1e6]")
        if eta < last_eta:
            raise ValueError(f"{where}: eta_s decreases along the route")
        last_eta = eta
        if not 0.0 < win <= 1e6:
            raise ValueError(f"{where}: window_s must be in (0, 1e6]")
        x, y = grid.xy(node)
        _near(origin, _lonlat(_obj(f["geometry"], where).get("coordinates"), where), (x, y), where)
        its.append(Intersection(iid, node, x, y, man, eta, win, ri))
    return Mission(
        mission_id=mission_id,
        vehicle_id=vehicle_id,
        origin=origin,
        grid=grid,
        route_nodes=nodes,
        route=tuple(grid.xy(n) for n in nodes),
        intersections=tuple(its),
    )


def _near(origin: GeoOrigin, lonlat: tuple[float, float], xy: tuple[float, float], where: str) -> None:
    x, y = origin.to_xy(*lonlat)
    err = math.hypot(x - xy[0], y - xy[1])
    if not err <= COORD_TOLERANCE_M:
        raise ValueError(f"{where}: position is {err:.1f} m away from its grid node (tolerance {COORD_TOLERANCE_M} m)")


def route_edges(mission: Mission) -> list[tuple[Node, Node]]:
    """The mission's street segments in driving order (canonical form)."""
    n = mission.route_nodes
    return [edge_key(a, b) for a, b in itertools.pairwise(n)]
