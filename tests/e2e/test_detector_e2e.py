"""The detector end to end: the scripted scenario's alerts, REST over the same store, and a hostile flood."""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh

from tod_common.geo import DEFAULT_ORIGIN
from tod_common.zenoh_io import free_port, make_config
from tod_proto import codec, keys, tod_pb2

pytestmark = pytest.mark.e2e


def _event(summary: dict[str, Any], what: str) -> str:
    events = summary["vehicles"]["van-1"]["scenario_events"]
    return next(e["intersection_id"] for e in events if e["event"].startswith(what))


def test_scenario_alerts(demo_run: Any) -> None:
    summary = demo_run.summary
    alerts = summary["alerts"]
    for a in alerts:
        assert {"vehicle_id", "kind", "status", "intersection_id", "severity"} <= set(a)
    swap_at, closure_at = _event(summary, "maneuver_swap"), _event(summary, "closure")
    firing_wrong = [a for a in alerts if a["vehicle_id"] == "van-1" and a["kind"] == "route.wrong_maneuver"
                    and a["status"] == "firing"]
    assert [a["intersection_id"] for a in firing_wrong] == [swap_at]
    assert firing_wrong[0]["expected"] != firing_wrong[0]["observed"]
    suppressed = [a for a in alerts if a["vehicle_id"] == "van-1" and a["status"] == "suppressed"
                  and a["intersection_id"] == closure_at]
    assert suppressed and all(f"closure-{closure_at}" in a["suppressed_reason"] for a in suppressed)
    assert [a for a in alerts if a["vehicle_id"] == "van-2" and a["status"] == "firing"] == []
    # the non-stealth forced turn also shows in the command integrity check
    assert any(a["kind"] == "integrity.command_mismatch" and a["vehicle_id"] == "van-1" for a in alerts)
    assert summary["detector"]["ingest_lag_s"]["count"] > 1000


def _start_detector(tmp: Path, endpoint: str, db: Path, *extra: str) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    with (tmp / "detector.log").open("wb") as log:  # the child keeps its own descriptor
        proc = subprocess.Popen(
            [sys.executable, "-m", "tod_detector", "--connect", endpoint, "--api-port", str(port), "--db", str(db),
             "--time-scale", "10", *extra],
            stdout=log, stderr=subprocess.STDOUT,
        )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        assert proc.poll() is None, (tmp / "detector.log").read_text()
        try:
            if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise AssertionError("detector did not become ready")


@pytest.fixture
def stop_after() -> Iterator[list[subprocess.Popen[bytes]]]:
    procs: list[subprocess.Popen[bytes]] = []
    yield procs
    for p in procs:
        p.terminate()
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()


def test_alerts_survive_and_are_queried_over_rest(demo_run: Any, zenoh_endpoint: str, tmp_path: Path,
                                                  stop_after: list[subprocess.Popen[bytes]]) -> None:
    """A fresh detector on the demo's alert store serves the same alerts (ids included)."""
    proc, url = _start_detector(tmp_path, zenoh_endpoint, demo_run.log_dir / "alerts.sqlite")
    stop_after.append(proc)
    r = httpx.get(f"{url}/api/v1/alerts", params={"vehicle_id": "van-1", "kind": "route.wrong_maneuver",
                                                  "status": "firing"})
    assert r.status_code == 200
    items = r.json()["items"]
    assert [a["intersection_id"] for a in items] == [_event(demo_run.summary, "maneuver_swap")]
    by_id = {a["id"]: a for a in demo_run.summary["alerts"]}
    assert items[0]["id"] in by_id
    one = httpx.get(f"{url}/api/v1/alerts/{items[0]['id']}").json()
    assert one == by_id[items[0]["id"]]
    assert httpx.get(f"{url}/api/v1/alerts", params={"vehicle_id": "van-2", "status": "firing"}).json()["items"] == []
    bad = httpx.get(f"{url}/api/v1/alerts", params={"limit": 5000})
    assert bad.status_code == 422 and bad.headers["content-type"].startswith("application/problem+json")


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def _metric(text: str, name: str, **labels: str) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    total = 0.0
    for line in text.splitlines():
        if line.startswith(name) and (not want or "{" + want + "}" in line or want in line):
            total += float(line.rsplit(" ", 1)[1])
    return total


def _telemetry(vid: str, seq: int, t: float, **fields: float) -> bytes:
    lon, lat = DEFAULT_ORIGIN.to_lonlat(10.0, 0.0)
    msg = tod_pb2.Telemetry(header=codec.header(vid, seq, t), latitude_deg=lat, longitude_deg=lon,
                            battery_soc=0.8, velocity_mps=5.0, health=tod_pb2.HEALTH_STATUS_OK)
    for k, v in fields.items():
        setattr(msg, k, v)
    return msg.SerializeToString()


def test_hostile_flood_is_counted_and_good_traffic_still_flows(
    zenoh_endpoint: str, tmp_path: Path, stop_after: list[subprocess.Popen[bytes]]
) -> None:
    proc, url = _start_detector(tmp_path, zenoh_endpoint, tmp_path / "flood.sqlite", "--max-vehicles", "40")
    stop_after.append(proc)
    rng = random.Random(7)
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as s:
        time.sleep(0.5)
        s.put(keys.vehicle_key("good-1", keys.TELEMETRY), _telemetry("good-1", 0, 1.0))
        time.sleep(0.5)
        rss0 = _rss_kib(proc.pid)
        for i in range(6000):
            vid = "".join(rng.choice("abcdefghijklmnopqrstuvwxyz0123456789-_") for _ in range(rng.randint(1, 64)))
            kind = i % 6
            if kind == 0:
                s.put(f"tod/{vid}/telemetry", os.urandom(rng.randint(1, 300)))  # garbage
            elif kind == 1:
                s.put(f"tod/{vid}/telemetry", _telemetry(vid, i, 1.0, yaw_rate_radps=math.nan))
            elif kind == 2:
                s.put(f"tod/{vid}/cmd/operator", os.urandom(70_000))  # oversized
            elif kind == 3:
                s.put(f"tod/{'x' * 70}/telemetry", _telemetry("x" * 64, i, 1.0))  # hostile id
            elif kind == 4:
                s.put(f"tod/{vid}/telemetry", _telemetry(vid, i, 1.0))  # valid, but a stranger per message
            else:
                s.put(f"tod/{vid}/mission", tod_pb2.Mission(header=codec.header(vid, 0, 0.0),
                                                            geojson="{not json").SerializeToString())
        time.sleep(1.0)
        s.put(keys.vehicle_key("good-1", keys.TELEMETRY), _telemetry("good-1", 1, 123.4))
        deadline = time.monotonic() + 20
        state: dict[str, Any] = {}
        while time.monotonic() < deadline:
            r = httpx.get(f"{url}/api/v1/vehicles/good-1")
            if r.status_code == 200 and (state := r.json()).get("last_seen_sim") == pytest.approx(123.4):
                break
            time.sleep(0.2)
        assert state.get("last_seen_sim") == pytest.approx(123.4), state
    assert proc.poll() is None, "the detector died"
    text = httpx.get(f"{url}/metrics").text
    for reason in ("malformed", "non_finite", "oversized", "bad_vehicle_id", "too_many_vehicles"):
        assert _metric(text, "tod_detector_rejected_messages_total", reason=reason) > 0, reason
    assert _metric(text, "tod_detector_vehicles") <= 40
    assert _rss_kib(proc.pid) - rss0 < 60 * 1024, "memory grew by more than 60 MiB under the flood"


def test_stealth_pulse_raises_a_physics_alert_on_van1_only(demo_run: Any) -> None:
    summary = demo_run.summary
    pulse = next(a for a in summary["mitm"]["attacks"] if a["profile"] == "pulse")
    assert pulse["stealth"]
    physics = [a for a in summary["alerts"] if a["kind"].startswith("physics.")]
    on_pulse = [a for a in physics if a["vehicle_id"] == "van-1" and a["status"] in ("firing", "resolved")
                and pulse["t_start"] <= a["starts_at_sim"] <= pulse["t_end"] + 1.0]
    assert on_pulse, physics
    assert min(a["starts_at_sim"] for a in on_pulse) - pulse["t_start"] <= 1.0  # detection delay
    # the stealth pulse left the cyber integrity check blind: no mismatch episode starts inside it
    assert not [a for a in summary["alerts"] if a["kind"] == "integrity.command_mismatch"
                and pulse["t_start"] <= a["starts_at_sim"] <= pulse["t_end"]]
    assert [a for a in physics if a["vehicle_id"] == "van-2"] == []


def test_alert_seq_counts_per_vehicle(zenoh_endpoint: str, tmp_path: Path,
                                      stop_after: list[subprocess.Popen[bytes]]) -> None:
    """Each tod/<v>/alerts stream numbers its alerts 0, 1, 2, ... on its own (no gaps for a subscriber)."""
    proc, url = _start_detector(tmp_path, zenoh_endpoint, tmp_path / "seq.sqlite")
    stop_after.append(proc)
    seqs: dict[str, list[int]] = {}
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as s:
        def on_alert(sample: Any) -> None:  # test code: decoding here is cheap
            vid = keys.parse_vehicle_key(str(sample.key_expr), keys.ALERTS)
            alert = codec.decode(tod_pb2.Alert, sample.payload.to_bytes(), key_vehicle=vid)
            seqs.setdefault(alert.header.vehicle_id, []).append(alert.header.seq)

        sub = s.declare_subscriber(keys.wildcard(keys.ALERTS), on_alert)
        time.sleep(0.5)
        for vid, rounds in (("seq-a", 4), ("seq-b", 3), ("seq-a", 0)):
            for r in range(rounds):  # a seq gap in a new minute per round: a new alert each
                for k in range(2):
                    s.put(keys.vehicle_key(vid, keys.TELEMETRY), _telemetry(vid, 10 * r + k, 70.0 * r + 0.1 * k))
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and (len(seqs.get("seq-a", [])) < 3 or len(seqs.get("seq-b", [])) < 2):
            time.sleep(0.1)
        sub.undeclare()
    assert seqs == {"seq-a": [0, 1, 2], "seq-b": [0, 1]}
    assert httpx.get(f"{url}/readyz").json() == {"zenoh": True, "workers": True, "database": True}


def test_the_mission_endpoint_serves_the_mission_as_published(
    zenoh_endpoint: str, tmp_path: Path, stop_after: list[subprocess.Popen[bytes]]
) -> None:
    """The console draws the streets from the mission's own ``grid`` property: the detector process keeps the text
    it received (not a reference rebuilt from the parsed route)."""
    from tod_operator_sim.mission import generate_mission, to_geojson

    doc = to_geojson(generate_mission(3, vehicle_id="map-1"))
    proc, url = _start_detector(tmp_path, zenoh_endpoint, tmp_path / "mission.sqlite")
    stop_after.append(proc)
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as s:
        time.sleep(0.5)
        s.put(keys.vehicle_key("map-1", keys.MISSION),
              tod_pb2.Mission(header=codec.header("map-1", 0, 0.0), mission_id="m-3",
                              geojson=json.dumps(doc)).SerializeToString())
        deadline = time.monotonic() + 20
        r = httpx.get(f"{url}/api/v1/vehicles/map-1/mission")
        while r.status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.2)
            r = httpx.get(f"{url}/api/v1/vehicles/map-1/mission")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("application/geo+json")
    assert r.json() == doc
