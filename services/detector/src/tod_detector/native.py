"""The detector's per-sample core, compiled with mypyc (issue 9; the mechanism: :mod:`tod_common.native`).

The modules every telemetry sample runs through: its event (:mod:`tod_detector.events`), the core, its checks and
the residual's plant model. Compiled (with ``tod_common.secoc``), the in-process ingest costs 0.60-0.74x the CPU per
message of the sources (``python -m tod_lab.ingest_bench --against-interpreted``, docs/bench/fleet.md), with the
same answers (the golden digest, ``tests/detector/test_core_golden.py``, compiled and interpreted).
"""

from __future__ import annotations

from tod_common import native

GROUP = native.Group("tod_detector", tuple(f"tod_detector.{m}" for m in (
    "events", "residual", "physics_stage", "core", "route_monitor", "integrity", "features", "factors", "reference")),
    "tod_detector_native")


def status() -> native.Status:
    """What this detector runs: its core and tod_common's authentication, compiled or interpreted."""
    return native.status(native.GROUP, GROUP)
