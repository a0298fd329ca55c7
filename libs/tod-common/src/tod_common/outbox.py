"""Zenoh puts handed off the caller's thread: a bounded FIFO drained by a sender thread of its own.

Why not a declared publisher per key: a Zenoh session holding many declared publishers pays for them on
every sample it *receives* (2,000 declared on a session receiving 2,000 vans' telemetry: ~4 -> ~41 µs CPU
per received sample, against ~4 with undeclared ``session.put``; ``python -m tod_lab.bench_subscribers
--vehicles 2000 --modes wild,wild+pubs,wild+puts``). And why not put on the caller's thread: a put with
``CongestionControl.BLOCK`` waits while the link pushes back, and the caller (a service's ingest worker)
must never wait on the network.

The sender puts with ``CongestionControl.BLOCK`` (nothing dropped by Zenoh) in the order offered. When the
FIFO is full the *oldest* waiting put is dropped for the new one and ``on_dropped`` is called (the caller
counts it): what a subscriber of a state stream wants is the newest state, and the caller keeps the durable
copy (the detector's alerts are stored before they are offered).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh


class Outbox:
    """``offer(key, payload)`` never blocks; a daemon thread puts on ``session`` (started on first use)."""

    def __init__(self, session: Any, maxsize: int, *, on_dropped: Callable[[str], None],
                 on_error: Callable[[str, Exception], None], name: str = "zenoh-outbox",
                 express: bool = True) -> None:
        """``on_dropped(key)``: a waiting put was dropped for a newer one (the FIFO held ``maxsize``).
        ``on_error(key, exc)``: a put raised (the session closed, a malformed key); the sender carries on."""
        if maxsize < 1:
            raise ValueError("maxsize must be >= 1")
        self.session, self.maxsize, self.name, self.express = session, maxsize, name, express
        self._on_dropped, self._on_error = on_dropped, on_error
        self._fifo: deque[tuple[str, bytes]] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._busy = False  # the sender holds a put taken from the FIFO
        self._thread: threading.Thread | None = None
        self.sent = 0

    def offer(self, key: str, payload: bytes) -> None:
        dropped: str | None = None
        with self._cond:
            if self._closed:
                dropped = key
            else:
                if len(self._fifo) >= self.maxsize:
                    dropped = self._fifo.popleft()[0]
                self._fifo.append((key, payload))
                if self._thread is None:
                    self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
                    self._thread.start()
                self._cond.notify()
        if dropped is not None:
            self._on_dropped(dropped)

    def qsize(self) -> int:
        return len(self._fifo)

    def flush(self, timeout: float) -> bool:
        """Wait until every put offered so far was sent (or dropped); whether it was within ``timeout``."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._fifo and not self._busy, timeout)

    def close(self, timeout: float = 1.0) -> None:
        """Send what waits for at most ``timeout`` s, then stop; later offers are dropped (and reported)."""
        self.flush(timeout)
        with self._cond:
            self._closed = True
            left = list(self._fifo)
            self._fifo.clear()
            self._cond.notify_all()
        for key, _ in left:
            self._on_dropped(key)
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self) -> None:
        block = zenoh.CongestionControl.BLOCK
        while True:
            with self._cond:
                self._busy = False
                self._cond.notify_all()
                while not self._fifo and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                key, payload = self._fifo.popleft()
                self._busy = True
            try:
                self.session.put(key, payload, congestion_control=block, express=self.express)
                self.sent += 1
            except Exception as exc:  # one bad put never stops the others
                self._on_error(key, exc)
