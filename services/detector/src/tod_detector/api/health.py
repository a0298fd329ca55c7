"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

import logging

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from tod_detector.api.deps import Readiness, Registry
from tod_detector.views import Health

router = APIRouter(tags=["health"])
_log = logging.getLogger("tod_detector.api")


@router.get("/healthz", summary="Liveness")
def healthz() -> Health:
    return Health()


@router.get(
    "/readyz",
    summary="Readiness",
    description="200 when every check (e.g. Zenoh session up, database writable) is true, else 503; "
    "the body maps each check to its result.",
    responses={
        200: {"content": {"application/json": {"example": {"zenoh": True, "database": True}}}},
        503: {
            "description": "Not ready",
            "content": {"application/json": {"example": {"zenoh": True, "database": False}}},
        },
    },
)
def readyz(readiness: Readiness) -> JSONResponse:
    try:
        checks = {str(k): bool(v) for k, v in readiness().items()}
    except Exception:
        _log.exception("readiness check failed")
        checks = {"readiness": False}
    return JSONResponse(checks, status_code=200 if all(checks.values()) else 503)


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}},
)
def metrics(registry: Registry) -> Response:
    return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
