"""Serve a Prometheus registry on /metrics for services without their own web app; batch observations."""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from typing import Any

from prometheus_client import CollectorRegistry, Histogram, start_http_server


def serve_metrics(registry: CollectorRegistry, port: int, addr: str = "127.0.0.1") -> Any:
    """Start the exposition server in a daemon thread; returns the server (call shutdown())."""
    server, _thread = start_http_server(port, addr=addr, registry=registry)
    return server


def observe_many(hist: Histogram, values: Iterable[float]) -> None:
    """``hist.observe(v)`` for every value, each bucket incremented once by its count (the counts and buckets
    are those of one ``observe`` per value; the sum is added once). Falls back to ``observe`` per value if the
    client library's histogram has not the layout this relies on (pinned by a test)."""
    bounds = getattr(hist, "_upper_bounds", None)
    buckets = getattr(hist, "_buckets", None)
    total = getattr(hist, "_sum", None)
    if bounds is None or buckets is None or total is None or len(bounds) != len(buckets):
        for v in values:
            hist.observe(v)
        return
    counts: dict[int, int] = {}
    s = 0.0
    n = 0
    for v in values:
        n += 1
        s += v
        i = bisect.bisect_left(bounds, v)  # the first bound >= v, as observe's "v <= bound" (NaN: none)
        if v == v and i < len(bounds):
            counts[i] = counts.get(i, 0) + 1
    if n == 0:
        return
    total.inc(s)
    for i, c in counts.items():
        buckets[i].inc(c)
