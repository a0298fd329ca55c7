"""``python -m tod_detector.bench_streams``: how long an alert takes from the store to an SSE client.

A real uvicorn server over a temporary SQLite file, one client on ``/api/v1/alerts/stream``; a
writer thread stores ``--alerts`` alerts ``--interval-s`` apart (as the ingest worker does) and the
client notes when each arrives. Prints the delivery latency (stored -> received) percentiles; the
target of issue 10 is <= 500 ms. A benchmark, not a test: it prints figures and never fails on them.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx
from prometheus_client import CollectorRegistry

from tod_common.tokens import TokenConfig, WriteAuth
from tod_detector.api import create_app
from tod_detector.model import AlertKind, AlertStatus, NewAlert, Severity, fingerprint
from tod_detector.server import ApiServer
from tod_detector.settings import DetectorSettings
from tod_detector.store_sqlite import SqliteAlertRepository
from tod_detector.views import NoVehicles


def run(alerts: int, interval_s: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        registry = CollectorRegistry()
        repo = SqliteAlertRepository(Path(tmp) / "alerts.db")
        app = create_app(DetectorSettings(), repo=repo, vehicles=NoVehicles(), readiness=dict, registry=registry,
                         auth=WriteAuth("detector", TokenConfig(b"bench-token-0123456789abcdef"), registry))
        stored_at: dict[str, float] = {}
        latencies: list[float] = []
        try:
            with ApiServer(app) as server, httpx.Client(base_url=server.url, timeout=30.0) as client, \
                    client.stream("GET", "/api/v1/alerts/stream") as response:
                lines = response.iter_lines()
                next(lines)  # the hello comment: the stream is open

                def writer() -> None:
                    for n in range(alerts):
                        a, _ = repo.upsert(NewAlert(
                            fingerprint=fingerprint("bench", n), vehicle_id="van-1",
                            kind=AlertKind.INTEGRITY_STREAM_GAP, severity=Severity.WARNING,
                            status=AlertStatus.FIRING, starts_at_sim=float(n), starts_at=datetime.now(UTC),
                            summary=f"bench #{n}"))
                        stored_at[a.id] = time.perf_counter()
                        time.sleep(interval_s)

                thread = threading.Thread(target=writer, daemon=True)
                thread.start()
                for line in lines:
                    if line.startswith("data: "):
                        now = time.perf_counter()
                        aid = json.loads(line[6:])["id"]
                        while aid not in stored_at:  # the event can beat the writer's own timestamp
                            time.sleep(0.0001)
                        latencies.append(max(0.0, now - stored_at[aid]))
                        if len(latencies) == alerts:
                            break
                thread.join()
        finally:
            repo.close()
    q = statistics.quantiles(latencies, n=100) if len(latencies) > 1 else latencies * 99
    return {"alerts": float(len(latencies)), "p50_ms": q[49] * 1e3, "p95_ms": q[94] * 1e3,
            "max_ms": max(latencies) * 1e3}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_detector.bench_streams", description=__doc__)
    p.add_argument("--alerts", type=int, default=200)
    p.add_argument("--interval-s", type=float, default=0.01)
    args = p.parse_args(argv)
    r = run(args.alerts, args.interval_s)
    print(f"SSE delivery (stored -> received), {int(r['alerts'])} alerts: p50 {r['p50_ms']:.1f} ms, "
          f"p95 {r['p95_ms']:.1f} ms, max {r['max_ms']:.1f} ms (target <= 500 ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
