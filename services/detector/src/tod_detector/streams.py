"""Live server-sent event streams: alert changes (resumable) and the fleet snapshot for the map.

- **Alerts** (``GET /api/v1/alerts/stream``): ``event: alert``, ``id:`` the store's change sequence
  (:class:`~tod_detector.repository.Change`; persisted, so ``Last-Event-ID`` resumes after a
  detector restart too), ``data:`` the Alert JSON, on every create, merge and lifecycle change.
  The store is the buffer: each client reads the changes after its last id from the repository
  (in batches of :data:`BATCH`), so a replay or a burst costs no memory per client, and a client
  is woken by the store's change listener (:class:`ChangeHub`, called by the writing thread after
  the commit: ``loop.call_soon_threadsafe``, no polling; within milliseconds of the store) or, for
  changes by another process on a shared PostgreSQL store, by a poll every :data:`POLL_S`.
  A fresh client (no ``Last-Event-ID``) starts at the newest change. If the last id is ahead of
  the store (another database, or a test), the stream restarts at the newest change.
- **Fleet** (``GET /api/v1/vehicles/stream``): ``event: vehicles`` every :data:`FLEET_PERIOD_S`
  with every vehicle's live state (:class:`~tod_detector.views.FleetSnapshot`).
- **Bounded**: per client at most the two events FastAPI's SSE machinery holds plus the socket
  buffer (the generator waits while the client does not read; the ingest thread never waits
  for a client). A client that takes longer than ``send_timeout_s`` to accept one event is cut
  off (``tod_detector_sse_disconnects_total{stream,reason="slow"}``) and resumes with its
  ``Last-Event-ID``; at most ``max_clients`` streams per kind are served (else a 503 problem,
  ``reason="too_many"``). A store that fails under a stream ends it (``reason="store"``, logged
  throttled); the client reconnects with its ``Last-Event-ID``. Heartbeats: FastAPI's SSE sends a
  ``: ping`` comment every 15 s of quiet.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from fastapi.concurrency import run_in_threadpool
from fastapi.sse import ServerSentEvent
from prometheus_client import CollectorRegistry, Counter, Gauge

from tod_common.badinput import Throttle
from tod_detector.repository import AlertRepository, Change
from tod_detector.views import FleetSnapshot, VehicleDirectory

BATCH = 200
POLL_S = 1.0
FLEET_PERIOD_S = 0.5
STREAMS = ("alerts", "vehicles")
REASONS = ("slow", "too_many", "store")
_log = logging.getLogger(__name__)
T = TypeVar("T")


class _StoreFailed(Exception):
    """Internal: the store failed under a stream (the stream ends)."""


class StreamMetrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.clients = Gauge("tod_detector_sse_clients", "Open event-stream clients, by stream", ["stream"],
                             registry=registry)
        self.events = Counter("tod_detector_sse_events", "Events sent on the event streams, by stream", ["stream"],
                              registry=registry)
        self.disconnects = Counter("tod_detector_sse_disconnects",
                                   "Event-stream clients cut off or refused by the server, by stream and reason "
                                   "(slow: did not take an event in time; too_many: over the client limit; "
                                   "store: the store failed)",
                                   ["stream", "reason"], registry=registry)
        for stream in STREAMS:
            self.clients.labels(stream)
            self.events.labels(stream)
            for reason in ("slow", "too_many", "store"):
                self.disconnects.labels(stream, reason)


class ChangeHub:
    """Wakes the alert streams when the store commits a change (a store listener; any thread)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._waiters: set[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = set()

    def on_change(self, _change: Change) -> None:
        with self._lock:
            waiters = list(self._waiters)
        for loop, event in waiters:
            with contextlib.suppress(RuntimeError):  # the loop is closed (server stopped)
                loop.call_soon_threadsafe(event.set)

    def register(self) -> tuple[asyncio.AbstractEventLoop, asyncio.Event]:
        waiter = (asyncio.get_running_loop(), asyncio.Event())
        with self._lock:
            self._waiters.add(waiter)
        return waiter

    def unregister(self, waiter: tuple[asyncio.AbstractEventLoop, asyncio.Event]) -> None:
        with self._lock:
            self._waiters.discard(waiter)

    def __len__(self) -> int:
        with self._lock:
            return len(self._waiters)


@dataclass
class StreamLimits:
    max_clients: int = 64
    send_timeout_s: float = 10.0


class Streams:
    """The app's event streams over ``repo`` and ``vehicles`` (one per app, in ``app.state.streams``)."""

    def __init__(self, repo: AlertRepository, vehicles: VehicleDirectory, registry: CollectorRegistry,
                 limits: StreamLimits | None = None, monotonic: Callable[[], float] = time.monotonic) -> None:
        self.repo = repo
        self.vehicles = vehicles
        self.hub = ChangeHub()
        self.metrics = StreamMetrics(registry)
        self.limits = limits or StreamLimits()
        self._mono = monotonic
        self._open = dict.fromkeys(STREAMS, 0)
        self._throttle = Throttle(60.0)
        repo.listen(self.hub.on_change)

    def admit(self, stream: str) -> bool:
        """Whether another ``stream`` client may open (counted as refused if not)."""
        if self._open[stream] >= self.limits.max_clients:
            self.metrics.disconnects.labels(stream, "too_many").inc()
            return False
        return True

    def _opened(self, stream: str, delta: int) -> None:
        self._open[stream] += delta
        self.metrics.clients.labels(stream).set(self._open[stream])

    def _slow(self, stream: str, started: float) -> bool:
        if self._mono() - started > self.limits.send_timeout_s:
            self.metrics.disconnects.labels(stream, "slow").inc()
            return True
        return False

    async def alerts(self, last_event_id: int | None) -> AsyncIterator[ServerSentEvent]:
        """Alert changes after ``last_event_id`` (None: from now on), then live."""
        self._opened("alerts", 1)
        waiter = self.hub.register()
        event = waiter[1]
        try:
            head = await self._read(self.repo.last_change)
            last = head if last_event_id is None or last_event_id > head else last_event_id
            yield ServerSentEvent(comment="pcads alerts", retry=1000)
            while True:
                event.clear()  # before reading: a change committed after this wakes the wait below
                changes = await self._read(self.repo.changes, last, BATCH)
                for change in changes:
                    started = self._mono()
                    yield ServerSentEvent(event="alert", id=str(change.seq), raw_data=change.alert.model_dump_json())
                    self.metrics.events.labels("alerts").inc()
                    last = change.seq
                    if self._slow("alerts", started):
                        return
                if len(changes) < BATCH:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(event.wait(), POLL_S)
        except _StoreFailed:
            return
        finally:
            self.hub.unregister(waiter)
            self._opened("alerts", -1)

    async def _read(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` on a worker thread; a store that fails ends the stream (counted, logged throttled):
        the client reconnects with its Last-Event-ID once it is back."""
        try:
            return await run_in_threadpool(fn, *args)
        except Exception as exc:
            self.metrics.disconnects.labels("alerts", "store").inc()
            now, held = self._throttle.admit(type(exc).__qualname__)
            if now:
                _log.warning("alert stream ended: the store failed: %r%s", exc,
                             f" (+{held} more since last report)" if held else "")
            raise _StoreFailed() from exc

    def fleet_json(self) -> str:
        return FleetSnapshot(items=self.vehicles.fleet()).model_dump_json()

    async def fleet(self) -> AsyncIterator[ServerSentEvent]:
        """The fleet snapshot now and every :data:`FLEET_PERIOD_S`."""
        self._opened("vehicles", 1)
        try:
            while True:
                data = await run_in_threadpool(self.fleet_json)
                started = self._mono()
                yield ServerSentEvent(event="vehicles", raw_data=data)
                self.metrics.events.labels("vehicles").inc()
                if self._slow("vehicles", started):
                    return
                await asyncio.sleep(max(0.0, FLEET_PERIOD_S - (self._mono() - started)))
        finally:
            self._opened("vehicles", -1)


def parse_last_event_id(header: str | None, query: int | None) -> int | None:
    """The resume point: the ``Last-Event-ID`` header (a browser's reconnect) or ``?last_event_id=``.

    A header that is not a change sequence (another server's id) means "from now on".
    """
    if header is not None:
        text = header.strip()
        if text.isdigit() and len(text) <= 18:
            return int(text)
        return None
    return query

