"""Relay added latency: ``python -m tod_mitm_proxy.bench`` (also ``tod bench relay``).

Set-up, all on 127.0.0.1 with multicast scouting off and explicit endpoints: an
embedded Zenoh router (this process) on a free port; an operator session and a
vehicle session (clients, this process); the MITM proxy as a separate process
(``python -m tod_mitm_proxy``, a client of the router, as deployed; ``--in-process``
runs it in this process instead, sharing the GIL).

Three phases, each N ControlCommands paced at ``--rate`` messages/s:

- ``direct``: operator publisher -> ``tod/bench-direct/cmd/vehicle`` -> vehicle subscriber
  (the same router, no relay): the bare ceiling;
- ``relay idle``: ``tod/bench/cmd/operator`` -> MITM -> ``tod/bench/cmd/vehicle`` (bytes forwarded);
- ``relay attacking``: the same with a pulse attack active on every command (decode,
  modify, re-encode, log line).

Latency is measured per message from just before ``put`` to the subscriber callback
(``time.perf_counter_ns`` in one process, so no clock skew). Printed: p50/p90/p99/max
in microseconds, losses, and the relay's added latency (relay minus direct) at p50/p99.
The relay path has one more hop through the router than the direct path: that is
part of what deploying a MITM relay costs, so it is counted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from tod_common.zenoh_io import free_port, make_config
from tod_proto import codec, tod_pb2

BENCH_V = "bench"
DIRECT_V = "bench-direct"
ATTACK_V = "bench-attacked"


@dataclass(frozen=True)
class Stats:
    name: str
    sent: int
    received: int
    p50_us: float
    p90_us: float
    p99_us: float
    max_us: float

    @property
    def lost(self) -> int:
        return self.sent - self.received


def percentile(sorted_values: Sequence[float], q: float) -> float:
    """Linear-interpolated percentile of an ascending sequence (q in [0, 100])."""
    if not sorted_values:
        return float("nan")
    pos = (len(sorted_values) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


class Probe:
    """Subscriber callback recording the arrival time of each seq (cheap, never blocks)."""

    def __init__(self) -> None:
        self.arrivals: dict[int, int] = {}
        self.lock = threading.Lock()

    def __call__(self, sample: Any) -> None:
        now = time.perf_counter_ns()
        msg = tod_pb2.ControlCommand()
        msg.ParseFromString(sample.payload.to_bytes())
        with self.lock:
            self.arrivals.setdefault(msg.header.seq, now)

    def reset(self) -> None:
        with self.lock:
            self.arrivals.clear()

    def count(self) -> int:
        with self.lock:
            return len(self.arrivals)


def _cmd(vid: str, seq: int) -> bytes:
    return tod_pb2.ControlCommand(
        header=codec.header(vid, seq, seq * 0.1), steering_wheel_deg=(seq % 90) - 45.0, accelerator_pct=10.0
    ).SerializeToString()


def run_phase(pub: Any, probe: Probe, vid: str, n: int, rate: float, seq0: int) -> tuple[int, list[float]]:
    """Publish ``n`` commands paced at ``rate``; (sent, latencies in us of those that arrived)."""
    probe.reset()
    period = 1.0 / rate
    sent_at: dict[int, int] = {}
    payloads = [_cmd(vid, seq0 + k) for k in range(n)]
    next_t = time.perf_counter()
    for k, payload in enumerate(payloads):
        now = time.perf_counter()
        if now < next_t:
            time.sleep(next_t - now)
        next_t += period
        sent_at[seq0 + k] = time.perf_counter_ns()
        pub.put(payload)
    deadline = time.monotonic() + 5.0
    while probe.count() < n and time.monotonic() < deadline:
        time.sleep(0.005)
    with probe.lock:
        arrivals = dict(probe.arrivals)
    return n, [(arrivals[s] - t0) / 1e3 for s, t0 in sent_at.items() if s in arrivals]


def summarize(name: str, sent: int, latencies: list[float]) -> Stats:
    lat = sorted(latencies)
    return Stats(
        name,
        sent,
        len(lat),
        percentile(lat, 50),
        percentile(lat, 90),
        percentile(lat, 99),
        lat[-1] if lat else float("nan"),
    )


def _wait_route(pub: Any, probe: Probe, vid: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pub.put(_cmd(vid, 0))
        time.sleep(0.05)
        if probe.count():
            return
    raise RuntimeError(f"no route to tod/{vid}/cmd/vehicle after {timeout} s (is the MITM running?)")


def _query(session: Any, key: str, payload: bytes | None = None) -> dict[str, Any]:
    for reply in session.get(key, payload=payload, timeout=5.0):
        if reply.ok is not None:
            return dict(json.loads(reply.ok.payload.to_bytes()))
        raise RuntimeError(f"{key}: {reply.err.payload.to_bytes()[:300]!r}")
    raise RuntimeError(f"{key}: no reply")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tod bench relay", description="Added latency of the MITM relay")
    p.add_argument("-n", "--messages", type=int, default=2000, help="messages per phase")
    p.add_argument("--rate", type=float, default=500.0, help="messages per second")
    p.add_argument("--rounds", type=int, default=10, help="interleaved rounds over the three paths")
    p.add_argument("--in-process", action="store_true", help="run the MITM in this process (shares the GIL)")
    p.add_argument("--json", action="store_true", help="also print the figures as one JSON line")
    args = p.parse_args(argv)
    if args.messages < 10 or not 1.0 <= args.rate <= 100_000.0 or not 1 <= args.rounds <= args.messages:
        p.error("need --messages >= 10, 1 <= --rate <= 100000 and 1 <= --rounds <= --messages")

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router: Any = zenoh.open(make_config("router", listen=[endpoint]))
    op: Any = zenoh.open(make_config("client", connect=[endpoint]))
    veh: Any = zenoh.open(make_config("client", connect=[endpoint]))
    proc: subprocess.Popen[bytes] | None = None
    mitm_log = tempfile.TemporaryFile()  # noqa: SIM115 - closed in the finally below
    service: Any = None
    mitm_session: Any = None
    try:
        if args.in_process:
            from tod_mitm_proxy.service import MitmService
            from tod_mitm_proxy.settings import MitmSettings

            mitm_session = zenoh.open(make_config("client", connect=[endpoint]))
            service = MitmService(MitmSettings(zenoh_connect=[endpoint]), mitm_session, serve_api=False)
            service.start()
        else:
            # INFO: the per-modified-command ground-truth log line is part of the cost measured
            cmd = [sys.executable, "-m", "tod_mitm_proxy", "--connect", endpoint, "--api-port", "0"]
            cmd += ["--log-level", "INFO"]
            proc = subprocess.Popen(cmd, env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=mitm_log)

        # three paths, each with its own vehicle id, publisher and probe
        paths = [
            ("direct", DIRECT_V, "cmd/vehicle"),
            ("relay idle", BENCH_V, "cmd/operator"),
            ("relay attacking", ATTACK_V, "cmd/operator"),
        ]
        pub_kw: dict[str, Any] = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": True}
        probes = {name: Probe() for name, _, _ in paths}
        subs = [veh.declare_subscriber(f"tod/{vid}/cmd/vehicle", probes[name]) for name, vid, _ in paths]
        pubs = {name: op.declare_publisher(f"tod/{vid}/{stream}", **pub_kw) for name, vid, stream in paths}
        vids = {name: vid for name, vid, _ in paths}
        for name in pubs:
            _wait_route(pubs[name], probes[name], vids[name])
        spec = {"vehicle_id": ATTACK_V, "profile": "pulse", "magnitude_deg": 30.0, "duration_s": 600.0}
        atk = _query(op, "tod/mitm/attacks/start", json.dumps(spec).encode())
        for name in pubs:  # warm-up
            run_phase(pubs[name], probes[name], vids[name], 100, args.rate, 1)

        n, rate, rounds = args.messages, args.rate, args.rounds
        chunk = max(1, n // rounds)
        sent = dict.fromkeys(pubs, 0)
        lat: dict[str, list[float]] = {name: [] for name in pubs}
        for rnd in range(rounds):  # interleaved, so drift on a shared machine hits every path alike
            for name in pubs:
                k, values = run_phase(pubs[name], probes[name], vids[name], chunk, rate, 1_000 + rnd * chunk)
                sent[name] += k
                lat[name].extend(values)
        _query(op, "tod/mitm/attacks/stop", json.dumps({"id": atk["id"]}).encode())
        status = _query(op, "tod/mitm/status")
        results = [summarize(name, sent[name], lat[name]) for name in pubs]
        for sub in subs:
            sub.undeclare()
    finally:
        if service is not None:
            service.stop()
        if mitm_session is not None:
            mitm_session.close()
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
        op.close()
        veh.close()
        router.close()
        if sys.exc_info()[0] is not None and proc is not None:
            mitm_log.seek(0)
            sys.stderr.write(mitm_log.read()[-4000:].decode(errors="replace"))
        mitm_log.close()

    mode = "in-process" if args.in_process else "separate process"
    print(
        f"relay added latency: {results[0].sent} msgs/path at {rate:g} msg/s in {rounds} interleaved rounds, "
        f"MITM in a {mode}, loopback Zenoh via a router"
    )
    print(f"{'path':<17}{'sent':>7}{'lost':>6}{'p50 us':>10}{'p90 us':>10}{'p99 us':>10}{'max us':>10}")
    for r in results:
        print(f"{r.name:<17}{r.sent:>7}{r.lost:>6}{r.p50_us:>10.1f}{r.p90_us:>10.1f}{r.p99_us:>10.1f}{r.max_us:>10.1f}")
    base = results[0]
    for r in results[1:]:
        d50, d99 = r.p50_us - base.p50_us, r.p99_us - base.p99_us
        print(f"added by {r.name:<16} p50 {d50:+.1f} us   p99 {d99:+.1f} us")
    print(f"mitm status: forwarded={status['forwarded']} modified={status['modified']}")
    if args.json:
        print(json.dumps({r.name: {"p50_us": r.p50_us, "p99_us": r.p99_us, "lost": r.lost} for r in results}))
    return 0 if all(r.lost == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
