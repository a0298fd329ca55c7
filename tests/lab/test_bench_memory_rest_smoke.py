"""``tod bench memory`` and ``tod bench rest`` on small fleets: the real service, core, store and (rest) API.

No timing or size assertion (the machine is shared): the JSON has every documented field, the vehicles are all
tracked with their missions, every message of the traffic was accepted, the sent-command rings are full after
the fill, and the REST client got answers from every route.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tod_lab import bench_memory, bench_rest


def test_bench_memory_smoke(tmp_path: Path) -> None:
    """In a process of its own, as the command runs: the RSS it reports is that process's, not a test session's
    whose allocator already holds the memory earlier tests freed (there the RSS need not grow with the fleet)."""
    out = tmp_path / "memory.json"
    done = subprocess.run([sys.executable, "-m", "tod_cli.main", "bench", "memory", "--vehicles", "200", "--ticks",
                           "3", "--json", str(out), "--no-progress"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    doc = json.loads(out.read_text())
    for key in ("vehicles", "ticks", "auth", "rss_mb", "per_vehicle_bytes", "target_mb", "within_target",
                "messages", "alerts", "tracked", "with_mission", "sent_rings_min_fill", "wall_s", "top_allocations",
                "gc_full_pass_ms", "gc_tracked_objects", "publish_views_ms",
                "loadavg"):
        assert key in doc, key
    assert doc["vehicles"] == doc["tracked"] == doc["with_mission"] == 200 and doc["messages"] == 200 * 3 * 2
    assert doc["sent_rings_min_fill"] == bench_memory.SENT_FILL  # every vehicle's rings at their bound
    assert set(doc["rss_mb"]) == {"setup", "missions", "traffic", "filled"}
    assert doc["rss_mb"]["filled"] > doc["rss_mb"]["setup"] > 0 and doc["per_vehicle_bytes"] > 0
    assert "per vehicle" in done.stdout


def test_bench_rest_smoke(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "rest.json"
    assert bench_rest.main(["--vehicles", "30", "--seconds", "2", "--alerts", "5", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    for key in ("vehicles", "seconds", "alerts", "feeders", "rate", "switch_interval_s", "loadavg",
                "handled_msgs_s", "overflow", "routes", "gc"):
        assert key in doc, key
    assert set(doc["routes"]) == set(bench_rest.ROUTES)
    for route in doc["routes"].values():
        assert route["requests"] > 0 and route["errors"] == 0 and route["p99_ms"] is not None
    assert doc["handled_msgs_s"] > 0
    assert "/api/v1/alerts" in capsys.readouterr().out
