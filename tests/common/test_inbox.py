"""The Inbox between Zenoh callbacks and workers (tod_common.zenoh_io): bounded, every drop counted and
attributed to its key, arrival order kept, a waiting worker woken by the first sample of an empty queue."""

from __future__ import annotations

import queue
import threading
from collections import defaultdict
from typing import Any

import pytest

from tod_common.zenoh_io import Inbox, Received


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data
        self.copies = 0

    def __len__(self) -> int:
        return len(self.data)

    def to_bytes(self) -> bytes:
        self.copies += 1
        return self.data


class _Sample:
    """What the callback reads of a zenoh.Sample: ``key_expr`` and ``payload`` (len, to_bytes)."""

    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr = key
        self.payload = _Payload(data)


def test_concurrent_callbacks_and_a_worker_lose_nothing_uncounted() -> None:
    """4 callback threads and a draining worker: per key, every sample is either delivered (in order) or counted
    as dropped exactly once, in the overflow callback and in the next delivered sample's ``dropped_before`` (or
    still pending); the queue never holds more than its bound."""
    overflows: list[str] = []
    lock = threading.Lock()

    def on_overflow(stream: str) -> None:
        with lock:
            overflows.append(stream)

    inbox = Inbox(maxsize=64, on_overflow=on_overflow)
    cb = inbox.callback("telemetry", max_bytes=100)
    per_thread, threads = 5000, 4
    done = threading.Event()
    got: list[Received] = []
    peak = [0]

    def worker() -> None:
        while not done.is_set() or inbox.qsize():
            peak[0] = max(peak[0], inbox.qsize())
            got.extend(inbox.get_batch(7, timeout=0.01))

    def producer(t: int) -> None:
        for i in range(per_thread):
            cb(_Sample(f"tod/v{t}-{i % 3}/telemetry", i.to_bytes(4, "big")))

    w = threading.Thread(target=worker)
    w.start()
    ps = [threading.Thread(target=producer, args=(t,)) for t in range(threads)]
    for p in ps:
        p.start()
    for p in ps:
        p.join()
    done.set()
    w.join()
    assert peak[0] <= 64 and overflows  # the bound held, and it was reached
    assert len(got) + len(overflows) == per_thread * threads
    by_key: dict[str, list[Received]] = defaultdict(list)
    for r in got:
        by_key[r.key].append(r)
    for t in range(threads):
        for j in range(3):
            key = f"tod/v{t}-{j}/telemetry"
            seqs = [int.from_bytes(r.payload, "big") for r in by_key[key]]
            assert seqs == sorted(seqs)  # arrival order per key
            sent = len(range(j, per_thread, 3))
            dropped = sum(r.dropped_before for r in by_key[key]) + inbox.pending_drops(key)
            assert len(seqs) + dropped == sent, key
            # each delivered sample names exactly the samples of its key missing before it
            prev = -3
            for r, s in zip(by_key[key], seqs, strict=True):
                assert r.dropped_before == (s - prev) // 3 - 1
                prev = s


def test_a_full_inbox_counts_without_copying_and_put_raises_full() -> None:
    overflows: list[str] = []
    inbox = Inbox(maxsize=2, on_overflow=overflows.append)
    cb = inbox.callback("cmd")
    samples = [_Sample("tod/a/cmd", b"1"), _Sample("tod/a/cmd", b"2"), _Sample("tod/a/cmd", b"3")]
    for s in samples:
        cb(s)
    assert [s.payload.copies for s in samples] == [1, 1, 0]  # the dropped one's payload was never copied
    assert overflows == ["cmd"] and inbox.pending_drops("tod/a/cmd") == 1 and inbox.qsize() == 2
    with pytest.raises(queue.Full):
        inbox.put(Received("alive", "tod/a/alive", b"", 0))
    assert [r.payload for r in inbox.get_batch(10, timeout=0.0)] == [b"1", b"2"]
    cb(_Sample("tod/a/cmd", b"4"))
    item = inbox.get(0.0)
    assert item is not None and item.payload == b"4" and item.dropped_before == 1
    assert inbox.pending_drops("tod/a/cmd") == 0
    assert inbox.get(0.0) is None and inbox.get_batch(5, timeout=0.0) == []


def test_the_first_sample_of_an_empty_queue_wakes_the_worker() -> None:
    """The event is set by a sample into an empty queue (a put or a callback) and only then; a worker clears it
    before it waits, so a sample queued after that check is never missed."""
    inbox = Inbox(maxsize=10)
    cb = inbox.callback("s")
    assert not inbox._ready.is_set()
    cb(_Sample("k", b"a"))
    assert inbox._ready.is_set()
    inbox._ready.clear()
    cb(_Sample("k", b"b"))  # not empty: no set
    assert not inbox._ready.is_set()
    assert len(inbox.get_batch(10, timeout=0.0)) == 2
    assert inbox.get_batch(10, timeout=0.0) == [] and not inbox._ready.is_set()
    inbox.put(Received("s", "k", b"c", 0))
    assert inbox._ready.is_set()
    got: list[Any] = []
    inbox.get_batch(10, timeout=0.0)
    t = threading.Thread(target=lambda: got.append(inbox.get_batch(10, timeout=60.0)))
    t.start()
    while t.is_alive() and not got:
        cb(_Sample("k", b"d"))  # lands in an empty queue (the worker takes each) or a non-empty one
        t.join(0.01)
    t.join()
    assert got and got[0] and all(r.payload == b"d" for r in got[0])


def test_maxsize_zero_is_unbounded_as_a_queue() -> None:
    inbox = Inbox(maxsize=0)
    cb = inbox.callback("s")
    for i in range(20_000):
        cb(_Sample("k", bytes([i % 256])))
    assert inbox.qsize() == 20_000


def test_oldest_ns_is_the_receive_time_of_the_next_sample_handed_out() -> None:
    inbox = Inbox(maxsize=4)
    assert inbox.oldest_ns() is None
    inbox.put(Received("s", "k", b"a", 5))
    inbox.put(Received("s", "k", b"b", 7))
    assert inbox.oldest_ns() == 5
    assert [r.payload for r in inbox.get_batch(1, timeout=0.0)] == [b"a"] and inbox.oldest_ns() == 7
    inbox.get_batch(4, timeout=0.0)
    assert inbox.oldest_ns() is None
