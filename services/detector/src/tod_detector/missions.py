"""Missions off the hot path: a bounded, per-vehicle latest-wins queue and the thread that parses it.

A mission is up to 2 MiB of untrusted JSON; parsing the biggest one the contract
allows takes ~0.1 s, far too long for the ingest worker that handles every
telemetry sample under the core's lock. So mission samples (subscription and
query replies alike) go to a :class:`MissionQueue` from the Zenoh callback, a
:class:`MissionWorker` thread decodes and parses them into a
:class:`~tod_detector.reference.Reference`, and hands the result to the ingest
worker (``Parsed``), which only installs it (cheap) under the lock.

Fairness and bounds:

- one pending mission per key: a newer one replaces it (latest wins, counted as
  ``superseded``), so a vehicle flooding missions holds one slot;
- keys are served round-robin (a key parsed goes to the back of the line);
- at most ``max_pending`` keys wait; a new key beyond that is rejected and
  counted (``overflow``), like a full inbox;
- a parse-time budget (a token bucket of ``burst_s`` seconds refilled at
  ``duty`` seconds per second): a burst (a fleet starting up) parses at once,
  a sustained flood gets at most ``duty`` of one core (and of the GIL), so the
  ingest worker keeps its latency whatever is sent. A legitimate mission
  (a few kB) parses in well under a millisecond.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from tod_common.zenoh_io import Received
from tod_detector.reference import Reference, parse_reference
from tod_proto import codec, keys, tod_pb2

#: Share of one core the mission worker may spend parsing, sustained, and its burst (see the module doc).
MISSION_DUTY = 0.05
MISSION_BURST_S = 0.25


class Offer(StrEnum):
    QUEUED = "queued"
    SUPERSEDED = "superseded"  # replaced the key's pending mission (latest wins)
    OVERFLOW = "overflow"  # too many keys waiting: rejected


class MissionQueue:
    """Per-key latest-wins, round-robin across keys, at most ``max_pending`` keys (thread-safe, never blocks)."""

    def __init__(self, max_pending: int) -> None:
        self._max = max_pending
        self._pending: OrderedDict[str, Received] = OrderedDict()
        self._cond = threading.Condition()

    def offer(self, item: Received) -> Offer:
        with self._cond:
            if item.key in self._pending:
                self._pending[item.key] = item  # keeps its place in line
                return Offer.SUPERSEDED
            if len(self._pending) >= self._max:
                return Offer.OVERFLOW
            self._pending[item.key] = item
            self._cond.notify()
            return Offer.QUEUED

    def take(self, timeout: float) -> Received | None:
        with self._cond:
            if not self._pending and not self._cond.wait_for(lambda: bool(self._pending), timeout):
                return None
            _key, item = self._pending.popitem(last=False)
            return item

    def qsize(self) -> int:
        with self._cond:
            return len(self._pending)


@dataclass(frozen=True, slots=True)
class Parsed:
    """A decoded, validated mission ready to install (handed to the ingest worker)."""

    vehicle_id: str
    mission: tod_pb2.Mission
    reference: Reference


class Rejected(Exception):
    """A mission the worker refused; ``reason`` is a bounded metric label."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def parse_mission(item: Received) -> Parsed:
    """Decode and parse one mission sample (pure; :class:`Rejected` with a bounded reason otherwise)."""
    vid = keys.parse_vehicle_key(item.key, keys.MISSION)
    if vid is None:
        raise Rejected("bad_vehicle_id", item.key[:80])
    try:
        msg = codec.decode(tod_pb2.Mission, item.payload, key_vehicle=vid)
    except codec.BadMessage as exc:
        raise Rejected(exc.reason, exc.detail) from None
    try:
        ref = parse_reference(msg.geojson)
    except (ValueError, RecursionError) as exc:  # every bound is a ValueError; deep JSON too, belt and braces
        raise Rejected("malformed", f"mission: {exc}") from None
    return Parsed(vid, msg, ref)


class MissionWorker:
    """The thread that drains a :class:`MissionQueue` through :func:`parse_mission`.

    ``on_parsed`` receives each parsed mission, ``on_rejected(reason, detail)``
    each refusal and ``on_error(where, exc)`` anything unexpected (the worker
    carries on); ``observe(seconds)`` times each parse.
    """

    def __init__(self, queue: MissionQueue, on_parsed: Callable[[Parsed], None],
                 on_rejected: Callable[[str, str], None], on_error: Callable[[str, BaseException], Any],
                 observe: Callable[[float], None], *, duty: float = MISSION_DUTY,
                 burst_s: float = MISSION_BURST_S) -> None:
        if not 0.0 < duty <= 1.0 or burst_s < 0.0:
            raise ValueError("duty must be in (0, 1] and burst_s >= 0")
        self.queue = queue
        self._on_parsed, self._on_rejected, self._on_error, self._observe = on_parsed, on_rejected, on_error, observe
        self._duty, self._burst = duty, burst_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="detector-missions", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

    def alive(self) -> bool:
        return self._thread.is_alive() and not self._stop.is_set()

    def _run(self) -> None:
        tokens, last = self._burst, time.monotonic()  # parse seconds we may spend now
        while not self._stop.is_set():
            if tokens < 0.0:  # over budget: rest until the bucket is back to zero
                self._stop.wait(-tokens / self._duty)
            now = time.monotonic()
            tokens, last = min(self._burst, tokens + (now - last) * self._duty), now
            if tokens < 0.0:
                continue
            item = self.queue.take(timeout=0.2)
            if item is None:
                continue
            t0 = time.perf_counter()
            try:
                parsed = parse_mission(item)
            except Rejected as exc:
                self._on_rejected(exc.reason, exc.detail)
                parsed = None
            except Exception as exc:  # a bug: counted and logged (throttled), the worker carries on
                self._on_error("mission.parse", exc)
                parsed = None
            dt = time.perf_counter() - t0
            tokens -= dt
            self._observe(dt)
            if parsed is not None:
                try:
                    self._on_parsed(parsed)
                except Exception as exc:
                    self._on_error("mission.handover", exc)
