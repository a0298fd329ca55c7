"""The cyclic garbage collector's full passes at a controlled cadence, run by the ingest worker (issue 9: REST p99).

Why: a full (generation 2) pass walks every tracked object that is not frozen and stops every thread, the REST
API's included: 117-207 ms each at 1,000 vehicles (``tod bench rest`` prints them), several per 12 s, because
CPython starts one whenever the objects promoted to the oldest generation since the last pass exceed a quarter
of it, and a saturated ingest queue (tens of thousands of samples waiting long enough to be promoted) promotes
them continuously. Those passes find nothing: over a 12 s run at 1,000 vehicles (ingest saturated, ~200 REST
requests) every generation collected 0 unreachable objects (``tod bench rest``: ``collected``); the queued
samples, the vehicles' state and the requests' objects are all freed by reference counting.

What (what long-running CPython services do, e.g. gc.freeze + scheduled collections): :meth:`FullPasses.install`
raises the oldest generation's threshold so the collector never starts a full pass by itself (the young
generations keep their thresholds: their passes are short and collect young cycles such as exception
tracebacks), and the ingest worker runs one itself every ``period_s`` (:meth:`FullPasses.tick`, between
batches), preferably when no REST request is in flight (deferred while one is, at most ``defer_max_s``).
Memory stays bounded: cyclic garbage that reaches the oldest generation lives at most one period, and
everything else is freed by reference counting as before. ``tod_detector`` installs it after its start-up
``gc.freeze()`` (modules, the app and the models out of every pass); :meth:`FullPasses.uninstall` restores the
thresholds.
"""

from __future__ import annotations

import gc
import threading
import time

#: Default wall seconds between the ingest worker's full passes (``--gc-full-period-s``; 0: CPython's own).
FULL_PERIOD_S = 60.0
#: A due pass waits at most this long for the REST requests in flight to complete.
DEFER_MAX_S = 5.0
#: The oldest generation's threshold while installed: never reached (a full pass per 10^9 young-pass pairs).
NEVER = 1_000_000_000

# The process's thresholds are one setting shared by every installed FullPasses (several services in one process,
# as in the tests): the first install saves CPython's, the last uninstall restores them.
_installed_lock = threading.Lock()
_installed: list[FullPasses] = []
_original: tuple[int, int, int] | None = None


class FullPasses:
    """Full collections every ``period_s`` on the calling thread (the ingest worker), off the REST requests."""

    def __init__(self, period_s: float = FULL_PERIOD_S, *, defer_max_s: float = DEFER_MAX_S) -> None:
        if period_s <= 0.0:
            raise ValueError(f"full gc period {period_s} s is not positive")
        self.period_s = period_s
        self.defer_max_s = defer_max_s
        self._due = time.monotonic() + period_s
        #: passes run, and their pauses (seconds): exported by the service
        self.passes = 0
        self.pause_s = 0.0

    def install(self) -> None:
        """Stop CPython's own full passes (the young generations keep their thresholds)."""
        global _original
        with _installed_lock:
            if self not in _installed:
                if not _installed:
                    _original = gc.get_threshold()
                    gc.set_threshold(_original[0], _original[1], NEVER)
                _installed.append(self)
        self._due = time.monotonic() + self.period_s

    def uninstall(self) -> None:
        """Give CPython its full passes back once no installed :class:`FullPasses` is left."""
        global _original
        with _installed_lock:
            if self in _installed:
                _installed.remove(self)
                if not _installed and _original is not None:
                    gc.set_threshold(*_original)
                    _original = None

    def tick(self, now: float, in_flight: int) -> float:
        """Run the full pass if it is due and no request is in flight (or it was deferred ``defer_max_s``); its
        pause in seconds (0.0 when none ran)."""
        if now < self._due or (in_flight and now < self._due + self.defer_max_s):
            return 0.0
        t0 = time.perf_counter()
        gc.collect(2)
        dt = time.perf_counter() - t0
        self._due = now + dt + self.period_s
        self.passes += 1
        self.pause_s += dt
        return dt
