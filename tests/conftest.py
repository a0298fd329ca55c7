"""Shared fixtures: real Zenoh sessions on 127.0.0.1 (scouting off, explicit endpoints, free ports)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
import zenoh
from pg_server import alert_store_url, postgres_server  # noqa: F401  # fixtures for every test directory

from tod_common.zenoh_io import free_port, make_config


@pytest.fixture
def zenoh_endpoint() -> Iterator[str]:
    """A Zenoh router listening on a free loopback port; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(make_config("router", listen=[endpoint]))
    try:
        yield endpoint
    finally:
        router.close()


@pytest.fixture
def zenoh_client(zenoh_endpoint: str) -> Iterator[Any]:
    session = zenoh.open(make_config("client", connect=[zenoh_endpoint]))
    try:
        yield session
    finally:
        session.close()
