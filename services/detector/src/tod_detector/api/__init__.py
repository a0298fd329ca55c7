"""REST API of the detector (FastAPI).

- ``GET /api/v1/alerts``: filters ``vehicle_id``, ``kind``, ``severity``, ``status``,
  ``since``/``until`` (ISO-8601 date and time, on ``starts_at``; naive means UTC; any
  year 1..9999 and offset is answered, compared exactly with the stored times, which
  the store clamps to 1970-01-01..2200-01-01 UTC), ``cursor`` (an opaque
  ``next_cursor``), ``limit`` (1..1000, default 100) -> ``{"items": [...],
  "next_cursor": ...}``, newest first
- ``GET /api/v1/alerts/{alert_id}``; ``GET /api/v1/vehicles`` -> ``{"items": [...]}``;
  ``GET /api/v1/vehicles/{vehicle_id}`` (live state)
- ``GET /healthz`` (liveness), ``GET /readyz`` (200 iff every check is true, else
  503; the body is the checks), ``GET /metrics``, ``/docs``, ``/openapi.json``

Reads are open (the SOC's dashboards and tools query them). Every request with a
method that writes (anything but GET/HEAD/OPTIONS) needs ``Authorization: Bearer
<token>`` (``TOD_DETECTOR_TOKEN`` or the file named by ``TOD_DETECTOR_TOKEN_FILE``;
see :mod:`tod_common.tokens`), checked before routing: 401 without or with a
malformed header, 403 with a wrong token or when none is configured (then writes are
refused unless ``TOD_DETECTOR_INSECURE_NO_TOKEN=1``). This API has no write endpoint
yet; the guard makes the next one (acknowledging alerts, say) protected from its first
line. Failures count in ``tod_detector_http_auth_failures_total{reason}``.

Errors are RFC 9457 problem details (``application/problem+json``): 404 for an
unknown id or route, 405 for another method, 422 naming each bad parameter in
``detail`` and in ``errors: [{"name", "reason"}]`` (one shape for every 422: a
parameter that does not parse or match its schema, a cursor this API did not
issue, ``until`` before ``since``). Input values are never echoed back. No
parameter combination answers 500 (tests/robustness/test_schemathesis_detector.py).
Requests are counted in ``tod_detector_http_requests_total{route,method,status}``
and timed in ``tod_detector_http_request_seconds{route}``, ``route`` being the
route template (``/api/v1/alerts/{alert_id}``) or ``unmatched``.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Callable
from datetime import datetime
from http import HTTPStatus
from importlib.metadata import PackageNotFoundError, version
from typing import Annotated, Any

from fastapi import FastAPI, Path, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram, generate_latest
from pydantic import BeforeValidator
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import BaseRoute, Route
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from tod_common.asgi import InternalErrors
from tod_common.badinput import ErrorLog
from tod_common.tokens import WriteAuth, WriteGuard
from tod_detector.model import Alert, AlertKind, AlertStatus, Severity
from tod_detector.repository import CURSOR_PATTERN, MAX_PAGE, AlertQuery, AlertRepository, exact_ns
from tod_detector.views import (
    VEHICLE_ID_PATTERN,
    AlertPage,
    Health,
    Problem,
    VehicleDirectory,
    VehicleList,
    VehicleState,
)

PROBLEM = "application/problem+json"
ALERT_ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
_log = logging.getLogger(__name__)


class ProblemError(Exception):
    """Raised by an endpoint to answer with problem details."""

    def __init__(self, status: int, detail: str, errors: list[dict[str, str]] | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.errors = errors


def problem(
    status: int,
    detail: str,
    errors: list[dict[str, str]] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": "about:blank",
        "title": HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
    }
    if errors is not None:
        body["errors"] = errors
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers=headers)


def _bad_params(errors: list[dict[str, str]]) -> str:
    plural = "s" if len({e["name"] for e in errors}) > 1 else ""
    return f"invalid parameter{plural} " + "; ".join(f"'{e['name']}': {e['reason']}" for e in errors[:10])


def _param_name(loc: Any) -> str:
    parts = [str(p) for p in loc] if isinstance(loc, list | tuple) else [str(loc)]
    if parts and parts[0] in ("query", "path", "header", "cookie", "body"):
        parts = parts[1:]
    return ".".join(parts) or "request"


_ISO_DATETIME = re.compile(r"^[0-9]{4}-[0-9]{2}-[0-9]{2}[Tt ][0-9]{2}:[0-9]{2}")


def _iso_only(value: object) -> object:
    """A date-time parameter must be an ISO-8601 date and time (pydantic alone also takes '0.5' as a Unix time)."""
    if isinstance(value, str) and not _ISO_DATETIME.match(value):
        raise ValueError("must be an ISO-8601 date-time such as 2026-05-01T12:00:00Z")
    return value


#: ISO-8601 date and time, any offset, naive = UTC; any year 1..9999 (the store clamps, never overflows)
IsoDateTime = Annotated[datetime, BeforeValidator(_iso_only)]
_BAD_CURSOR = "not a cursor returned by this API (use next_cursor)"


def _param_error(e: Any) -> dict[str, str]:
    """``{"name", "reason"}`` of one pydantic error: the parameter and the message, never the input."""
    name = _param_name(e.get("loc", ()))
    return {"name": name, "reason": _BAD_CURSOR if name == "cursor" else str(e.get("msg", ""))}


def _problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    text = {404: "Unknown id", 422: "A bad parameter (named in `detail` and `errors`)", 500: "Server error"}
    return {
        s: {"model": Problem, "description": text.get(s, HTTPStatus(s).phrase), "content": {PROBLEM: {}}}
        for s in statuses
    }


class HttpMetrics:
    """Pure ASGI middleware counting and timing requests by route template (bounded labels)."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        routes: Callable[[], list[BaseRoute]],
        requests: Counter,
        latency: Histogram,
    ) -> None:
        self.app = app
        self._routes = routes
        self._templates: dict[Any, str] | None = None
        self.requests = requests
        self.latency = latency

    def _template(self, scope: Scope) -> str:
        if self._templates is None:
            self._templates = {r.endpoint: r.path for r in self._routes() if isinstance(r, Route)}
        endpoint = scope.get("endpoint")
        return self._templates.get(endpoint, "unmatched") if endpoint is not None else "unmatched"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = self._template(scope)
            method = str(scope.get("method", "")).upper()
            self.requests.labels(route, method if method in _METHODS else "OTHER", str(status)).inc()
            self.latency.labels(route).observe(time.perf_counter() - start)


def _package_version() -> str:
    try:
        return version("tod-detector")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree without metadata
        return "0.0.0"


def create_app(
    *,
    repo: AlertRepository,
    vehicles: VehicleDirectory,
    readiness: Callable[[], dict[str, bool]],
    registry: CollectorRegistry,
    errors: ErrorLog | None = None,
    auth: WriteAuth | None = None,
) -> FastAPI:
    """The REST app over ``repo`` and ``vehicles``; ``/metrics`` exposes ``registry`` (HTTP metrics added to it).

    An unexpected exception answers a 500 problem, counted in ``errors`` (``where="api"``; by
    default ``tod_detector_internal_errors_total`` in ``registry``) and logged once per cause per interval.
    ``auth`` guards every write (default: from the environment, ``TOD_DETECTOR_TOKEN`` ..., its metrics in
    ``registry``).
    """
    guard = auth if auth is not None else WriteAuth.from_env("detector", registry, logger=_log)
    app = FastAPI(
        title="PCADS detector",
        version=_package_version(),
        description=(
            "Alerts raised by the PCADS detector (context-aware route validation and "
            "integrity checks on the tele-operation command link), the vehicles it "
            "tracks and their live state, health, readiness and Prometheus metrics. "
            "Errors are RFC 9457 problem details (`application/problem+json`)."
        ),
    )

    @app.exception_handler(ProblemError)
    async def on_problem(_request: Request, exc: ProblemError) -> JSONResponse:
        return problem(exc.status, exc.detail, exc.errors)

    @app.exception_handler(RequestValidationError)
    async def on_validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        # only the parameter name and pydantic's message: never the (possibly hostile) input
        errors = [_param_error(e) for e in exc.errors()]
        return problem(422, _bad_params(errors), errors)

    @app.exception_handler(StarletteHTTPException)
    async def on_http(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = "no such resource" if exc.status_code == 404 else str(exc.detail)
        return problem(exc.status_code, detail, headers=dict(exc.headers) if exc.headers else None)

    @app.get(
        "/api/v1/alerts",
        summary="List alerts",
        description="Newest first. Filters combine with AND; `since`/`until` bound `starts_at` "
        "(`since` inclusive, `until` exclusive; ISO-8601 date and time, naive means UTC; `until` before "
        "`since` is a 422). Stored times lie in 1970-01-01..2200-01-01 UTC (an alert's time outside is "
        "stored as the nearest bound); bounds outside that range are answered exactly against them. "
        "Follow `next_cursor` for older alerts: pages stay stable while new alerts arrive and old ones "
        "are pruned by the retention policy.",
        responses=_problem_responses(422),
        tags=["alerts"],
    )
    def list_alerts(
        vehicle_id: Annotated[str | None, Query(pattern=VEHICLE_ID_PATTERN, description="A vehicle id")] = None,
        kind: Annotated[AlertKind | None, Query(description="Alert kind")] = None,
        severity: Annotated[Severity | None, Query()] = None,
        status: Annotated[AlertStatus | None, Query()] = None,
        since: Annotated[IsoDateTime | None, Query(description="starts_at >= since")] = None,
        until: Annotated[IsoDateTime | None, Query(description="starts_at < until")] = None,
        cursor: Annotated[
            str | None,
            Query(pattern=CURSOR_PATTERN, description="`next_cursor` of the previous page (opaque)"),
        ] = None,
        limit: Annotated[int, Query(ge=1, le=MAX_PAGE, description="Page size")] = 100,
    ) -> AlertPage:
        # any datetime the parser accepts (years 1..9999, offsets up to +-24 h) is a valid bound: the store
        # compares it exactly with its clamped times; comparing in exact ns cannot overflow like astimezone()
        if since is not None and until is not None and exact_ns(since) > exact_ns(until):
            errors = [{"name": "until", "reason": "must not be before since"}]
            raise ProblemError(422, _bad_params(errors), errors)
        q = AlertQuery(vehicle_id=vehicle_id, kind=kind, severity=severity, status=status, since=since, until=until)
        try:
            page = repo.query(q, cursor=cursor, limit=limit)
        except ValueError:
            if cursor is None:
                raise
            errors = [{"name": "cursor", "reason": _BAD_CURSOR}]
            raise ProblemError(422, _bad_params(errors), errors) from None
        return AlertPage(items=page.items, next_cursor=page.next_cursor)

    @app.get(
        "/api/v1/alerts/{alert_id}",
        summary="One alert",
        responses=_problem_responses(404, 422),
        tags=["alerts"],
    )
    def get_alert(alert_id: Annotated[str, Path(pattern=ALERT_ID_PATTERN)]) -> Alert:
        alert = repo.get(alert_id)
        if alert is None:
            raise ProblemError(404, f"no alert with id {alert_id}")  # pattern-checked: safe to echo
        return alert

    @app.get("/api/v1/vehicles", summary="The vehicles the detector knows", tags=["vehicles"])
    def list_vehicles() -> VehicleList:
        return VehicleList(items=vehicles.list_vehicles())

    @app.get(
        "/api/v1/vehicles/{vehicle_id}",
        summary="A vehicle's live state",
        description="Position, speed, heading, mission progress, health and its latest alerts (at most 10).",
        responses=_problem_responses(404, 422),
        tags=["vehicles"],
    )
    def get_vehicle(vehicle_id: Annotated[str, Path(pattern=VEHICLE_ID_PATTERN)]) -> VehicleState:
        state = vehicles.vehicle(vehicle_id)
        if state is None:
            raise ProblemError(404, f"no vehicle with id {vehicle_id}")  # pattern-checked: safe to echo
        return state

    @app.get("/healthz", summary="Liveness", tags=["health"])
    def healthz() -> Health:
        return Health()

    @app.get(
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
        tags=["health"],
    )
    def readyz() -> JSONResponse:
        try:
            checks = {str(k): bool(v) for k, v in readiness().items()}
        except Exception:
            _log.exception("readiness check failed")
            checks = {"readiness": False}
        return JSONResponse(checks, status_code=200 if all(checks.values()) else 503)

    @app.get(
        "/metrics",
        summary="Prometheus metrics",
        response_class=Response,
        responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}},
        tags=["health"],
    )
    def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    base_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        # FastAPI documents every response model as application/json; ours are problem+json
        if app.openapi_schema is None:
            for operation in (op for path in base_openapi()["paths"].values() for op in path.values()):
                for response in operation.get("responses", {}).values():
                    content = response.get("content", {})
                    if PROBLEM in content and "application/json" in content:
                        content[PROBLEM] = content.pop("application/json")
        return app.openapi_schema or base_openapi()

    app.openapi = openapi  # type: ignore[method-assign]
    requests = Counter(
        "tod_detector_http_requests",
        "REST requests served, by route template, method and status",
        ["route", "method", "status"],
        registry=registry,
    )
    latency = Histogram(
        "tod_detector_http_request_seconds", "REST request latency, by route template", ["route"], registry=registry
    )
    app.add_middleware(InternalErrors, errors=errors or ErrorLog(registry, "tod_detector_internal_errors_total", _log))
    app.add_middleware(WriteGuard, auth=guard)  # inside HttpMetrics: refused writes are counted as requests too
    app.add_middleware(HttpMetrics, routes=lambda: app.routes, requests=requests, latency=latency)
    return app
