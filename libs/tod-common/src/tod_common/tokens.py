"""Bearer tokens on the write endpoints of the services' REST apps.

Who may arm an attack on the MITM or change the detector's state is whoever holds
the service's token. Configuration, read once at start-up (``<P>`` = ``TOD_MITM`` or
``TOD_DETECTOR``):

- ``<P>_TOKEN``: the token itself, or ``<P>_TOKEN_FILE``: a file holding it (a compose
  / Kubernetes secret; surrounding whitespace and the final newline are ignored).
  Setting both is an error; an empty variable counts as unset. A token is at least :data:`MIN_TOKEN_CHARS` characters of
  the RFC 6750 ``b64token`` alphabet (``secrets.token_urlsafe(32)`` is a good one).
- **Principals** (who wrote: the actor of the detector's audit trail). The file (or the variable) may
  instead hold one ``name:token`` per line (``#`` comments and blank lines ignored), one token per
  operator or tool: ``alice:Zk3...``, ``soc-bot:Qm9...``. A name is 1..64 of ``A-Z a-z 0-9 _ . @ -``;
  names and tokens must be unique (``:`` is not in the token alphabet, so the two forms cannot be
  confused). A single token without a name identifies the principal :data:`DEFAULT_PRINCIPAL`
  (``operator``); with the insecure opt-out every writer is :data:`ANONYMOUS` (``anonymous``). The
  principal a request's token identifies is put in ``request.state.principal`` (ASGI
  ``scope["state"]["principal"]``) by :class:`WriteGuard`; an endpoint records that, never a name the
  client sent.
- Neither set: **every write is refused** (403, reason ``not_configured``): a service
  started without a token fails closed, it never silently accepts anonymous writes.
- ``<P>_INSECURE_NO_TOKEN=1``: the explicit local-development opt-out; writes are open
  to anyone who can reach the port, a warning is logged at start-up and the gauge
  ``tod_<service>_http_auth_required`` reads 0. Combining it with a token is an error.

Checking (:func:`check`, pure): every request whose method is not safe (anything but
GET, HEAD, OPTIONS) must carry exactly one ``Authorization: Bearer <token>`` header.
Missing or malformed -> 401 with ``WWW-Authenticate: Bearer``; a wrong token -> 403.
The comparison is constant time (:func:`hmac.compare_digest` on SHA-256 digests, so
not even the length leaks). Answers are RFC 9457 problems (``application/problem+json``,
the apps' shape); failures are counted in ``tod_<service>_http_auth_failures_total{reason}``
(reasons :data:`REASONS`) and logged throttled, with method, path and peer address but
never the presented or the configured token.

:class:`WriteGuard` enforces this as pure ASGI middleware *before* routing and before
the body is read (an anonymous client cannot make the server buffer a body, and a
write route added later is protected without anyone remembering to);
:meth:`WriteAuth.dependency` is the FastAPI dependency for the write routes, which
documents the scheme in OpenAPI and checks again where the middleware is absent.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import re
from collections.abc import Callable, Coroutine, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from prometheus_client import CollectorRegistry, Gauge

from tod_common.asgi import ASGIApp, Receive, Scope, Send, send_problem
from tod_common.badinput import RejectCounter

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
MIN_TOKEN_CHARS = 16
MAX_TOKEN_CHARS = 4096
#: RFC 6750 section 2.1 ``b64token``
_B64TOKEN = re.compile(rb"[A-Za-z0-9\-._~+/]+=*")
REASONS = ("missing", "malformed", "wrong", "not_configured")
DEFAULT_PRINCIPAL = "operator"
ANONYMOUS = "anonymous"
PRINCIPAL_PATTERN = r"^[A-Za-z0-9_.@-]{1,64}$"
_PRINCIPAL = re.compile(PRINCIPAL_PATTERN)
_TRUE = frozenset({"1", "true", "yes", "on"})
_FALSE = frozenset({"", "0", "false", "no", "off"})


class TokenConfigError(ValueError):
    """The token configuration cannot be used (the message names variables and paths, never a token)."""


@dataclass(frozen=True, slots=True)
class TokenConfig:
    """The configured token (``None``: none) or named tokens, and the insecure opt-out; ``source`` says where
    they came from. ``token`` identifies :data:`DEFAULT_PRINCIPAL`; ``principals`` are ``(name, token)`` pairs."""

    token: bytes | None = field(default=None, repr=False)
    insecure: bool = False
    source: str = "none"
    principals: tuple[tuple[str, bytes], ...] = field(default=(), repr=False)

    def __post_init__(self) -> None:
        entries = self.entries
        for name, token in entries:
            _validate(token, self.source)
            if _PRINCIPAL.fullmatch(name) is None:
                raise TokenConfigError(f"{self.source}: a principal name must be 1..64 of A-Z a-z 0-9 _ . @ -")
        if len({n for n, _ in entries}) != len(entries) or len({t for _, t in entries}) != len(entries):
            raise TokenConfigError(f"{self.source}: every principal name and every token must be unique")
        if entries and self.insecure:
            raise TokenConfigError(f"{self.source}: a token and the insecure no-token opt-out contradict")

    @property
    def entries(self) -> tuple[tuple[str, bytes], ...]:
        """Every ``(principal, token)`` that may write."""
        unnamed = ((DEFAULT_PRINCIPAL, self.token),) if self.token is not None else ()
        return (*self.principals, *unnamed)

    @property
    def required(self) -> bool:
        """Whether writes need a token (True also when none is configured: then they are all refused)."""
        return not self.insecure


def _validate(token: bytes, source: str) -> None:
    if not MIN_TOKEN_CHARS <= len(token) <= MAX_TOKEN_CHARS or _B64TOKEN.fullmatch(token) is None:
        raise TokenConfigError(
            f"{source}: a token must be {MIN_TOKEN_CHARS}..{MAX_TOKEN_CHARS} characters of A-Z a-z 0-9 - . _ ~ + / "
            "(optionally ending in =); generate one with: python -c 'import secrets; print(secrets.token_urlsafe(32))'"
        )


def parse_tokens(raw: bytes, source: str, insecure: bool = False) -> TokenConfig:
    """A token, or ``name:token`` lines (see the module doc), as a :class:`TokenConfig`."""
    lines = [ln.strip() for ln in raw.strip().splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith(b"#")]
    if not any(b":" in ln for ln in lines):
        if len(lines) > 1:
            raise TokenConfigError(f"{source}: several tokens need a name each (one name:token per line)")
        return TokenConfig(lines[0] if lines else raw.strip(), insecure, source)
    pairs = []
    for ln in lines:
        name, sep, token = ln.partition(b":")
        if not sep:
            raise TokenConfigError(f"{source}: with named tokens every line must be name:token")
        pairs.append((name.strip().decode("utf-8", "replace"), token.strip()))
    return TokenConfig(None, insecure, source, tuple(pairs))


def env_prefix(service: str) -> str:
    """``mitm`` -> ``TOD_MITM`` (the variables are ``<prefix>_TOKEN``, ``_TOKEN_FILE``, ``_INSECURE_NO_TOKEN``)."""
    return "TOD_" + re.sub(r"[^A-Za-z0-9]", "_", service).upper()


def token_config(service: str, environ: Mapping[str, str] | None = None) -> TokenConfig:
    """The token configuration of ``service`` from ``environ`` (default: the process environment)."""
    env = os.environ if environ is None else environ
    p = env_prefix(service)
    # an empty variable counts as unset (so a launcher can clear one it inherited)
    value, path = env.get(f"{p}_TOKEN") or None, env.get(f"{p}_TOKEN_FILE") or None
    insecure_raw = env.get(f"{p}_INSECURE_NO_TOKEN")
    flag = (insecure_raw or "").strip().lower()
    if flag not in _TRUE | _FALSE:
        raise TokenConfigError(f"{p}_INSECURE_NO_TOKEN must be 1/true/yes or 0/false/no")
    insecure = flag in _TRUE
    if value is not None and path is not None:
        raise TokenConfigError(f"set {p}_TOKEN or {p}_TOKEN_FILE, not both")
    if path is not None:
        try:
            raw = Path(path).read_bytes()
        except OSError as exc:
            raise TokenConfigError(f"{p}_TOKEN_FILE: cannot read {path}: {exc.strerror or exc}") from None
        return parse_tokens(raw, f"{p}_TOKEN_FILE ({path})", insecure)
    if value is not None:
        return parse_tokens(value.strip().encode("utf-8", "replace"), f"{p}_TOKEN", insecure)
    return TokenConfig(None, insecure, "none")


def _digest(b: bytes) -> bytes:
    return hashlib.sha256(b).digest()


def check(config: TokenConfig, authorization: Iterable[bytes]) -> str | None:
    """``None`` if a write with these ``Authorization`` header values is allowed, else the reason (:data:`REASONS`)."""
    return identify(config, authorization)[1]


def identify(config: TokenConfig, authorization: Iterable[bytes]) -> tuple[str | None, str | None]:
    """``(principal, None)`` if a write with these ``Authorization`` values is allowed, else ``(None, reason)``.

    Every configured token is compared (constant time, no early exit), so timing tells nothing either.
    """
    entries = config.entries
    if not entries:
        return (ANONYMOUS, None) if config.insecure else (None, "not_configured")
    values = list(authorization)
    if not values:
        return None, "missing"
    if len(values) > 1:
        return None, "malformed"
    scheme, _, credentials = values[0].strip().partition(b" ")
    credentials = credentials.strip()
    if scheme.lower() != b"bearer" or len(credentials) > MAX_TOKEN_CHARS or _B64TOKEN.fullmatch(credentials) is None:
        return None, "malformed"
    presented = _digest(credentials)
    found: str | None = None
    for name, token in entries:
        if hmac.compare_digest(presented, _digest(token)):
            found = name
    return (found, None) if found is not None else (None, "wrong")


def needs_token(method: str) -> bool:
    """Whether a request with this method writes (anything not safe; unknown methods too: fail closed)."""
    return method.upper() not in SAFE_METHODS


@dataclass(frozen=True, slots=True)
class Refusal:
    status: int
    detail: str
    headers: dict[str, str]


def refusal(reason: str, realm: str) -> Refusal:
    """The answer to a refused write (status, problem detail, headers) for ``reason``."""
    challenge = f'Bearer realm="{realm}"'
    if reason == "missing":
        return Refusal(401, "this endpoint needs a bearer token (Authorization: Bearer <token>)",
                       {"WWW-Authenticate": challenge})
    if reason == "malformed":
        return Refusal(401, "the Authorization header must be exactly one 'Bearer <token>'",
                       {"WWW-Authenticate": f'{challenge}, error="invalid_request"'})
    if reason == "wrong":
        return Refusal(403, "the bearer token is not valid for this service",
                       {"WWW-Authenticate": f'{challenge}, error="invalid_token"'})
    return Refusal(403, "writes are disabled: the service was started without a token", {})


class WriteAuth:
    """A service's write authorisation: its :class:`TokenConfig`, failure counter and required gauge.

    ``service`` names the metrics (``tod_<service>_http_auth_failures_total{reason}``,
    ``tod_<service>_http_auth_required``) and the realm.
    """

    def __init__(self, service: str, config: TokenConfig, registry: CollectorRegistry,
                 logger: logging.Logger | None = None) -> None:
        self.service = service
        self.config = config
        self.realm = f"tod-{service}"
        self._log = logger or logging.getLogger(f"tod.{service}.auth")
        self.failures = RejectCounter(registry, f"tod_{service}_http_auth_failures_total", self._log,
                                      reasons=REASONS)  # every refusal reason at 0 from the start
        required = Gauge(f"tod_{service}_http_auth_required",
                         "1 if REST writes need the bearer token (0: insecure no-token opt-out)", registry=registry)
        required.set(1 if config.required else 0)
        if config.insecure:
            self._log.warning("REST writes are OPEN to anyone who reaches the port (%s_INSECURE_NO_TOKEN): "
                              "local development only", env_prefix(service))
        elif not config.entries:
            self._log.warning("no %s_TOKEN / %s_TOKEN_FILE configured: every REST write is refused",
                              env_prefix(service), env_prefix(service))

    @classmethod
    def from_env(cls, service: str, registry: CollectorRegistry, environ: Mapping[str, str] | None = None,
                 logger: logging.Logger | None = None) -> WriteAuth:
        return cls(service, token_config(service, environ), registry, logger)

    def verdict(self, method: str, authorization: Iterable[bytes], where: str) -> Refusal | None:
        """``None`` if allowed, else the refusal (counted and logged throttled; ``where`` is for the log)."""
        return self.authorize(method, authorization, where)[1]

    def authorize(self, method: str, authorization: Iterable[bytes], where: str) -> tuple[str | None, Refusal | None]:
        """``(principal, None)`` for an allowed write (``(None, None)`` for a read), else ``(None, refusal)``."""
        if not needs_token(method):
            return None, None
        principal, reason = identify(self.config, authorization)
        if reason is None:
            return principal, None
        self.failures.reject(reason, where)
        return None, refusal(reason, self.realm)

    def failure_count(self, reason: str) -> float:
        return self.failures.count(reason)

    def dependency(self) -> Callable[..., Coroutine[Any, Any, None]]:
        """A FastAPI dependency for write routes: documents HTTP bearer auth in OpenAPI and enforces it
        (raises an ``HTTPException`` 401/403 that the app's handler turns into a problem)."""
        from fastapi import HTTPException, Request, Security  # the services' framework, not tod-common's
        from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

        bearer = HTTPBearer(auto_error=False, scheme_name=f"{self.realm}-token",
                            description=f"{env_prefix(self.service)}_TOKEN (or _TOKEN_FILE) of the service")

        credentials = Security(bearer)

        async def require_token(request: Request, _credentials: Any = credentials) -> None:
            # _credentials puts the scheme into OpenAPI; the check is ours (all the headers, constant time)
            headers = request.headers.getlist("authorization")
            principal, refused = self.authorize(request.method, [h.encode("latin-1") for h in headers],
                                                _where(request.scope))
            if refused is not None:
                raise HTTPException(refused.status, refused.detail, headers=refused.headers or None)
            request.state.principal = principal

        # this module's annotations are strings and these types are imported here: give FastAPI the objects
        require_token.__annotations__ = {"request": Request, "_credentials": HTTPAuthorizationCredentials | None,
                                         "return": None}
        return require_token


def _where(scope: Scope) -> str:
    client = scope.get("client") or ("?", 0)
    return f"{scope.get('method', '')} {str(scope.get('path', ''))[:100]} from {client[0]}"


class WriteGuard:
    """Pure ASGI middleware: a write without the right bearer token is answered 401/403 before routing."""

    def __init__(self, app: ASGIApp, auth: WriteAuth) -> None:
        self.app = app
        self.auth = auth

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            headers = [v for k, v in scope.get("headers", ()) if k == b"authorization"]
            principal, refused = self.auth.authorize(str(scope.get("method", "")), headers, _where(scope))
            if refused is not None:
                await send_problem(send, refused.status, refused.detail, headers=refused.headers)
                return
            if principal is not None:
                scope.setdefault("state", {})["principal"] = principal
        await self.app(scope, receive, send)
