"""Local ENU metres <-> WGS-84 longitude/latitude.

The simulated city is small (a few km), so an equirectangular projection around a
reference origin is exact to well under a centimetre. Conventions used across the
stack: x points east, y points north, heading is the ENU yaw angle in radians
(0 = east, counter-clockwise positive, so a left turn increases it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

EARTH_RADIUS_M = 6_371_008.8


@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """The point that maps to local (0, 0)."""

    lon: float
    lat: float

    def to_lonlat(self, x: float, y: float) -> tuple[float, float]:
        lat = self.lat + math.degrees(y / EARTH_RADIUS_M)
        lon = self.lon + math.degrees(x / (EARTH_RADIUS_M * math.cos(math.radians(self.lat))))
        return lon, lat

    def to_xy(self, lon: float, lat: float) -> tuple[float, float]:
        y = math.radians(lat - self.lat) * EARTH_RADIUS_M
        x = math.radians(lon - self.lon) * EARTH_RADIUS_M * math.cos(math.radians(self.lat))
        return x, y


#: Default origin of the synthetic city (a business district; any point works).
DEFAULT_ORIGIN = GeoOrigin(lon=11.5755, lat=48.1374)


def wrap_angle(a: float) -> float:
    """Wrap an angle in radians to (-pi, pi]."""
    w = math.fmod(a + math.pi, 2.0 * math.pi)
    if w <= 0.0:
        w += 2.0 * math.pi
    return w - math.pi
