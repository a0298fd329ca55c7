"""``/api/v1/vehicles``: the vehicles the detector tracks, their live state, mission and the map's stream."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path, Response
from fastapi.sse import EventSourceResponse, ServerSentEvent

from tod_common.problems import ProblemError, responses
from tod_detector.api.deps import StreamsDep, Vehicles, admitted
from tod_detector.api.params import json_body
from tod_detector.views import VEHICLE_ID_PATTERN, VehicleList, VehicleState

router = APIRouter(prefix="/api/v1/vehicles", tags=["vehicles"])
VehicleId = Annotated[str, Path(pattern=VEHICLE_ID_PATTERN)]
GEOJSON = "application/geo+json"
_MISSION_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["type", "features"],
    "properties": {"type": {"type": "string", "enum": ["FeatureCollection"]},
                   "features": {"type": "array", "items": {"type": "object"}}},
}


@router.get("", summary="The vehicles the detector knows", response_model=VehicleList)
def list_vehicles(vehicles: Vehicles) -> Response:
    return json_body(VehicleList(items=vehicles.list_vehicles()))


@router.get(
    "/stream",
    summary="Live fleet (server-sent events)",
    description="`event: vehicles` every 0.5 s, `data:` {\"items\": [...]} with each vehicle's position, heading, "
    "speed, firing alerts and their worst severity, mission progress and staleness (for the map).",
    response_class=EventSourceResponse,
    responses=responses(503),
    dependencies=[Depends(admitted("vehicles"))],
)
async def fleet_stream(streams: StreamsDep) -> AsyncIterator[ServerSentEvent]:
    async for event in streams.fleet():
        yield event


@router.get(
    "/{vehicle_id}",
    summary="A vehicle's live state",
    description="Position, speed, heading, mission progress, health and its latest alerts (at most 10).",
    response_model=VehicleState,
    responses=responses(404, 422),
)
def get_vehicle(vehicle_id: VehicleId, vehicles: Vehicles) -> Response:
    state = vehicles.vehicle(vehicle_id)
    if state is None:
        raise ProblemError(404, f"no vehicle with id {vehicle_id}")  # pattern-checked: safe to echo
    return json_body(state)


@router.get(
    "/{vehicle_id}/mission",
    summary="A vehicle's mission (GeoJSON)",
    description="The mission FeatureCollection as the detector received it: the route LineString and the "
    "intersection Points (id, maneuver, eta_s, window_s).",
    response_class=Response,
    responses={200: {"content": {GEOJSON: {"schema": _MISSION_SCHEMA}}}, **responses(404, 422)},
)
def get_mission(vehicle_id: VehicleId, vehicles: Vehicles) -> Response:
    mission = vehicles.mission(vehicle_id)
    if mission is None:
        raise ProblemError(404, f"no mission known for vehicle {vehicle_id}")
    return Response(json.dumps(mission, allow_nan=False, default=str), media_type=GEOJSON)
