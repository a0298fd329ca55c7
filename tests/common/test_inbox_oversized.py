"""The inbox never copies nor queues a payload over its limit: a flood of big payloads is counted, not held."""

from __future__ import annotations

import time
from typing import Any

import zenoh

from tod_common.zenoh_io import Inbox, make_config


def test_a_payload_over_the_limit_is_counted_and_never_queued(zenoh_endpoint: str, zenoh_client: Any) -> None:
    inbox = Inbox(maxsize=100)
    oversized: list[tuple[str, int]] = []
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as receiver:
        sub = receiver.declare_subscriber(
            "tod/*/telemetry",
            inbox.callback("telemetry", max_bytes=1000, on_oversized=lambda s, n: oversized.append((s, n))))
        time.sleep(0.5)
        for i in range(20):
            zenoh_client.put(f"tod/v{i}/telemetry", b"x" * (5000 if i % 2 else 1000))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and inbox.qsize() + len(oversized) < 20:
            time.sleep(0.05)
        sub.undeclare()
    assert sorted(oversized) == [("telemetry", 5000)] * 10
    queued = inbox.get_batch(100, timeout=0.1)
    assert [len(r.payload) for r in queued] == [1000] * 10  # exactly at the limit is still queued
    assert sorted(r.key for r in queued) == sorted(f"tod/v{i}/telemetry" for i in range(0, 20, 2))
