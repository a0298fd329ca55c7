"""The Outbox (tod_common.outbox): puts sent off the caller's thread, in order, bounded, every drop and error
reported; on a real Zenoh session, plus a sender held still behind its ``session`` seam to fill it."""

from __future__ import annotations

import threading
from typing import Any

import zenoh
from helpers import wait_until

from tod_common.outbox import Outbox
from tod_common.zenoh_io import make_config


def test_puts_arrive_in_order_on_a_real_session(zenoh_endpoint: str, zenoh_client: Any) -> None:
    got: list[bytes] = []
    sub = zenoh_client.declare_subscriber("tod/*/alerts", lambda s: got.append(s.payload.to_bytes()))
    dropped: list[str] = []
    errors: list[Exception] = []
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as session:
        box = Outbox(session, 1000, on_dropped=dropped.append, on_error=lambda _k, e: errors.append(e))
        for i in range(500):
            box.offer(f"tod/v{i % 7}/alerts", str(i).encode())
        assert box.flush(30.0)
        assert wait_until(lambda: len(got) == 500)
        box.close()
    sub.undeclare()
    assert [int(p) for p in got] == list(range(500))
    assert box.sent == 500 and not dropped and not errors


def test_a_put_that_raises_is_reported_and_the_next_ones_still_go(zenoh_endpoint: str, zenoh_client: Any) -> None:
    got: list[str] = []
    sub = zenoh_client.declare_subscriber("tod/**", lambda s: got.append(str(s.key_expr)))
    errors: list[str] = []
    with zenoh.open(make_config("client", connect=[zenoh_endpoint])) as session:
        box = Outbox(session, 10, on_dropped=lambda _k: None, on_error=lambda k, _e: errors.append(k))
        box.offer("tod/v1/alerts", b"a")
        box.offer("tod//bad key", b"b")  # not a key expression: session.put raises
        box.offer("tod/v2/alerts", b"c")
        assert box.flush(30.0)
        assert wait_until(lambda: len(got) == 2)
        box.close()
    sub.undeclare()
    assert got == ["tod/v1/alerts", "tod/v2/alerts"]
    assert errors == ["tod//bad key"]


class _HeldSession:
    """The ``session`` seam: ``put`` waits for ``release`` (a link that pushes back), recording what it sent."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.entered = threading.Event()
        self.sent: list[bytes] = []

    def put(self, _key: str, payload: bytes, **_kw: Any) -> None:
        self.entered.set()
        self.release.wait(30.0)
        self.sent.append(payload)


def test_a_full_outbox_drops_the_oldest_waiting_and_never_blocks_the_caller() -> None:
    held = _HeldSession()
    dropped: list[str] = []
    box = Outbox(held, 3, on_dropped=dropped.append, on_error=lambda _k, e: None)
    box.offer("k/0", b"0")
    assert held.entered.wait(30.0)  # the sender holds 0 and waits on the link
    for i in range(1, 8):  # 1..7 while the link is stuck: returns at once, keeps the newest 3
        box.offer(f"k/{i}", str(i).encode())
    assert box.qsize() == 3
    assert dropped == ["k/1", "k/2", "k/3", "k/4"]
    held.release.set()
    assert box.flush(30.0)
    assert held.sent == [b"0", b"5", b"6", b"7"]
    box.close()
    box.offer("k/8", b"8")  # closed: reported, never sent
    assert dropped[-1] == "k/8" and held.sent[-1] == b"7"


def test_close_reports_what_it_could_not_send_in_time() -> None:
    held = _HeldSession()
    dropped: list[str] = []
    box = Outbox(held, 10, on_dropped=dropped.append, on_error=lambda _k, e: None)
    for i in range(4):
        box.offer(f"k/{i}", b"x")
    assert held.entered.wait(30.0)
    box.close(timeout=0.2)  # the link never frees: 1..3 still wait, 0 is in the sender's hands
    assert dropped == ["k/1", "k/2", "k/3"]
    held.release.set()
    assert wait_until(lambda: held.sent == [b"x"])
