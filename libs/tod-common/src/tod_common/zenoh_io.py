"""Thin Zenoh adapter: configuration and a bounded inbox fed by subscriber callbacks.

Rules of the stack: multicast scouting is off and endpoints are explicit; Zenoh
callbacks never block and never call Zenoh, they only hand the sample to an
:class:`Inbox` that worker threads drain.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import zenoh

from tod_common.zenoh_acl import ROLES, acl_config, vehicle_identity

Mode = Literal["peer", "client", "router"]

#: Reconnect to a router that comes back within about a second (Zenoh's default back-off grows to 4 s).
RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}

__all__ = ["ROLES", "TlsFiles", "acl_config", "make_config", "tls_from_env", "vehicle_identity"]


@dataclass(frozen=True, slots=True)
class TlsFiles:
    """PEM files of a TLS endpoint: the CA that signs the peers, this node's certificate and key.

    A router *listens* with them (``enable_mtls``: every client must present a certificate
    the CA signed); a client *connects* with them (its certificate's common name is its
    role in the router's access control). Endpoints are then ``tls/host:port``.
    """

    ca: str
    cert: str
    key: str
    mtls: bool = True


def tls_from_env(environ: Mapping[str, str] | None = None) -> TlsFiles | None:
    """``TOD_ZENOH_TLS_CA``, ``_CERT``, ``_KEY`` (all three or none; raises ValueError on a partial set)."""
    env = os.environ if environ is None else environ
    names = ("TOD_ZENOH_TLS_CA", "TOD_ZENOH_TLS_CERT", "TOD_ZENOH_TLS_KEY")
    values = [env.get(n) or None for n in names]
    if not any(values):
        return None
    if not all(values):
        missing = [n for n, v in zip(names, values, strict=True) if not v]
        raise ValueError(f"Zenoh TLS needs {', '.join(names)}; missing {', '.join(missing)}")
    ca, cert, key = (str(v) for v in values)
    return TlsFiles(ca, cert, key)


def make_config(
    mode: Mode = "client",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    *,
    tls: TlsFiles | None = None,
    acl: Mapping[str, Any] | None = None,
    environ: Mapping[str, str] | None = None,
) -> zenoh.Config:
    """A Zenoh config with multicast scouting off and explicit endpoints.

    ``tls``: the node's certificates (default: :func:`tls_from_env`, so a service gets TLS from
    its environment without a settings change); a router listens with them and requires a
    client certificate (mutual TLS), a client or peer connects with them. ``acl``: the
    ``access_control`` section (routers; see :func:`acl_config`). TLS endpoints are
    ``tls/host:port``; the verification of the router's name is on (its certificate's SAN).
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if mode != "router":
        # Keep retrying the router instead of failing at start-up (compose starts us in any order).
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/retry", json.dumps(RECONNECT))
    files = tls if tls is not None else tls_from_env(environ)
    if files is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(files.ca))
        for side in ("connect",) if mode == "client" else ("listen", "connect"):  # a router may join a mesh
            conf.insert_json5(f"transport/link/tls/{side}_certificate", json.dumps(files.cert))
            conf.insert_json5(f"transport/link/tls/{side}_private_key", json.dumps(files.key))
        conf.insert_json5("transport/link/tls/enable_mtls", json.dumps(files.mtls))
    if acl is not None:
        conf.insert_json5("access_control", json.dumps(dict(acl)))
    return conf


def companion_endpoints(connect: Sequence[str], listen: Sequence[str]) -> list[str]:
    """Where a service's second session connects (its egress or discovery session, beside the one that subscribes
    to the fleet): the first one's ``connect`` endpoints, or, for a peer that only listens, its ``listen``
    endpoints (a wildcard host becomes loopback). Never a listen of its own: the port is the first session's."""
    if connect:
        return list(connect)
    out = []
    for ep in listen:
        proto, sep, addr = ep.partition("/")
        host, colon, port = addr.rpartition(":")
        host = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]", "": "127.0.0.1"}.get(host, host)
        out.append(f"{proto}{sep}{host}{colon}{port}" if sep and colon else ep)
    return out


def companion_config(mode: Mode, connect: Sequence[str], listen: Sequence[str]) -> zenoh.Config:
    """The config of a service's second session (:func:`companion_endpoints`; TLS from the environment too)."""
    return make_config(mode, companion_endpoints(connect, listen))


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for tests and the local launcher)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


class Received(NamedTuple):
    """One sample as handed over by a Zenoh callback (a named tuple: immutable, and built in half the time of a
    frozen dataclass, once per sample)."""

    stream: str
    key: str
    payload: bytes
    recv_ns: int
    #: Samples of the same key the inbox itself dropped (overflow) since the previous one it queued: a gap in
    #: the stream that the receiver made, not the wire (a sequence check should not alert on it).
    dropped_before: int = 0


#: Keys whose inbox drops are remembered until their next sample is queued (a bound: hostile keys cannot grow it).
MAX_DROP_KEYS = 65_536


class Inbox:
    """A bounded queue between Zenoh callbacks and worker threads.

    ``on_overflow`` is called (from the callback thread, must not block) when the
    queue is full, so overload is counted instead of silently lost. The drops are
    also remembered per key and handed over with the key's next queued sample
    (:attr:`Received.dropped_before`), so the worker knows which gaps are its own;
    beyond ``max_drop_keys`` keys with pending drops, further keys' drops are only
    counted (:attr:`drops_unattributed`).

    A deque under one short lock (the length check, the drop accounting and the append of a callback; the pops
    of a worker's batch), and an event set only when a sample lands in an empty queue: a callback costs a lock
    and an append, not a condition variable's notify, and a sample of a full queue is counted without copying
    its payload. ``maxsize`` <= 0 is unbounded (as :class:`queue.Queue`).
    """

    def __init__(self, maxsize: int = 10_000, on_overflow: Callable[[str], None] | None = None, *,
                 max_drop_keys: int = MAX_DROP_KEYS) -> None:
        self._items: deque[Received] = deque()
        self._maxsize = maxsize if maxsize > 0 else sys.maxsize
        self._lock = threading.Lock()
        self._ready = threading.Event()  # set when a sample was queued into an empty queue
        self._on_overflow = on_overflow
        self._dropped: dict[str, int] = {}  # key -> samples dropped since its last queued one
        self._last_drop_ns: dict[str, int] = {}  # key -> when its latest drop happened (oldest key first)
        self._max_drop_keys = max_drop_keys
        self.drops_unattributed = 0

    def callback(self, stream: str, *, max_bytes: int | None = None,
                 on_oversized: Callable[[str, int], None] | None = None) -> Callable[[Any], None]:
        """A Zenoh subscriber callback for ``stream``: copies the bytes and enqueues.

        With ``max_bytes``, a payload over it is neither copied nor queued: ``on_oversized(stream, size)`` is
        called instead (from the callback thread, must not block), so a flood of big payloads cannot fill the
        queue with them and the queue's memory stays bounded by ``maxsize * max_bytes``."""
        items, lock, ready, dropped, maxsize = self._items, self._lock, self._ready, self._dropped, self._maxsize
        on_overflow = self._on_overflow
        time_ns = time.time_ns

        def on_sample(sample: Any) -> None:
            if max_bytes is not None and (size := len(sample.payload)) > max_bytes:
                if on_oversized is not None:
                    on_oversized(stream, size)
                return
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes() if len(items) < maxsize else None  # no copy for a full queue
            now = time_ns()
            with lock:
                n = len(items)
                if n < maxsize:
                    if payload is None:
                        payload = sample.payload.to_bytes()
                    items.append(Received(stream, key, payload, now, dropped.pop(key, 0) if dropped else 0))
                else:
                    self._drop(key, now)
            if n >= maxsize:
                if on_overflow is not None:
                    on_overflow(stream)
            elif n == 0:
                ready.set()

        return on_sample

    def _drop(self, key: str, now_ns: int) -> None:  # under the lock
        pending = self._dropped.get(key, 0)
        if pending or len(self._dropped) < self._max_drop_keys:
            self._dropped[key] = pending + 1
        else:
            self.drops_unattributed += 1
        last = self._last_drop_ns
        last.pop(key, None)
        last[key] = now_ns
        if len(last) > self._max_drop_keys:
            last.pop(next(iter(last)), None)

    def pending_drops(self, key: str) -> int:
        """Samples of ``key`` dropped since its last queued one (not handed over yet)."""
        return self._dropped.get(key, 0)

    def dropped_since(self, key: str, since_ns: int) -> bool:
        """Whether the inbox dropped a sample of ``key`` at or after ``since_ns`` (``time.time_ns()``; the
        latest drop of the ``max_drop_keys`` keys that dropped last is remembered)."""
        return self._last_drop_ns.get(key, -1) >= since_ns

    def put(self, item: Received) -> None:
        """Queue ``item`` (:class:`queue.Full` when the queue is full; no drop accounting)."""
        with self._lock:
            n = len(self._items)
            if n >= self._maxsize:
                raise queue.Full
            self._items.append(item)
        if n == 0:
            self._ready.set()

    def get(self, timeout: float) -> Received | None:
        got = self.get_batch(1, timeout)
        return got[0] if got else None

    def get_batch(self, max_items: int, timeout: float) -> list[Received]:
        """Up to ``max_items`` samples in arrival order: waits up to ``timeout`` for the first, then takes what is
        queued without waiting (empty when nothing came)."""
        items = self._items
        if not items:
            self._ready.clear()
            if not items and (timeout <= 0 or not self._ready.wait(timeout)) and not items:
                return []
        with self._lock:
            n = min(max_items, len(items))
            pop = items.popleft
            return [pop() for _ in range(n)]

    def qsize(self) -> int:
        return len(self._items)

    def oldest_ns(self) -> int | None:
        """The receive time (``recv_ns``) of the oldest queued sample; None when empty."""
        try:
            return self._items[0].recv_ns
        except IndexError:
            return None


#: Samples a drained subscriber's channel holds (:func:`subscribe_drained`); beyond, Zenoh's receive thread waits.
DRAIN_CAPACITY = 8192
#: Samples a drain hands over per wake-up before it looks at the channel's blocking end again.
DRAIN_BATCH = 1024


class Drained:
    """A subscriber whose samples Zenoh queues in a channel of its own (no Python callback on Zenoh's receive
    thread) and a thread of ours hands to ``on_sample`` in batches: :func:`subscribe_drained`."""

    def __init__(self, subscriber: Any, on_sample: Callable[[Any], None], name: str,
                 on_error: Callable[[Exception], None] | None = None) -> None:
        self._sub, self._on_sample, self._on_error = subscriber, on_sample, on_error
        self._thread = threading.Thread(target=self._run, args=(subscriber.handler,), name=name, daemon=True)
        self._thread.start()

    def _run(self, handler: Any) -> None:
        on_sample, batch = self._on_sample, DRAIN_BATCH
        while True:
            try:
                sample = handler.recv()  # blocks with the GIL released; raises once undeclared and empty
            except Exception:
                return
            try:
                on_sample(sample)
                for _ in range(batch):  # what queued meanwhile, with the GIL held: one hand-off for many samples
                    if (sample := handler.try_recv()) is None:
                        break
                    on_sample(sample)
            except Exception as exc:  # on_sample must not raise (an Inbox callback does not); never stop
                if self._on_error is not None:
                    self._on_error(exc)

    def alive(self) -> bool:
        return self._thread.is_alive()

    def undeclare(self) -> None:
        """Undeclare the subscriber; the thread hands over what is queued, then ends."""
        self._sub.undeclare()
        self._thread.join(timeout=5.0)


def subscribe_drained(session: Any, key: str, on_sample: Callable[[Any], None], *, name: str,
                      capacity: int = DRAIN_CAPACITY, on_error: Callable[[Exception], None] | None = None) -> Drained:
    """Subscribe ``key`` with a bounded Zenoh channel drained by a thread of its own into ``on_sample`` (e.g. an
    :meth:`Inbox.callback`: it must not block). For a subscriber of a whole fleet's streams in a process whose
    worker holds the GIL most of the time: zenoh-python calls a plain Python callback from a thread of its own
    that takes the GIL once per sample, each time behind the worker; the drain takes it once per batch
    (``python -m tod_lab.bench_subscribers --vehicles 2000 --messages 120000 --modes wild,wild-drained --busy``,
    beside a CPU-bound Python thread: 25-29 k of 120 k received at 28-38 µs per sample with the callback,
    103-109 k at 9-11 µs drained). The channel holds
    ``capacity`` samples; full, Zenoh's receive thread waits (the drain only copies and enqueues, so it is not
    what falls behind: the bounded queue it feeds drops, and counts, first)."""
    sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
    return Drained(sub, on_sample, name, on_error)


def connected(session: Any) -> bool:
    """Whether ``session`` is connected to at least one router or peer right now (for readiness).

    A client whose router went away has no router in ``session.info`` any more; a
    closed session counts as not connected.
    """
    try:
        info = session.info
        return any(True for _ in info.routers_zid()) or any(True for _ in info.peers_zid())
    except Exception:  # a closed session raises: not connected
        return False


def declare_publisher(session: Any, key: str, *, express: bool = True) -> Any:
    """A publisher that blocks instead of dropping under congestion (nothing silently lost).

    ``express`` (the default: commands, alerts, missions, context events) sends each sample in a frame of its
    own at once. Without it (:func:`declare_telemetry_publisher`) Zenoh batches the samples queued for a link
    while the link pushes back, each held at most ``transport/link/tx/queue/batching/time_limit`` (1 ms by
    default), and sends at once on an idle link: at fleet rates a receiver then pays one frame for many
    samples instead of one per sample (half its cost per sample, docs/bench/fleet.md)."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, express=express)


def declare_telemetry_publisher(session: Any, key: str) -> Any:
    """The publisher of a telemetry stream (10 Hz per vehicle, many vehicles per link): batched, not express.

    Commands stay express: they close the operator -> vehicle control loop, and the back-pressure that makes
    Zenoh batch is exactly when their latency matters; telemetry feeds monitors (the detector, the operator's
    display) that work per 100 ms tick, and a batch holds a sample 1 ms at most."""
    return declare_publisher(session, key, express=False)
