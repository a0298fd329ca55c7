"""``tod bench rest``: REST latency of the detector while its ingest worker is saturated (issue 9 target:
``/api/v1/alerts`` p99 <= 50 ms while ingesting 1,000 vehicles).

``tod bench rest [--vehicles N] [--seconds S] [--alerts A] [--feeders F] [--rate R] [--switch-interval MS]
[--yield-share S] [--gc-full-period S] [--json F]``

In one process, as ``python -m tod_detector`` runs it: the real :class:`~tod_detector.service.DetectorService`
(its ``run`` loop: ingest worker, mission worker, a real Zenoh session without endpoints), the real core
(shipped turn model, residual calibration), a SQLite store holding ``A`` alerts (with a 200-sample evidence
trace each, like the physics alerts), the real FastAPI app behind uvicorn (:class:`ApiServer`). ``F`` feeder
threads stand in for Zenoh's callback threads: they encode and sign the replayed telemetry and commands of
``N`` vehicles (``tod_lab.fleet_wire``, the fleet bench's recordings) and put them into the service's inbox at
``R`` messages/s in total (default 20 N, the fleet's 10 Hz), contending for the GIL as the callbacks do; the
inbox overflows (counted) when the worker cannot keep up, as in the fleet bench at 1,000 vehicles.

A client in a separate process (its own GIL) requests ``/api/v1/alerts?limit=100``, ``/api/v1/vehicles``,
``/api/v1/vehicles/{id}`` and ``/api/v1/vehicles/stream``'s snapshot route in turn, one request at a time, for
``S`` seconds, and reports per route p50/p99/max (ms) and the errors. Printed with the ingest worker's handled
messages/s, the 1-minute load average before and after, and the interpreter's switch interval.

JSON fields: ``vehicles``, ``seconds``, ``alerts``, ``feeders``, ``rate``, ``switch_interval_s``, ``loadavg``
(before, after), ``handled_msgs_s``, ``ingest_yield_s`` (the ingest worker's waits for REST requests in flight,
:mod:`tod_detector.inflight`), ``rss_mb`` (before, after), ``overflow``, ``routes`` {route: {p50_ms, p99_ms,
max_ms, requests, errors}}, ``gc`` (per generation: passes, max and total pause, unreachable objects collected).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROUTES = ("/api/v1/alerts?limit=100", "/api/v1/vehicles", "/api/v1/vehicles/{vid}")


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    return s[min(len(s) - 1, int(q / 100 * len(s)))]


def client(url: str, seconds: float, vid: str, out: Path) -> None:
    """Request the routes in turn for ``seconds`` (one at a time); write the latencies to ``out``."""
    import httpx

    lat: dict[str, list[float]] = {r: [] for r in ROUTES}
    err: dict[str, int] = dict.fromkeys(ROUTES, 0)
    end = time.monotonic() + seconds
    with httpx.Client(timeout=10.0) as http:
        http.get(f"{url}/healthz")
        while time.monotonic() < end:
            for r in ROUTES:
                t0 = time.perf_counter()
                try:
                    ok = http.get(url + r.format(vid=vid)).status_code == 200
                except httpx.HTTPError:
                    ok = False
                dt = time.perf_counter() - t0
                if ok:
                    lat[r].append(dt)
                else:
                    err[r] += 1
                time.sleep(0.02)
    out.write_text(json.dumps({"lat": lat, "err": err}))


def _alerts(repo: Any, n: int, vids: list[str]) -> None:
    import numpy as np

    from tod_detector.core import TRACE_SERIES, TraceRing
    from tod_detector.model import AlertKind, AlertStatus, NewAlert, Severity, fingerprint

    ring = TraceRing()
    rng = np.random.default_rng(1)
    for k in range(200):
        ring.add((0.1 * k, *rng.normal(size=len(TRACE_SERIES)).tolist()))
    trace = ring.snapshot({"residual_score": 1.0}, {"alarm": 12.3})
    now = datetime.now(UTC)
    for i in range(n):
        vid = vids[i % len(vids)]
        repo.upsert(NewAlert(fingerprint=fingerprint(vid, "bench", i), vehicle_id=vid,
                             kind=AlertKind.PHYSICS_RESIDUAL, severity=Severity.CRITICAL, status=AlertStatus.FIRING,
                             starts_at_sim=12.3, starts_at=now, evidence={"trace": trace, "peak": 4.2},
                             summary=f"{vid}: yaw rate residual above threshold"))


class GcPauses:
    """Wall time of the cyclic garbage collector's collections, by generation (a pause stops every thread)."""

    def __init__(self) -> None:
        self.pauses: dict[int, list[float]] = {0: [], 1: [], 2: []}
        self.collected: dict[int, int] = {0: 0, 1: 0, 2: 0}  # unreachable objects found (cyclic garbage)
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.pauses[int(info["generation"])].append(time.perf_counter() - self._t0)
            self.collected[int(info["generation"])] += int(info["collected"])

    def summary(self) -> dict[str, Any]:
        return {f"gen{g}": {"count": len(v), "max_ms": _ms(max(v, default=None)), "total_ms": _ms(sum(v)),
                            "collected": self.collected[g]} for g, v in self.pauses.items()}


def run(ns: argparse.Namespace) -> dict[str, Any]:
    import gc

    import zenoh
    from prometheus_client import CollectorRegistry

    from tod_common import keyring as keyring_mod
    from tod_common.badinput import ErrorLog
    from tod_common.secoc import AuthConfig, Signer, new_epoch
    from tod_common.zenoh_io import Received, make_config
    from tod_detector.api import create_app
    from tod_detector.core import CoreConfig, DetectorCore
    from tod_detector.fleet_view import ConsoleVehicles
    from tod_detector.missions import parse_mission
    from tod_detector.physics_stage import shipped_stage
    from tod_detector.residual import ResidualCalibration
    from tod_detector.server import ApiServer
    from tod_detector.service import DetectorService
    from tod_detector.settings import DetectorSettings
    from tod_detector.store_sqlite import SqliteAlertRepository
    from tod_lab import fleet_gen, fleet_wire
    from tod_operator_sim.mission import to_geojson
    from tod_proto import codec, keys, tod_pb2

    logging.getLogger("tod.detector").setLevel(logging.ERROR)
    n = ns.vehicles
    rate = ns.rate or 20.0 * n
    os.environ.setdefault("TOD_DETECTOR_INSECURE_NO_TOKEN", "1")
    with tempfile.TemporaryDirectory(prefix="tod-bench-rest-") as tmp:
        keys_path = Path(tmp) / "keys.json"
        keyring_mod.write_key_file(keys_path, keyring_mod.generate(), overwrite=True)
        ring = keyring_mod.read_key_file(keys_path)
        print("recording drives ...", file=sys.stderr)
        recs = fleet_wire.record(seconds=60.0)
        registry = CollectorRegistry()
        errors = ErrorLog(registry, "tod_detector_internal_errors_total", logging.getLogger("tod.detector"))
        repo = SqliteAlertRepository(str(Path(tmp) / "alerts.sqlite"), registry=registry)
        vids = [fleet_gen.vehicle_id(i) for i in range(n)]
        _alerts(repo, ns.alerts, vids)
        core = DetectorCore(CoreConfig(max_vehicles=n + 100), turn_stage=shipped_stage(lambda _f: None),
                            residual=ResidualCalibration.load(), on_error=errors.report)
        with zenoh.open(make_config("peer")) as session:
            tuning: dict[str, float] = {}  # as python -m tod_detector passes them (absent before issue 9's)
            if ns.yield_share is not None:
                tuning["yield_share"] = ns.yield_share
            if ns.gc_full_period:
                tuning["gc_full_period_s"] = ns.gc_full_period
            svc = DetectorService(session, core, repo, registry, auth=AuthConfig(ring, True), errors=errors,
                                  **tuning)
            signer = Signer(ring, "operator")
            epoch = new_epoch()
            plans = [fleet_gen.plan(i, n, recs, 600.0, 0) for i in range(n)]
            encs = []
            for i, p in enumerate(plans):
                m = fleet_wire.mission_for(recs[p.rec], vids[i])
                msg = tod_pb2.Mission(header=codec.header(vids[i], 0, 0.0), mission_id=m.mission_id,
                                      geojson=json.dumps(to_geojson(m)))
                svc._on_parsed(parse_mission(Received(keys.MISSION, keys.vehicle_key(vids[i], keys.MISSION),
                                                      signer.payload(msg, keys.MISSION), time.time_ns())))
                encs.append((vids[i], recs[p.rec], p.offset,
                             fleet_wire.StreamEncoder(vids[i], keys.TELEMETRY, "tod.v1.Telemetry", ring, "vehicle",
                                                      epoch),
                             fleet_wire.StreamEncoder(vids[i], keys.CMD_OPERATOR, "tod.v1.ControlCommand", ring,
                                                      "operator", epoch)))
            svc.install_missions()
            settings = DetectorSettings(webhook_urls=[])
            views = getattr(svc, "views", None)  # the published vehicle views (absent before issue 9's snapshot)
            directory = ConsoleVehicles(core, svc.lock, repo) if views is None else \
                ConsoleVehicles(core, svc.lock, repo, published=views.current)
            in_flight = getattr(svc, "requests", None)  # the requests the ingest worker yields to (issue 9)
            extra = {} if in_flight is None else {"in_flight": in_flight}
            app = create_app(settings, repo=repo, vehicles=directory, readiness=lambda: {"ok": True},
                             registry=registry, errors=errors, **extra)
            stop = threading.Event()
            overflow = [0]

            def feed(part: list[Any]) -> None:
                per_s = rate / ns.feeders
                k = 0
                t_next = time.monotonic()
                while not stop.is_set():
                    for vid, rec, off, tel, cmd in part:
                        rk = (off + k) % len(rec)
                        now = time.time_ns()
                        for stream, enc, body, seq in ((keys.TELEMETRY, tel, rec.telemetry[rk], k + 1),
                                                       (keys.CMD_OPERATOR, cmd, rec.commands[rk], k + 1)):
                            item = Received(stream, keys.vehicle_key(vid, stream),
                                            enc.encode(body, seq, 0.1 * (k + 1), now), now)
                            try:
                                svc.inbox.put(item)
                            except Exception:  # queue.Full: counted like the callbacks' overflow
                                overflow[0] += 1
                    k += 1
                    t_next += 2 * len(part) / per_s
                    time.sleep(max(0.0, t_next - time.monotonic()))

            worker = threading.Thread(target=svc.run, args=(stop,), name="ingest", daemon=True)
            feeders = [threading.Thread(target=feed, args=(encs[j::ns.feeders],), name=f"feed-{j}", daemon=True)
                       for j in range(ns.feeders)]
            with ApiServer(app, "127.0.0.1", 0, name="detector-api") as api:
                if ns.gc_freeze:
                    gc.collect()
                    gc.freeze()
                if ns.gc_threshold:
                    gc.set_threshold(*(int(x) for x in ns.gc_threshold.split(",")))
                worker.start()
                for f in feeders:
                    f.start()
                time.sleep(2.0)  # warm up: the queue fills
                gcp = GcPauses()
                gc.callbacks.append(gcp)
                load0 = os.getloadavg()
                rss0 = _rss_mb()
                done0 = _handled(svc)
                yield0 = _counter(svc, "ingest_yield")
                out = Path(tmp) / "client.json"
                t0 = time.monotonic()
                subprocess.run([sys.executable, "-m", "tod_lab.bench_rest", "--client", api.url,
                                "--seconds", str(ns.seconds), "--vid", vids[0], "--out", str(out)],
                               check=True, timeout=ns.seconds + 60)
                span = time.monotonic() - t0
                gc.callbacks.remove(gcp)
                objects = len(gc.get_objects())
                frozen = gc.get_freeze_count()
                handled = _handled(svc) - done0
                yielded = _counter(svc, "ingest_yield") - yield0
                load1 = os.getloadavg()
                rss1 = _rss_mb()
                stop.set()
                for f in feeders:
                    f.join(5)
                worker.join(10)
        repo.close()
        got = json.loads(out.read_text())
    routes = {r: {"p50_ms": _ms(_pct(got["lat"][r], 50)), "p99_ms": _ms(_pct(got["lat"][r], 99)),
                  "max_ms": _ms(max(got["lat"][r], default=None)), "requests": len(got["lat"][r]),
                  "errors": got["err"][r]} for r in ROUTES}
    return {"vehicles": n, "seconds": ns.seconds, "alerts": ns.alerts, "feeders": ns.feeders, "rate": rate,
            "switch_interval_s": sys.getswitchinterval(), "loadavg": [round(load0[0], 2), round(load1[0], 2)],
            "handled_msgs_s": round(handled / span, 1),
            "ingest_yield_s": round(yielded, 3), "rss_mb": [rss0, rss1], "overflow": overflow[0], "routes": routes,
            "gc": gcp.summary(), "gc_threshold": list(gc.get_threshold()), "gc_objects": objects,
            "gc_frozen": frozen}


def _handled(svc: Any) -> float:
    total = 0.0
    for metric in svc.metrics.messages.collect():
        for s in metric.samples:
            if s.name.endswith("_total"):
                total += s.value
    return total


def _rss_mb() -> float:
    """This process's resident set (MB), from /proc (0.0 where there is none)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        pass
    return 0.0


def _counter(svc: Any, attr: str) -> float:
    """A counter of the service's metrics by attribute (0.0 when this detector has none)."""
    c = getattr(svc.metrics, attr, None)
    if c is None:
        return 0.0
    return sum(s.value for m in c.collect() for s in m.samples if s.name.endswith("_total"))


def _ms(x: float | None) -> float | None:
    return None if x is None else round(1000 * x, 1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tod bench rest", description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicles", type=int, default=1000)
    p.add_argument("--seconds", type=float, default=15.0)
    p.add_argument("--alerts", type=int, default=300, help="alerts stored before the run")
    p.add_argument("--feeders", type=int, default=2, help="threads standing in for Zenoh's callback threads")
    p.add_argument("--rate", type=float, default=0.0, help="messages/s offered in total (default 20 x vehicles)")
    p.add_argument("--switch-interval", type=float, default=None, metavar="MS",
                   help="override sys.setswitchinterval for this run (ms)")
    p.add_argument("--gc-freeze", action="store_true", help="gc.freeze() once the service is set up")
    p.add_argument("--gc-threshold", default="", metavar="G0,G1,G2", help="gc.set_threshold for this run")
    p.add_argument("--yield-share", type=float, default=None, metavar="S",
                   help="the ingest worker's yield budget for REST requests in flight (default: the service's)")
    p.add_argument("--gc-full-period", type=float, default=0.0, metavar="S",
                   help="full gc passes on the ingest worker every S s (tod_detector.gcpolicy; default: CPython's)")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--client", default=None, help=argparse.SUPPRESS)
    p.add_argument("--vid", default="", help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, default=None, help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    if ns.client:
        client(ns.client, ns.seconds, ns.vid, ns.out)
        return 0
    if not (1 <= ns.vehicles <= 20_000 and 1.0 <= ns.seconds <= 120.0 and ns.feeders >= 1):
        p.error("--vehicles 1..20000, --seconds 1..120, --feeders >= 1")
    if ns.switch_interval is not None:
        sys.setswitchinterval(ns.switch_interval / 1000.0)
    res = run(ns)
    print(f"rest under ingest: {res['vehicles']} vehicles, {res['rate']:.0f} msg/s offered, "
          f"switch interval {1000 * res['switch_interval_s']:.2f} ms, load {res['loadavg'][0]} -> {res['loadavg'][1]}")
    print(f"  ingest handled {res['handled_msgs_s']:.0f} msg/s, feeder overflow {res['overflow']}, "
          f"yielded to REST requests {res['ingest_yield_s']} s, RSS {res['rss_mb'][0]} -> {res['rss_mb'][1]} MB")
    print(f"  gc pauses (threshold {res['gc_threshold']}, {res['gc_objects']} tracked objects, "
          f"{res['gc_frozen']} frozen): {res['gc']}")
    for r, v in res["routes"].items():
        print(f"  {r:28s} p50 {v['p50_ms']} ms  p99 {v['p99_ms']} ms  max {v['max_ms']} ms "
              f"({v['requests']} requests, {v['errors']} errors)")
    if ns.json is not None:
        ns.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
