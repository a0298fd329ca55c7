"""The world end to end: the real processes over Zenoh on loopback, through `tod demo`.

One demo run (time scale 10, ``conftest.demo_run``) is shared by the e2e tests; a test
subscriber connects to the launcher's embedded router and checks the streams
independently of the launcher's own summary.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tod_proto import keys

pytestmark = pytest.mark.e2e

TIME_SCALE = 10.0  # the shared demo run's (conftest.demo_run)
STREAMS = (keys.TELEMETRY, keys.TELEMETRY_RAW, keys.CMD_OPERATOR, keys.CMD_VEHICLE)


def test_both_missions_completed(demo_run: Any) -> None:
    summary = demo_run.summary
    assert summary["time_scale"] == TIME_SCALE
    for vid in ("van-1", "van-2"):
        v = summary["vehicles"][vid]
        assert v["mission_completed"], (vid, v["intersections"])
        assert v["telemetry_published"] > 1000
        assert v["commands_received"] > 1000
    assert summary["vehicles"]["van-1"]["config"] == "ev4"
    assert summary["vehicles"]["van-2"]["config"] == "ev1"


def test_streams_run_at_10hz_without_gaps(demo_run: Any) -> None:
    summary, watcher = demo_run.summary, demo_run.watcher
    for vid in ("van-1", "van-2"):
        for stream in STREAMS:
            st = summary["vehicles"][vid]["streams"][stream]
            assert st["gaps"] == 0 and st["out_of_order"] == 0, (vid, stream, st)
            assert st["rate_hz_sim"] == pytest.approx(10.0, rel=0.02), (vid, stream, st)
            seq = watcher.seqs[(vid, stream)]
            assert seq.received > 500, (vid, stream)
            assert seq.gaps == 0 and seq.out_of_order == 0, (vid, stream, seq)
            t0, t1 = watcher.span[(vid, stream)]
            assert (seq.received - 1) / (t1 - t0) == pytest.approx(10.0, rel=0.02)


def _event(summary: dict[str, Any], what: str) -> dict[str, Any]:
    events = summary["vehicles"]["van-1"]["scenario_events"]
    found = [e for e in events if e["event"].startswith(what)]
    assert found, events
    return found[0]


def test_forced_wrong_turn_at_the_scripted_intersection_only(demo_run: Any) -> None:
    summary = demo_run.summary
    swap_at = _event(summary, "maneuver_swap")["intersection_id"]
    closure_at = _event(summary, "closure")["intersection_id"]
    opposite = {"lt": "rt", "rt": "lt"}
    for it in summary["vehicles"]["van-1"]["intersections"]:
        if it["id"] == swap_at:
            assert it["executed"] == opposite[it["expected"]], it
        elif it["id"] != closure_at and it["executed"] is not None:
            assert it["executed"] == it["expected"], it
    for it in summary["vehicles"]["van-2"]["intersections"]:
        assert it["executed"] == it["expected"], it


def test_detour_at_the_closure(demo_run: Any) -> None:
    summary = demo_run.summary
    closure_at = _event(summary, "closure")["intersection_id"]
    at = next(i for i in summary["vehicles"]["van-1"]["intersections"] if i["id"] == closure_at)
    assert at["executed"] is not None and at["executed"] != at["expected"], at


def test_mitm_ground_truth(demo_run: Any) -> None:
    summary = demo_run.summary
    mitm = summary["mitm"]
    assert mitm["modified"] > 0
    assert mitm["forwarded"] > 2000
    by_profile = {a["profile"]: a for a in mitm["attacks"]}
    swap, pulse = by_profile["maneuver_swap"], by_profile["pulse"]
    assert swap["vehicle_id"] == pulse["vehicle_id"] == "van-1"
    assert not swap["stealth"] and pulse["stealth"]
    assert pulse["t_end"] - pulse["t_start"] == pytest.approx(2.0, abs=0.15)
    assert swap["t_start"] < pulse["t_start"]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is not running any more
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _start_and_wait_children(
    demo_cmd: Callable[..., list[str]], tmp_path: Path, *args: str
) -> tuple[subprocess.Popen[bytes], list[int]]:
    proc = subprocess.Popen(demo_cmd("--log-dir", str(tmp_path), *args),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not (tmp_path / "pids.json").exists():
        assert proc.poll() is None and time.monotonic() < deadline, "demo did not start its children"
        time.sleep(0.1)
    children = list(json.loads((tmp_path / "pids.json").read_text())["children"].values())
    assert len(children) >= 3
    assert all(_alive(p) for p in children)
    return proc, children


def test_ctrl_c_stops_every_child(demo_cmd: Callable[..., list[str]], tmp_path: Path) -> None:
    proc, children = _start_and_wait_children(demo_cmd, tmp_path, "--time-scale", "5")
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 0
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [p for p in children if _alive(p)]


def test_duration_exits_cleanly(demo_cmd: Callable[..., list[str]], tmp_path: Path) -> None:
    summary = str(tmp_path / "s.json")
    proc, children = _start_and_wait_children(demo_cmd, tmp_path, "--duration", "4", "--summary", summary)
    assert proc.wait(timeout=60) == 0
    assert not [p for p in children if _alive(p)]
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["duration_s"] >= 4.0
    assert set(s["vehicles"]) == {"van-1", "van-2"}


def test_demo_fleet_runs_the_whole_world_with_n_vans(demo_cmd: Callable[..., list[str]], tmp_path: Path) -> None:
    """``tod demo --fleet 12``: the scenario's two vans plus fleet-0001..0010 driven by the same operator-sim and
    vehicle-sim processes, relayed by the MITM, tracked by the detector; a test subscriber on the launcher's
    router sees every van's telemetry and commands."""
    import threading

    import zenoh

    from tod_common.zenoh_io import free_port, make_config

    n = 12
    port = free_port()
    summary = tmp_path / "s.json"
    proc = subprocess.Popen(demo_cmd("--fleet", str(n), "--duration", "25", "--summary", str(summary),
                                     "--log-dir", str(tmp_path / "logs"), "--port", str(port)),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    seen: dict[str, set[str]] = {s: set() for s in (keys.TELEMETRY, keys.CMD_VEHICLE)}
    lock = threading.Lock()
    deadline = time.monotonic() + 30
    while not (tmp_path / "logs" / "pids.json").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    session = zenoh.open(make_config("client", connect=[f"tcp/127.0.0.1:{port}"]))

    def watch(stream: str) -> Any:
        def cb(sample: Any) -> None:
            vid = keys.parse_vehicle_key(str(sample.key_expr), stream)
            with lock:
                seen[stream].add(str(vid))
        return cb

    subs = [session.declare_subscriber(keys.wildcard(s), watch(s)) for s in seen]
    try:
        out, _ = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
        for s in subs:
            s.undeclare()
        session.close()
    text = out.decode(errors="replace")
    assert proc.returncode == 0, text[-4000:]
    assert "console: http://127.0.0.1:" in text
    vans = {"van-1", "van-2"} | {f"fleet-{i:04d}" for i in range(1, n - 1)}
    assert seen[keys.TELEMETRY] == vans and seen[keys.CMD_VEHICLE] == vans
    s = json.loads(summary.read_text())
    assert s["fleet"] == {**s["fleet"], "vans": n, "fleet_vans": n - 2}
    assert s["detector"]["vehicles_tracked"] == n
    assert set(s["vehicles"]) == {"van-1", "van-2"}  # the table follows the scenario's vans
