"""The detector's :class:`~tod_detector.views.VehicleDirectory`: the live vehicle state plus missions and the map.

:class:`ConsoleVehicles` extends :class:`~tod_detector.directory.LiveVehicles` (list and one vehicle)
with the vehicle's mission GeoJSON (``DetectorCore.mission``: as received, else rebuilt from the
parsed reference) and :meth:`fleet`, the map's snapshot: every
track read under the service lock, and one grouped query for the firing alerts of all vehicles.
"""

from __future__ import annotations

import math
from typing import Any

from tod_detector.core import VehicleTrack
from tod_detector.directory import LiveVehicles
from tod_detector.model import Location
from tod_detector.views import FleetItem, MissionProgress


class ConsoleVehicles(LiveVehicles):
    def mission(self, vehicle_id: str) -> dict[str, Any] | None:
        with self.lock:
            return self.core.mission(vehicle_id)

    @staticmethod
    def _item(tr: VehicleTrack) -> dict[str, Any]:
        last, mon = tr.last, tr.monitor
        nxt = mon.next_intersection() if mon else None
        finite = last is not None and math.isfinite(last.lat) and math.isfinite(last.lon) \
            and abs(last.lat) <= 90.0 and abs(last.lon) <= 180.0
        return {
            "vehicle_id": tr.vehicle_id,
            "config": last.config if last else None,
            "position": Location(lat=last.lat, lon=last.lon) if last is not None and finite else None,
            "heading_deg": math.degrees(last.heading_rad) if last and math.isfinite(last.heading_rad) else None,
            "speed_mps": last.speed_mps if last and math.isfinite(last.speed_mps) else None,
            "mission_id": tr.ref.mission_id if tr.ref else None,
            "mission_progress": MissionProgress(
                next_intersection_id=nxt.id if nxt else None,
                intersections_passed=mon.passed if mon else 0,
                intersections_total=len(tr.ref.intersections) if tr.ref else 0,
                off_route=mon.off_route if mon else False,
            ),
            "last_seen_sim": last.t_sim if last and math.isfinite(last.t_sim) else None,
            "stale": tr.stale,
        }

    def fleet(self) -> list[FleetItem]:
        with self.lock:
            rows = [self._item(tr) for tr in self.core.tracks.values()]
        firing = self.repo.firing_by_vehicle()
        out = []
        for row in rows:
            count, worst = firing.get(str(row["vehicle_id"]), (0, None))
            out.append(FleetItem(**row, alerts_firing=count, severity=worst))
        return out
