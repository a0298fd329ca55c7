"""Bad-input accounting: count by bounded reason, log once per reason per interval."""

from __future__ import annotations

import logging
import threading
import time

from prometheus_client import CollectorRegistry, Counter


class RejectCounter:
    """``<prefix>_rejected_messages_total{reason}`` plus a rate-limited warning log."""

    def __init__(
        self,
        registry: CollectorRegistry,
        name: str,
        logger: logging.Logger,
        interval_s: float = 10.0,
    ) -> None:
        self._counter = Counter(name, "Messages rejected on input, by reason", ["reason"], registry=registry)
        self._log = logger
        self._interval = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def reject(self, reason: str, detail: str = "") -> None:
        self._counter.labels(reason=reason).inc()
        now = time.monotonic()
        with self._lock:
            last = self._last.get(reason)
            if last is not None and now - last < self._interval:
                self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
                return
            self._last[reason] = now
            skipped = self._suppressed.pop(reason, 0)
        more = f" (+{skipped} more since last report)" if skipped else ""
        self._log.warning("rejected input: %s %s%s", reason, detail[:200], more)

    def count(self, reason: str) -> float:
        return float(self._counter.labels(reason=reason)._value.get())
