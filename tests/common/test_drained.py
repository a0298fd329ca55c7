"""Drained subscribers (tod_common.zenoh_io.subscribe_drained): a Zenoh channel emptied by a thread of ours into an
Inbox callback, in order, every overflow still counted by the Inbox, the thread gone once undeclared; real Zenoh."""

from __future__ import annotations

import threading
from typing import Any

import zenoh
from helpers import wait_until

from tod_common.zenoh_io import Inbox, Received, subscribe_drained

#: The tests' publishers wait instead of dropping, so every loss would be the drain's or the Inbox's.
BLOCK = zenoh.CongestionControl.BLOCK


def test_a_drained_subscriber_feeds_the_inbox_in_order_and_ends_when_undeclared(zenoh_client: Any) -> None:
    inbox = Inbox(maxsize=10_000)
    d = subscribe_drained(zenoh_client, "tod/*/telemetry", inbox.callback("telemetry"), name="t-drain")
    pub = zenoh_client.declare_publisher("tod/v1/telemetry", congestion_control=BLOCK)
    try:
        got: list[Received] = []
        assert wait_until(lambda: (pub.put(b"warm"), bool(inbox.get_batch(1, 0.01)))[1])
        for i in range(2000):
            pub.put(str(i).encode())
        assert wait_until(lambda: (got.extend(inbox.get_batch(512, 0.01)), len(got) >= 2000)[1])
        assert [int(r.payload) for r in got if r.payload != b"warm"] == list(range(2000))
        assert {r.key for r in got} == {"tod/v1/telemetry"} and d.alive()
    finally:
        pub.undeclare()
        d.undeclare()
    assert not d.alive()


def test_a_full_inbox_behind_a_drain_counts_every_drop(zenoh_client: Any) -> None:
    overflows: list[str] = []
    lock = threading.Lock()

    def on_overflow(stream: str) -> None:
        with lock:
            overflows.append(stream)

    inbox = Inbox(maxsize=100, on_overflow=on_overflow)
    d = subscribe_drained(zenoh_client, "tod/*/cmd/operator", inbox.callback("cmd/operator"), name="c-drain")
    pub = zenoh_client.declare_publisher("tod/v2/cmd/operator", congestion_control=BLOCK)
    try:
        assert wait_until(lambda: (pub.put(b"w"), inbox.qsize() > 0)[1])
        while inbox.get_batch(100, 0.0):
            pass
        for i in range(1000):  # nobody drains the inbox: 100 kept, the rest counted as overflow
            pub.put(str(i).encode())
        assert wait_until(lambda: inbox.qsize() + len(overflows) >= 1000)
        assert inbox.qsize() == 100
        kept = [int(r.payload) for r in inbox.get_batch(100, 0.0) if r.payload != b"w"]  # a late warm-up put
        assert kept == list(range(len(kept))) and len(kept) >= 90  # the first ones, in order
        assert len(overflows) >= 900 and set(overflows) == {"cmd/operator"}
    finally:
        pub.undeclare()
        d.undeclare()


def test_an_on_sample_that_raises_is_reported_and_the_drain_goes_on(zenoh_client: Any) -> None:
    seen: list[bytes] = []
    errors: list[Exception] = []

    def on_sample(sample: Any) -> None:
        data = sample.payload.to_bytes()
        if data == b"bad":
            raise ValueError("boom")
        seen.append(data)

    d = subscribe_drained(zenoh_client, "tod/*/context", on_sample, name="x-drain", on_error=errors.append)
    pub = zenoh_client.declare_publisher("tod/v3/context", congestion_control=BLOCK)
    try:
        assert wait_until(lambda: (pub.put(b"w"), bool(seen))[1])
        pub.put(b"bad")
        pub.put(b"good")
        assert wait_until(lambda: b"good" in seen)
        assert [type(e) for e in errors] == [ValueError] and d.alive()
    finally:
        pub.undeclare()
        d.undeclare()
