"""Read figures off a service's /metrics text: histogram quantiles and means (pure).

Quantiles are estimated from the cumulative buckets by linear interpolation
inside the bucket, as Prometheus' ``histogram_quantile`` does.
"""

from __future__ import annotations

import math
from typing import Any

from prometheus_client.parser import text_string_to_metric_families


def histogram_quantile(q: float, buckets: list[tuple[float, float]]) -> float | None:
    """``q``-quantile of cumulative ``(upper_bound, count)`` buckets sorted by bound; None without data."""
    if not buckets or buckets[-1][1] <= 0:
        return None
    total = buckets[-1][1]
    rank = q * total
    lower, below = 0.0, 0.0
    for le, count in buckets:
        if count >= rank:
            if math.isinf(le):
                return lower  # in the overflow bucket: the best bound known
            inside = count - below
            return lower + (le - lower) * ((rank - below) / inside if inside > 0 else 0.0)
        lower, below = le, count
    return lower


def histogram_summary(text: str, name: str) -> dict[str, Any] | None:
    """count, mean, p50, p90, p99 (in the metric's unit) of histogram ``name`` summed over labels."""
    buckets: dict[float, float] = {}
    total = count = 0.0
    for fam in text_string_to_metric_families(text):
        if fam.name != name:
            continue
        for s in fam.samples:
            if s.name == f"{name}_bucket":
                le = float(s.labels["le"])
                buckets[le] = buckets.get(le, 0.0) + s.value
            elif s.name == f"{name}_sum":
                total += s.value
            elif s.name == f"{name}_count":
                count += s.value
    if not buckets or count <= 0:
        return None
    b = sorted(buckets.items())
    return {
        "count": int(count),
        "mean": total / count,
        "p50": histogram_quantile(0.5, b),
        "p90": histogram_quantile(0.9, b),
        "p99": histogram_quantile(0.99, b),
    }
