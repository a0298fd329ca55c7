"""Serve a Prometheus registry on /metrics for services without their own web app."""

from __future__ import annotations

from typing import Any

from prometheus_client import CollectorRegistry, start_http_server


def serve_metrics(registry: CollectorRegistry, port: int, addr: str = "127.0.0.1") -> Any:
    """Start the exposition server in a daemon thread; returns the server (call shutdown())."""
    server, _thread = start_http_server(port, addr=addr, registry=registry)
    return server
