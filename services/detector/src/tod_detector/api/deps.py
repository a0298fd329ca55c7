"""FastAPI dependencies of the detector's routers: what ``create_app`` put in ``app.state``.

``Repo``, ``Vehicles``, ``StreamsDep``, ``Registry``, ``Readiness`` read the app's parts; ``Writer`` is
the principal of a write's bearer token (set by :class:`tod_common.tokens.WriteGuard` before routing,
checked again here where the middleware is absent) and documents the bearer scheme in OpenAPI.

Every dependency is ``async``: FastAPI runs a plain ``def`` dependency in its thread pool, and each such hop
is two thread wake-ups that, while the ingest worker holds the GIL, wait up to a switch interval each (issue
9: ``/api/v1/alerts`` p99 while ingesting 1,000 vehicles). These only read ``app.state``.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Annotated, cast

from fastapi import Depends, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CollectorRegistry

from tod_common.problems import ProblemError
from tod_common.tokens import WriteAuth
from tod_detector.repository import AlertRepository
from tod_detector.streams import Streams
from tod_detector.views import VehicleDirectory


def _repo(request: Request) -> AlertRepository:
    return cast(AlertRepository, request.app.state.repo)


def _vehicles(request: Request) -> VehicleDirectory:
    return cast(VehicleDirectory, request.app.state.vehicles)


def _streams(request: Request) -> Streams:
    return cast(Streams, request.app.state.streams)


def _registry(request: Request) -> CollectorRegistry:
    return cast(CollectorRegistry, request.app.state.registry)


def _readiness(request: Request) -> Callable[[], dict[str, bool]]:
    return cast(Callable[[], dict[str, bool]], request.app.state.readiness)


_bearer = HTTPBearer(auto_error=False, scheme_name="tod-detector-token",
                     description="TOD_DETECTOR_TOKEN (or _TOKEN_FILE; `name:token` lines name the principals)")


async def _writer(request: Request,
                  _credentials: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)] = None) -> str:
    principal = getattr(request.state, "principal", None)
    if isinstance(principal, str):
        return principal
    auth = cast(WriteAuth, request.app.state.auth)
    headers = [h.encode("latin-1") for h in request.headers.getlist("authorization")]
    principal, refused = auth.authorize(request.method, headers, f"{request.method} {request.url.path[:100]}")
    if refused is not None:
        raise ProblemError(refused.status, refused.detail, headers=refused.headers or None)
    if principal is None:  # pragma: no cover - a write route is never a safe method
        raise ProblemError(403, "writes need a bearer token")
    return principal


def admitted(stream: str) -> Callable[[Request], Awaitable[None]]:
    """A dependency refusing a new ``stream`` client over the limit (503): it runs before the response starts."""

    async def admit(request: Request) -> None:
        if not _streams(request).admit(stream):
            raise ProblemError(503, "too many event-stream clients; retry later", headers={"Retry-After": "5"})

    return admit


async def _repo_dep(request: Request) -> AlertRepository:
    return _repo(request)


async def _vehicles_dep(request: Request) -> VehicleDirectory:
    return _vehicles(request)


async def _streams_dep(request: Request) -> Streams:
    return _streams(request)


async def _registry_dep(request: Request) -> CollectorRegistry:
    return _registry(request)


async def _readiness_dep(request: Request) -> Callable[[], dict[str, bool]]:
    return _readiness(request)


Repo = Annotated[AlertRepository, Depends(_repo_dep)]
Vehicles = Annotated[VehicleDirectory, Depends(_vehicles_dep)]
StreamsDep = Annotated[Streams, Depends(_streams_dep)]
Registry = Annotated[CollectorRegistry, Depends(_registry_dep)]
Readiness = Annotated[Callable[[], dict[str, bool]], Depends(_readiness_dep)]
Writer = Annotated[str, Depends(_writer)]
