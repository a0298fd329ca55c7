"""mitm-proxy imperative shell and composition root: Zenoh in/out, control, REST.

Threads:

- Zenoh callbacks only copy the sample into a bounded :class:`~tod_common.zenoh_io.Inbox`
  (one per direction; overflow is counted) or a query into a bounded queue; they
  never block and never call Zenoh.
- ``mitm-cmd`` drains ``tod/*/cmd/operator`` -> :meth:`Relay.on_command` -> ``tod/<v>/cmd/vehicle``.
- ``mitm-tel`` drains ``tod/*/telemetry/raw`` -> :meth:`Relay.on_telemetry` -> ``tod/<v>/telemetry``.
  One worker per direction keeps every key in order and keeps telemetry off the command path.
- ``mitm-ctl`` answers queries on ``tod/mitm/**`` (JSON, same objects as REST):

  ========================  =====================  ===========================================
  key                       payload                reply
  ========================  =====================  ===========================================
  tod/mitm/attacks          -                      ``{"attacks": [...]}``
  tod/mitm/attacks/start    AttackSpec JSON        the attack (``reply_err`` 422/409 problem)
  tod/mitm/attacks/stop     ``{"id": ...}`` or -   ``{"stopped": [...]}`` (all when no id; 404)
  tod/mitm/status           -                      status (forwarded, modified, attacks)
  ========================  =====================  ===========================================

- uvicorn serves :func:`tod_mitm_proxy.api.create_app` in its own thread.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
from pathlib import Path
from typing import Any

import zenoh
from prometheus_client import CollectorRegistry
from pydantic import TypeAdapter, ValidationError

from tod_common.zenoh_io import Inbox, declare_publisher
from tod_mitm_proxy.api import ApiServer, create_app
from tod_mitm_proxy.attacks import AttackSpec
from tod_mitm_proxy.relay import AttackConflict, AttackController, Relay, RelayMetrics
from tod_mitm_proxy.settings import MitmSettings
from tod_proto import keys

log = logging.getLogger("tod.mitm_proxy")

CONTROL_KEY = f"{keys.MITM_PREFIX}/**"
MAX_QUERY_BYTES = 256 * 1024
_POLL_S = 0.2
_SPEC_LIST = TypeAdapter(list[AttackSpec])


def load_attacks_file(path: Path) -> list[AttackSpec]:
    """A JSON list of AttackSpec (or ``{"attacks": [...]}``); raises ValidationError/ValueError."""
    raw = json.loads(path.read_text(encoding="utf-8"))
    if isinstance(raw, dict) and "attacks" in raw:
        raw = raw["attacks"]
    return _SPEC_LIST.validate_python(raw)


class ControlHandler:
    """Answers the Zenoh control queries (pure over the controller; the shell replies)."""

    def __init__(self, controller: AttackController) -> None:
        self.controller = controller

    def handle(self, key: str, payload: bytes | None, parameters: str = "") -> tuple[bool, dict[str, Any]]:
        """(ok, body): ok False means a ``reply_err`` with a problem body."""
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
                    422, "Invalid attack specification", "body: an AttackSpec JSON object is required"
                )
            try:
                spec = AttackSpec.model_validate_json(payload)
            except ValidationError as exc:
                errors = [
                    {
                        "field": ".".join(str(p) for p in e["loc"]) or "body",
                        "message": e["msg"],
                        "type": e["type"],
                    }
                    for e in exc.errors()
                ]
                detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors[:10])
                return False, _problem(422, "Invalid attack specification", detail, errors=errors)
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
        return False, _problem(
            404,
            "Not Found",
            "use tod/mitm/attacks, tod/mitm/attacks/start, tod/mitm/attacks/stop or tod/mitm/status",
        )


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
    ) -> None:
        self.settings = settings
        self.session = session
        self.registry = registry if registry is not None else CollectorRegistry()
        self.controller = controller or AttackController(settings.max_live_attacks, settings.max_attack_history)
        self.metrics = RelayMetrics(self.registry, self.controller, log)
        self.relay = Relay(self.controller, self.metrics, log, max_vehicles=settings.max_vehicles)
        self.control = ControlHandler(self.controller)
        self._cmd_inbox = Inbox(settings.inbox_size, on_overflow=self.relay.reject_overflow)
        self._tel_inbox = Inbox(settings.inbox_size, on_overflow=self.relay.reject_overflow)
        self._queries: queue.Queue[Any] = queue.Queue(maxsize=64)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._decls: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self.api: ApiServer | None = None
        self._serve_api = serve_api
        self._ready = False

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
                create_app(self.controller, self.registry, ready=lambda: self._ready),
                self.settings.api_host,
                self.settings.api_port,
            )
            self.api.start()
            log.info("REST API on %s", self.api.url)
        self._ready = True
        log.info(
            "relaying %s -> cmd/vehicle and %s -> telemetry",
            keys.wildcard(keys.CMD_OPERATOR),
            keys.wildcard(keys.TELEMETRY_RAW),
        )

    def stop(self) -> None:
        self._ready = False
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        if self.api is not None:
            self.api.stop()
        for d in (*self._decls, *self._publishers.values()):
            with contextlib.suppress(Exception):  # best effort on shutdown (session may be closed)
                d.undeclare()
        self._decls.clear()
        self._publishers.clear()

    def run(self, stop: threading.Event) -> None:
        self.start()
        try:
            stop.wait()
        finally:
            self.stop()

    # -- Zenoh callbacks (never block, never call Zenoh) ----------------------

    def _on_query(self, query: Any) -> None:
        try:
            self._queries.put_nowait(query)
        except queue.Full:
            self.relay.reject_overflow("control")

    # -- workers --------------------------------------------------------------

    def _publisher(self, key: str) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            pub = declare_publisher(self.session, key)
            self._publishers[key] = pub
        return pub

    def _cmd_loop(self) -> None:
        self._drain(self._cmd_inbox, self.relay.on_command)

    def _tel_loop(self) -> None:
        self._drain(self._tel_inbox, self.relay.on_telemetry)

    def _drain(self, inbox: Inbox, handle: Any) -> None:
        while not self._stop.is_set():
            item = inbox.get(_POLL_S)
            if item is None:
                continue
            try:
                out = handle(item.key, item.payload)
                if out is not None:
                    self._publisher(out.key).put(out.payload)
            except Exception:  # one bad sample must not stop the relay
                log.exception("relay failed on a sample of %s", item.stream)

    def _ctl_loop(self) -> None:
        while not self._stop.is_set():
            try:
                query = self._queries.get(timeout=_POLL_S)
            except queue.Empty:
                continue
            try:
                key = str(query.key_expr)
                payload = query.payload.to_bytes() if query.payload is not None else None
                ok, body = self.control.handle(key, payload, str(query.parameters))
                data = json.dumps(body).encode()
                if ok:
                    query.reply(key, data, encoding=zenoh.Encoding.APPLICATION_JSON)
                else:
                    query.reply_err(data, encoding=zenoh.Encoding.APPLICATION_JSON)
            except Exception:  # a bad query must not stop the control loop
                log.exception("control query failed")
            finally:
                with contextlib.suppress(Exception):
                    query.drop()
