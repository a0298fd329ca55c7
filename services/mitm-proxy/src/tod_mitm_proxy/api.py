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
the offending fields in ``errors`` as ``{"name", "reason"}`` (the shape of every service's 422), ``name``
the dotted AttackSpec path (e.g. ``trigger.t_sim``). Every
request body is limited to :data:`MAX_BODY_BYTES` on the bytes actually received
(``Content-Length`` or chunked alike): 413. An unexpected exception answers a 500
problem and is counted in ``tod_mitm_internal_errors_total{where="api"}``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from fastapi import Depends, FastAPI, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest

from tod_common import problems
from tod_common.apiserver import ApiServer as _Server
from tod_common.asgi import BodyLimit, InternalErrors
from tod_common.badinput import ErrorLog
from tod_common.problems import PROBLEM, problem
from tod_common.tokens import WriteAuth, WriteGuard
from tod_mitm_proxy import specwire
from tod_mitm_proxy.attacks import AttackSpec
from tod_mitm_proxy.relay import AttackConflict, AttackController

PROTOBUF = "application/x-protobuf"
MAX_BODY_BYTES = 256 * 1024
__all__ = ["MAX_BODY_BYTES", "PROBLEM", "PROTOBUF", "ApiServer", "create_app", "errors_of"]


_log = logging.getLogger("tod.mitm_proxy.api")


def errors_of(spec_errors: list[dict[str, str]]) -> list[dict[str, str]]:
    """The spec's errors (``{"field", "message", "type"}``) in the services' one 422 shape ``{"name", "reason"}``:
    the dotted AttackSpec field and the message, as every 422 of the detector and the MITM has."""
    return [{"name": e.get("field") or "body", "reason": e.get("message", "")} for e in spec_errors]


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


class ApiServer(_Server):
    """The MITM's REST server: :class:`tod_common.apiserver.ApiServer` (one server class for every service)."""

    def __init__(self, app: Any, host: str, port: int) -> None:
        super().__init__(app, host, port, name="mitm-api")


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

    problems.install(app)

    @app.post(
        "/api/v1/attacks",
        status_code=201,
        summary="Arm an attack",
        openapi_extra=_START_BODY,
        responses=problems.responses(401, 403, 409, 413, 415, 422),
        dependencies=writes,
    )
    async def start_attack(request: Request) -> Any:
        data = await request.body()
        media = specwire.media_type(request.headers.get("content-type"))
        if media and media not in specwire.PROTOBUF_MEDIA_TYPES and media not in specwire.JSON_MEDIA_TYPES \
                and not media.endswith("+json"):
            return problem(415, f"use application/json or {PROTOBUF}, not {media[:80]!r}")
        try:
            spec = specwire.from_payload(data, media or "application/json")
        except specwire.SpecError as exc:
            errors = errors_of(exc.errors)
            return problem(422, problems.bad_params(errors), errors, title=exc.title)
        try:
            view = controller.start(spec)
        except AttackConflict as exc:
            return problem(409, str(exc))
        return JSONResponse(view.to_json(), status_code=201, headers={"Location": f"/api/v1/attacks/{view.id}"})

    @app.get("/api/v1/attacks", summary="List attacks (finished ones included)")
    def list_attacks() -> dict[str, Any]:
        return {"attacks": [a.to_json() for a in controller.list()]}

    @app.get("/api/v1/attacks/{attack_id}", summary="One attack", responses=problems.responses(404))
    def get_attack(attack_id: str) -> Any:
        view = controller.get(attack_id)
        if view is None:
            return problem(404, f"no attack with id {attack_id[:80]!r}")
        return view.to_json()

    @app.delete("/api/v1/attacks/{attack_id}", summary="Stop one attack",
                responses=problems.responses(401, 403, 404), dependencies=writes)
    def stop_attack(attack_id: str) -> Any:
        view = controller.stop(attack_id)
        if view is None:
            return problem(404, f"no attack with id {attack_id[:80]!r}")
        return view.to_json()

    @app.delete("/api/v1/attacks", summary="Stop every live attack", responses=problems.responses(401, 403),
                dependencies=writes)
    def stop_all() -> dict[str, Any]:
        return {"stopped": [a.to_json() for a in controller.stop_all()]}

    @app.get("/api/v1/status", summary="Relay counters and attacks")
    def status() -> dict[str, Any]:
        return controller.status().to_json()

    @app.get("/metrics", include_in_schema=False)
    def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/healthz", summary="Liveness", responses=problems.responses(503))
    def healthz() -> Any:
        if live is not None and not live():
            return problem(503, "a relay worker thread has stopped")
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

    def extend(doc: dict[str, Any]) -> None:
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        spec_schema = AttackSpec.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(spec_schema.pop("$defs", {}))
        schemas["AttackSpec"] = spec_schema

    problems.fix_openapi(app, extend)
    return app
