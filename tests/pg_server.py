"""A real PostgreSQL server for the alert store tests: the Debian package's initdb + pg_ctl on loopback.

The ``postgres_server`` fixture (registered in ``tests/conftest.py``, so the detector's and the robustness tests
share it): one server per test session, in a temporary directory, listening on 127.0.0.1 and a free port only
(no Unix socket), trust authentication, durability off (fsync) since the data dies with the session.
As root, the server runs as the ``postgres`` user the package creates (initdb refuses root).
Each test gets its own schema (or database) in it. PostgreSQL missing is a failure naming ``make postgres``.
"""

from __future__ import annotations

import os
import pwd
import shutil
import subprocess
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

import psycopg
import pytest

from tod_common.zenoh_io import free_port

if TYPE_CHECKING:
    from tod_detector.repository import AlertRepository

MISSING = ("PostgreSQL server binaries (initdb, pg_ctl) not found under /usr/lib/postgresql/*/bin or on PATH: "
           "run `make postgres` (installs the Debian package postgresql)")


def postgres_bindir() -> Path | None:
    """The newest /usr/lib/postgresql/<ver>/bin holding initdb and pg_ctl (Debian keeps them off PATH), else PATH."""
    def version(p: Path) -> int:
        return int(p.parent.name) if p.parent.name.isdigit() else -1

    for d in sorted(Path("/usr/lib/postgresql").glob("*/bin"), key=version, reverse=True):
        if (d / "initdb").is_file() and (d / "pg_ctl").is_file():
            return d
    pg_ctl, initdb = shutil.which("pg_ctl"), shutil.which("initdb")
    if pg_ctl and initdb and Path(pg_ctl).parent == Path(initdb).parent:
        return Path(pg_ctl).parent
    return None


@dataclass
class PostgresServer:
    bindir: Path
    root: Path
    port: int
    run_as: list[str]
    start_s: float = 0.0
    host: str = "127.0.0.1"
    _n: int = field(default=0)

    @property
    def data(self) -> Path:
        return self.root / "data"

    def url(self, dbname: str = "postgres", *, schema: str | None = None, app: str | None = None) -> str:
        params = []
        if schema is not None:
            params.append("options=" + quote(f"-csearch_path={schema}", safe=""))
        if app is not None:
            params.append(f"application_name={app}")
        query = ("?" + "&".join(params)) if params else ""
        return f"postgresql://postgres@{self.host}:{self.port}/{dbname}{query}"

    def admin(self, dbname: str = "postgres") -> psycopg.Connection[tuple[object, ...]]:
        return psycopg.connect(self.url(dbname), autocommit=True)

    def new_schema(self) -> str:
        """A fresh, empty schema (its name)."""
        name = f"t_{uuid.uuid4().hex[:12]}"
        with self.admin() as conn:
            conn.execute(f"CREATE SCHEMA {name}")  # name is ours: hex
        return name

    def new_database(self) -> str:
        name = f"d_{uuid.uuid4().hex[:12]}"
        with self.admin() as conn:
            conn.execute(f"CREATE DATABASE {name}")
        return name

    def pg_ctl(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*self.run_as, str(self.bindir / "pg_ctl"), "-D", str(self.data), *args],
                              capture_output=True, text=True, timeout=60, check=check)

    def log_tail(self) -> str:
        try:
            return (self.root / "server.log").read_text(errors="replace")[-2000:]
        except OSError:
            return "(no server log)"


def _run_as() -> tuple[list[str], int | None]:
    """Command prefix and uid to run the server as: ourselves, or the ``postgres`` user when we are root."""
    if os.geteuid() != 0:
        return [], None
    try:
        uid = pwd.getpwnam("postgres").pw_uid
    except KeyError:
        pytest.fail(f"running as root and no 'postgres' user to run the server as: {MISSING}")
    runuser = shutil.which("runuser")
    if runuser is None:
        pytest.fail("running as root and no runuser(1) to start PostgreSQL as the 'postgres' user")
    return [runuser, "-u", "postgres", "--"], uid


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    bindir = postgres_bindir()
    if bindir is None:
        pytest.fail(MISSING)
    run_as, uid = _run_as()
    root = Path(tempfile.mkdtemp(prefix="tod-pg-"))
    if uid is not None:
        os.chown(root, uid, -1)
    t0 = time.monotonic()
    server = PostgresServer(bindir=bindir, root=root, port=0, run_as=run_as)
    try:
        init = subprocess.run(
            [*run_as, str(bindir / "initdb"), "-D", str(server.data), "-U", "postgres", "--auth=trust",
             "--no-sync", "-E", "UTF8", "--locale=C"],
            capture_output=True, text=True, timeout=120,
        )
        if init.returncode != 0:
            pytest.fail(f"initdb failed ({init.returncode}): {init.stderr[-2000:]}")
        for _attempt in range(3):  # a free port can be taken between the probe and the bind
            server.port = free_port()
            opts = (f"-c listen_addresses={server.host} -p {server.port} -c unix_socket_directories='' "
                    "-c fsync=off -c synchronous_commit=off -c full_page_writes=off -c max_connections=200")
            started = server.pg_ctl("-l", str(root / "server.log"), "-w", "-t", "60", "-o", opts, "start",
                                    check=False)
            if started.returncode == 0:
                break
        else:
            pytest.fail(f"pg_ctl start failed: {started.stdout}{started.stderr}\n{server.log_tail()}")
        server.start_s = time.monotonic() - t0
        yield server
    finally:
        if server.data.exists():
            server.pg_ctl("-m", "fast", "-w", "stop", check=False)
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(params=["sqlite", "postgres"])
def alert_store_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """The ``--db`` of a test's one alert store, shared by every detector of the test: a SQLite file (WAL) in
    ``tmp_path``, or a fresh schema of the session's PostgreSQL server (partitioned detectors run on both)."""
    if request.param == "sqlite":
        return str(tmp_path / "alerts.sqlite")
    server: PostgresServer = request.getfixturevalue("postgres_server")
    schema = server.new_schema()
    return server.url(schema=schema, app=schema)


def open_alert_store(url: str, **kw: Any) -> AlertRepository:
    """The store ``url`` names, as ``--db`` does: PostgreSQL for a ``postgresql://`` URL, else a SQLite file."""
    from tod_detector.store_postgres import PostgresAlertRepository, is_postgres_url
    from tod_detector.store_sqlite import SqliteAlertRepository

    if is_postgres_url(url):
        return PostgresAlertRepository(url, **kw)
    return SqliteAlertRepository(url, **kw)
