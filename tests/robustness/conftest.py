"""Process fixtures of the robustness tests: a killable Zenoh router and detector processes.

Everything is real: a router in its own Python process (so it can be killed
and restarted on the same port), ``python -m tod_detector`` with its REST API
on a free loopback port and its SQLite file in ``tmp_path``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from tod_common.zenoh_io import free_port

ROUTER_CODE = textwrap.dedent("""
    import sys, threading
    import zenoh
    from tod_common.zenoh_io import make_config
    session = zenoh.open(make_config("router", listen=[sys.argv[1]]))
    print("ready", flush=True)
    threading.Event().wait()
""")


def wait_for(what: str, cond: Callable[[], bool], timeout: float, interval: float = 0.05) -> float:
    """Poll ``cond`` until it holds; returns the seconds it took (AssertionError naming ``what`` on timeout)."""
    t0 = time.monotonic()
    while True:
        if cond():
            return time.monotonic() - t0
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(interval)


@dataclass
class RouterProc:
    """A Zenoh router in its own process on ``endpoint`` (kill and start again on the same port)."""

    endpoint: str
    log: Path
    proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        assert self.proc is None or self.proc.poll() is not None
        with self.log.open("ab") as out:
            self.proc = subprocess.Popen([sys.executable, "-c", ROUTER_CODE, self.endpoint],
                                         stdout=subprocess.PIPE, stderr=out)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        assert line.strip() == b"ready", (line, self.log.read_text())

    def kill(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def metrics(text: str) -> dict[tuple[str, frozenset[tuple[str, str]]], float]:
    """Prometheus text -> {(sample name, labels): value}."""
    out: dict[tuple[str, frozenset[tuple[str, str]]], float] = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, frozenset(s.labels.items()))] = float(s.value)
    return out


def metric(samples: dict[tuple[str, frozenset[tuple[str, str]]], float], name: str, **labels: str) -> float:
    """The sum of the samples of ``name`` whose labels include ``labels`` (0 when there is none)."""
    want = set(labels.items())
    return sum(v for (n, lab), v in samples.items() if n == name and want <= lab)


@dataclass
class DetectorProc:
    """``python -m tod_detector`` as a child process, its REST API at ``url``; ``db`` its ``--db`` (a SQLite file or
    a ``postgresql://`` URL)."""

    endpoint: str
    db: Path | str
    log: Path
    extra: tuple[str, ...] = ()
    env: dict[str, str] = field(default_factory=dict)
    port: int = 0
    proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, *, ready: bool = True, timeout: float = 30.0) -> None:
        self.port = free_port()
        with self.log.open("ab") as out:  # the child keeps its own descriptor
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "tod_detector", "--connect", self.endpoint, "--api-port", str(self.port),
                 "--db", str(self.db), *self.extra],
                stdout=out, stderr=subprocess.STDOUT, env={**os.environ, **self.env},
            )
        wait_for("detector REST API up" + (" and ready" if ready else ""),
                 lambda: self.readyz() == 200 if ready else self.readyz() in (200, 503), timeout, 0.1)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def readyz(self) -> int | None:
        assert self.alive(), self.log.read_text()[-4000:]
        try:
            return httpx.get(f"{self.url}/readyz", timeout=1.0).status_code
        except httpx.HTTPError:
            return None

    def get(self, path: str, **params: Any) -> httpx.Response:
        return httpx.get(f"{self.url}{path}", params=params, timeout=5.0)

    def metrics(self) -> dict[tuple[str, frozenset[tuple[str, str]]], float]:
        return metrics(self.get("/metrics").text)

    def alerts(self, **params: Any) -> list[dict[str, Any]]:
        r = self.get("/api/v1/alerts", limit=1000, **params)
        assert r.status_code == 200, r.text
        items: list[dict[str, Any]] = r.json()["items"]
        return items

    def kill9(self) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


@pytest.fixture(name="wait_for")
def wait_for_fixture() -> Callable[..., float]:
    """:func:`wait_for` (test modules cannot import a conftest)."""
    return wait_for


@pytest.fixture
def router(tmp_path: Path) -> Iterator[RouterProc]:
    r = RouterProc(f"tcp/127.0.0.1:{free_port()}", tmp_path / "router.log")
    r.start()
    try:
        yield r
    finally:
        r.kill()


@pytest.fixture
def detectors(tmp_path: Path) -> Iterator[Callable[..., DetectorProc]]:
    """``detectors(endpoint, db=..., *extra flags, ready=True, env=...)`` starts one; all are stopped at the end."""
    started: list[DetectorProc] = []

    def start(endpoint: str, *extra: str, db: Path | str | None = None, ready: bool = True,
              env: dict[str, str] | None = None) -> DetectorProc:
        n = len(started)
        d = DetectorProc(endpoint, db or tmp_path / "alerts.sqlite", tmp_path / f"detector-{n}.log", extra,
                         env or {})
        started.append(d)
        d.start(ready=ready)
        return d

    yield start
    for d in started:
        d.stop()
