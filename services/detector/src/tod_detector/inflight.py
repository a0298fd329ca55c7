"""REST requests in flight, and the ingest worker's bounded yielding to them (issue 9: REST p99 under ingest load).

Why: the detector serves its REST API from the same process as its ingest worker (the SSE and webhook change
feeds, ``/metrics``, readiness and the vehicle views live with the core). A saturated ingest worker holds the
GIL; every time the API's threads wake during a request (the event loop after ``epoll``, the thread-pool hop of
a ``def`` endpoint, the loop again for the response) they wait for CPython's forced switch, up to the 5 ms
switch interval each, and longer when the Zenoh callback threads are queued for the GIL too.

How: :class:`tod_detector.api.inflight.InFlightGate` (pure ASGI middleware, outermost) counts the HTTP requests
in flight in :class:`RequestsInFlight`: from the request's arrival until its response is complete, or until the
first part of a streamed body, or the headers of an event stream (an SSE stream sends on its own schedule for as
long as its client listens: it is never waited for). The ingest worker reads :attr:`RequestsInFlight.count`
between messages (an int attribute: ~nothing per message) and, while it is
non-zero, calls :meth:`RequestsInFlight.pause`: it waits on an event set when the last request completes, at
most :data:`YIELD_SLICE_S` at a time, so the API's threads take the GIL without waiting for a forced switch.

Bound: a token bucket of ``share`` seconds of yielding per second of wall time (``--ingest-yield-share``,
default :data:`YIELD_SHARE`), holding at most one second's worth: a flood of requests (or one request that never
completes) takes at most that share of the ingest worker's time, never all of it. The first GIL wait of a
request (its arrival, before the middleware runs) is not avoided: the worker cannot know of a request before the
loop thread runs.

This module imports nothing of the web stack (the ingest worker's side). Only the event loop thread calls
:meth:`enter`/:meth:`leave` (a lock keeps the count and the event consistent for any caller); only the ingest
worker calls :meth:`pause`.
"""

from __future__ import annotations

import threading
import time

#: Default share of the ingest worker's wall time it may spend yielding to REST requests (200 ms per second).
YIELD_SHARE = 0.2
#: Longest single wait of the ingest worker for the requests in flight; it checks again after one more message.
YIELD_SLICE_S = 0.002


class RequestsInFlight:
    """The number of REST requests in flight (:attr:`count`) and the ingest worker's bounded wait for them."""

    def __init__(self, share: float = YIELD_SHARE, slice_s: float = YIELD_SLICE_S) -> None:
        """``share``: seconds of yielding per second of wall time (0: never yield; at most 1); ``slice_s``: the
        longest single wait."""
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"yield share {share} is not in 0..1")
        if slice_s <= 0.0:
            raise ValueError(f"yield slice {slice_s} s is not positive")
        self.count = 0
        self.share = share
        self.slice_s = slice_s
        self._lock = threading.Lock()
        self._idle = threading.Event()
        self._idle.set()
        self._tokens = share  # seconds of yielding left (at most one second's worth)
        self._last = time.monotonic()
        #: pauses refused because the budget was spent (ingest worker; exported by the service)
        self.refused = 0

    def enter(self) -> None:
        with self._lock:
            self.count += 1
            self._idle.clear()

    def leave(self) -> None:
        with self._lock:
            self.count -= 1
            if self.count <= 0:
                self.count = 0
                self._idle.set()

    def pause(self) -> float:
        """Wait (releasing the GIL) until no request is in flight, at most :attr:`slice_s` and the budget left;
        the seconds waited (0.0 and :attr:`refused` counted when the budget is spent)."""
        now = time.monotonic()
        self._tokens = min(self.share, self._tokens + (now - self._last) * self.share)
        self._last = now
        if self._tokens <= 0.0:
            self.refused += 1
            return 0.0
        self._idle.wait(min(self.slice_s, self._tokens))
        waited = time.monotonic() - now
        self._tokens -= waited
        self._last = now + waited
        return waited
