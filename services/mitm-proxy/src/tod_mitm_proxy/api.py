"""REST API of the MITM (FastAPI): the same operations as the Zenoh queryable.

- ``POST /api/v1/attacks`` -> 201 + the attack. Body: an AttackSpec as snake_case JSON,
  as the proto3 JSON mapping of ``tod.v1.AttackSpec`` (both ``application/json``), or
  binary ``tod.v1.AttackSpec`` (``application/x-protobuf``); see :mod:`tod_mitm_proxy.specwire`
- ``GET /api/v1/attacks`` -> ``{"attacks": [...]}``; ``GET /api/v1/attacks/{id}``
- ``DELETE /api/v1/attacks/{id}`` -> the stopped attack (404 if unknown);
  ``DELETE /api/v1/attacks`` stops every live attack
- ``GET /api/v1/status``, ``GET /metrics``
- ``GET /healthz``: liveness (200 while the process serves and its workers run);
  ``GET /readyz``: readiness, 200 iff every check is true (started, Zenoh connected
  to a router or peer right now), else 503; the body maps each check to its result

Writes (``POST``, ``DELETE``, any method but GET/HEAD/OPTIONS) need ``Authorization:
Bearer <token>``, the token from ``TOD_MITM_TOKEN`` or the file named by
``TOD_MITM_TOKEN_FILE`` (see :mod:`tod_common.tokens`): 401 without or with a malformed
header, 403 with a wrong one, checked before the body is read; with no token
configured every write is refused unless ``TOD_MITM_INSECURE_NO_TOKEN=1`` (local
development only). Failures count in ``tod_mitm_http_auth_failures_total{reason}``.
Reads stay open (they show attack state, never keys or tokens). The Zenoh control
path ``tod/mitm/**`` is not covered by the token: the router's access control
(deploy/zenoh/zenohd.json5, :func:`tod_common.zenoh_io.acl_config`) lets only the
``attack-control`` certificate query it.

Errors are RFC 9457 problem details (``application/problem+json``); a 422 lists
the offending fields as dotted paths (e.g. ``trigger.t_sim``) in ``errors``. Every
request body is limited to :data:`MAX_BODY_BYTES` on the bytes actually received
(``Content-Length`` or chunked alike): 413. An unexpected exception answers a 500
problem and is counted in ``tod_mitm_internal_errors_total{where="api"}``.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import uvicorn
from fastapi import Depends, FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException

from tod_common.asgi import BodyLimit, InternalErrors
from tod_common.badinput import ErrorLog
from tod_common.tokens import WriteAuth, WriteGuard
from tod_mitm_proxy import specwire
from tod_mitm_proxy.attacks import AttackSpec
from tod_mitm_proxy.relay import AttackConflict, AttackController

PROBLEM = "application/problem+json"
PROTOBUF = "application/x-protobuf"
MAX_BODY_BYTES = 256 * 1024


_log = logging.getLogger("tod.mitm_proxy.api")


def problem(status: int, title: str, detail: str, **extra: Any) -> JSONResponse:
    body: dict[str, Any] = {"type": "about:blank", "title": title, "status": status, "detail": detail}
    body.update(extra)
    return JSONResponse(body, status_code=status, media_type=PROBLEM)


def _problem_schema() -> dict[str, Any]:
    return {
        "type": "object",
        "required": ["type", "title", "status", "detail"],
        "properties": {
            "type": {"type": "string"},
            "title": {"type": "string"},
            "status": {"type": "integer"},
            "detail": {"type": "string"},
            "errors": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "field": {"type": "string"},
                        "message": {"type": "string"},
                        "type": {"type": "string"},
                    },
                },
            },
        },
    }


def _problems(*codes: int) -> dict[int | str, dict[str, Any]]:
    content = {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}}
    return {c: {"description": "problem details", "content": content} for c in codes}


_START_BODY = {
    "requestBody": {
        "required": True,
        "description": "An AttackSpec: snake_case JSON (this schema), the proto3 JSON mapping of "
        "tod.v1.AttackSpec (lowerCamelCase, as json_format.MessageToJson writes it; also application/json), "
        "or binary tod.v1.AttackSpec (application/x-protobuf). See proto/README.md.",
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/AttackSpec"}},
            PROTOBUF: {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


def create_app(
    controller: AttackController,
    registry: CollectorRegistry,
    ready: Callable[[], dict[str, bool]] | None = None,
    *,
    live: Callable[[], bool] | None = None,
    errors: ErrorLog | None = None,
    auth: WriteAuth | None = None,
) -> FastAPI:
    """The REST app over ``controller``; ``/metrics`` exposes ``registry``.

    ``ready`` returns the readiness checks (``/readyz``), ``live`` the liveness
    (``/healthz``); ``errors`` counts internal errors (a private one when None);
    ``auth`` guards the writes (default: from the environment, ``TOD_MITM_TOKEN`` ...,
    its metrics in ``registry``).
    """
    errs = errors if errors is not None else ErrorLog(CollectorRegistry(), "tod_mitm_internal_errors", _log)
    guard = auth if auth is not None else WriteAuth.from_env("mitm", registry, logger=_log)
    writes = [Depends(guard.dependency())]
    app = FastAPI(
        title="PCADS MITM proxy",
        version="0.2.0",
        description="Arms and stops FDI attacks on the commands relayed from cmd/operator to cmd/vehicle (steering, "
        "accelerator or brake), with the adaptive attacker's telemetry and context spoofs (health_spoof, "
        "config_spoof, replay, context_forge; see proto/README.md).",
    )
    app.add_middleware(InternalErrors, errors=errs)
    app.add_middleware(BodyLimit, limit=MAX_BODY_BYTES)
    app.add_middleware(WriteGuard, auth=guard)  # outermost: refused before the body is read

    @app.exception_handler(RequestValidationError)
    async def on_validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {
                "field": ".".join(str(p) for p in e.get("loc", ())[1:]) or "body",
                "message": str(e.get("msg", "")),
                "type": str(e.get("type", "")),
            }
            for e in exc.errors()
        ]
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors[:10])
        return problem(422, "Invalid request", detail, errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def on_http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        resp = problem(exc.status_code, str(exc.detail), str(exc.detail))
        resp.headers.update(exc.headers or {})
        if exc.status_code == 405:  # Allow lists every method of the path, not just those of the first route
            path = request.url.path
            methods = {m for r in app.routes if isinstance(r, APIRoute) and r.path_regex.match(path)
                       for m in (r.methods or ())}
            resp.headers["Allow"] = ", ".join(sorted(methods))
        return resp

    @app.post(
        "/api/v1/attacks",
        status_code=201,
        summary="Arm an attack",
        openapi_extra=_START_BODY,
        responses=_problems(401, 403, 409, 413, 415, 422),
        dependencies=writes,
    )
    async def start_attack(request: Request) -> Any:
        data = await request.body()
        media = specwire.media_type(request.headers.get("content-type"))
        if media and media not in specwire.PROTOBUF_MEDIA_TYPES and media not in specwire.JSON_MEDIA_TYPES \
                and not media.endswith("+json"):
            return problem(415, "Unsupported Media Type", f"use application/json or {PROTOBUF}, not {media[:80]!r}")
        try:
            spec = specwire.from_payload(data, media or "application/json")
        except specwire.SpecError as exc:
            return problem(422, exc.title, exc.detail, errors=exc.errors)
        try:
            view = controller.start(spec)
        except AttackConflict as exc:
            return problem(409, "Conflict", str(exc))
        return JSONResponse(view.to_json(), status_code=201, headers={"Location": f"/api/v1/attacks/{view.id}"})

    @app.get("/api/v1/attacks", summary="List attacks (finished ones included)")
    def list_attacks() -> dict[str, Any]:
        return {"attacks": [a.to_json() for a in controller.list()]}

    @app.get("/api/v1/attacks/{attack_id}", summary="One attack", responses=_problems(404))
    def get_attack(attack_id: str) -> Any:
        view = controller.get(attack_id)
        if view is None:
            return problem(404, "Not Found", f"no attack with id {attack_id[:80]!r}")
        return view.to_json()

    @app.delete("/api/v1/attacks/{attack_id}", summary="Stop one attack", responses=_problems(401, 403, 404),
                dependencies=writes)
    def stop_attack(attack_id: str) -> Any:
        view = controller.stop(attack_id)
        if view is None:
            return problem(404, "Not Found", f"no attack with id {attack_id[:80]!r}")
        return view.to_json()

    @app.delete("/api/v1/attacks", summary="Stop every live attack", responses=_problems(401, 403),
                dependencies=writes)
    def stop_all() -> dict[str, Any]:
        return {"stopped": [a.to_json() for a in controller.stop_all()]}

    @app.get("/api/v1/status", summary="Relay counters and attacks")
    def status() -> dict[str, Any]:
        return controller.status().to_json()

    @app.get("/metrics", include_in_schema=False)
    def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/healthz", summary="Liveness", responses=_problems(503))
    def healthz() -> Any:
        if live is not None and not live():
            return problem(503, "Service Unavailable", "a relay worker thread has stopped")
        return {"status": "ok"}

    @app.get(
        "/readyz",
        summary="Readiness",
        description="200 when every check is true (started; Zenoh session connected to a router or peer now), "
        "else 503; the body maps each check to its result.",
        responses={
            200: {"content": {"application/json": {"example": {"started": True, "zenoh": True}}}},
            503: {
                "description": "Not ready",
                "content": {"application/json": {"example": {"started": True, "zenoh": False}}},
            },
        },
    )
    def readyz() -> JSONResponse:
        try:
            checks = {str(k): bool(v) for k, v in (ready() if ready is not None else {}).items()}
        except Exception as exc:  # a failing check means not ready, never a 500
            errs.report("readiness", exc)
            checks = {"readiness": False}
        return JSONResponse(checks, status_code=200 if all(checks.values()) else 503)

    base_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            doc = base_openapi()
            schemas = doc.setdefault("components", {}).setdefault("schemas", {})
            spec_schema = AttackSpec.model_json_schema(ref_template="#/components/schemas/{model}")
            schemas.update(spec_schema.pop("$defs", {}))
            schemas["AttackSpec"] = spec_schema
            schemas["Problem"] = _problem_schema()
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


class ApiServer:
    """uvicorn in a daemon thread on a socket bound up front (port 0 = free port)."""

    def __init__(self, app: Any, host: str, port: int) -> None:
        self._sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((host, port))
        self.host = host
        self.port: int = self._sock.getsockname()[1]
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off")
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [self._sock]}, name="mitm-api", daemon=True
        )

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self, timeout: float = 10.0) -> None:
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"REST API failed to start on {self.host}:{self.port}")
            time.sleep(0.01)

    def stop(self) -> None:
        self._server.should_exit = True
        self._thread.join(timeout=5.0)
        self._sock.close()
