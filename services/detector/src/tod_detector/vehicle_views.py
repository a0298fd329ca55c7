"""The vehicle state the REST API reads: an immutable snapshot the ingest worker publishes (issue 9).

The API never takes the core's lock for ``/api/v1/vehicles``, ``/api/v1/vehicles/{id}`` or the map's stream:
the ingest worker, which owns the core, rebuilds the :class:`VehicleView` of every vehicle it touched since
its last publication and swaps in a new read-only mapping (:meth:`ViewPublisher.publish`, one reference
assignment: a reader holds either the old or the new mapping, never a half-built one). A published mapping
and its views are never modified afterwards. The work is proportional to the vehicles touched (each one at
most once per publication, whatever its message count) plus a C-level copy of the mapping, never a Python
walk over every vehicle. The service publishes after every batch while its ingest worker keeps up (before the
batch's metrics are exported) and every :data:`tod_detector.service.VIEWS_PERIOD_S` when it is saturated, so
the views lag the core by at most that period plus a batch.

A view holds the vehicle's :class:`~tod_detector.core.LastTelemetry` by reference: the core replaces that
object on every sample and never changes it after the sample was handled, so sharing it is safe.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

from tod_detector.core import DetectorCore, LastTelemetry, VehicleTrack


@dataclass(frozen=True, slots=True)
class VehicleView:
    """What the API shows of one vehicle, as of a publication."""

    vehicle_id: str
    last: LastTelemetry | None
    mission_id: str | None
    next_intersection_id: str | None
    intersections_passed: int
    intersections_total: int
    off_route: bool
    stale: bool


def view_of(tr: VehicleTrack) -> VehicleView:
    """The view of one track (read under the lock that guards the core)."""
    mon, ref = tr.monitor, tr.ref
    nxt = mon.next_intersection() if mon is not None else None
    return VehicleView(
        vehicle_id=tr.vehicle_id,
        last=tr.last,
        mission_id=ref.mission_id if ref is not None else None,
        next_intersection_id=nxt.id if nxt is not None else None,
        intersections_passed=mon.passed if mon is not None else 0,
        intersections_total=len(ref.intersections) if ref is not None else 0,
        off_route=mon.off_route if mon is not None else False,
        stale=tr.stale,
    )


Views = Mapping[str, VehicleView]
EMPTY: Views = MappingProxyType({})


class ViewPublisher:
    """The published views (:attr:`current`, any thread) and the vehicles touched since (ingest worker only)."""

    def __init__(self) -> None:
        self._current: Views = EMPTY
        self._dirty: set[str] = set()
        self.publications = 0
        #: wall time spent publishing (s), in total and the longest publication (``tod bench memory`` prints them)
        self.publish_s = 0.0
        self.publish_max_s = 0.0

    def current(self) -> Views:
        """The latest published mapping (read-only; never changes once returned)."""
        return self._current

    def touch(self, vehicle_id: str) -> None:
        """The vehicle's state may have changed (ingest worker, with or without the core's lock)."""
        self._dirty.add(vehicle_id)

    def touch_all(self, vehicle_ids: Iterable[str]) -> None:
        self._dirty.update(vehicle_ids)

    @property
    def pending(self) -> int:
        return len(self._dirty)

    def publish(self, core: DetectorCore, lock: threading.Lock) -> int:
        """Rebuild the touched vehicles' views (a vehicle the core no longer tracks is dropped) and publish;
        returns how many were rebuilt or dropped. Nothing touched: nothing published."""
        if not self._dirty:
            return 0
        t0 = time.perf_counter()
        dirty, self._dirty = self._dirty, set()
        new = dict(self._current)
        with lock:
            tracks = core.tracks
            for vid in dirty:
                tr = tracks.get(vid)
                if tr is None:
                    new.pop(vid, None)
                else:
                    new[vid] = view_of(tr)
        self._current = MappingProxyType(new)
        self.publications += 1
        dt = time.perf_counter() - t0
        self.publish_s += dt
        self.publish_max_s = max(self.publish_max_s, dt)
        return len(dirty)


def views_now(core: DetectorCore, lock: threading.Lock) -> Views:
    """Every track's view read now under ``lock`` (a directory without a publishing service: tests, tools)."""
    with lock:
        return MappingProxyType({vid: view_of(tr) for vid, tr in core.tracks.items()})
