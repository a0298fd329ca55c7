"""RFC 9457 problem details for the services' FastAPI apps (the detector and the MITM): one helper, one 422 shape.

Every error a service answers is ``application/problem+json``::

    {"type": "about:blank", "title": "Unprocessable Content", "status": 422,
     "detail": "invalid parameter 'limit': ...", "errors": [{"name": "limit", "reason": "..."}]}

- :func:`problem` builds the response; :class:`ProblemError` raised by an endpoint (or a dependency)
  answers it.
- :func:`install` registers the handlers: a request that does not validate (query, path, header or
  body, or whose JSON body does not parse) is a 422 whose ``errors`` name each bad parameter or body
  field as a dotted path (``trigger.t_sim``, the ``body.`` prefix dropped) with pydantic's message,
  never the (possibly hostile) input; any ``HTTPException`` (404 of an unknown route, 405, the
  write guard's 401/403) is a problem with its headers; a 405 lists in ``Allow`` every method of the path.
- :func:`responses` documents problem responses in OpenAPI (``$ref: Problem``), and :func:`fix_openapi`
  moves their content from ``application/json`` to ``application/problem+json``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

PROBLEM = "application/problem+json"
_LOC_KINDS = ("query", "path", "header", "cookie", "body")
_UNPARSED = "There was an error parsing the body"  # FastAPI's HTTPException(400) for a body that is not JSON


class ParameterError(BaseModel):
    model_config = ConfigDict(frozen=True, extra="allow")

    name: str = Field(description="The offending parameter or body field (dotted path, e.g. trigger.t_sim)")
    reason: str


class Problem(BaseModel):
    """RFC 9457 problem details (``application/problem+json``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    errors: list[ParameterError] | None = Field(default=None, description="For 422: each bad parameter or field")


class ProblemError(Exception):
    """Raised by an endpoint or dependency to answer with problem details."""

    def __init__(self, status: int, detail: str, errors: list[dict[str, str]] | None = None,
                 headers: Mapping[str, str] | None = None, title: str | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.errors = errors
        self.headers = dict(headers) if headers else None
        self.title = title


def problem(status: int, detail: str, errors: Sequence[Mapping[str, str]] | None = None,
            headers: Mapping[str, str] | None = None, title: str | None = None) -> JSONResponse:
    body: dict[str, Any] = {"type": "about:blank", "title": title or HTTPStatus(status).phrase, "status": status,
                            "detail": detail}
    if errors is not None:
        body["errors"] = [dict(e) for e in errors]
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers=dict(headers) if headers else None)


def unprocessable(errors: Sequence[Mapping[str, str]], title: str | None = None) -> ProblemError:
    """The one 422 of both services: ``detail`` lists the names and reasons, ``errors`` each of them."""
    return ProblemError(422, bad_params(errors), [dict(e) for e in errors], title=title)


def bad_params(errors: Sequence[Mapping[str, str]]) -> str:
    plural = "s" if len({e["name"] for e in errors}) > 1 else ""
    return f"invalid parameter{plural} " + "; ".join(f"'{e['name']}': {e['reason']}" for e in errors[:10])


def param_name(loc: Any) -> str:
    """``("query", "limit")`` -> ``limit``; ``("body", "trigger", "t_sim")`` -> ``trigger.t_sim``."""
    parts = [str(p) for p in loc] if isinstance(loc, list | tuple) else [str(loc)]
    if parts and parts[0] in _LOC_KINDS:
        parts = parts[1:]
    return ".".join(parts) or "body"


def validation_errors(errors: Iterable[Mapping[str, Any]],
                      reason: Callable[[str, Mapping[str, Any]], str] | None = None) -> list[dict[str, str]]:
    """pydantic errors as ``{"name", "reason"}``: the parameter and the message, never the input.

    ``reason(name, error)`` may replace the message (e.g. one text for any bad cursor).
    """
    out = []
    for e in errors:
        if e.get("type") == "json_invalid":  # loc is ("body", <character offset>): the body as a whole
            out.append({"name": "body", "reason": "not valid JSON"})
            continue
        name = param_name(e.get("loc", ()))
        out.append({"name": name, "reason": reason(name, e) if reason else str(e.get("msg", ""))})
    return out


def install(app: FastAPI, *, reason: Callable[[str, Mapping[str, Any]], str] | None = None,
            not_found: str = "no such resource") -> None:
    """Register the problem handlers on ``app`` (see the module doc).

    ``reason`` may replace a 422's message per parameter.
    """

    @app.exception_handler(ProblemError)
    async def on_problem(_request: Request, exc: ProblemError) -> JSONResponse:
        return problem(exc.status, exc.detail, exc.errors, exc.headers, exc.title)

    @app.exception_handler(RequestValidationError)
    async def on_validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = validation_errors(exc.errors(), reason)
        return problem(422, bad_params(errors), errors)

    @app.exception_handler(StarletteHTTPException)
    async def on_http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400 and exc.detail == _UNPARSED:  # FastAPI's body that is not JSON: a bad body
            errors = [{"name": "body", "reason": "not valid JSON"}]
            return problem(422, bad_params(errors), errors)
        detail = not_found if exc.status_code == 404 else str(exc.detail)
        headers = dict(exc.headers) if exc.headers else {}
        if exc.status_code == 405:  # Allow lists every method of the path, not just those of the first route
            methods = allowed_methods(app, request)
            if methods:
                headers["Allow"] = ", ".join(sorted(methods))
        return problem(exc.status_code, detail, headers=headers or None)


_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


def allowed_methods(app: FastAPI, request: Request) -> set[str]:
    """Every method a route of ``app`` fully matches at the request's path (routers included)."""
    out = set()
    for method in _METHODS:
        scope = {**request.scope, "method": method}
        if any(route.matches(scope)[0] is Match.FULL for route in app.router.routes):
            out.add(method)
    return out


_TEXT = {400: "Bad request", 401: "No or a malformed bearer token", 403: "A wrong bearer token, or writes disabled",
         404: "Unknown id", 409: "Conflict with the current state", 413: "Request body too large",
         415: "Unsupported media type", 422: "A bad parameter or body field (named in `detail` and `errors`)",
         500: "Server error", 503: "Not available"}


def responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` of problem answers (``$ref: Problem``, ``application/problem+json``)."""
    return {s: {"model": Problem, "description": _TEXT.get(s, HTTPStatus(s).phrase), "content": {PROBLEM: {}}}
            for s in statuses}


def fix_openapi(app: FastAPI, extend: Callable[[dict[str, Any]], None] | None = None) -> None:
    """FastAPI documents every response model as ``application/json``: move problems to problem+json.

    ``extend(doc)`` may add to the document once, when it is first built.
    """
    base = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            doc = base()
            for operation in (op for path in doc["paths"].values() for op in path.values()):
                for response in operation.get("responses", {}).values():
                    content = response.get("content", {})
                    if PROBLEM in content and "application/json" in content:
                        content[PROBLEM] = content.pop("application/json")
            if extend is not None:
                extend(doc)
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
