"""The intersection reference table E of a mission (pure).

Built from the public mission contract (a GeoJSON FeatureCollection, see
``proto/README.md``) so the detector depends on nothing but the wire: the route
LineString, its ``origin`` (local frame), and one Point per intersection with
``id``, ``maneuver``, ``eta_s``, ``window_s``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from tod_common.geo import GeoOrigin
from tod_common.maneuver import Maneuver

MAX_FEATURES = 10_000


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


@dataclass(frozen=True)
class Reference:
    mission_id: str
    origin: GeoOrigin
    route_xy: npt.NDArray[np.float64]  # (M, 2) route centre-line vertices
    intersections: tuple[RefIntersection, ...]  # in route order

    @property
    def end_xy(self) -> tuple[float, float]:
        return float(self.route_xy[-1, 0]), float(self.route_xy[-1, 1])

    def match(self, x: float, y: float) -> tuple[float, float]:
        """Map-match a point to the route: (distance to the route, arc length of the match)."""
        a, b = self.route_xy[:-1], self.route_xy[1:]
        d = b - a
        seg_len2 = np.maximum((d * d).sum(axis=1), 1e-12)
        p = np.array([x, y])
        t = np.clip(((p - a) * d).sum(axis=1) / seg_len2, 0.0, 1.0)
        proj = a + d * t[:, None]
        dist = np.hypot(*(proj - p).T)
        i = int(np.argmin(dist))
        cum = np.concatenate([[0.0], np.cumsum(np.sqrt(seg_len2))])
        return float(dist[i]), float(cum[i] + t[i] * math.sqrt(seg_len2[i]))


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


def parse_reference(geojson_text: str) -> Reference:
    """Parse and validate a mission; ``ValueError`` with a clear message when malformed."""
    try:
        doc = json.loads(geojson_text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"mission is not JSON: {exc.msg}") from None
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise ValueError("mission is not a GeoJSON FeatureCollection")
    feats = doc.get("features")
    if not isinstance(feats, list) or not feats or len(feats) > MAX_FEATURES:
        raise ValueError("mission features must be a non-empty list of at most 10000")
    route = [f for f in feats if isinstance(f, dict) and (f.get("geometry") or {}).get("type") == "LineString"]
    if len(route) != 1:
        raise ValueError("mission must have exactly one route LineString")
    props = route[0].get("properties") or {}
    coords = route[0]["geometry"].get("coordinates")
    if not isinstance(coords, list) or not 2 <= len(coords) <= MAX_FEATURES:
        raise ValueError("route must have 2..10000 coordinates")
    lonlat = [_lonlat(c, f"route[{i}]") for i, c in enumerate(coords)]
    o = props.get("origin")
    if isinstance(o, dict):
        origin = GeoOrigin(lon=_num(o.get("lon"), "origin.lon"), lat=_num(o.get("lat"), "origin.lat"))
    else:
        origin = GeoOrigin(lon=lonlat[0][0], lat=lonlat[0][1])
    route_xy = np.array([origin.to_xy(lon, lat) for lon, lat in lonlat], dtype=np.float64)
    mission_id = str(props.get("mission_id") or (doc.get("properties") or {}).get("mission_id") or "")[:128]
    out: list[RefIntersection] = []
    for n, f in enumerate(feats):
        if not isinstance(f, dict) or (f.get("geometry") or {}).get("type") != "Point":
            continue
        p = f.get("properties") or {}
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
        if eta < 0 or window < 0:
            raise ValueError(f"{where}: eta_s and window_s must be >= 0")
        ri = p.get("route_index")
        if isinstance(ri, int) and not isinstance(ri, bool) and 1 <= ri < len(route_xy):
            k = ri
        else:
            k = int(np.argmin(np.hypot(*(route_xy - np.array([x, y])).T)))
            k = max(k, 1)
        px, py = route_xy[k - 1]
        out.append(RefIntersection(iid, x, y, lat, lon, maneuver, eta, window, k,
                                   math.atan2(y - py, x - px)))
    out.sort(key=lambda r: r.route_index)
    return Reference(mission_id, origin, route_xy, tuple(out))
