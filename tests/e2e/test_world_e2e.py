"""The world end to end: the real processes over Zenoh on loopback, through `tod demo`.

One demo run (time scale 10) is shared by the tests of this module; a test
subscriber connects to the launcher's embedded router and checks the streams
independently of the launcher's own summary.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from tod_common.seq import SeqTracker
from tod_common.zenoh_io import free_port, make_config
from tod_proto import codec, keys, tod_pb2

pytestmark = pytest.mark.e2e

TIME_SCALE = 10.0
STREAMS = {keys.TELEMETRY: tod_pb2.Telemetry, keys.TELEMETRY_RAW: tod_pb2.Telemetry,
           keys.CMD_OPERATOR: tod_pb2.ControlCommand, keys.CMD_VEHICLE: tod_pb2.ControlCommand}


def _demo_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "tod_cli.main", "demo", "--no-live", *args]


class StreamWatcher:
    """A test subscriber: per (vehicle, stream) sequence tracking and sim-time span."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.seqs: dict[tuple[str, str], SeqTracker] = defaultdict(SeqTracker)
        self.span: dict[tuple[str, str], list[float]] = {}
        self.lock = threading.Lock()
        self.session: Any = None
        self.subs: list[Any] = []

    def start(self) -> None:
        self.session = zenoh.open(make_config("client", connect=[self.endpoint]))
        for stream in STREAMS:
            self.subs.append(self.session.declare_subscriber(keys.wildcard(stream), self._cb(stream)))

    def _cb(self, stream: str) -> Any:
        def on_sample(sample: Any) -> None:  # test code: decoding here is cheap and keeps it simple
            vid = keys.parse_vehicle_key(str(sample.key_expr), stream)
            msg = codec.decode(STREAMS[stream], sample.payload.to_bytes(), key_vehicle=vid)
            with self.lock:
                self.seqs[(vid or "?", stream)].observe(msg.header.seq)
                span = self.span.setdefault((vid or "?", stream), [msg.header.t_sim, msg.header.t_sim])
                span[1] = msg.header.t_sim

        return on_sample

    def stop(self) -> None:
        if self.session is not None:
            self.session.close()


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[dict[str, Any], StreamWatcher]]:
    out = tmp_path_factory.mktemp("demo")
    port = free_port()
    summary_path = out / "summary.json"
    watcher = StreamWatcher(f"tcp/127.0.0.1:{port}")
    proc = subprocess.Popen(
        _demo_cmd("--time-scale", str(TIME_SCALE), "--summary", str(summary_path), "--log-dir", str(out / "logs"),
                  "--port", str(port)),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )
    # connect the watcher once the launcher's router is up
    deadline = time.monotonic() + 30
    while not (out / "logs" / "pids.json").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    watcher.start()
    try:
        output, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.kill()
        watcher.stop()
    text = output.decode(errors="replace")
    assert proc.returncode == 0, text[-4000:] + "".join(
        f"\n--- {p.name}\n" + p.read_text()[-3000:] for p in (out / "logs").glob("*.log"))
    yield json.loads(summary_path.read_text()), watcher


def test_both_missions_completed(demo_run: tuple[dict[str, Any], StreamWatcher]) -> None:
    summary, _ = demo_run
    assert summary["time_scale"] == TIME_SCALE
    for vid in ("van-1", "van-2"):
        v = summary["vehicles"][vid]
        assert v["mission_completed"], (vid, v["intersections"])
        assert v["telemetry_published"] > 1000
        assert v["commands_received"] > 1000
    assert summary["vehicles"]["van-1"]["config"] == "ev4"
    assert summary["vehicles"]["van-2"]["config"] == "ev1"


def test_streams_run_at_10hz_without_gaps(demo_run: tuple[dict[str, Any], StreamWatcher]) -> None:
    summary, watcher = demo_run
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


def test_forced_wrong_turn_at_the_scripted_intersection_only(demo_run: tuple[dict[str, Any], StreamWatcher]) -> None:
    summary, _ = demo_run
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


def test_detour_at_the_closure(demo_run: tuple[dict[str, Any], StreamWatcher]) -> None:
    summary, _ = demo_run
    closure_at = _event(summary, "closure")["intersection_id"]
    at = next(i for i in summary["vehicles"]["van-1"]["intersections"] if i["id"] == closure_at)
    assert at["executed"] is not None and at["executed"] != at["expected"], at


def test_mitm_ground_truth(demo_run: tuple[dict[str, Any], StreamWatcher]) -> None:
    summary, _ = demo_run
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


def _start_and_wait_children(tmp_path: Path, *args: str) -> tuple[subprocess.Popen[bytes], list[int]]:
    proc = subprocess.Popen(_demo_cmd("--log-dir", str(tmp_path), *args),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not (tmp_path / "pids.json").exists():
        assert proc.poll() is None and time.monotonic() < deadline, "demo did not start its children"
        time.sleep(0.1)
    children = list(json.loads((tmp_path / "pids.json").read_text())["children"].values())
    assert len(children) >= 3
    assert all(_alive(p) for p in children)
    return proc, children


def test_ctrl_c_stops_every_child(tmp_path: Path) -> None:
    proc, children = _start_and_wait_children(tmp_path, "--time-scale", "5")
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 0
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [p for p in children if _alive(p)]


def test_duration_exits_cleanly(tmp_path: Path) -> None:
    proc, children = _start_and_wait_children(tmp_path, "--duration", "4", "--summary", str(tmp_path / "s.json"))
    assert proc.wait(timeout=60) == 0
    assert not [p for p in children if _alive(p)]
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["duration_s"] >= 4.0
    assert set(s["vehicles"]) == {"van-1", "van-2"}
