"""mitm-proxy imperative shell and composition root: Zenoh in/out, control, REST.

Threads:

- Zenoh callbacks only copy the sample into a bounded :class:`~tod_common.zenoh_io.Inbox`
  (one per direction; overflow is counted) or a query into a bounded queue; they
  never block and never call Zenoh.
- ``mitm-cmd`` drains ``tod/*/cmd/operator`` -> :meth:`Relay.on_command` -> ``tod/<v>/cmd/vehicle``.
- ``mitm-tel`` drains ``tod/*/telemetry/raw`` -> :meth:`Relay.on_telemetry` -> ``tod/<v>/telemetry``,
  plus the extra messages the relay asks for (a ``context_forge`` attack's forged ``tod/<v>/context``).
  One worker per direction keeps every key in order and keeps telemetry off the command path.
- ``mitm-ctl`` answers queries on ``tod/mitm/**`` (JSON, same objects as REST):

  ========================  =====================  ===========================================
  key                       payload                reply
  ========================  =====================  ===========================================
  tod/mitm/attacks          -                      ``{"attacks": [...]}``
  tod/mitm/attacks/start    AttackSpec (any form)  the attack (``reply_err`` 422/409/413 problem)
  tod/mitm/attacks/stop     ``{"id": ...}`` or -   ``{"stopped": [...]}`` (all when no id; 404)
  tod/mitm/status           -                      status (forwarded, modified, attacks)
  ========================  =====================  ===========================================

  Only queries whose key expression is *included* in ``tod/mitm/**`` are answered;
  a query that merely intersects it (``tod/*/mission``, ``tod/**``) is someone
  else's: no reply at all (counted as ``ignored``). Any other key under
  ``tod/mitm/`` gets a 404 problem.

- uvicorn serves :func:`tod_mitm_proxy.api.create_app` in its own thread.

Each worker keeps its own publishers in a bounded :class:`~tod_mitm_proxy.relay.IdleLru`
(undeclared when idle or least recently used), so per-vehicle Zenoh state stays
bounded. An exception in a worker is counted and logged once per cause per interval
(``tod_mitm_internal_errors_total{where}``); the worker carries on.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
from functools import partial
from pathlib import Path
from typing import Any

import zenoh
from prometheus_client import CollectorRegistry, Counter

from tod_common.keyring import Keyring, symmetric_only
from tod_common.zenoh_io import Inbox, connected, declare_publisher, declare_telemetry_publisher
from tod_mitm_proxy import specwire
from tod_mitm_proxy.api import ApiServer, create_app, errors_of
from tod_mitm_proxy.attacks import AttackSpec
from tod_mitm_proxy.relay import AttackConflict, AttackController, IdleLru, Relay, RelayMetrics
from tod_mitm_proxy.settings import MitmSettings
from tod_proto import codec, keys

log = logging.getLogger("tod.mitm_proxy")

CONTROL_KEY = f"{keys.MITM_PREFIX}/**"
#: The exact control keys (anything else under tod/mitm/ gets a 404 problem).
CONTROL_KEYS = tuple(f"{keys.MITM_PREFIX}/{op}" for op in ("attacks", "attacks/start", "attacks/stop", "status"))
MAX_QUERY_BYTES = 256 * 1024
#: Labels of ``tod_mitm_control_queries_total{result}``.
QUERY_RESULTS = ("ok", "error", "ignored", "overflow")
#: Every reason of ``tod_mitm_rejected_messages_total`` (each series exists at 0 from the start): the codec's,
#: and a full inbox.
REJECT_REASONS = (*codec.REASONS, "overflow")
#: Every ``where`` of ``tod_mitm_internal_errors_total``: each relay direction and its publisher clean-up, the
#: control queryable, the REST API and its readiness checks.
ERROR_WHERES = ("command", "telemetry", "command.undeclare", "telemetry.undeclare", "control", "api", "readiness")
_POLL_S = 0.2
_SWEEP_S = 1.0


def load_attacks_file(path: Path) -> list[AttackSpec]:
    """The specs of an ``--attacks-file`` (JSON list, ``{"attacks": [...]}``, or binary ``tod.v1.AttackList``;
    each spec in any JSON form, see :mod:`tod_mitm_proxy.specwire`); raises OSError or SpecError."""
    return specwire.specs_from_file(path.read_bytes())
#: The relayed telemetry (tod/<v>/telemetry) is published batched (not express), as vehicle-sim's; commands express.
_TELEMETRY_SUFFIX = "/" + keys.TELEMETRY


class ControlHandler:
    """Answers the Zenoh control queries (pure over the controller; the shell replies)."""

    def __init__(self, controller: AttackController) -> None:
        self.controller = controller

    def handle(
        self, key: str, payload: bytes | None, parameters: str = "", encoding: str | None = None
    ) -> tuple[bool, dict[str, Any]]:
        """(ok, body): ok False means a ``reply_err`` with a problem body.

        ``encoding`` is the query's payload encoding: ``application/protobuf`` (or
        ``application/x-protobuf``) = binary AttackSpec, ``application/json`` = JSON,
        anything else = JSON when it parses as JSON, else binary.
        """
        if payload is not None and len(payload) > MAX_QUERY_BYTES:
            return False, _problem(413, "Payload Too Large", f"control payloads are limited to {MAX_QUERY_BYTES} bytes")
        prefix = keys.MITM_PREFIX + "/"
        op = key[len(prefix) :] if key.startswith(prefix) else ""
        if op == "attacks":
            return True, {"attacks": [a.to_json() for a in self.controller.list()]}
        if op == "status":
            return True, self.controller.status().to_json()
        if op == "attacks/start":
            if not payload:
                return False, _problem(
                    422, "Invalid attack specification", "body: an AttackSpec JSON object is required",
                    errors=[{"name": "body", "reason": "an AttackSpec JSON object is required"}],
                )
            try:
                spec = specwire.from_payload(payload, encoding)
            except specwire.SpecError as exc:
                return False, _problem(422, exc.title, exc.detail, errors=errors_of(exc.errors))
            try:
                return True, self.controller.start(spec).to_json()
            except AttackConflict as exc:
                return False, _problem(409, "Conflict", str(exc))
        if op == "attacks/stop":
            attack_id = _stop_id(payload, parameters)
            if attack_id is None:
                return True, {"stopped": [a.to_json() for a in self.controller.stop_all()]}
            view = self.controller.stop(attack_id)
            if view is None:
                return False, _problem(404, "Not Found", f"no attack with id {attack_id[:80]!r}")
            return True, {"stopped": [view.to_json()]}
        return False, _problem(404, "Not Found", "use " + ", ".join(CONTROL_KEYS))


def _problem(status: int, title: str, detail: str, **extra: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"type": "about:blank", "title": title, "status": status, "detail": detail}
    body.update(extra)
    return body


def _stop_id(payload: bytes | None, parameters: str) -> str | None:
    if payload:
        try:
            doc = json.loads(payload)
        except ValueError:
            doc = None
        if isinstance(doc, dict) and isinstance(doc.get("id"), str):
            return str(doc["id"])
        if isinstance(doc, str):
            return doc
    for part in parameters.split(";"):
        name, _, value = part.partition("=")
        if name == "id" and value:
            return value
    return None


class MitmService:
    """Wires Zenoh, the relay, the controller and the REST API together."""

    def __init__(
        self,
        settings: MitmSettings,
        session: zenoh.Session,
        registry: CollectorRegistry | None = None,
        controller: AttackController | None = None,
        serve_api: bool = True,
        insider: Keyring | None = None,
        egress: zenoh.Session | None = None,
    ) -> None:
        """``insider``: the symmetric keys the relay re-signs what it modifies with (None: it holds no keys).
        ``egress``: the session the relayed streams are published on (default ``session``). Give it a session
        of its own: a session holding a declared publisher per vehicle pays for them on every sample it
        receives (2,000: ~4 -> ~41 µs CPU per received sample, ~4 with them on a second session; ``python -m
        tod_lab.bench_subscribers --vehicles 2000 --modes wild,wild+pubs,wild+pubs-apart``)."""
        self.settings = settings
        self.session = session
        self.egress = egress if egress is not None else session
        self.registry = registry if registry is not None else CollectorRegistry()
        self.controller = controller or AttackController(settings.max_live_attacks, settings.max_attack_history)
        self.metrics = RelayMetrics(self.registry, self.controller, log)
        self.metrics.rejected.declare(REJECT_REASONS)  # every series at 0 from the start, for rate() and alerts
        self.metrics.errors.declare(ERROR_WHERES)
        self.relay = Relay(
            self.controller, self.metrics, log, max_vehicles=settings.max_vehicles, idle_s=settings.vehicle_idle_s,
            insider=None if insider is None else symmetric_only(insider),
        )
        self.queries = Counter(
            "tod_mitm_control_queries", "Zenoh control queries, by result", ["result"], registry=self.registry
        )
        for r in QUERY_RESULTS:
            self.queries.labels(result=r)
        self._control_ke = zenoh.KeyExpr(CONTROL_KEY)
        self.control = ControlHandler(self.controller)
        self._cmd_inbox = Inbox(settings.inbox_size, on_overflow=self.relay.reject_overflow)
        self._tel_inbox = Inbox(settings.inbox_size, on_overflow=self.relay.reject_overflow)
        self._queries: queue.Queue[Any] = queue.Queue(maxsize=64)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._decls: list[Any] = []
        self._caches: list[IdleLru[str, Any]] = []
        self.api: ApiServer | None = None
        self._serve_api = serve_api
        self._started = False

    # -- health -----------------------------------------------------------------

    def readiness(self) -> dict[str, bool]:
        """The /readyz checks: started, and the Zenoh session connected to a router or peer right now."""
        return {"started": self._started,
                "zenoh": connected(self.session) and (self.egress is self.session or connected(self.egress))}

    def alive(self) -> bool:
        """Liveness: every worker thread runs (before start: nothing to run yet, alive)."""
        return all(t.is_alive() for t in self._threads) or self._stop.is_set()

    # -- lifecycle ------------------------------------------------------------

    def start(self) -> None:
        if self.settings.attacks_file is not None:
            for spec in load_attacks_file(self.settings.attacks_file):
                view = self.controller.start(spec)
                log.info(json.dumps({"event": "attack_armed", "attack_id": view.id, "source": "attacks_file"}))
        s = self.session
        self._decls.append(s.declare_subscriber(keys.wildcard(keys.CMD_OPERATOR), self._cmd_inbox.callback("cmd")))
        self._decls.append(s.declare_subscriber(keys.wildcard(keys.TELEMETRY_RAW), self._tel_inbox.callback("tel")))
        self._decls.append(s.declare_queryable(CONTROL_KEY, self._on_query))
        for name, target in (
            ("mitm-cmd", self._cmd_loop),
            ("mitm-tel", self._tel_loop),
            ("mitm-ctl", self._ctl_loop),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        if self._serve_api:
            self.api = ApiServer(
                create_app(self.controller, self.registry, self.readiness, live=self.alive,
                           errors=self.metrics.errors),
                self.settings.api_host,
                self.settings.api_port,
            )
            self.api.start()
            log.info("REST API on %s", self.api.url)
        self._started = True
        log.info(
            "relaying %s -> cmd/vehicle and %s -> telemetry",
            keys.wildcard(keys.CMD_OPERATOR),
            keys.wildcard(keys.TELEMETRY_RAW),
        )

    def stop(self) -> None:
        self._started = False
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        if self.api is not None:
            self.api.stop()
        pubs = [pub for cache in self._caches for pub in cache.clear()]
        for d in (*self._decls, *pubs):
            with contextlib.suppress(Exception):  # best effort on shutdown (session may be closed)
                d.undeclare()
        self._decls.clear()
        self._caches.clear()

    def run(self, stop: threading.Event) -> None:
        self.start()
        try:
            stop.wait()
        finally:
            self.stop()

    # -- Zenoh callbacks (never block, never call Zenoh) ----------------------

    def _on_query(self, query: Any) -> None:
        # Only queries *included* in tod/mitm/** are ours; tod/*/mission or tod/** merely intersect
        # it (a pure key-expression test, no Zenoh I/O). Not keeping the query = no reply from us.
        try:
            ours = self._control_ke.includes(query.key_expr)
        except Exception:
            ours = False
        if not ours:
            self.queries.labels(result="ignored").inc()
            return
        try:
            self._queries.put_nowait(query)
        except queue.Full:
            self.queries.labels(result="overflow").inc()
            self.relay.reject_overflow("control")

    # -- workers --------------------------------------------------------------

    def _new_cache(self) -> IdleLru[str, Any]:
        cache: IdleLru[str, Any] = IdleLru(self.settings.max_vehicles, self.settings.vehicle_idle_s)
        self._caches.append(cache)
        return cache

    def _cmd_loop(self) -> None:
        self._drain(self._cmd_inbox, self.relay.on_command, "command", sweep=True)

    def _tel_loop(self) -> None:
        self._drain(self._tel_inbox, self.relay.on_telemetry, "telemetry", sweep=False)

    def _drain(self, inbox: Inbox, handle: Any, where: str, sweep: bool) -> None:
        """One direction: relay every sample; this thread owns its publishers (bounded, idle ones undeclared)."""
        publishers = self._new_cache()
        next_sweep = time.monotonic() + _SWEEP_S
        while not self._stop.is_set():
            item = inbox.get(_POLL_S)
            if time.monotonic() >= next_sweep:
                next_sweep = time.monotonic() + _SWEEP_S
                self._undeclare(publishers.expire(), where)
                if sweep:
                    self.relay.sweep()
            if item is None:
                continue
            try:
                out = handle(item.key, item.payload)
                if out is not None:
                    self._put(publishers, out.key, out.payload, where)
                    for extra in out.extra:  # e.g. a forged ContextEvent (context_forge)
                        self._put(publishers, extra.key, extra.payload, where)
            except Exception as exc:  # one bad sample must not stop the relay
                self.metrics.errors.report(where, exc, item.key[:80])

    def _put(self, publishers: IdleLru[str, Any], key: str, payload: bytes, where: str) -> None:
        declare = declare_telemetry_publisher if key.endswith(_TELEMETRY_SUFFIX) else declare_publisher
        pub, evicted = publishers.touch(key, partial(declare, self.egress, key))
        self._undeclare(evicted, where)
        pub.put(payload)

    def _undeclare(self, evicted: list[Any], where: str) -> None:
        for ev in evicted:
            try:
                ev.value.undeclare()
            except Exception as exc:
                self.metrics.errors.report(f"{where}.undeclare", exc)

    def _ctl_loop(self) -> None:
        while not self._stop.is_set():
            try:
                query = self._queries.get(timeout=_POLL_S)
            except queue.Empty:
                continue
            try:
                key = str(query.key_expr)
                payload = query.payload.to_bytes() if query.payload is not None else None
                encoding = str(query.encoding) if query.encoding is not None else None
                ok, body = self.control.handle(key, payload, str(query.parameters), encoding)
                data = json.dumps(body).encode()
                if ok:
                    query.reply(key, data, encoding=zenoh.Encoding.APPLICATION_JSON)
                else:
                    query.reply_err(data, encoding=zenoh.Encoding.APPLICATION_JSON)
                self.queries.labels(result="ok" if ok else "error").inc()
            except Exception as exc:  # a bad query must not stop the control loop
                self.metrics.errors.report("control", exc)
            finally:
                with contextlib.suppress(Exception):
                    query.drop()
