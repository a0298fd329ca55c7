"""Shared fixtures: real Zenoh sessions on 127.0.0.1 (scouting off, explicit endpoints, free ports).

Tests marked ``interpreted`` replace a method of a class mypyc compiles to inject a fault, which a compiled class
does not allow: where the compiled modules run (``tod_common.native``) they are deselected and the summary says
so; ``make test`` runs them in its second run, ``TOD_NATIVE=0 pytest -m interpreted``."""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh
from pg_server import alert_store_url, postgres_server  # noqa: F401  # fixtures for every test directory

from tod_common.zenoh_io import free_port, make_config

_DESELECTED = pytest.StashKey[int]()


def _core_compiled() -> bool:
    from tod_common import native
    from tod_detector.native import GROUP

    return (os.environ.get(native.ENV, "").strip() != "0"
            and all(native.inspect_build(g).state == "compiled" for g in (native.GROUP, GROUP)))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    drop = [it for it in items if it.get_closest_marker("interpreted") is not None]
    if drop and _core_compiled():
        config.hook.pytest_deselected(items=drop)
        items[:] = [it for it in items if it.get_closest_marker("interpreted") is None]
        config.stash[_DESELECTED] = len(drop)


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    n = config.stash.get(_DESELECTED, 0)
    if n:
        terminalreporter.write_line(f"{n} test(s) marked 'interpreted' inject faults into compiled classes and need "
                                    "them interpreted: deselected here, run by `make test` as "
                                    "`TOD_NATIVE=0 pytest -m interpreted`", yellow=True)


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
