"""detector imperative shell: Zenoh ingest -> core -> repository -> Zenoh alerts.

Zenoh callbacks only copy the sample into a bounded :class:`Inbox`; one worker
thread decodes, runs the core, persists every alert through the repository
*before* publishing it on ``tod/<v>/alerts``. The REST API reads the repository
and, through :class:`DetectorService` (lock-protected), the live vehicle state.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import zenoh
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from tod_common.badinput import RejectCounter
from tod_common.zenoh_io import Inbox, Received, declare_publisher
from tod_detector.alerts_wire import to_proto
from tod_detector.core import DetectorCore, TooManyVehicles
from tod_detector.model import Alert, NewAlert
from tod_detector.repository import AlertRepository
from tod_proto import codec, keys, tod_pb2

log = logging.getLogger("tod.detector")

STREAMS: dict[str, type[Any]] = {
    keys.CMD_OPERATOR: tod_pb2.ControlCommand,
    keys.TELEMETRY: tod_pb2.Telemetry,
    keys.MISSION: tod_pb2.Mission,
    keys.CONTEXT: tod_pb2.ContextEvent,
}
LAG_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
PROC_BUCKETS = (0.00002, 0.00005, 0.0001, 0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.05)


class Metrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.messages = Counter("tod_detector_messages_total", "Messages received, by stream and result",
                                ["stream", "result"], registry=registry)
        self.alerts = Counter("tod_detector_alerts_total", "Alerts raised or updated, by kind and status",
                              ["kind", "status"], registry=registry)
        self.ingest_lag = Histogram("tod_detector_ingest_lag_seconds",
                                    "Wall time from a message's send (t_wall_ns) to its processing",
                                    buckets=LAG_BUCKETS, registry=registry)
        self.processing = Histogram("tod_detector_processing_seconds", "Processing time of one message",
                                    buckets=PROC_BUCKETS, registry=registry)
        self.vehicles = Gauge("tod_detector_vehicles", "Vehicles with live state", registry=registry)
        self.queue = Gauge("tod_detector_queue_depth", "Samples waiting for the worker", registry=registry)
        self.rejected = RejectCounter(registry, "tod_detector_rejected_messages_total", log)


class DetectorService:
    def __init__(self, session: zenoh.Session, core: DetectorCore, repo: AlertRepository,
                 registry: CollectorRegistry, *, queue_size: int = 50_000, tick_s: float = 0.1) -> None:
        self.tick_s = tick_s
        self.session = session
        self.core = core
        self.repo = repo
        self.metrics = Metrics(registry)
        self.inbox = Inbox(maxsize=queue_size, on_overflow=lambda s: self.metrics.rejected.reject("overflow", s))
        self.lock = threading.Lock()  # guards the core (worker writes, API reads)
        self._decl: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self._alert_seq = 0
        self._asked: set[str] = set()
        self.zenoh_ok = False

    def declare(self) -> None:
        for stream in STREAMS:
            self._decl.append(self.session.declare_subscriber(keys.wildcard(stream), self.inbox.callback(stream)))
        self.zenoh_ok = True

    def _ask_mission(self, vid: str) -> None:
        """Query the vehicle's mission (the reply lands in the inbox, never handled in the callback)."""
        if vid in self._asked or len(self._asked) > 10 * self.core.config.max_vehicles:
            return
        self._asked.add(vid)

        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                self.inbox.callback(keys.MISSION)(reply.ok)

        self.session.get(keys.vehicle_key(vid, keys.MISSION), on_reply, timeout=2.0)

    def handle(self, item: Received) -> list[Alert]:
        stream = item.stream
        t0 = time.perf_counter()
        vid = keys.parse_vehicle_key(item.key, stream)
        if vid is None:
            self.metrics.rejected.reject("bad_vehicle_id", item.key[:80])
            self.metrics.messages.labels(stream=stream, result="rejected").inc()
            return []
        try:
            msg = codec.decode(STREAMS[stream], item.payload, key_vehicle=vid)
        except codec.BadMessage as exc:
            self.metrics.rejected.reject(exc.reason, exc.detail)
            self.metrics.messages.labels(stream=stream, result="rejected").inc()
            return []
        self.metrics.ingest_lag.observe(max(0.0, (time.time_ns() - msg.header.t_wall_ns) / 1e9))
        now = time.monotonic()
        try:
            with self.lock:
                known = vid in self.core.tracks
                if stream == keys.TELEMETRY:
                    new = self.core.on_telemetry(vid, msg, now)
                elif stream == keys.CMD_OPERATOR:
                    new = self.core.on_command(vid, msg, now)
                elif stream == keys.MISSION:
                    new = self.core.on_mission(vid, msg, now)
                else:
                    new = self.core.on_context(vid, msg, now)
                needs_mission = self.core.tracks[vid].ref is None
                self.metrics.vehicles.set(len(self.core.tracks))
        except TooManyVehicles:
            self.metrics.rejected.reject("too_many_vehicles", vid)
            self.metrics.messages.labels(stream=stream, result="rejected").inc()
            return []
        except ValueError as exc:  # a mission that does not parse
            self.metrics.rejected.reject("malformed", f"{stream}: {exc}")
            self.metrics.messages.labels(stream=stream, result="rejected").inc()
            return []
        if needs_mission and (not known or stream == keys.TELEMETRY):
            self._ask_mission(vid)
        self.metrics.messages.labels(stream=stream, result="accepted").inc()
        stored = self.raise_alerts(new)
        self.metrics.processing.observe(time.perf_counter() - t0)
        return stored

    def raise_alerts(self, new: list[NewAlert]) -> list[Alert]:
        out = []
        for a in new:
            alert, _created = self.repo.upsert(a)  # persisted before it is published
            self.metrics.alerts.labels(kind=str(alert.kind), status=str(alert.status)).inc()
            self.publish(alert)
            out.append(alert)
            log.info("alert %s %s %s %s: %s", alert.id, alert.vehicle_id, alert.kind, alert.status, alert.summary)
        return out

    def publish(self, alert: Alert) -> None:
        pub = self._pubs.get(alert.vehicle_id)
        if pub is None:
            if len(self._pubs) >= self.core.config.max_vehicles:
                self._pubs.pop(next(iter(self._pubs))).undeclare()
            pub = self._pubs[alert.vehicle_id] = declare_publisher(
                self.session, keys.vehicle_key(alert.vehicle_id, keys.ALERTS))
        pub.put(to_proto(alert, self._alert_seq).SerializeToString())
        self._alert_seq += 1

    def sweep(self) -> None:
        with self.lock:
            new, evicted = self.core.sweep(time.monotonic())
            self.metrics.vehicles.set(len(self.core.tracks))
        self._asked.difference_update(evicted)
        for vid in evicted:
            pub = self._pubs.pop(vid, None)
            if pub is not None:
                pub.undeclare()
        self.raise_alerts(new)

    def flush(self) -> list[Alert]:
        """The physics stage's batched model call for every window that became ready this tick."""
        t0 = time.perf_counter()
        with self.lock:
            new = self.core.flush_physics()
        if new:
            self.metrics.processing.observe(time.perf_counter() - t0)
        return self.raise_alerts(new)

    def run(self, stop: threading.Event) -> None:
        self.declare()
        next_sweep = time.monotonic() + 0.5
        next_flush = time.monotonic() + self.tick_s
        while not stop.is_set():
            item = self.inbox.get(timeout=min(0.1, self.tick_s))
            if item is not None:
                try:
                    self.handle(item)
                except Exception as exc:  # never let one message take the detector down
                    log.exception("internal error on %s", item.key[:80])
                    self.metrics.rejected.reject("internal_error", repr(exc))
            if time.monotonic() >= next_flush:
                next_flush = time.monotonic() + self.tick_s
                try:
                    self.flush()
                except Exception as exc:
                    log.exception("internal error in the physics stage")
                    self.metrics.rejected.reject("internal_error", repr(exc))
            if time.monotonic() >= next_sweep:
                self.metrics.queue.set(self.inbox.qsize())
                self.sweep()
                next_sweep = time.monotonic() + 0.5
        for d in (*self._decl, *self._pubs.values()):
            d.undeclare()
        self.zenoh_ok = False
