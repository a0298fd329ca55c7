"""REST API of the detector (FastAPI): resource routers over the app's parts, one composition root.

:func:`create_app` is the composition root: it puts the repository, the vehicle directory, the
readiness checks, the metrics registry, the write authorisation, the event streams and the webhook
sender in ``app.state``; the routers (:mod:`.alerts`, :mod:`.vehicles`, :mod:`.silences`,
:mod:`.health`) get them through dependencies (:mod:`.deps`). The console
(:func:`tod_detector.console.mount`) is served at ``/``.

- ``GET /api/v1/alerts``: filters ``vehicle_id``, ``kind``, ``severity``, ``status``, ``lifecycle``,
  ``since``/``until`` (ISO-8601 date and time, on ``starts_at``; naive means UTC; any
  year 1..9999 and offset is answered, compared exactly with the stored times, which
  the store clamps to 1970-01-01..2200-01-01 UTC), ``cursor`` (an opaque
  ``next_cursor``), ``limit`` (1..1000, default 100) -> ``{"items": [...],
  "next_cursor": ...}``, newest first
- ``GET /api/v1/alerts/{alert_id}``; ``POST /api/v1/alerts/{alert_id}/ack``, ``.../resolve``
  (body ``{"comment"}`` optional), ``.../comments`` (``{"text"}``, 201): the alert lifecycle
  (:mod:`tod_detector.lifecycle`), each recorded in the alert's ``lifecycle.audit``
- ``GET /api/v1/silences``, ``POST /api/v1/silences`` (201), ``GET|DELETE /api/v1/silences/{id}``
  (:mod:`tod_detector.silencing`)
- ``GET /api/v1/alerts/stream``, ``GET /api/v1/vehicles/stream``: server-sent events
  (:mod:`tod_detector.streams`)
- ``GET /api/v1/vehicles`` -> ``{"items": [...]}``; ``GET /api/v1/vehicles/{vehicle_id}`` (live
  state); ``GET /api/v1/vehicles/{vehicle_id}/mission`` (GeoJSON)
- ``GET /healthz`` (liveness), ``GET /readyz`` (200 iff every check is true, else
  503; the body is the checks), ``GET /metrics``, ``/docs``, ``/openapi.json``

Reads are open (the SOC's dashboards and tools query them). Every request with a
method that writes (anything but GET/HEAD/OPTIONS) needs ``Authorization: Bearer
<token>`` (``TOD_DETECTOR_TOKEN`` or the file named by ``TOD_DETECTOR_TOKEN_FILE``;
see :mod:`tod_common.tokens`, whose ``name:token`` lines name the principals), checked
before routing: 401 without or with a malformed header, 403 with a wrong token or when
none is configured (then writes are refused unless ``TOD_DETECTOR_INSECURE_NO_TOKEN=1``).
The audit trail records the principal the token identifies, never a name in the body.
Failures count in ``tod_detector_http_auth_failures_total{reason}``.

Errors are RFC 9457 problem details (:mod:`tod_common.problems`, the MITM's too):
404 for an unknown id or route, 405 for another method, 409 for a lifecycle conflict,
413 for a request body over :data:`MAX_BODY_BYTES` (checked on the bytes received, after the token),
422 naming each bad parameter or body field in ``detail`` and in ``errors: [{"name",
"reason"}]`` (one shape for every 422: a parameter that does not parse or match its
schema, a cursor this API did not issue, ``until`` before ``since``). Input values are
never echoed back. No parameter combination answers 500
(tests/robustness/test_schemathesis_detector.py). Requests are counted in
``tod_detector_http_requests_total{route,method,status}`` and timed in
``tod_detector_http_request_seconds{route}``, ``route`` being the route template
(``/api/v1/alerts/{alert_id}``) or ``unmatched``.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from importlib.metadata import PackageNotFoundError, version

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from prometheus_client import CollectorRegistry, Counter, Histogram

from tod_common import problems
from tod_common.asgi import BodyLimit, InternalErrors
from tod_common.badinput import ErrorLog
from tod_common.problems import PROBLEM, ProblemError, problem
from tod_common.tokens import WriteAuth, WriteGuard
from tod_detector import console
from tod_detector.api import alerts, health, silences
from tod_detector.api import vehicles as vehicle_routes
from tod_detector.api.http_metrics import HttpMetrics
from tod_detector.api.inflight import InFlightGate, RequestsInFlight
from tod_detector.api.params import ALERT_ID_PATTERN, reason
from tod_detector.repository import AlertRepository
from tod_detector.settings import DetectorSettings
from tod_detector.store_postgres import StoreUnavailable
from tod_detector.streams import StreamLimits, Streams
from tod_detector.views import VehicleDirectory
from tod_detector.webhook import WebhookSender

#: every request body (a comment, a silence) is at most this long, on the bytes received (413 problem)
MAX_BODY_BYTES = 64 * 1024
__all__ = ["ALERT_ID_PATTERN", "MAX_BODY_BYTES", "PROBLEM", "HttpMetrics", "ProblemError", "create_app", "problem",
           "webhook_sender"]
_log = logging.getLogger(__name__)


def _package_version() -> str:
    try:
        return version("tod-detector")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree without metadata
        return "0.0.0"


def webhook_sender(settings: DetectorSettings, registry: CollectorRegistry,
                   repo: AlertRepository | None) -> WebhookSender:
    """The webhook sender the settings configure (no receivers: it sends nothing)."""
    base = settings.public_url or f"http://{settings.api_host}:{settings.api_port}"
    return WebhookSender(list(settings.webhook_urls), registry, base_url=base, repo=repo,
                         queue_max=settings.webhook_queue_size, max_attempts=settings.webhook_max_attempts,
                         backoff_s=settings.webhook_backoff_s, backoff_max_s=settings.webhook_backoff_max_s,
                         timeout_s=settings.webhook_timeout_s, resend_s=settings.webhook_resend_s)


def create_app(
    settings: DetectorSettings | None = None,
    *,
    repo: AlertRepository,
    vehicles: VehicleDirectory,
    readiness: Callable[[], dict[str, bool]],
    registry: CollectorRegistry,
    errors: ErrorLog | None = None,
    auth: WriteAuth | None = None,
    webhook: WebhookSender | None = None,
    in_flight: RequestsInFlight | None = None,
) -> FastAPI:
    """The REST app over ``repo`` and ``vehicles``; ``/metrics`` exposes ``registry`` (HTTP metrics added to it).

    ``settings`` (default: from the environment) configure the streams and, unless ``webhook`` is
    given, the webhook sender; the sender runs while the app does (its lifespan). An unexpected
    exception answers a 500 problem, counted in ``errors`` (``where="api"``; by default
    ``tod_detector_internal_errors_total`` in ``registry``) and logged once per cause per interval.
    ``auth`` guards every write (default: from the environment, ``TOD_DETECTOR_TOKEN`` ..., its metrics
    in ``registry``). ``in_flight``: counts the HTTP requests in flight (the service's
    :attr:`~tod_detector.service.DetectorService.requests`: its ingest worker yields to them,
    :mod:`tod_detector.inflight`); default: a counter nothing reads.
    """
    settings = settings if settings is not None else DetectorSettings()
    guard = auth if auth is not None else WriteAuth.from_env("detector", registry, logger=_log)
    sender = webhook if webhook is not None else webhook_sender(settings, registry, repo)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        sender.start()
        try:
            yield
        finally:
            sender.stop()

    app = FastAPI(
        title="PCADS detector",
        version=_package_version(),
        description=(
            "Alerts raised by the PCADS detector (context-aware route validation and "
            "integrity checks on the tele-operation command link), their lifecycle (acknowledge, "
            "resolve, comment, silence; an audit trail per alert), live event streams, the vehicles "
            "it tracks and their live state and missions, health, readiness and Prometheus metrics. "
            "Errors are RFC 9457 problem details (`application/problem+json`)."
        ),
        lifespan=lifespan,
    )
    app.state.repo = repo
    app.state.vehicles = vehicles
    app.state.readiness = readiness
    app.state.registry = registry
    app.state.auth = guard
    app.state.settings = settings
    app.state.webhook = sender
    app.state.streams = Streams(repo, vehicles, registry,
                                StreamLimits(settings.sse_max_clients, settings.sse_send_timeout_s))
    if sender.receivers:
        repo.listen(sender.on_change)
    problems.install(app, reason=reason)

    @app.exception_handler(StoreUnavailable)
    async def on_store_down(_request: Request, _exc: StoreUnavailable) -> JSONResponse:
        return problem(503, "the alert store is unreachable; retry later", headers={"Retry-After": "5"})

    for router in (alerts.router, vehicle_routes.router, silences.router, health.router):
        app.include_router(router)
    console.mount(app)
    problems.fix_openapi(app)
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
    app.add_middleware(BodyLimit, limit=MAX_BODY_BYTES)
    app.add_middleware(WriteGuard, auth=guard)  # before the body is read; inside HttpMetrics: refusals are counted
    app.add_middleware(HttpMetrics, requests=requests, latency=latency)
    # outermost: a request is in flight from its arrival (the ingest worker yields to it)
    app.add_middleware(InFlightGate, requests=in_flight if in_flight is not None else RequestsInFlight(0.0))
    return app
