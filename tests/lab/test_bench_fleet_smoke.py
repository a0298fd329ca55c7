"""``tod bench fleet`` end to end on a tiny fleet: real router, generator, detector and sink processes.

No timing assertion (the machine is shared): the JSON has every documented field, the accounting
closes (offered == accepted + lost, in the detector phase and the ceiling phase), the attacked
vehicle's attack is found in the alerts the bench received, its latency split into the detection delay (attack
start -> the message the alert was raised on) and the rest; --shards 2 kills one shard and measures the takeover.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from tod_lab import bench_fleet, fleet_gen, fleet_wire
from tod_proto import keys, tod_pb2


@pytest.mark.e2e
def test_bench_fleet_smoke(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_file = tmp_path / "fleet.json"
    rc = bench_fleet.main(["--vehicles", "5", "--seconds", "6", "--attacked", "1", "--json", str(out_file),
                           "--no-progress", "--drain", "5"])
    assert rc == 0, capsys.readouterr()
    doc = json.loads(out_file.read_text())
    (run,) = doc["runs"]
    for key in ("vehicles", "seconds", "msg_rate_nominal", "auth", "through_mitm", "machine", "generator",
                "detector", "ceiling", "naive", "ratios", "wall_s", "detector_source"):
        assert key in run, key
    d = run["detector"]
    for key in ("offered", "accepted", "lost", "lost_by_cause", "throughput_msgs_s", "lag_s", "lag_hist_s",
                "lag_fifo_s", "queue_depth_max", "cpu_pct", "rss_mb", "us_per_msg_cpu", "alerts",
                "missions_installed", "rest_alerts_s"):
        assert key in d, key
    assert d["offered"] > 0
    assert d["offered"] == d["accepted"] + d["lost"]
    assert sum(d["lost_by_cause"].values()) == d["lost"]
    assert d["missions_installed"] == 5
    assert d["rss_mb"] > 0
    assert d["router_cpu_pct"] is not None and d["router_cpu_pct"] > 0  # the router carried the traffic
    assert d["rest_alerts_s"]["requests"] > 0 and d["rest_alerts_s"]["p99"] is not None
    for key in ("p50", "p99"):
        assert key in d["lag_s"] and key in d["alerts"]["latency_s"]
    assert d["alerts"]["attacked"] == 1
    # the attack -> alert latency split into the detection delay and what the system adds above it
    a = d["alerts"]
    assert a["detected"] == 1, a
    assert a["trigger_unmatched"] == 0, a
    for part in ("latency_s", "detection_delay_s", "latency_over_delay_s"):
        for key in ("p50", "p99", "max"):
            assert a[part][key] is not None and math.isfinite(a[part][key]), (part, a)
    for vid, pv in a["per_vehicle"].items():
        assert pv["trigger"]["stream"] in (keys.TELEMETRY, keys.CMD_OPERATOR) and pv["trigger"]["seq"] >= 0, pv
        assert pv["trigger"]["ticks_after_attack"] >= 0, pv
        assert 0.0 <= pv["detection_delay_s"] <= pv["latency_s"], (vid, pv)
        assert pv["latency_over_delay_s"] > 0.0, (vid, pv)
        assert pv["detection_delay_s"] + pv["latency_over_delay_s"] == pytest.approx(pv["latency_s"], abs=2e-4)
    assert a["detection_delay_s"]["p99"] <= a["latency_s"]["p99"]
    # the cross-check: the attacked vehicle replayed in-process, no transport, is alerted too (on which tick,
    # against the run's, is reported: the streams' interleaving over the wire may move it)
    rp = a["replay"]
    assert "error" not in rp, rp
    assert rp["attacked"] == 1 and rp["detected"] == 1, rp
    assert rp["same_tick"] + len(rp["differ"]) == 1 and rp["ticks_after_attack"]["max"] >= 0, rp
    c = run["ceiling"]
    assert c["offered"] == c["decoded"] + c["lost"]
    assert c["lag_s"]["p99"] is not None
    assert run["naive"].get("msgs_per_cpu_s"), run["naive"]
    assert run["generator"]["published"] == d["offered"]
    printed = capsys.readouterr().out
    assert "detector" in printed and "of which detection delay" in printed
    # a second run appends to the same file (docs/bench/fleet.json collects the sizes)
    bench_fleet.write_json(out_file, {"vehicles": 1})
    assert len(json.loads(out_file.read_text())["runs"]) == 2


@pytest.mark.e2e
def test_bench_fleet_shards_smoke(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--shards 2: two real shards, one killed mid-run; the survivor takes over all its vehicles, no stored alert
    is lost, and the accounting closes."""
    out_file = tmp_path / "shards.json"
    rc = bench_fleet.main(["--vehicles", "8", "--seconds", "10", "--shards", "2", "--json", str(out_file),
                           "--no-progress", "--drain", "6"])
    assert rc == 0, capsys.readouterr()
    (run,) = json.loads(out_file.read_text())["runs"]
    for key in ("vehicles", "seconds", "msg_rate_nominal", "auth", "machine", "generator", "shards", "wall_s",
                "detector_source"):
        assert key in run, key
    s = run["shards"]
    assert s["k"] == 2 and len(s["per_shard"]) == 2 and s["victim"] in s["members"]
    assert sum(p["owns_by_hash"] for p in s["per_shard"]) == 8
    (dead,) = [p for p in s["per_shard"] if p["killed"]]
    (alive,) = [p for p in s["per_shard"] if not p["killed"]]
    assert dead["owned_before_kill"] == dead["owns_by_hash"] and alive["owned_before_kill"] == alive["owns_by_hash"]
    assert alive["owned_at_end"] == 8 and alive["accepted"] > 0 and dead["accepted"] > 0
    # each subscribed to its own vehicles only (the survivor to all of them after the kill): nothing to skip
    assert alive["skipped"] == 0 == dead["skipped"]
    assert alive["subscribed"] == 8 and dead["subscribed"] == dead["owns_by_hash"]
    t = s["takeover"]
    assert t["vehicles"] == dead["owns_by_hash"] == t["taken_over"] == t["missions_reinstalled"]
    assert t["takeover_s"] is not None and t["membership_s"] is not None
    a = s["alerts"]
    assert a["stored_before_kill"] > 0 and a["lost"] == 0 and a["firing_left_by_dead_shard"] == 0
    assert s["offered"] == s["accepted"] + s["lost"] == run["generator"]["published"]
    assert "takeover" in capsys.readouterr().out


def test_fleet_plan_attacks_a_few_and_spreads_phases() -> None:
    assert fleet_gen.attacked_indices(1000, 10) == sorted(set(fleet_gen.attacked_indices(1000, 10)))
    assert len(fleet_gen.attacked_indices(1000, 10)) == 10
    assert fleet_gen.attacked_indices(5, 0) == []
    assert fleet_gen.attacked_indices(3, 10) == [0, 1, 2]


def test_fleet_wire_matches_the_signer(tmp_path: Path) -> None:
    """The hand-built header and authenticator are byte for byte what Signer.payload makes and verify."""
    from tod_common import keyring

    recs = fleet_wire.record(1, (("pulse", 90.0, False),), seconds=35.0)
    assert recs[1].attack_tick is not None and recs[0].attack_tick is None
    path = tmp_path / "k.json"
    keyring.write_key_file(path, keyring.generate())
    fleet_wire.self_check(recs, keyring.read_key_file(path))
    fleet_wire.self_check(recs, None)
    assert fleet_wire.header_field(b"\x12\x01a", 0, 0.0, 0) == b"\x0a\x05\x08\x01\x12\x01a"


def test_alert_latency_splits_each_attack_at_the_message_the_alert_was_raised_on() -> None:
    """The split is found from the alert's own starts_at_wall_ns: delay = that message's stamp - attack start, the
    rest = received - that stamp; an alert raised on a message before the attack is not this attack's detection."""
    t0 = 1_800_000_000_000_000_000
    ticks = [[k, 100 + k, t0 + k * 100_000_000, 200 + k, t0 + k * 100_000_000 + 40_000] for k in range(20)]
    gstats = [{"attack_start_ns": {"fv00001": ticks[8][2]},
               "attacked_sent": {"fv00001": {"attack_k": 8, "ticks": ticks}}}]

    def alert(vid: str, starts_at_ns: int, kind: str) -> tuple[str, bytes]:
        # the store keeps microseconds: the wire value is the stamp truncated (and off by float rounding)
        a = tod_pb2.Alert(kind=kind, starts_at_wall_ns=(starts_at_ns // 1000) * 1000 - 1)
        return keys.vehicle_key(vid, keys.ALERTS), a.SerializeToString()

    got = [
        (ticks[9][2], *alert("fv00001", ticks[3][2], "integrity.stream_gap")),  # an update of an earlier alert
        (ticks[11][2] + 70_000_000, *alert("fv00001", ticks[11][2], "physics.residual")),  # tick 11's telemetry
        (ticks[12][2], *alert("fv00001", ticks[12][2], "route.off_route")),  # a later one: not the first
        (ticks[5][2], *alert("fv00003", ticks[5][2], "integrity.stream_gap")),  # a clean vehicle
    ]
    a = bench_fleet._alert_latency(got, gstats, 5)
    assert a["attacked"] == 1 and a["detected"] == 1 and a["earlier_alerts_skipped"] == 1
    assert a["trigger_unmatched"] == 0 and a["clean_vehicles_alerting"] == 1
    pv = a["per_vehicle"]["fv00001"]
    assert pv["kind"] == "physics.residual"
    assert pv["trigger"] == {"stream": keys.TELEMETRY, "seq": 111, "ticks_after_attack": 3}
    assert pv["detection_delay_s"] == pytest.approx(0.3) and pv["latency_over_delay_s"] == pytest.approx(0.07)
    assert pv["latency_s"] == pytest.approx(0.37)
    assert a["latency_over_delay_s"]["p99"] == pytest.approx(0.07)
    # an alert whose starts_at is no published message: detected, but left out of the split (and counted)
    lost = bench_fleet._alert_latency([(ticks[10][2], *alert("fv00001", ticks[10][2] + 50_000_000, "x"))], gstats, 5)
    assert lost["detected"] == 1 and lost["trigger_unmatched"] == 1
    assert lost["latency_over_delay_s"]["p99"] is None and lost["per_vehicle"]["fv00001"]["trigger"] is None


def test_the_generators_mission_server_answers_queries_before_the_traffic(zenoh_endpoint: str) -> None:
    """The detector asks for a mission whose put it missed; the bench waits for every mission before the traffic
    starts, so the generator answers from the start (it answered only inside the tick loop: 245 of 250 once)."""
    import zenoh

    from tod_common.zenoh_io import make_config
    from tod_proto import keys

    conf = make_config("client", connect=[zenoh_endpoint])
    with zenoh.open(conf) as gen, zenoh.open(make_config("client", connect=[zenoh_endpoint])) as det:
        server = fleet_gen.MissionServer(gen.declare_queryable(keys.wildcard(keys.MISSION)), {"van-1": b"mission"})
        server.start()
        try:
            got = [bytes(r.ok.payload.to_bytes()) for r in det.get(keys.vehicle_key("van-1", keys.MISSION),
                                                                  timeout=5.0) if r.ok is not None]
            unknown = [r for r in det.get(keys.vehicle_key("van-2", keys.MISSION), timeout=1.0) if r.ok is not None]
        finally:
            assert server.stop() == 2
    assert got == [b"mission"] and unknown == []
