"""REST API of the MITM (FastAPI): the same operations as the Zenoh queryable.

- ``POST /api/v1/attacks`` (body: :class:`~tod_mitm_proxy.attacks.AttackSpec`) -> 201 + the attack
- ``GET /api/v1/attacks`` -> ``{"attacks": [...]}``; ``GET /api/v1/attacks/{id}``
- ``DELETE /api/v1/attacks/{id}`` -> the stopped attack (404 if unknown);
  ``DELETE /api/v1/attacks`` stops every live attack
- ``GET /api/v1/status``, ``GET /metrics``, ``GET /healthz``

Errors are RFC 9457 problem details (``application/problem+json``); a 422 lists
the offending fields as dotted paths (e.g. ``trigger.t_sim``).
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Awaitable, Callable
from typing import Any

import uvicorn
from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException

from tod_mitm_proxy.attacks import AttackSpec
from tod_mitm_proxy.relay import AttackConflict, AttackController

PROBLEM = "application/problem+json"
MAX_BODY_BYTES = 256 * 1024


def problem(status: int, title: str, detail: str, **extra: Any) -> JSONResponse:
    body: dict[str, Any] = {"type": "about:blank", "title": title, "status": status, "detail": detail}
    body.update(extra)
    return JSONResponse(body, status_code=status, media_type=PROBLEM)


def _field(loc: tuple[Any, ...] | list[Any]) -> str:
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("body", "query", "path"):
        parts = parts[1:]
    return ".".join(parts) or "body"


def create_app(
    controller: AttackController,
    registry: CollectorRegistry,
    ready: Callable[[], bool] | None = None,
) -> FastAPI:
    """The REST app over ``controller``; ``/metrics`` exposes ``registry``."""
    app = FastAPI(
        title="PCADS MITM proxy",
        version="0.1.0",
        description="Arms and stops FDI attacks on the steering command relayed from cmd/operator to cmd/vehicle.",
    )

    @app.middleware("http")
    async def limit_body(request: Request, call_next: Callable[[Request], Awaitable[Response]]) -> Response:
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
            return problem(413, "Payload Too Large", f"request bodies are limited to {MAX_BODY_BYTES} bytes")
        return await call_next(request)

    @app.exception_handler(RequestValidationError)
    async def on_validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {
                "field": _field(e.get("loc", ())),
                "message": str(e.get("msg", "")),
                "type": str(e.get("type", "")),
            }
            for e in exc.errors()
        ]
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors[:10])
        return problem(422, "Invalid attack specification", detail, errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def on_http(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return problem(exc.status_code, str(exc.detail), str(exc.detail))

    @app.post("/api/v1/attacks", status_code=201)
    def start_attack(spec: AttackSpec, response: Response) -> Any:
        try:
            view = controller.start(spec)
        except AttackConflict as exc:
            return problem(409, "Conflict", str(exc))
        response.headers["Location"] = f"/api/v1/attacks/{view.id}"
        return view.to_json()

    @app.get("/api/v1/attacks")
    def list_attacks() -> dict[str, Any]:
        return {"attacks": [a.to_json() for a in controller.list()]}

    @app.get("/api/v1/attacks/{attack_id}")
    def get_attack(attack_id: str) -> Any:
        view = controller.get(attack_id)
        if view is None:
            return problem(404, "Not Found", f"no attack with id {attack_id[:80]!r}")
        return view.to_json()

    @app.delete("/api/v1/attacks/{attack_id}")
    def stop_attack(attack_id: str) -> Any:
        view = controller.stop(attack_id)
        if view is None:
            return problem(404, "Not Found", f"no attack with id {attack_id[:80]!r}")
        return view.to_json()

    @app.delete("/api/v1/attacks")
    def stop_all() -> dict[str, Any]:
        return {"stopped": [a.to_json() for a in controller.stop_all()]}

    @app.get("/api/v1/status")
    def status() -> dict[str, Any]:
        return controller.status().to_json()

    @app.get("/metrics", include_in_schema=False)
    def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/healthz")
    def healthz() -> Any:
        if ready is not None and not ready():
            return problem(503, "Service Unavailable", "relay not connected to Zenoh yet")
        return {"status": "ok"}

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
