"""The cyclic collector's full passes are the ingest worker's, at a controlled cadence (tod_detector.gcpolicy).

Unit: CPython's own full passes are off while installed (the oldest generation's threshold), the young
generations keep theirs, uninstall restores them; a due pass waits for the requests in flight, at most
``defer_max_s``; a pass collects real cyclic garbage. End to end: the real service loop (real Zenoh session)
with a short period runs passes (``tod_detector_gc_full_pass_seconds``) and restores the thresholds when it stops.
"""

from __future__ import annotations

import gc
import threading
import weakref
from pathlib import Path
from typing import Any

import pytest
from helpers import wait_until
from prometheus_client import CollectorRegistry

from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.gcpolicy import NEVER, FullPasses
from tod_detector.service import DetectorService
from tod_detector.store_sqlite import SqliteAlertRepository


@pytest.fixture
def thresholds() -> Any:
    saved = gc.get_threshold()
    yield saved
    gc.set_threshold(*saved)


def test_install_stops_only_cpythons_full_passes_and_uninstall_restores(thresholds: tuple[int, int, int]) -> None:
    passes = FullPasses(60.0)
    passes.install()
    t0, t1, t2 = gc.get_threshold()
    assert (t0, t1) == thresholds[:2] and t2 == NEVER
    passes.install()  # idempotent: the saved thresholds are the original ones
    passes.uninstall()
    assert gc.get_threshold() == thresholds


def test_two_installed_services_restore_the_original_thresholds_whatever_their_stop_order(
        thresholds: tuple[int, int, int]) -> None:
    a, b = FullPasses(60.0), FullPasses(60.0)
    a.install()
    b.install()  # a second service in the same process: still CPython's thresholds saved, not a's
    a.uninstall()
    assert gc.get_threshold()[2] == NEVER  # b still runs its own passes
    b.uninstall()
    assert gc.get_threshold() == thresholds


class _Cycle:
    def __init__(self) -> None:
        self.me = self


def test_a_due_pass_waits_for_the_requests_in_flight_at_most_defer_max_s(thresholds: tuple[int, int, int]) -> None:
    passes = FullPasses(10.0, defer_max_s=5.0)
    passes.install()
    due = passes._due
    assert passes.tick(due - 1.0, 0) == 0.0 and passes.passes == 0  # not due
    assert passes.tick(due + 1.0, 1) == 0.0 and passes.passes == 0  # due, a request in flight: deferred
    gc.collect()
    gc.freeze()  # what is already tracked stays out of this pass (the test session's objects)
    try:
        garbage = _Cycle()
        gone = weakref.ref(garbage)
        del garbage
        assert gone() is not None  # a cycle: reference counting alone never frees it
        assert passes.tick(due + 5.0, 1) > 0.0 and passes.passes == 1  # deferred long enough: it runs anyway
        assert gone() is None  # the pass collected the cycle
    finally:
        gc.unfreeze()
    assert passes.tick(due + 6.0, 0) == 0.0  # the next one is a period later
    passes.uninstall()


def test_a_period_that_is_not_positive_is_refused() -> None:
    with pytest.raises(ValueError, match="period"):
        FullPasses(0.0)


def test_the_service_loop_runs_the_full_passes_and_restores_the_thresholds(
        zenoh_client: Any, tmp_path: Path, thresholds: tuple[int, int, int]) -> None:
    repo = SqliteAlertRepository(tmp_path / "alerts.sqlite")
    registry = CollectorRegistry()
    svc = DetectorService(zenoh_client, DetectorCore(CoreConfig(max_vehicles=8)), repo, registry,
                          gc_full_period_s=0.05)
    stop = threading.Event()
    worker = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    worker.start()
    try:
        assert wait_until(lambda: (registry.get_sample_value("tod_detector_gc_full_pass_seconds_count") or 0) >= 2)
        assert gc.get_threshold()[2] == NEVER
    finally:
        stop.set()
        worker.join(10)
        repo.close()
    assert not worker.is_alive() and gc.get_threshold() == thresholds
