"""``python -m tod_lab.bench_subscribers``: a Zenoh client's receive cost with wildcard or per-vehicle subscribers.

What a partitioned detector's receive costs in the Zenoh client alone (docs/bench/fleet.md, "Per-vehicle
subscriptions"): a router process, a publisher process putting ``--messages`` 300-byte samples on
``tod/<v>/telemetry`` of ``--vehicles`` vehicles, and this process subscribed either with the three wildcards
of an unsharded detector (``wild``) or with one subscriber per stream and vehicle (``exact``; ``exact-direct``:
their callbacks on Zenoh's receive thread instead of a Python thread each; ``declared``: on key expressions
declared first), its callback only counting; ``wild+tokens``: the wildcards, the
publisher declaring each vehicle's liveliness token and this session subscribed to them (as a detector
discovers its vehicles), ``wild+tokens-apart``: the same with the liveliness subscriber on a second session;
``wild+pubs``, ``wild+pubs-apart``, ``wild+pubchurn``, ``wild+puts``: the wildcards while this process sends a
few alerts per second in four ways (:class:`_Alerts`); ``wild-drained``: the wildcards through
:func:`tod_common.zenoh_io.subscribe_drained` (a Zenoh channel and a drain thread instead of a callback). With
``--busy`` a CPU-bound Python thread runs beside the receive (an ingest worker's stand-in: the GIL contended), and
its progress is printed. Prints the CPU time of this process per received sample
for each mode, ``--rounds`` times alternated. A benchmark (figures printed), not a test.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from typing import Any

import zenoh

from tod_common.zenoh_io import free_port, make_config, subscribe_drained

STREAMS = ("telemetry", "cmd/operator", "context")
MODES = ("wild", "wild-drained", "exact", "exact-direct", "declared", "wild+tokens", "wild+tokens-apart", "wild+pubs",
         "wild+pubs-apart", "wild+pubchurn", "wild+puts")


def _cpu_s() -> float:
    return time.process_time()  # every thread of this process (Zenoh's included), finer than os.times()


def _router(endpoint: str) -> None:
    session: Any = zenoh.open(make_config("router", listen=[endpoint]))
    sys.stdin.readline()
    session.close()


def _publisher(endpoint: str, vehicles: int, messages: int, tokens: bool) -> None:
    session: Any = zenoh.open(make_config("client", connect=[endpoint]))
    pubs = [session.declare_publisher(f"tod/fv{i:05d}/telemetry") for i in range(vehicles)]
    alive = [session.liveliness().declare_token(f"tod/fv{i:05d}/alive") for i in range(vehicles)] if tokens else []
    sys.stdin.readline()
    payload = b"x" * 300
    for _ in range(max(1, messages // vehicles)):
        for p in pubs:
            p.put(payload)
        time.sleep(0.002)
    for token in alive:
        token.undeclare()
    session.close()


class _Alerts:
    """What the session sends while it receives, 20 alerts per s in all: ``wild+pubs`` on one declared
    publisher per vehicle (``wild+pubs-apart``: declared on a second session, ``tx``); ``wild+pubchurn`` each on
    a publisher declared for it and undeclared after (an LRU of publishers under churn); ``wild+puts``
    undeclared ``session.put``s."""

    def __init__(self, session: Any, mode: str, vehicles: int, tx: Any) -> None:
        self.session, self.mode, self.vehicles = session, mode, vehicles
        self.pubs = ([(tx or session).declare_publisher(f"tod/fv{i:05d}/alerts") for i in range(vehicles)]
                     if mode.startswith("wild+pubs") else [])
        self.done = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        if mode in ("wild+pubs", "wild+pubs-apart", "wild+pubchurn",
         "wild+puts"):
            self.thread.start()

    def run(self) -> None:
        i = 0
        while not self.done.wait(0.05):
            key = f"tod/fv{i % self.vehicles:05d}/alerts"
            if self.mode.startswith("wild+pubs"):
                self.pubs[i % self.vehicles].put(b"a" * 200)
            elif self.mode == "wild+pubchurn":
                p = self.session.declare_publisher(key)
                p.put(b"a" * 200)
                p.undeclare()
            else:
                self.session.put(key, b"a" * 200)
            i += 1

    def stop(self) -> None:
        self.done.set()
        if self.thread.is_alive():
            self.thread.join()
        for p in self.pubs:
            p.undeclare()
        self.pubs = []


def _busy(stop: threading.Event, loops: list[int]) -> None:
    while not stop.is_set():
        x = 0
        for i in range(2000):
            x += i * i
        loops[0] += 1


def measure(mode: str, vehicles: int, messages: int, busy: bool = False) -> tuple[int, float, float]:
    """(samples received, CPU µs of this process per received sample, the busy thread's loops per s)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    me = [sys.executable, "-m", "tod_lab.bench_subscribers"]
    router = subprocess.Popen([*me, "--role", "router", "--endpoint", endpoint], stdin=subprocess.PIPE)
    time.sleep(1.0)
    session: Any = zenoh.open(make_config("client", connect=[endpoint]))
    got = [0]

    def on_sample(_sample: Any) -> None:
        got[0] += 1

    subs: list[Any] = []
    apart: Any = zenoh.open(make_config("client", connect=[endpoint])) if mode.endswith("-apart") else None
    try:
        if mode == "wild-drained":
            subs = [subscribe_drained(session, f"tod/*/{s}", on_sample, name=f"drain-{i}")
                    for i, s in enumerate(STREAMS)]
        elif mode.startswith("wild"):
            subs = [session.declare_subscriber(f"tod/*/{s}", on_sample) for s in STREAMS]
            if "tokens" in mode:
                subs.append((apart or session).liveliness().declare_subscriber("tod/*/alive", lambda _s: None,
                                                                                history=True))
        else:
            # a plain callable gets a Python thread of its own from zenoh-python (one per subscriber); a direct
            # Callback runs on Zenoh's receive thread
            handler: Any = zenoh.handlers.Callback(on_sample, indirect=False) if mode == "exact-direct" else on_sample
            for i in range(vehicles):
                for s in STREAMS:
                    key: Any = f"tod/fv{i:05d}/{s}"
                    if mode == "declared":
                        key = session.declare_keyexpr(key)
                    subs.append(session.declare_subscriber(key, handler))
        churn = _Alerts(session, mode, vehicles, apart)
        pub = subprocess.Popen([*me, "--role", "pub", "--endpoint", endpoint, "--vehicles", str(vehicles),
                                "--messages", str(messages), *(["--tokens"] if "tokens" in mode else [])],
                               stdin=subprocess.PIPE)
        assert pub.stdin is not None
        time.sleep(1.5)
        stop, loops = threading.Event(), [0]
        worker = threading.Thread(target=_busy, args=(stop, loops), daemon=True)
        if busy:
            worker.start()
        c0, t0 = _cpu_s(), time.monotonic()
        pub.stdin.write(b"go\n")
        pub.stdin.flush()
        pub.wait(timeout=120)
        pub.stdin.close()
        time.sleep(0.3)
        cpu, wall = _cpu_s() - c0, time.monotonic() - t0
        churn.stop()
        stop.set()
        if busy:
            worker.join()
        return got[0], 1e6 * cpu / max(1, got[0]), loops[0] / wall
    finally:
        for s in subs:
            s.undeclare()
        session.close()
        if apart is not None:
            apart.close()
        assert router.stdin is not None
        router.stdin.write(b"\n")
        router.stdin.flush()
        router.stdin.close()
        router.wait(timeout=10)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_lab.bench_subscribers", description=__doc__)
    p.add_argument("--vehicles", type=int, default=400)
    p.add_argument("--messages", type=int, default=60_000)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--modes", default=",".join(MODES))
    p.add_argument("--busy", action="store_true", help="a CPU-bound Python thread beside the receive")
    p.add_argument("--role", choices=("bench", "router", "pub"), default="bench", help=argparse.SUPPRESS)
    p.add_argument("--endpoint", default="", help=argparse.SUPPRESS)
    p.add_argument("--tokens", action="store_true", help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    if ns.role == "router":
        _router(ns.endpoint)
        return 0
    if ns.role == "pub":
        _publisher(ns.endpoint, ns.vehicles, ns.messages, ns.tokens)
        return 0
    modes = [m for m in ns.modes.split(",") if m]
    if not modes or any(m not in MODES for m in modes) or ns.vehicles < 1 or ns.messages < 1:
        p.error(f"--modes from {','.join(MODES)}; --vehicles and --messages >= 1")
    print(f"load average {os.getloadavg()[0]:.2f}")
    for r in range(ns.rounds):
        for mode in modes:
            n, us, loops = measure(mode, ns.vehicles, ns.messages, ns.busy)
            subs = 3 if mode.startswith("wild") else 3 * ns.vehicles
            busy = f", busy thread {loops:,.0f} loops/s" if ns.busy else ""
            print(f"round {r + 1} {mode:8} {subs:5} subscribers: received {n}/{ns.messages}, {us:.1f} us CPU per "
                  f"sample{busy}", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
