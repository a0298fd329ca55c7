"""Pure ASGI middleware counting and timing requests by route template (bounded labels)."""

from __future__ import annotations

import time

from prometheus_client import Counter, Histogram
from starlette.routing import Mount
from starlette.types import ASGIApp, Message, Receive, Scope, Send

_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


def template(scope: Scope) -> str:
    """The matched route's template (``/api/v1/alerts/{alert_id}``, a mount's ``/console/{path}``) or ``unmatched``."""
    route = scope.get("route")
    path = getattr(route, "path", None)
    if not isinstance(path, str) or scope.get("endpoint") is None:
        return "unmatched"
    return path + "/{path}" if isinstance(route, Mount) else path


class HttpMetrics:
    """``requests{route,method,status}`` and ``latency{route}`` (``route``: :func:`template`)."""

    def __init__(self, app: ASGIApp, *, requests: Counter, latency: Histogram) -> None:
        self.app = app
        self.requests = requests
        self.latency = latency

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
            route = template(scope)
            method = str(scope.get("method", "")).upper()
            self.requests.labels(route, method if method in _METHODS else "OTHER", str(status)).inc()
            self.latency.labels(route).observe(time.perf_counter() - start)
