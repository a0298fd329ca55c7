"""The intersection reference table E of a mission (pure).

Built from the public mission contract (a GeoJSON FeatureCollection, see
``proto/README.md``) so the detector depends on nothing but the wire: the route
LineString, its ``origin`` (local frame), and one Point per intersection with
``id``, ``maneuver``, ``eta_s``, ``window_s`` (and ``route_index``).

A mission is untrusted input of up to 2 MiB, so :func:`parse_reference` bounds
its complexity (features, route points, intersections, nesting depth, string
lengths; see the ``MAX_*`` constants) and its cost stays bounded and roughly
linear in the size of the text: every bound is checked before the work it
limits, and the intersections' route vertices are found by ``route_index``, by
an exact vertex match, or (bounded by the counts) by a nearest-vertex search. Anything outside the bounds
is a ``ValueError`` with a clear message (the shell counts it as ``malformed``).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from tod_common.geo import GeoOrigin
from tod_common.maneuver import Maneuver
from tod_proto.limits import MISSION_MAX_FEATURES, MISSION_MAX_INTERSECTIONS, MISSION_MAX_ROUTE_POINTS

#: The contract's complexity bounds, well above what the shipped missions and ``tod mission generate`` produce
#: (at most 202 route points and 200 intersections, nesting depth 6, strings under 40 characters) and far
#: below what 2 MiB of JSON could carry (~50,000 points): a route point is a grid node, so 2,000 of them
#: is a 240 km route of 120 m blocks.
MAX_TEXT_CHARS = 2 * 1024 * 1024  # the codec's MAX_MISSION_BYTES
MAX_FEATURES = MISSION_MAX_FEATURES  # features of any type (others than the route and the intersections are ignored)
MAX_ROUTE_POINTS = MISSION_MAX_ROUTE_POINTS
MAX_INTERSECTIONS = MISSION_MAX_INTERSECTIONS
MAX_DEPTH = 32  # JSON nesting (a mission needs 6)
MAX_STRING_CHARS = 1024  # any JSON string, keys included
MAX_TIME_S = 1e9  # eta_s and window_s (the codec's bound on t_sim)
MAX_ORIGIN_LAT = 85.0  # the local frame is equirectangular
#: Cell of the spatial index of intersections (m).
INDEX_CELL_M = 50.0

_BAD = "mission"


@dataclass(frozen=True, slots=True)
class RefIntersection:
    id: str
    x: float
    y: float
    lat: float
    lon: float
    maneuver: Maneuver
    eta_s: float
    window_s: float
    route_index: int  # vertex of the route polyline at this intersection
    approach_heading: float  # rad, direction of travel arriving along the route


def _route_index(it: RefIntersection) -> int:
    return it.route_index


def _cell(x: float, y: float) -> tuple[int, int]:
    return math.floor(x / INDEX_CELL_M), math.floor(y / INDEX_CELL_M)


def _box(x: float, y: float, r: float) -> tuple[tuple[int, int], tuple[int, int]]:
    """The index cells a disc of radius ``r`` at (x, y) may touch, widened by a rounding margin: ``hypot`` may round
    a distance just above ``r`` down to ``r`` (a point at 1e-42 m below the box's edge, ``r`` = 1, is at 1.0), and
    the scan it must equal keeps that point. Monotone in ``r`` (:meth:`Reference.near_pair` relies on it)."""
    m = r + (abs(x) + abs(y) + r) * 1e-12 + 1e-9
    return _cell(x - m, y - m), _cell(x + m, y + m)


@dataclass(frozen=True)
class Reference:
    mission_id: str
    origin: GeoOrigin
    route_xy: npt.NDArray[np.float64]  # (M, 2) route centre-line vertices
    intersections: tuple[RefIntersection, ...]  # in route order
    # derived once (map-matching runs on every telemetry sample)
    _seg_a: npt.NDArray[np.float64] = field(init=False, repr=False, compare=False)
    _seg_d: npt.NDArray[np.float64] = field(init=False, repr=False, compare=False)
    _seg_len2: npt.NDArray[np.float64] = field(init=False, repr=False, compare=False)
    _cum: npt.NDArray[np.float64] = field(init=False, repr=False, compare=False)
    _cells: dict[tuple[int, int], tuple[RefIntersection, ...]] = field(init=False, repr=False, compare=False)
    #: per segment j, ``_seg[6 j : 6 j + 6]`` = ax, ay, dx, dy, len2, cum (Python floats on indexing; 48 bytes)
    _seg: Sequence[float] = field(init=False, repr=False, compare=False)
    #: the largest coordinate magnitude of the route (the rounding margin of :class:`NearMatcher` scales with it)
    _scale: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        a = np.ascontiguousarray(self.route_xy[:-1])
        d = self.route_xy[1:] - a
        len2 = np.maximum((d * d).sum(axis=1), 1e-12)
        cells: dict[tuple[int, int], list[RefIntersection]] = defaultdict(list)
        for it in self.intersections:
            cells[_cell(it.x, it.y)].append(it)
        object.__setattr__(self, "_seg_a", a)
        object.__setattr__(self, "_seg_d", d)
        object.__setattr__(self, "_seg_len2", len2)
        object.__setattr__(self, "_cum", np.concatenate([[0.0], np.cumsum(np.sqrt(len2))]))
        object.__setattr__(self, "_cells", {k: tuple(v) for k, v in cells.items()})
        packed = np.column_stack([a, d, len2, self._cum[:-1]]).astype(np.float64).ravel()
        object.__setattr__(self, "_seg", packed.data)
        object.__setattr__(self, "_scale", float(np.abs(self.route_xy).max()) if self.route_xy.size else 0.0)

    @property
    def end_xy(self) -> tuple[float, float]:
        return float(self.route_xy[-1, 0]), float(self.route_xy[-1, 1])

    def match(self, x: float, y: float) -> tuple[float, float]:
        """Map-match a point to the route: (distance to the route, arc length of the match).

        The full search (an argmin over every segment); :class:`NearMatcher` gives the same answers from
        the segments near the previous match."""
        dist, t = self._distances(x, y)
        i = int(np.argmin(dist))
        return self._answer(dist, t, i)

    def _distances(self, x: float, y: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Distance from (x, y) to every segment and the segments' projection parameters."""
        a, d, len2 = self._seg_a, self._seg_d, self._seg_len2
        p = np.array([x, y])
        t = np.clip(((p - a) * d).sum(axis=1) / len2, 0.0, 1.0)
        proj = a + d * t[:, None]
        return np.hypot(*(proj - p).T), t

    def _answer(self, dist: npt.NDArray[np.float64], t: npt.NDArray[np.float64], i: int) -> tuple[float, float]:
        return float(dist[i]), float(self._cum[i] + t[i] * math.sqrt(self._seg_len2[i]))

    def near(self, x: float, y: float, radius_m: float) -> list[RefIntersection]:
        """The intersections within ``radius_m`` of (x, y), in route order (a spatial-index lookup)."""
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(radius_m)) or radius_m < 0:
            return []
        (i0, j0), (i1, j1) = _box(x, y, radius_m)
        cells = self._cells
        hypot = math.hypot
        if (i1 - i0 + 1) * (j1 - j0 + 1) > max(64, len(cells)):
            out = [it for it in self.intersections  # a huge radius: scan them all
                   if hypot(x - it.x, y - it.y) <= radius_m]
        else:
            out = []
            for i in range(i0, i1 + 1):
                for j in range(j0, j1 + 1):
                    cell = cells.get((i, j))
                    if cell is not None:
                        out += [it for it in cell if hypot(x - it.x, y - it.y) <= radius_m]
        if len(out) > 1:
            out.sort(key=_route_index)
        return out

    def near_pair(self, x: float, y: float, r_in: float, r_out: float
                  ) -> tuple[list[RefIntersection], list[RefIntersection]]:
        """``(self.near(x, y, r_in), self.near(x, y, r_out))`` for ``r_in <= r_out`` from one walk over the
        outer radius's cells (the route monitor asks both per sample). Each list is exactly :meth:`near`'s: the
        inner box's cells lie in the outer box (its bounds are the same roundings, monotone in the radius) and are
        visited in the same order, each distance is the same expression, the same stable sort; any case
        :meth:`near` would not walk cells for is left to it."""
        finite = math.isfinite(x) and math.isfinite(y) and math.isfinite(r_in) and math.isfinite(r_out)
        if not (finite and 0 <= r_in <= r_out):
            return self.near(x, y, r_in), self.near(x, y, r_out)
        (i0, j0), (i1, j1) = _box(x, y, r_out)
        (a0, b0), (a1, b1) = _box(x, y, r_in)
        cells = self._cells
        limit = max(64, len(cells))
        if (i1 - i0 + 1) * (j1 - j0 + 1) > limit or (a1 - a0 + 1) * (b1 - b0 + 1) > limit:
            return self.near(x, y, r_in), self.near(x, y, r_out)
        hypot = math.hypot
        inner: list[RefIntersection] = []
        outer: list[RefIntersection] = []
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                cell = cells.get((i, j))
                if cell is not None:
                    in_box = a0 <= i <= a1 and b0 <= j <= b1
                    for it in cell:
                        d = hypot(x - it.x, y - it.y)
                        if d <= r_out:
                            outer.append(it)
                        if in_box and d <= r_in:
                            inner.append(it)
        if len(inner) > 1:
            inner.sort(key=_route_index)
        if len(outer) > 1:
            outer.sort(key=_route_index)
        return inner, outer


#: :class:`NearMatcher`: segments kept as candidates after a full search, and how far (m) the vehicle may
#: move from that search's point before the next full search.
NEAR_CANDIDATES = 12
NEAR_RADIUS_M = 25.0
#: Coordinates beyond this (m, the local frame) always take the full search (the rounding margin holds below).
NEAR_MAX_COORD_M = 1e7


class NearMatcher:
    """Map matching near the previous match, with exactly the answers of :meth:`Reference.match`.

    A full search at a point p0 (the *anchor*) gives every segment's distance D0_j; the ``NEAR_CANDIDATES``
    nearest are kept, sorted, with the next distance as the bound of the rest. A segment's distance is
    1-Lipschitz in the point, so at p with r = |p - p0| every segment j has D_j(p) >= D0_j - r: the
    candidates are scanned in order of D0 until D0 - r exceeds the best distance found, and the answer is
    the full search's as long as the rest's bound minus r exceeds it too (with a rounding margin);
    otherwise, when p is farther than ``NEAR_RADIUS_M`` from the anchor or not finite, a full search
    re-anchors. Each candidate is computed with the full search's own float operations (the distance by
    libm's ``hypot``, the call ``np.hypot`` makes, through ``abs(complex)``), ties go to the lowest segment
    index as ``argmin`` does. Per vehicle state: ~13 (distance, index) pairs."""

    __slots__ = ("_cands", "_eps", "_rest", "_x0", "_y0", "full_searches", "near_searches", "ref")

    def __init__(self, ref: Reference) -> None:
        self.ref = ref
        self._x0 = math.nan
        self._y0 = math.nan
        self._cands: list[tuple[float, int]] = []
        self._rest = math.inf
        self._eps = 1e-6
        self.full_searches = 0
        self.near_searches = 0

    def match(self, x: float, y: float) -> tuple[float, float]:
        """(distance to the route, arc length of the match): :meth:`Reference.match`'s answer."""
        if not (abs(x) <= NEAR_MAX_COORD_M and abs(y) <= NEAR_MAX_COORD_M):  # NaN too
            return self.ref.match(x, y)
        r = math.hypot(x - self._x0, y - self._y0)
        if r <= NEAR_RADIUS_M:  # False for NaN: no anchor yet
            near = self._near(x, y, r)
            if near is not None:
                self.near_searches += 1
                return near
        return self._anchor(x, y)

    def _anchor(self, x: float, y: float) -> tuple[float, float]:
        ref = self.ref
        dist, t = ref._distances(x, y)
        i = int(np.argmin(dist))
        self.full_searches += 1
        n = len(dist)
        if n > NEAR_CANDIDATES:
            part = np.argpartition(dist, NEAR_CANDIDATES)
            keep = part[:NEAR_CANDIDATES]
            self._rest = float(dist[part[NEAR_CANDIDATES:]].min())
        else:
            keep = np.arange(n)
            self._rest = math.inf
        self._cands = sorted(zip(dist[keep].tolist(), keep.tolist(), strict=True))
        self._x0, self._y0 = x, y
        self._eps = 1e-6 + 1e-12 * (ref._scale + abs(x) + abs(y))
        return ref._answer(dist, t, i)

    def _near(self, x: float, y: float, r: float) -> tuple[float, float] | None:
        """The answer from the candidates, or None when they cannot prove it (the caller re-anchors)."""
        seg, eps = self.ref._seg, self._eps
        best = math.inf
        found: list[tuple[float, int, float]] = []  # distance, j, t
        for d0, j in self._cands:
            if d0 - r - eps > best:
                break
            b = 6 * j
            ax, ay, dx, dy, len2 = seg[b], seg[b + 1], seg[b + 2], seg[b + 3], seg[b + 4]
            t = ((x - ax) * dx + (y - ay) * dy) / len2  # the full search's operations, in its order
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            # the full search's distance: abs(complex) is libm's hypot(), the call np.hypot makes (bit for bit,
            # pinned by a test; math.hypot is not: it differs by an ulp in ~0.15 % of points)
            h = abs(complex((ax + dx * t) - x, (ay + dy * t) - y))
            found.append((h, j, t))
            if h < best:
                best = h
        if not found or not self._rest - r - eps > best:
            return None
        d, j, t = min(found)  # the smallest distance, ties to the lowest segment index (as argmin)
        return d, seg[6 * j + 5] + t * math.sqrt(seg[6 * j + 4])


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{where} must be a finite number")
    return float(v)


def _lonlat(v: Any, where: str) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) < 2:
        raise ValueError(f"{where} must be [lon, lat]")
    lon, lat = _num(v[0], f"{where}[0]"), _num(v[1], f"{where}[1]")
    if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
        raise ValueError(f"{where} is out of range")
    return lon, lat


def _check_shape(doc: Any) -> None:
    """Nesting depth and string lengths of the whole document (iterative: no recursion, linear)."""
    containers: list[Any] = [doc]
    depth = 0
    while containers:
        depth += 1
        if depth > MAX_DEPTH:
            raise ValueError(f"mission JSON is nested deeper than {MAX_DEPTH} levels")
        strings: list[str] = []
        below: list[Any] = []
        for c in containers:
            items: Iterable[Any]
            if type(c) is dict:
                strings.extend(c)
                items = c.values()
            elif type(c) is list:
                items = c
            else:
                continue
            for v in items:
                t = type(v)
                if t is str:
                    strings.append(v)
                elif t is list or t is dict:
                    below.append(v)
        if strings and max(map(len, strings)) > MAX_STRING_CHARS:
            raise ValueError(f"mission has a string longer than {MAX_STRING_CHARS} characters")
        containers = below


def _geometry_type(f: Any) -> Any:
    g = f.get("geometry") if isinstance(f, dict) else None
    return g.get("type") if isinstance(g, dict) else None


def _props(f: dict[str, Any], where: str) -> dict[str, Any]:
    p = f.get("properties")
    if p is None:
        return {}
    if not isinstance(p, dict):
        raise ValueError(f"{where}: properties must be an object")
    return p


def _loads(geojson_text: str) -> Any:
    if len(geojson_text) > MAX_TEXT_CHARS:
        raise ValueError(f"mission text is longer than {MAX_TEXT_CHARS} characters")
    try:
        return json.loads(geojson_text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"mission is not JSON: {exc.msg}") from None
    except RecursionError:
        raise ValueError(f"mission JSON is nested deeper than {MAX_DEPTH} levels") from None


def parse_reference(geojson_text: str) -> Reference:
    """Parse and validate a mission; ``ValueError`` with a clear message when malformed or over the bounds."""
    doc = _loads(geojson_text)
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise ValueError("mission is not a GeoJSON FeatureCollection")
    feats = doc.get("features")
    if not isinstance(feats, list) or not feats or len(feats) > MAX_FEATURES:
        raise ValueError(f"mission features must be a non-empty list of at most {MAX_FEATURES}")
    route = [f for f in feats if _geometry_type(f) == "LineString"]
    if len(route) != 1:
        raise ValueError("mission must have exactly one route LineString")
    points = [(n, f) for n, f in enumerate(feats) if _geometry_type(f) == "Point"]
    if len(points) > MAX_INTERSECTIONS:
        raise ValueError(f"mission has more than {MAX_INTERSECTIONS} intersections")
    coords = route[0]["geometry"].get("coordinates")
    if not isinstance(coords, list) or not 2 <= len(coords) <= MAX_ROUTE_POINTS:
        raise ValueError(f"route must have 2..{MAX_ROUTE_POINTS} coordinates")
    _check_shape(doc)  # after the counts: they are cheaper
    props = _props(route[0], "route")
    lonlat = np.array([_lonlat(c, f"route[{i}]") for i, c in enumerate(coords)], dtype=np.float64)
    o = props.get("origin")
    if isinstance(o, dict):
        origin = GeoOrigin(lon=_num(o.get("lon"), "origin.lon"), lat=_num(o.get("lat"), "origin.lat"))
    else:
        origin = GeoOrigin(lon=float(lonlat[0, 0]), lat=float(lonlat[0, 1]))
    if not (-180.0 <= origin.lon <= 180.0 and abs(origin.lat) <= MAX_ORIGIN_LAT):
        raise ValueError(f"origin is out of range (|lat| <= {MAX_ORIGIN_LAT:g}, |lon| <= 180)")
    route_xy = np.array([origin.to_xy(lon, lat) for lon, lat in lonlat.tolist()], dtype=np.float64)
    mid = props.get("mission_id") or _props(doc, "mission").get("mission_id") or ""
    mission_id = str(mid)[:128]
    vertex_of: dict[tuple[float, float], int] = {}
    rows: list[list[float]] = lonlat.tolist()
    for k in range(len(rows) - 1, -1, -1):  # the first vertex of a repeated point wins
        vertex_of[(rows[k][0], rows[k][1])] = k
    out: list[RefIntersection] = []
    for n, f in points:
        p = _props(f, f"intersection feature {n}")
        where = f"intersection feature {n}"
        iid = p.get("id")
        if not isinstance(iid, str) or not 1 <= len(iid) <= 64:
            raise ValueError(f"{where}: id must be a string of 1..64 characters")
        try:
            maneuver = Maneuver(str(p.get("maneuver")))
        except ValueError:
            raise ValueError(f"{where}: maneuver must be one of st, lt, rt, ut") from None
        lon, lat = _lonlat(f["geometry"].get("coordinates"), f"{where}.coordinates")
        x, y = origin.to_xy(lon, lat)
        eta, window = _num(p.get("eta_s"), f"{where}.eta_s"), _num(p.get("window_s"), f"{where}.window_s")
        if not (0.0 <= eta <= MAX_TIME_S and 0.0 <= window <= MAX_TIME_S):
            raise ValueError(f"{where}: eta_s and window_s must be in [0, {MAX_TIME_S:g}]")
        ri = p.get("route_index")
        if isinstance(ri, int) and not isinstance(ri, bool) and 1 <= ri < len(route_xy):
            k = ri
        elif (exact := vertex_of.get((lon, lat))) is not None:
            k = max(exact, 1)
        else:  # bounded: at most MAX_INTERSECTIONS x MAX_ROUTE_POINTS
            k = max(int(np.argmin(np.hypot(*(route_xy - np.array([x, y])).T))), 1)
        px, py = route_xy[k - 1]
        out.append(RefIntersection(iid, x, y, lat, lon, maneuver, eta, window, k,
                                   math.atan2(y - py, x - px)))
    out.sort(key=lambda r: r.route_index)
    return Reference(mission_id, origin, route_xy, tuple(out))

