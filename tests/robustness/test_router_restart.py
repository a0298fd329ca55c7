"""The Zenoh router dies and comes back: readiness follows it, streams resume, the gap is an alert.

Real processes: a router in its own process (killed with SIGKILL, restarted on
the same port), ``python -m tod_detector`` as a client of it, and a publisher of
telemetry and commands for one vehicle (this test's Zenoh client session, which
keeps publishing while the router is down: those messages are lost on the wire).
The deadlines are the issue's targets (readiness false within 2 s of the loss,
streams back within 3 s of the router's return); the measured times are printed.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest
import zenoh

from tod_common.zenoh_io import declare_publisher, make_config
from tod_detector.bench_missions import command_message, telemetry_message
from tod_proto import keys

pytestmark = pytest.mark.e2e

VID = "rr-1"


class Publisher:
    """Telemetry + a command per 100 ms for one vehicle, seq counting on whether or not anyone listens."""

    def __init__(self, endpoint: str) -> None:
        conf = make_config("client", connect=[endpoint])
        conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 250}))
        self.session = zenoh.open(conf)
        self.tlm = declare_publisher(self.session, keys.vehicle_key(VID, keys.TELEMETRY))
        self.cmd = declare_publisher(self.session, keys.vehicle_key(VID, keys.CMD_OPERATOR))
        self.seq = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def t_sim(self) -> float:
        return round(self.seq * 0.1, 1)

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self.stop.is_set():
            t = self.t_sim()
            self.cmd.put(command_message(VID, self.seq, t))
            self.tlm.put(telemetry_message(VID, self.seq, t, t * 10.0))
            self.seq += 1
            self.stop.wait(max(0.0, t0 + self.seq * 0.1 - time.monotonic()))

    def __enter__(self) -> Publisher:
        self.thread.start()
        return self

    def __exit__(self, *_: Any) -> None:
        self.stop.set()
        self.thread.join(5)
        self.session.close()


def _last_seen(d: Any) -> float:
    r = d.get(f"/api/v1/vehicles/{VID}")
    return float(r.json()["last_seen_sim"] or 0.0) if r.status_code == 200 else -1.0


def test_router_restart(router: Any, detectors: Callable[..., Any], wait_for: Callable[..., float]) -> None:
    det = detectors(router.endpoint)
    with Publisher(router.endpoint) as pub:
        wait_for("telemetry processed", lambda: _last_seen(det) >= 2.0, 20)
        assert det.get("/readyz").json()["zenoh"] is True

        router.kill()
        killed_at = pub.t_sim()
        down = wait_for("/readyz 503 after the router died", lambda: det.readyz() == 503, 2.0, 0.02)
        body = det.get("/readyz").json()
        assert body["zenoh"] is False and body["database"] is True, body
        time.sleep(2.5)  # the vehicle keeps publishing into the void

        router.start()
        lost_until = pub.t_sim()
        ready = wait_for("/readyz 200 after the router came back", lambda: det.readyz() == 200, 3.0, 0.02)
        resumed = wait_for("new telemetry processed after the router came back",
                           lambda: _last_seen(det) > lost_until, 3.0, 0.02)
        print(f"\nreadiness false {down:.3f} s after the router died; ready {ready:.3f} s and telemetry "
              f"processed {resumed:.3f} s after it came back")

        def gap_alerts() -> list[dict[str, Any]]:  # seq gaps of the telemetry lost while the router was down
            return [a for a in det.alerts(vehicle_id=VID, kind="integrity.stream_gap")
                    if a["evidence"].get("stream") == "telemetry" and a["evidence"].get("missing", 0) >= 10]

        wait_for("a stream-gap alert for the telemetry lost while the router was down", lambda: bool(gap_alerts()), 5)
        (gap,) = gap_alerts()
        assert killed_at <= gap["starts_at_sim"] <= pub.t_sim(), (gap, killed_at)
        assert gap["evidence"]["missing"] <= round((lost_until - killed_at) * 10) + 10, gap
        print(f"gap alert: {gap['summary']}; all alerts of {VID}: "
              f"{[(a['kind'], a['status'], a['evidence']) for a in det.alerts(vehicle_id=VID)]}")
    assert det.alive()
    samples = det.metrics()
    assert not any(n == "tod_detector_internal_errors_total" and v > 0 for (n, _l), v in samples.items()), samples
