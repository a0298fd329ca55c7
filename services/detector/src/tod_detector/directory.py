"""The live per-vehicle state behind ``/api/v1/vehicles``.

It reads the views the ingest worker publishes (:mod:`tod_detector.vehicle_views`: no lock shared with the
hot path) when given ``published`` (the service's :meth:`ViewPublisher.current`); without it (tests and
tools that drive a bare core) it reads the core under ``lock`` on each request. The firing-alert counts come
from one grouped store query per request, never one query per vehicle.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

from tod_detector.core import DetectorCore, wall
from tod_detector.model import AlertStatus, Location
from tod_detector.repository import AlertQuery, AlertRepository
from tod_detector.vehicle_views import VehicleView, Views, view_of, views_now
from tod_detector.views import MAX_LATEST_ALERTS, MissionProgress, VehicleState, VehicleSummary

#: A vehicle's firing alerts counted by ``GET /api/v1/vehicles/{id}`` (the count saturates there).
MAX_FIRING_COUNTED = 1000


class LiveVehicles:
    def __init__(self, core: DetectorCore, lock: threading.Lock, repo: AlertRepository,
                 published: Callable[[], Views] | None = None) -> None:
        self.core = core
        self.lock = lock
        self.repo = repo
        self._published = published

    def views(self) -> Views:
        """Every vehicle's view: the published snapshot, else read now under the lock."""
        if self._published is not None:
            return self._published()
        return views_now(self.core, self.lock)

    def view(self, vehicle_id: str) -> VehicleView | None:
        if self._published is not None:
            return self._published().get(vehicle_id)
        with self.lock:
            tr = self.core.tracks.get(vehicle_id)
            return view_of(tr) if tr is not None else None

    def _firing(self, vid: str) -> int:
        q = AlertQuery(vehicle_id=vid, status=AlertStatus.FIRING)
        return len(self.repo.query(q, limit=MAX_FIRING_COUNTED).items)

    @staticmethod
    def _summary_fields(v: VehicleView) -> dict[str, object]:
        last = v.last
        return {
            "vehicle_id": v.vehicle_id,
            "config": last.config if last else None,
            "last_seen_sim": last.t_sim if last else None,
            "last_seen": wall(last.t_wall_ns) if last else None,
            "mission_id": v.mission_id,
        }

    @staticmethod
    def _progress(v: VehicleView) -> MissionProgress:
        return MissionProgress(next_intersection_id=v.next_intersection_id,
                               intersections_passed=v.intersections_passed,
                               intersections_total=v.intersections_total, off_route=v.off_route)

    def list_vehicles(self) -> list[VehicleSummary]:
        views = self.views()
        firing = self.repo.firing_by_vehicle() if views else {}
        return [VehicleSummary(**self._summary_fields(v),  # type: ignore[arg-type]
                               alerts_firing=firing.get(vid, (0, None))[0]) for vid, v in views.items()]

    def vehicle(self, vehicle_id: str) -> VehicleState | None:
        v = self.view(vehicle_id)
        if v is None:
            return None
        last = v.last
        position = Location(lat=last.lat, lon=last.lon) if last else None
        speed = last.speed_mps if last else None
        heading = math.degrees(last.heading_rad) if last else None
        health = last.health if last else None
        latest = self.repo.query(AlertQuery(vehicle_id=vehicle_id), limit=MAX_LATEST_ALERTS).items
        return VehicleState(**self._summary_fields(v), alerts_firing=self._firing(vehicle_id),  # type: ignore[arg-type]
                            position=position, speed_mps=speed, heading_deg=heading,
                            mission_progress=self._progress(v), health=health, latest_alerts=latest)
