"""Hostile missions against a real detector process, and vehicles discovered by their liveliness tokens.

A burst of hostile missions (the biggest the bounds allow, again and again; the
1.6 MB, 10,000-point mission that once took 2 s to parse, from several vehicles;
deeply nested JSON; one over the wire limit) is counted by reason while three
good vehicles stream telemetry and commands: every good message is processed
(counters), no good vehicle gets a stale or gap alert, the hostile vehicle ends
with its latest mission. The timing comparison (processing p99 with and
without a hostile flood) is a benchmark: ``python -m tod_detector.bench_missions``.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest
import zenoh

from tod_common.geo import GeoOrigin
from tod_common.zenoh_io import Received, declare_publisher, make_config
from tod_detector.bench_missions import (
    big_mission,
    command_message,
    mission_doc,
    mission_message,
    mission_text,
    nested_mission,
    over_bounds_mission,
    telemetry_message,
)
from tod_detector.missions import MissionQueue, Offer, Rejected, parse_mission
from tod_detector.reference import MAX_DEPTH, MAX_INTERSECTIONS, MAX_ROUTE_POINTS, MAX_STRING_CHARS, parse_reference
from tod_proto import codec, keys

GOOD = ("good-1", "good-2", "good-3")
BIG = 30  # hostile-big's missions
OVER = 5  # vehicles sending the 1.6 MB over-bounds mission


# -- the bounds (pure) ---------------------------------------------------------------------------------

def test_the_biggest_mission_within_the_bounds_parses() -> None:
    ref = parse_reference(big_mission("m-big"))
    assert len(ref.route_xy) == MAX_ROUTE_POINTS and len(ref.intersections) == MAX_INTERSECTIONS
    assert [it.route_index for it in ref.intersections[:3]] == [1, 1, 2]  # in route order
    # without route_index the exact route vertex is found (no quadratic nearest-vertex search)
    ref2 = parse_reference(mission_text("m-big", MAX_ROUTE_POINTS, MAX_INTERSECTIONS, route_index=False))
    assert [it.route_index for it in ref2.intersections] == [it.route_index for it in ref.intersections]


@pytest.mark.parametrize(("text", "message"), [
    (mission_text("m", MAX_ROUTE_POINTS + 1, 10), "route must have 2..2000 coordinates"),
    (mission_text("m", 12, MAX_INTERSECTIONS + 1), "more than 2000 intersections"),
    (over_bounds_mission("m"), "more than 2000 intersections"),
    (nested_mission("m", MAX_DEPTH), "nested deeper than 32 levels"),
    (nested_mission("m", 100_000), "nested deeper than 32 levels"),  # RecursionError inside json
    (mission_text("m", 12, 10).replace('"kind":"route"', '"kind":"' + "r" * (MAX_STRING_CHARS + 1) + '"'),
     "string longer than 1024"),
    (mission_text("m", 12, 10).replace('"kind":"route"', '"' + "k" * (MAX_STRING_CHARS + 1) + '":1'),
     "string longer than 1024"),  # a key is a string too
    (mission_text("m", 12, 10).replace('"eta_s":1.0', '"eta_s":1e300'), "eta_s and window_s must be in"),
    (mission_text("m", 12, 10, origin=GeoOrigin(lon=11.0, lat=88.0)), "origin is out of range"),
    (" " * (codec.MAX_MISSION_BYTES + 1), "longer than"),
])
def test_missions_over_the_bounds_are_value_errors(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_reference(text)


def test_nesting_within_the_bound_is_accepted() -> None:
    assert parse_reference(nested_mission("m-nested", MAX_DEPTH - 3)).mission_id == "m-nested"


def test_intersections_off_the_route_vertices_match_the_nearest() -> None:
    """Without route_index and not exactly on a vertex: the nearest route vertex (bounded by the counts)."""
    doc = mission_doc("m", MAX_ROUTE_POINTS, MAX_INTERSECTIONS, route_index=False)
    for f in doc["features"][1:]:
        lon, lat = f["geometry"]["coordinates"]
        f["geometry"]["coordinates"] = [lon + 2e-5, lat + 1e-5]  # ~1.5 m east, ~1 m north
    ref = parse_reference(json.dumps(doc))
    want = [1 + k % (MAX_ROUTE_POINTS - 2) for k in range(MAX_INTERSECTIONS)]
    assert sorted(it.route_index for it in ref.intersections) == sorted(want)


def _item(key: str, payload: bytes = b"") -> Received:
    return Received(keys.MISSION, key, payload, 0)


def test_mission_queue_latest_wins_round_robin_bounded() -> None:
    q = MissionQueue(max_pending=2)
    assert q.offer(_item("tod/a/mission", b"a1")) is Offer.QUEUED
    assert q.offer(_item("tod/b/mission", b"b1")) is Offer.QUEUED
    assert q.offer(_item("tod/a/mission", b"a2")) is Offer.SUPERSEDED  # keeps its place, newest payload
    assert q.offer(_item("tod/c/mission", b"c1")) is Offer.OVERFLOW
    assert q.qsize() == 2
    first = q.take(0.1)
    assert first is not None and first.payload == b"a2"
    assert q.offer(_item("tod/a/mission", b"a3")) is Offer.QUEUED  # back of the line, after b
    got = [q.take(0.1), q.take(0.1)]
    assert [g.payload for g in got if g is not None] == [b"b1", b"a3"]
    assert q.take(0.01) is None


def test_parse_mission_rejects_by_bounded_reason() -> None:
    def reason(key: str, payload: bytes) -> str:
        with pytest.raises(Rejected) as exc:
            parse_mission(_item(key, payload))
        return exc.value.reason

    assert reason("tod/x/mission", mission_message("x", 0, nested_mission("m", 100_000))) == "malformed"
    assert reason("tod/x/mission", mission_message("y", 0, mission_text("m", 12, 10))) == "key_mismatch"
    assert reason("tod/bad id/mission", b"") == "bad_vehicle_id"
    assert reason("tod/x/mission", b"\xff" * (codec.MAX_MISSION_BYTES + 1)) == "oversized"
    ok = parse_mission(_item("tod/x/mission", mission_message("x", 0, mission_text("m-ok", 12, 10))))
    assert ok.vehicle_id == "x" and ok.reference.mission_id == "m-ok"


# -- a real detector process -------------------------------------------------------------------------

class GoodTraffic:
    """Each good vehicle: a small mission, then telemetry + a command every 100 ms until stopped."""

    def __init__(self, session: Any) -> None:
        self.session = session
        self.pubs = {(v, st): declare_publisher(session, keys.vehicle_key(v, st))
                     for v in GOOD for st in (keys.TELEMETRY, keys.CMD_OPERATOR)}
        self.sent = 0  # telemetry samples
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        for v in GOOD:
            self.session.put(keys.vehicle_key(v, keys.MISSION), mission_message(v, 0, mission_text(f"m-{v}", 400, 40)))
        t0, n = time.monotonic(), 0
        while not self.stop.is_set():
            t = round(n * 0.1, 1)
            for v in GOOD:
                self.pubs[(v, keys.CMD_OPERATOR)].put(command_message(v, n, t))
                self.pubs[(v, keys.TELEMETRY)].put(telemetry_message(v, n, t, t * 10.0))
                self.sent += 1
            n += 1
            self.stop.wait(max(0.0, t0 + n * 0.1 - time.monotonic()))


@pytest.mark.e2e
def test_hostile_missions_are_counted_and_other_vehicles_keep_flowing(
        zenoh_endpoint: str, detectors: Callable[..., Any], wait_for: Callable[..., float]) -> None:
    det = detectors(zenoh_endpoint)
    m0 = det.metrics()
    sent_missions = len(GOOD)
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as s:
        good = GoodTraffic(s)
        good.thread.start()
        time.sleep(1.0)
        big_pub = declare_publisher(s, keys.vehicle_key("hostile-big", keys.MISSION))
        big = big_mission("m-big-XXX")
        for i in range(BIG):
            big_pub.put(mission_message("hostile-big", i, big.replace("m-big-XXX", f"m-big-{i:03d}")))
        over = over_bounds_mission("m-over")
        for i in range(OVER):
            s.put(keys.vehicle_key(f"hostile-over-{i}", keys.MISSION), mission_message(f"hostile-over-{i}", 0, over))
        for vid, depth in (("hostile-deep", 100_000), ("hostile-deep40", 40)):
            s.put(keys.vehicle_key(vid, keys.MISSION), mission_message(vid, 0, nested_mission("m-deep", depth)))
        huge = mission_text("m-huge", 400, 40) + " " * codec.MAX_MISSION_BYTES
        s.put(keys.vehicle_key("hostile-huge", keys.MISSION), mission_message("hostile-huge", 0, huge))
        sent_missions += BIG + OVER + 3

        def settled() -> bool:
            m = det.metrics()
            done = sum(_delta(m, m0, "tod_detector_messages_total", stream="mission", result=r)
                       for r in ("accepted", "superseded", "rejected"))
            return done >= sent_missions

        wait_for("every mission accounted for", settled, 45, 0.25)
        time.sleep(1.0)  # good traffic goes on after the hostile missions were dealt with
        good.stop.set()
        good.thread.join(5)
        wait_for("every good telemetry sample processed", lambda: _delta(
            det.metrics(), m0, "tod_detector_messages_total", stream="telemetry", result="accepted") >= good.sent, 10)

    m = det.metrics()
    assert _delta(m, m0, "tod_detector_rejected_messages_total", reason="malformed") == OVER + 2
    assert _delta(m, m0, "tod_detector_rejected_messages_total", reason="oversized") == 1
    assert _delta(m, m0, "tod_detector_messages_total", stream="mission", result="rejected") == OVER + 3
    installed = _delta(m, m0, "tod_detector_messages_total", stream="mission", result="accepted")
    superseded = _delta(m, m0, "tod_detector_messages_total", stream="mission", result="superseded")
    assert installed + superseded == len(GOOD) + BIG and installed >= len(GOOD) + 1
    assert _delta(m, m0, "tod_detector_messages_total", stream="telemetry", result="accepted") == good.sent
    assert _delta(m, m0, "tod_detector_messages_total", stream="telemetry", result="rejected") == 0
    assert _delta(m, m0, "tod_detector_internal_errors_total") == 0
    # latest wins: the hostile vehicle ends with its last mission; the refused ones created no vehicle
    assert det.get("/api/v1/vehicles/hostile-big").json()["mission_id"] == f"m-big-{BIG - 1:03d}"
    for vid in ("hostile-over-0", "hostile-deep", "hostile-deep40", "hostile-huge"):
        assert det.get(f"/api/v1/vehicles/{vid}").status_code == 404, vid
    for vid in GOOD:
        state = det.get(f"/api/v1/vehicles/{vid}").json()
        assert state["mission_id"] == f"m-{vid}"
        assert det.alerts(vehicle_id=vid, kind="integrity.stream_gap") == [], vid  # no false stale, no gap
    assert det.alive()


def _delta(m: dict[Any, float], m0: dict[Any, float], name: str, **labels: str) -> float:
    want = set(labels.items())

    def total(ms: dict[Any, float]) -> float:
        return sum(v for (n, lab), v in ms.items() if n == name and want <= lab)

    return total(m) - total(m0)


@pytest.mark.e2e
def test_vehicles_are_discovered_by_liveliness(zenoh_endpoint: str, detectors: Callable[..., Any],
                                               wait_for: Callable[..., float]) -> None:
    """A token ``tod/<v>/alive`` makes the detector ask for the vehicle's mission (present at start-up or
    appearing later); its removal is a signal only: the vehicle's alerts stay."""
    answered: list[str] = []

    def answer(query: Any) -> None:  # the operator station's mission queryable
        vid = keys.parse_vehicle_key(str(query.key_expr), keys.MISSION)
        assert vid is not None
        answered.append(vid)
        query.reply(keys.vehicle_key(vid, keys.MISSION), mission_message(vid, 0, mission_text(f"m-{vid}", 12, 10)))

    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as s:
        queryable = s.declare_queryable("tod/*/mission", answer)
        early = s.liveliness().declare_token(keys.alive_key("lv-early"))
        det = detectors(zenoh_endpoint)
        wait_for("the mission of a vehicle alive before the detector started",
                 lambda: det.get("/api/v1/vehicles/lv-early").status_code == 200, 15)
        assert det.get("/api/v1/vehicles/lv-early").json()["mission_id"] == "m-lv-early"

        late = s.liveliness().declare_token(keys.alive_key("lv-late"))
        wait_for("the mission of a vehicle that appeared later",
                 lambda: det.get("/api/v1/vehicles/lv-late").status_code == 200, 15)
        assert det.get("/api/v1/vehicles/lv-late").json()["mission_id"] == "m-lv-late"
        assert sorted(answered) == ["lv-early", "lv-late"]

        # an alert for lv-early (a telemetry seq gap), then its token goes away
        tlm = declare_publisher(s, keys.vehicle_key("lv-early", keys.TELEMETRY))
        tlm.put(telemetry_message("lv-early", 0, 1.0, 0.0))
        tlm.put(telemetry_message("lv-early", 5, 1.5, 0.0))
        wait_for("a gap alert for lv-early", lambda: len(det.alerts(vehicle_id="lv-early")) == 1, 10)
        early.undeclare()
        wait_for("the token's removal seen", lambda: _delta(
            det.metrics(), {}, "tod_detector_liveliness_events_total", event="gone") == 1, 10)
        assert len(det.alerts(vehicle_id="lv-early")) == 1
        assert det.get("/api/v1/vehicles/lv-early").status_code == 200
        m = det.metrics()
        assert _delta(m, {}, "tod_detector_liveliness_events_total", event="appeared") == 2
        late.undeclare()
        tlm.undeclare()
        queryable.undeclare()
