"""Pure ASGI pieces shared by the services' REST apps (no framework import).

- :func:`send_problem`: answer with an RFC 9457 problem (``application/problem+json``).
- :class:`BodyLimit`: a request body over a limit is refused (413) on the bytes
  actually received, ``Content-Length`` or chunked alike.
- :class:`InternalErrors`: an unexpected exception becomes a 500 problem on a
  connection that stays usable, counted and logged by
  :class:`~tod_common.badinput.ErrorLog` (once per cause per interval, never a
  traceback per request). Starlette's own ``Exception`` handler re-raises after
  answering, which makes uvicorn drop the keep-alive connection.
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, Mapping, MutableMapping
from http import HTTPStatus
from typing import Any

from tod_common.badinput import ErrorLog

PROBLEM = "application/problem+json"

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


async def send_problem(send: Send, status: int, detail: str, title: str | None = None,
                       headers: Mapping[str, str] | None = None) -> None:
    body = json.dumps({"type": "about:blank", "title": title or HTTPStatus(status).phrase, "status": status,
                       "detail": detail}).encode()
    extra = [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", PROBLEM.encode()), (b"content-length", str(len(body)).encode()),
                            *extra]})
    await send({"type": "http.response.body", "body": body, "more_body": False})


class BodyLimit:
    """Pure ASGI middleware: refuse a request body over ``limit`` bytes with a 413 problem.

    The limit holds on the bytes actually received, however the body is sent: a
    ``Content-Length`` over the limit is refused before reading; a chunked (or lying)
    body is read up to the limit and refused as soon as it passes it. The body is
    buffered (at most ``limit`` bytes) and replayed to the app.
    """

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        too_large = f"request bodies are limited to {self.limit} bytes"
        for name, value in scope.get("headers", ()):
            if name == b"content-length" and (not value.isdigit() or int(value) > self.limit):
                await send_problem(send, 413, too_large)
                return
        chunks: list[bytes] = []
        total = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # http.disconnect: nobody to answer
                return
            chunk = message.get("body", b"")
            total += len(chunk)
            if total > self.limit:
                await send_problem(send, 413, too_large)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        replay: list[Message] = [{"type": "http.request", "body": b"".join(chunks), "more_body": False}]

        async def replayed() -> Message:
            return replay.pop() if replay else await receive()

        await self.app(scope, replayed, send)


class InternalErrors:
    """Pure ASGI middleware: an unhandled exception -> a counted, throttled-logged 500 problem."""

    def __init__(self, app: ASGIApp, errors: ErrorLog, where: str = "api") -> None:
        self.app = app
        self.errors = errors
        self.where = where

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking)
        except Exception as exc:
            self.errors.report(self.where, exc, f"{scope.get('method', '')} {str(scope.get('path', ''))[:100]}")
            if started:  # half a response is out: nothing valid can follow, let the server close it
                raise
            await send_problem(send, 500, "unexpected error; it was logged and counted")
