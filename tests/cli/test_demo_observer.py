"""``tod demo``'s live table counts distinct alerts (issue 10 item 7) and the demo says where the console is.

The detector publishes an alert again on every update (repeats, status changes); the live table
counted those messages ("22 firing / 28" for 10 alerts in the summary). The observer now keeps the
newest version of each alert id, over a real Zenoh session.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from tod_cli.demo import DemoOptions, Stack
from tod_cli.observer import Observer
from tod_operator_sim.mission import generate_mission
from tod_proto import codec, keys, tod_pb2

VID = "veh-1"


def _alert(alert_id: str, seq: int, status: int) -> bytes:
    return tod_pb2.Alert(header=codec.header(VID, seq, 1.0 + seq), id=alert_id, kind="physics.residual",
                         status=status, summary="s").SerializeToString()


def test_live_table_counts_distinct_alerts_not_updates(zenoh_client: Any) -> None:
    obs = Observer(zenoh_client, {VID: generate_mission(1, VID)})
    obs.start()
    try:
        time.sleep(0.3)
        key = keys.vehicle_key(VID, keys.ALERTS)
        firing, resolved = tod_pb2.ALERT_STATUS_FIRING, tod_pb2.ALERT_STATUS_RESOLVED
        for payload in (_alert("a-1", 0, firing), _alert("a-1", 1, firing), _alert("a-2", 2, firing),
                        _alert("a-1", 3, resolved), _alert("a-2", 4, firing), _alert("a-1", 2, firing)):
            zenoh_client.put(key, payload)  # the last: an older update of a-1 arriving late
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and obs.vehicles[VID].alert_updates < 6:
            time.sleep(0.05)
        with obs.lock:
            view = obs.vehicles[VID]
            assert view.alert_updates == 6
            assert view.alert_counts() == (1, 2)  # a-1 resolved, a-2 firing: 2 alerts, not 6 updates
            assert view.alerts["a-1"].status == resolved
    finally:
        obs.stop()


def test_demo_prints_console_url_and_write_token(tmp_path: Path) -> None:
    stack = Stack(DemoOptions(log_dir=tmp_path), {}, {})
    try:
        lines = "\n".join(stack.access_lines())
    finally:
        stack.http.close()
    if stack.has_detector:
        assert f"console: http://127.0.0.1:{stack.detector_api_port}/" in lines
        assert f"Bearer {stack.tokens['detector']}" in lines
        assert str(tmp_path / "detector-token") in lines
    assert str(tmp_path / "mitm-token") in lines
