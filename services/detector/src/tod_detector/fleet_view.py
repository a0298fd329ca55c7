"""The detector's :class:`~tod_detector.views.VehicleDirectory`: the live vehicle state plus missions and the map.

:class:`ConsoleVehicles` extends :class:`~tod_detector.directory.LiveVehicles` (list and one vehicle)
with the vehicle's mission GeoJSON (``DetectorCore.mission``: as received, else rebuilt from the
parsed reference; one vehicle, read under the service lock since the core parses and caches it on the
first request) and :meth:`fleet`, the map's snapshot: every vehicle's published view
(:mod:`tod_detector.vehicle_views`, no lock shared with the ingest worker), and one grouped query for the
firing alerts of all vehicles.
"""

from __future__ import annotations

import math
from typing import Any

from tod_detector.directory import LiveVehicles
from tod_detector.model import Location
from tod_detector.vehicle_views import VehicleView
from tod_detector.views import FleetItem


class ConsoleVehicles(LiveVehicles):
    def mission(self, vehicle_id: str) -> dict[str, Any] | None:
        with self.lock:
            return self.core.mission(vehicle_id)

    @classmethod
    def _item(cls, v: VehicleView) -> dict[str, Any]:
        last = v.last
        finite = last is not None and math.isfinite(last.lat) and math.isfinite(last.lon) \
            and abs(last.lat) <= 90.0 and abs(last.lon) <= 180.0
        return {
            "vehicle_id": v.vehicle_id,
            "config": last.config if last else None,
            "position": Location(lat=last.lat, lon=last.lon) if last is not None and finite else None,
            "heading_deg": math.degrees(last.heading_rad) if last and math.isfinite(last.heading_rad) else None,
            "speed_mps": last.speed_mps if last and math.isfinite(last.speed_mps) else None,
            "mission_id": v.mission_id,
            "mission_progress": cls._progress(v),
            "last_seen_sim": last.t_sim if last and math.isfinite(last.t_sim) else None,
            "stale": v.stale,
        }

    def fleet(self) -> list[FleetItem]:
        rows = [self._item(v) for v in self.views().values()]
        firing = self.repo.firing_by_vehicle()
        out = []
        for row in rows:
            count, worst = firing.get(str(row["vehicle_id"]), (0, None))
            out.append(FleetItem(**row, alerts_firing=count, severity=worst))
        return out
