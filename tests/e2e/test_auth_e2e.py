"""Message authentication end to end: the real detector, vehicle, operator station and MITM processes on a
loopback Zenoh router with one key file.

A bit-flipped payload, a payload of another type, a replayed message, a message for another vehicle and the
rewrites of a MITM without keys are rejected with reason ``auth`` and counted by the real detector and vehicle
(the detector alerts ``integrity.auth_failure``); the rewrites of an insider MITM verify.
"""

from __future__ import annotations

import math
import os
import secrets
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tod_common import keyring as kr
from tod_common import secoc
from tod_common.zenoh_io import free_port
from tod_proto import codec, keys, tod_pb2

pytestmark = pytest.mark.e2e

V = "van-1"
TIME_SCALE = "10"


class Stack:
    def __init__(self, tmp: Path, endpoint: str) -> None:
        self.tmp, self.endpoint = tmp, endpoint
        self.keys = tmp / "keys.json"
        kr.write_key_file(self.keys, kr.generate())
        self.token = secrets.token_urlsafe(32)
        self.env = {**os.environ, "TOD_KEYS_FILE": str(self.keys), "TOD_MITM_TOKEN": self.token,
                    "TOD_DETECTOR_TOKEN": secrets.token_urlsafe(32), "PYTHONUNBUFFERED": "1"}
        self.env.pop("TOD_KEYS", None)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.ports = {"detector": free_port(), "vehicle": free_port(), "mitm": free_port()}

    def start(self, name: str, module: str, *args: str) -> None:
        with (self.tmp / f"{name}.log").open("ab") as log:
            self.procs[name] = subprocess.Popen(
                [sys.executable, "-m", module, "--connect", self.endpoint, "--time-scale", TIME_SCALE, *args],
                stdout=log, stderr=subprocess.STDOUT, env=self.env)

    def stop(self, name: str) -> None:
        p = self.procs.pop(name)
        p.terminate()
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()

    def logs(self) -> str:
        return "".join(f"\n--- {p.name}\n{p.read_text()[-2500:]}" for p in self.tmp.glob("*.log"))

    def wait_http(self, url: str, timeout_s: float = 40.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for name, p in self.procs.items():
                assert p.poll() is None, f"{name} exited" + self.logs()
            try:
                if httpx.get(url, timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise AssertionError(f"{url} not ready" + self.logs())

    def metrics(self, name: str) -> str:
        url = {"detector": f"http://127.0.0.1:{self.ports['detector']}/metrics",
               "vehicle": f"http://127.0.0.1:{self.ports['vehicle']}/metrics",
               "mitm": f"http://127.0.0.1:{self.ports['mitm']}/metrics"}[name]
        return httpx.get(url, timeout=5).text

    def start_mitm(self, *extra: str) -> None:
        self.start("mitm", "tod_mitm_proxy", "--api-port", str(self.ports["mitm"]), *extra)
        self.wait_http(f"http://127.0.0.1:{self.ports['mitm']}/readyz")

    def attack(self, spec: dict[str, Any]) -> None:
        r = httpx.post(f"http://127.0.0.1:{self.ports['mitm']}/api/v1/attacks", json=spec,
                       headers={"Authorization": f"Bearer {self.token}"}, timeout=5)
        assert r.status_code == 201, r.text

    def close(self) -> None:
        for name in list(self.procs):
            self.stop(name)


def metric(text: str, name: str, **labels: str) -> float:
    total = 0.0
    for line in text.splitlines():
        if (line.startswith((name + "{", name + " "))
                and all(f'{k}="{v}"' in line for k, v in labels.items())):
            total += float(line.rsplit(" ", 1)[1])
    return total


class Capture:
    """The last few payloads seen on each of a vehicle's streams (the callback only copies bytes)."""

    def __init__(self, session: Any) -> None:
        self.lock = threading.Lock()
        self.last: dict[str, list[bytes]] = {}
        self.subs = [session.declare_subscriber(keys.vehicle_key(V, s), self._cb(s))
                     for s in (keys.CMD_OPERATOR, keys.CMD_VEHICLE, keys.TELEMETRY)]

    def _cb(self, stream: str) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            with self.lock:
                buf = self.last.setdefault(stream, [])
                buf.append(sample.payload.to_bytes())
                del buf[:-600]

        return on_sample

    def latest(self, stream: str) -> bytes:
        with self.lock:
            return self.last[stream][-1]

    def count(self, stream: str) -> int:
        with self.lock:
            return len(self.last.get(stream, []))


def wait_for(cond: Callable[[], bool], what: str, stack: Stack, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.25)
    auth = [line for name in ("detector", "vehicle") for line in stack.metrics(name).splitlines()
            if "auth_failures_total{" in line and not line.endswith(" 0.0")]
    raise AssertionError(f"timed out waiting for {what}\n" + "\n".join(auth) + stack.logs())


@pytest.fixture
def stack(tmp_path: Path, zenoh_endpoint: str) -> Iterator[Stack]:
    s = Stack(tmp_path, zenoh_endpoint)
    try:
        s.start("detector", "tod_detector", "--api-port", str(s.ports["detector"]), "--db",
                str(tmp_path / "alerts.sqlite"))
        s.start("vehicle", "tod_vehicle_sim", "--vehicle", f"{V}:ev2", "--metrics-port", str(s.ports["vehicle"]))
        s.start("operator", "tod_operator_sim", "--mission", f"{V}=seed:1")
        s.start_mitm()
        s.wait_http(f"http://127.0.0.1:{s.ports['detector']}/readyz")
        s.wait_http(f"http://127.0.0.1:{s.ports['vehicle']}/metrics")
        yield s
    finally:
        s.close()


def test_forgeries_are_rejected_counted_and_alerted_and_the_insider_verifies(stack: Stack,
                                                                             zenoh_client: Any) -> None:
    cap = Capture(zenoh_client)
    wait_for(lambda: cap.count(keys.TELEMETRY) > 20 and cap.count(keys.CMD_OPERATOR) > 20, "traffic", stack)
    det = stack.metrics("detector")
    assert metric(det, "tod_detector_auth_verified_total", stream=keys.TELEMETRY) > 0
    assert metric(det, "tod_detector_rejected_messages_total", reason="auth") == 0  # clean traffic verifies

    def put(stream: str, payload: bytes, vid: str = V) -> None:
        zenoh_client.put(keys.vehicle_key(vid, stream), payload)

    # genuine payloads, taken before the test publishes anything (its session hears its own puts too)
    tel_bytes, cmd_bytes, delivered_bytes = (cap.latest(s) for s in (keys.TELEMETRY, keys.CMD_OPERATOR,
                                                                     keys.CMD_VEHICLE))

    # 1. a bit flipped in a signed telemetry sample (the velocity's lowest mantissa bit)
    tel = codec.decode(tod_pb2.Telemetry, tel_bytes, key_vehicle=V)
    assert tel.HasField("auth") and tel.auth.alg == kr.ALG_HMAC
    tel.velocity_mps = math.nextafter(tel.velocity_mps, math.inf)
    put(keys.TELEMETRY, tel.SerializeToString())
    # 2. a payload of another type: a signed command published as a context event
    put(keys.CONTEXT, cmd_bytes)
    # 3. a replayed telemetry sample (to the detector) and a replayed command (to the vehicle)
    put(keys.TELEMETRY, tel_bytes)
    put(keys.CMD_VEHICLE, delivered_bytes)
    # 4. van-1's telemetry addressed to another vehicle (a few: a vehicle without an established stream raises
    # its alert only after several failures, so that one-message garbage ids raise none)
    other = codec.decode(tod_pb2.Telemetry, tel_bytes, key_vehicle=V)
    other.header.vehicle_id = "van-9"
    for _ in range(12):
        other.header.seq += 1
        put(keys.TELEMETRY, other.SerializeToString(), "van-9")

    def det_fail(stream: str, reason: str) -> float:
        return metric(stack.metrics("detector"), "tod_detector_auth_failures_total", stream=stream, reason=reason)

    wait_for(lambda: det_fail(keys.TELEMETRY, "bad_tag") >= 13 and det_fail(keys.CONTEXT, "unknown_key") >= 1
             and det_fail(keys.TELEMETRY, "stale") >= 1, "the detector's rejections", stack)
    veh = stack.metrics("vehicle")
    assert metric(veh, "tod_vehicle_sim_auth_failures_total", stream=keys.CMD_VEHICLE, reason="stale") >= 1
    assert metric(veh, "tod_vehicle_sim_rejected_messages_total", reason="auth") >= 1
    det = stack.metrics("detector")
    assert metric(det, "tod_detector_rejected_messages_total", reason="auth") >= 4
    alerts = httpx.get(f"http://127.0.0.1:{stack.ports['detector']}/api/v1/alerts",
                       params={"kind": "integrity.auth_failure", "limit": 100}, timeout=5).json()["items"]
    assert {a["vehicle_id"] for a in alerts} >= {V, "van-9"}, alerts

    # 5. a MITM without keys: every command it modifies is refused by the vehicle (and counted in its telemetry)
    before = metric(stack.metrics("vehicle"), "tod_vehicle_sim_auth_failures_total", stream=keys.CMD_VEHICLE,
                    reason="bad_tag")
    stack.attack({"vehicle_id": V, "profile": "bias", "magnitude_deg": 40.0, "duration_s": 5.0,
                  "trigger": {"kind": "now"}, "stealth": True})

    def vehicle_bad_tags() -> float:
        return metric(stack.metrics("vehicle"), "tod_vehicle_sim_auth_failures_total", stream=keys.CMD_VEHICLE,
                      reason="bad_tag")

    wait_for(lambda: vehicle_bad_tags() >= before + 10, "the vehicle refusing the outsider's commands", stack)
    wait_for(lambda: codec.decode(tod_pb2.Telemetry, cap.latest(keys.TELEMETRY)).commands_rejected_auth >= 10,
             "commands_rejected_auth in the telemetry", stack)
    # the detector sees the same telemetry rewritten by the stealth attack fail
    wait_for(lambda: det_fail(keys.TELEMETRY, "bad_tag") >= 4, "the detector refusing rewritten telemetry", stack)

    # 6. an insider MITM re-signs what it modifies: the vehicle executes it
    stack.stop("mitm")
    stack.start_mitm("--insider")
    time.sleep(1.0)
    refused = vehicle_bad_tags()
    det_refused = det_fail(keys.TELEMETRY, "bad_tag")
    stack.attack({"vehicle_id": V, "profile": "bias", "magnitude_deg": 40.0, "duration_s": 5.0,
                  "trigger": {"kind": "now"}, "stealth": True})

    def resigned() -> float:
        return metric(stack.metrics("mitm"), "tod_mitm_resigned_messages_total", stream="cmd")

    wait_for(lambda: resigned() >= 10, "the insider re-signing", stack)
    time.sleep(1.0)
    with cap.lock:
        delivered = [codec.decode(tod_pb2.ControlCommand, p) for p in cap.last[keys.CMD_VEHICLE]]
        sent = {c.header.seq: c.steering_wheel_deg
                for c in (codec.decode(tod_pb2.ControlCommand, p) for p in cap.last[keys.CMD_OPERATOR])}
    assert any(c.header.seq in sent and abs(c.steering_wheel_deg - sent[c.header.seq]) > 1.0 for c in delivered)
    assert vehicle_bad_tags() == refused  # every modified command verified
    assert det_fail(keys.TELEMETRY, "bad_tag") == det_refused  # and every stealth-rewritten sample
    ring = kr.read_key_file(stack.keys)
    verifier = secoc.Verifier(ring, require=True, max_age_s=None)
    modified = [c for c in delivered if c.header.seq in sent and abs(c.steering_wheel_deg - sent[c.header.seq]) > 1]
    assert verifier.verify(modified[-1], keys.CMD_VEHICLE).role == "operator"
