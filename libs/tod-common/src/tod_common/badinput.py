"""Bad-input and internal-error accounting: count by bounded reason, log once per cause per interval.

- :class:`RejectCounter`: ``<prefix>_rejected_messages_total{reason}`` plus a
  rate-limited warning log (input the service refused, by bounded reason).
- :class:`ErrorLog`: ``<prefix>_internal_errors_total{where}`` for exceptions
  the code did not expect; the first of each cause (where + exception type) in
  an interval is logged with its traceback, the rest are counted and reported
  as ``(+N more since last report)`` on the next line of that cause.

Both take the bounded label values they know of (``reasons`` / ``wheres``) and create
those series at 0 from the start, so that ``rate()``/``increase()`` and alerting rules
see the first event as a step from 0 rather than a new series (:meth:`declare` adds more).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable

from prometheus_client import CollectorRegistry, Counter

#: At most this many distinct causes are remembered by a :class:`Throttle` (bounded state).
MAX_CAUSES = 256


class Throttle:
    """Once per cause per ``interval_s``: ``admit(cause)`` says whether to log now and how many were held back."""

    def __init__(self, interval_s: float = 10.0, clock: Callable[[], float] = time.monotonic) -> None:
        self._interval = interval_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def admit(self, cause: str) -> tuple[bool, int]:
        """(log now?, number held back since the cause was last logged)."""
        now = self._clock()
        with self._lock:
            last = self._last.get(cause)
            if last is not None and now - last < self._interval:
                self._held[cause] = self._held.get(cause, 0) + 1
                return False, 0
            if last is None and len(self._last) >= MAX_CAUSES:
                oldest = min(self._last, key=self._last.__getitem__)
                del self._last[oldest]
                self._held.pop(oldest, None)
            self._last[cause] = now
            return True, self._held.pop(cause, 0)


def _more(held: int) -> str:
    return f" (+{held} more since last report)" if held else ""


class RejectCounter:
    """``<prefix>_rejected_messages_total{reason}`` plus a rate-limited warning log.

    ``reasons``: the bounded reasons the service can reject with; each series exists at 0 from the start.
    """

    def __init__(
        self,
        registry: CollectorRegistry,
        name: str,
        logger: logging.Logger,
        interval_s: float = 10.0,
        reasons: Iterable[str] = (),
    ) -> None:
        self._counter = Counter(name, "Messages rejected on input, by reason", ["reason"], registry=registry)
        self._log = logger
        self._throttle = Throttle(interval_s)
        self.declare(reasons)

    def declare(self, reasons: Iterable[str]) -> None:
        """Create the series of ``reasons`` at 0 (those already counted keep their value)."""
        for reason in reasons:
            self._counter.labels(reason=reason)

    def reject(self, reason: str, detail: str = "") -> None:
        self._counter.labels(reason=reason).inc()
        log_now, held = self._throttle.admit(reason)
        if log_now:
            self._log.warning("rejected input: %s %s%s", reason, detail[:200], _more(held))

    def count(self, reason: str) -> float:
        return float(self._counter.labels(reason=reason)._value.get())


class ErrorLog:
    """Internal errors: counted by ``where`` (a bounded label chosen by the code), logged once per cause per interval.

    ``where`` names the place (``"telemetry"``, ``"check.residual"``, ``"sweep"``); the
    cause adds the exception type, so a new kind of failure at the same place is
    logged at once. The first of a cause carries the traceback; repeats do not.
    ``wheres``: the places the code reports from; each series exists at 0 from the start.
    """

    def __init__(
        self,
        registry: CollectorRegistry,
        name: str,
        logger: logging.Logger,
        interval_s: float = 10.0,
        wheres: Iterable[str] = (),
    ) -> None:
        self._counter = Counter(name, "Internal errors (a bug or an unexpected state), by place", ["where"],
                                registry=registry)
        self._log = logger
        self._throttle = Throttle(interval_s)
        self.declare(wheres)

    def declare(self, wheres: Iterable[str]) -> None:
        """Create the series of ``wheres`` at 0 (those already counted keep their value)."""
        for where in wheres:
            self._counter.labels(where=where)

    def report(self, where: str, exc: BaseException, detail: str = "") -> None:
        self._counter.labels(where=where).inc()
        log_now, held = self._throttle.admit(f"{where}:{type(exc).__qualname__}")
        if log_now:
            self._log.error("internal error in %s: %r %s%s", where, exc, detail[:200], _more(held),
                            exc_info=(type(exc), exc, exc.__traceback__))

    def count(self, where: str) -> float:
        return float(self._counter.labels(where=where)._value.get())
