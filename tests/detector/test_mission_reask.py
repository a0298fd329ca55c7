"""A vehicle without a mission is asked for it again until it has one (its put and the first reply may both be
lost in a start-up burst), and no longer once its liveliness token is gone; real Zenoh router and sessions."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import zenoh
from helpers import wait_until
from prometheus_client import CollectorRegistry

from tod_common.zenoh_io import make_config
from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.service import DetectorService
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_operator_sim.mission import generate_mission, to_geojson
from tod_proto import codec, keys, tod_pb2

VID = "van-r"


def _queries(reg: CollectorRegistry) -> float:
    return reg.get_sample_value("tod_detector_mission_queries_total") or 0.0


def _has_mission(svc: DetectorService) -> bool:
    with svc.lock:
        tr = svc.core.tracks.get(VID)
        return tr is not None and tr.ref is not None


def _answer(queryable: Any, payload: bytes, stop: threading.Event) -> None:
    """Answers the queries on a thread of its own (the queryable's channel, never a Zenoh callback)."""
    while not stop.is_set():
        q = queryable.try_recv()
        if q is None:
            stop.wait(0.01)
            continue
        q.reply(keys.vehicle_key(VID, keys.MISSION), payload)


def test_a_vehicle_whose_first_ask_went_unanswered_is_asked_again_and_gets_its_mission(
        zenoh_endpoint: str, zenoh_client: Any, tmp_path: Path) -> None:
    reg = CollectorRegistry()
    repo = SqliteAlertRepository(str(tmp_path / "d.sqlite"))
    van = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    stop, done = threading.Event(), threading.Event()
    svc = DetectorService(zenoh_client, DetectorCore(CoreConfig(max_vehicles=8)), repo, reg,
                          mission_ask_interval_s=0.5)
    worker = threading.Thread(target=svc.run, args=(stop,))
    worker.start()
    answerer: threading.Thread | None = None
    try:
        assert wait_until(lambda: svc.readiness()["zenoh"])
        token = van.liveliness().declare_token(keys.alive_key(VID))
        assert wait_until(lambda: _queries(reg) >= 1)  # asked on its token: nobody answers yet
        assert not _has_mission(svc)
        m = generate_mission(7, VID)
        payload = tod_pb2.Mission(header=codec.header(VID, 0, 0.0), mission_id=m.mission_id,
                                  geojson=json.dumps(to_geojson(m))).SerializeToString()
        queryable = van.declare_queryable(keys.vehicle_key(VID, keys.MISSION))
        answerer = threading.Thread(target=_answer, args=(queryable, payload, done))
        answerer.start()
        assert wait_until(lambda: _has_mission(svc))  # asked again, without any telemetry of it
        assert _queries(reg) >= 2
        # a vehicle with its mission is asked no more
        asked = _queries(reg)
        assert not wait_until(lambda: _queries(reg) > asked, timeout=2.0)
        token.undeclare()
    finally:
        done.set()
        if answerer is not None:
            answerer.join()
        stop.set()
        worker.join()
        van.close()
        repo.close()


def test_a_vehicle_whose_token_went_is_not_asked_again(zenoh_endpoint: str, zenoh_client: Any,
                                                       tmp_path: Path) -> None:
    reg = CollectorRegistry()
    repo = SqliteAlertRepository(str(tmp_path / "d.sqlite"))
    van = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    stop = threading.Event()
    svc = DetectorService(zenoh_client, DetectorCore(CoreConfig(max_vehicles=8)), repo, reg,
                          mission_ask_interval_s=0.5)
    worker = threading.Thread(target=svc.run, args=(stop,))
    worker.start()
    try:
        assert wait_until(lambda: svc.readiness()["zenoh"])
        token = van.liveliness().declare_token(keys.alive_key(VID))
        assert wait_until(lambda: _queries(reg) >= 2)  # unanswered: asked again while its token lives
        token.undeclare()
        assert wait_until(lambda: (reg.get_sample_value("tod_detector_liveliness_events_total",
                                                        {"event": "gone"}) or 0.0) >= 1)
        asked = _queries(reg)
        assert not wait_until(lambda: _queries(reg) > asked, timeout=2.0)  # four intervals: no ask
    finally:
        stop.set()
        worker.join()
        van.close()
        repo.close()
