"""The live per-vehicle state behind ``/api/v1/vehicles`` (reads the core under the service lock)."""

from __future__ import annotations

import math
import threading

from tod_detector.core import DetectorCore, VehicleTrack, wall
from tod_detector.model import AlertStatus, Location
from tod_detector.repository import AlertQuery, AlertRepository
from tod_detector.views import MAX_LATEST_ALERTS, MissionProgress, VehicleState, VehicleSummary


class LiveVehicles:
    def __init__(self, core: DetectorCore, lock: threading.Lock, repo: AlertRepository) -> None:
        self.core = core
        self.lock = lock
        self.repo = repo

    def _firing(self, vid: str) -> int:
        return len(self.repo.query(AlertQuery(vehicle_id=vid, status=AlertStatus.FIRING), limit=1000).items)

    @staticmethod
    def _summary_fields(tr: VehicleTrack) -> dict[str, object]:
        last = tr.last
        return {
            "vehicle_id": tr.vehicle_id,
            "config": last.config if last else None,
            "last_seen_sim": last.t_sim if last else None,
            "last_seen": wall(last.t_wall_ns) if last else None,
            "mission_id": tr.ref.mission_id if tr.ref else None,
        }

    def list_vehicles(self) -> list[VehicleSummary]:
        with self.lock:
            rows = [self._summary_fields(tr) for tr in self.core.tracks.values()]
        return [VehicleSummary(**r, alerts_firing=self._firing(str(r["vehicle_id"]))) for r in rows]  # type: ignore[arg-type]

    def vehicle(self, vehicle_id: str) -> VehicleState | None:
        with self.lock:
            tr = self.core.tracks.get(vehicle_id)
            if tr is None:
                return None
            fields = self._summary_fields(tr)
            last, mon = tr.last, tr.monitor
            nxt = mon.next_intersection() if mon else None
            progress = MissionProgress(
                next_intersection_id=nxt.id if nxt else None,
                intersections_passed=mon.passed if mon else 0,
                intersections_total=len(tr.ref.intersections) if tr.ref else 0,
                off_route=mon.off_route if mon else False,
            )
            position = Location(lat=last.lat, lon=last.lon) if last else None
            speed = last.speed_mps if last else None
            heading = math.degrees(last.heading_rad) if last else None
            health = last.health if last else None
        latest = self.repo.query(AlertQuery(vehicle_id=vehicle_id), limit=MAX_LATEST_ALERTS).items
        return VehicleState(**fields, alerts_firing=self._firing(vehicle_id), position=position,  # type: ignore[arg-type]
                            speed_mps=speed, heading_deg=heading, mission_progress=progress, health=health,
                            latest_alerts=latest)
