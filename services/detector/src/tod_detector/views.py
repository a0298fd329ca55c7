"""What the REST API returns (pydantic response models) and the vehicle-state seam.

:class:`VehicleDirectory` is implemented by the detection core (its per-vehicle
state); the API only reads it.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Protocol

from pydantic import BaseModel, ConfigDict, Field

from tod_common.problems import ParameterError as ParameterError  # re-exported: the one problem shape
from tod_common.problems import Problem as Problem
from tod_detector.model import Alert, Location, Severity

VEHICLE_ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
MAX_LATEST_ALERTS = 10


class _View(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class VehicleSummary(_View):
    vehicle_id: str = Field(pattern=VEHICLE_ID_PATTERN)
    config: str | None = Field(default=None, description="Vehicle model configuration (ev1, ev2, ev4)")
    last_seen_sim: float | None = Field(default=None, description="Simulation time of the last telemetry, s")
    last_seen: datetime | None = Field(default=None, description="Wall time of the last telemetry")
    mission_id: str | None = None
    alerts_firing: int = Field(default=0, ge=0, description="Alerts of this vehicle currently firing")


class MissionProgress(_View):
    next_intersection_id: str | None = None
    intersections_passed: int = Field(default=0, ge=0)
    intersections_total: int = Field(default=0, ge=0)
    off_route: bool = False


class VehicleState(VehicleSummary):
    position: Location | None = None
    speed_mps: float | None = None
    heading_deg: float | None = None
    mission_progress: MissionProgress = Field(default_factory=MissionProgress)
    health: str | None = Field(default=None, description="Vehicle health as last reported (e.g. ok)")
    latest_alerts: list[Alert] = Field(
        default_factory=list, max_length=MAX_LATEST_ALERTS, description="Newest first, at most 10"
    )


class FleetItem(_View):
    """One vehicle of the map's live stream (``GET /api/v1/vehicles/stream``)."""

    vehicle_id: str = Field(pattern=VEHICLE_ID_PATTERN)
    config: str | None = None
    position: Location | None = None
    heading_deg: float | None = None
    speed_mps: float | None = None
    alerts_firing: int = Field(default=0, ge=0)
    severity: Severity | None = Field(default=None, description="The worst severity of its firing alerts")
    mission_id: str | None = None
    mission_progress: MissionProgress = Field(default_factory=MissionProgress)
    last_seen_sim: float | None = None
    stale: bool = Field(default=False, description="Its telemetry stopped (an integrity.stream_gap is open)")


class FleetSnapshot(_View):
    items: list[FleetItem]


class VehicleDirectory(Protocol):
    """The live per-vehicle state the API reads (implemented by the detection core)."""

    def list_vehicles(self) -> list[VehicleSummary]: ...

    def vehicle(self, vehicle_id: str) -> VehicleState | None: ...

    def mission(self, vehicle_id: str) -> dict[str, Any] | None:
        """The vehicle's mission GeoJSON FeatureCollection as received (route + intersections); None if unknown."""
        ...

    def fleet(self) -> list[FleetItem]:
        """Every vehicle's live state for the map (cheap: called every 0.5 s per stream client)."""
        ...


class NoVehicles:
    """A :class:`VehicleDirectory` without vehicles (an API over a store alone: benchmarks, tests, tools)."""

    def list_vehicles(self) -> list[VehicleSummary]:
        return []

    def vehicle(self, vehicle_id: str) -> VehicleState | None:
        return None

    def mission(self, vehicle_id: str) -> dict[str, Any] | None:
        return None

    def fleet(self) -> list[FleetItem]:
        return []


class AlertPage(_View):
    items: list[Alert]
    next_cursor: str | None = Field(description="Pass as `cursor` to get the next (older) page; null on the last page")


class VehicleList(_View):
    items: list[VehicleSummary]


class Health(_View):
    status: str = "ok"

