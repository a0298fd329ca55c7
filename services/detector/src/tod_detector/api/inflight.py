"""The API's side of :mod:`tod_detector.inflight`: :class:`InFlightGate` counts the HTTP requests in flight (the
ingest worker yields to them)."""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from tod_detector.inflight import RequestsInFlight

__all__ = ["InFlightGate", "RequestsInFlight"]


def _event_stream(message: Message) -> bool:
    """A response start of ``text/event-stream`` (an SSE stream: open for as long as its client listens)."""
    if message["type"] != "http.response.start":
        return False
    return any(k.lower() == b"content-type" and v.lower().startswith(b"text/event-stream")
               for k, v in message.get("headers", ()))


class InFlightGate:
    """ASGI middleware: each HTTP request is in ``requests`` (:class:`RequestsInFlight`) until the first part of its
    response body is sent (all of it for a plain response), or its event-stream headers are, or it fails."""

    def __init__(self, app: ASGIApp, *, requests: RequestsInFlight) -> None:
        self.app = app
        self.requests = requests

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        requests = self.requests
        requests.enter()
        inside = True

        async def send_until_done(message: Message) -> None:
            nonlocal inside
            await send(message)  # written to the socket (released only after: the worker would take the GIL)
            if inside and (message["type"] == "http.response.body" or _event_stream(message)):
                inside = False  # the whole body, the first part of a streamed one, an event stream's headers
                requests.leave()

        try:
            await self.app(scope, receive, send_until_done)
        finally:
            if inside:
                inside = False
                requests.leave()
