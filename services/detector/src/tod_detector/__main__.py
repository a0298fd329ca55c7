"""``python -m tod_detector``: the detector service (composition root; flags only at the edge).

Every setting of :class:`~tod_detector.settings.DetectorSettings` is a flag (``--help`` lists them with
their types and defaults), parsed by pydantic-settings (:mod:`tod_common.cli_settings`).
"""

from __future__ import annotations

import gc
import logging
import os
import re
import socket
import sys
import threading

import zenoh
from prometheus_client import CollectorRegistry

from tod_common.badinput import ErrorLog
from tod_common.cli_settings import settings_from_cli
from tod_common.clock import SIM_DT
from tod_common.lifecycle import stop_on_signals
from tod_common.logs import setup_logging
from tod_common.secoc import AuthConfig, load_auth_or_exit
from tod_common.tokens import TokenConfigError, token_config
from tod_common.zenoh_io import companion_config, make_config
from tod_detector import native
from tod_detector.api import create_app
from tod_detector.core import CoreConfig, DetectorCore
from tod_detector.fleet_view import ConsoleVehicles
from tod_detector.physics_stage import shipped_stage
from tod_detector.repository import AlertRepository
from tod_detector.residual import ResidualCalibration
from tod_detector.server import ApiServer
from tod_detector.service import DetectorService
from tod_detector.settings import DetectorSettings
from tod_detector.shard_member import ShardMember
from tod_detector.store_postgres import PostgresAlertRepository, StoreStartError, is_postgres_url
from tod_detector.store_sqlite import SqliteAlertRepository

log = logging.getLogger("tod.detector")


#: the historical flag names kept beside the fields' own (--webhook-urls)
SHORTCUTS = {"webhook-urls": "webhook-url"}


def parse_settings(argv: list[str] | None) -> DetectorSettings:
    """Flags (pydantic-settings' CLI: one per field, see ``--help``), then ``TOD_DETECTOR_*``, then defaults."""
    return settings_from_cli(DetectorSettings, argv, "tod-detector", SHORTCUTS)


def _no_turn_model(feature_set: str) -> None:
    log.warning("no shipped turn model for feature set %s; its vehicles get no turn-signature check", feature_set)


def zenoh_config(settings: DetectorSettings, companion: bool = False) -> zenoh.Config:
    """The data session's config; ``companion``: the discovery session's (no listen of its own)."""
    conf = (companion_config if companion else make_config)(settings.zenoh_mode, settings.zenoh_connect,
                                                            settings.zenoh_listen)
    if settings.shard_group is not None:  # the router drops a silent shard (and its token) after the lease
        lease_ms = round(settings.shard_lease_s * 1000)
        conf.insert_json5("transport/link/tx/lease", str(lease_ms))
        conf.insert_json5("transport/link/tx/keep_alive", "4")
    return conf


def shard_member_id(settings: DetectorSettings) -> str:
    """``--shard-member``, else ``<host>-<pid>`` (the host name reduced to the id's characters)."""
    if settings.shard_member is not None:
        return settings.shard_member
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:48] or "detector"
    return f"{host}-{os.getpid()}"


def open_store(settings: DetectorSettings, registry: CollectorRegistry) -> AlertRepository:
    """The alert store ``--db`` names: PostgreSQL for a ``postgresql://`` URL, else a SQLite file.

    :class:`StoreStartError` when a PostgreSQL store cannot be opened (bad URL, unreachable, newer schema).
    """
    max_age_s, max_rows = settings.alert_max_age_days * 86_400.0, settings.alert_max_rows
    if is_postgres_url(settings.db):
        repo = PostgresAlertRepository(settings.db, max_age_s=max_age_s, max_rows=max_rows, registry=registry)
        log.info("alert store: PostgreSQL %s", repo.where)
        return repo
    return SqliteAlertRepository(settings.db, max_age_s=max_age_s, max_rows=max_rows, registry=registry)


def main(settings: DetectorSettings, stop: threading.Event, auth: AuthConfig | None = None) -> None:
    """``auth``: the keys (loaded from the settings when None)."""
    if auth is None:
        auth = load_auth_or_exit(settings, "tod-detector", log)
    registry = CollectorRegistry()
    errors = ErrorLog(registry, "tod_detector_internal_errors_total", log)
    build = native.status()
    log.info("detection core: %s%s", build.mode, f" ({build.reason})" if build.reason else " (mypyc)")
    repo = open_store(settings, registry)
    core = DetectorCore(CoreConfig(
        max_vehicles=settings.max_vehicles, idle_ttl_s=settings.idle_ttl_s,
        stale_after_s=max(settings.stale_after_sim_s / settings.time_scale, 10 * SIM_DT / settings.time_scale),
    ), turn_stage=shipped_stage(_no_turn_model), residual=ResidualCalibration.load(), on_error=errors.report)
    try:
        # the vehicles' liveliness tokens on a session of their own, off the data session's routing (see
        # DetectorService's ``discovery``)
        with zenoh.open(zenoh_config(settings)) as session, \
                zenoh.open(zenoh_config(settings, companion=True)) as discovery:
            shard = None if settings.shard_group is None else ShardMember(
                session, settings.shard_group, shard_member_id(settings), registry)
            service = DetectorService(session, core, repo, registry, queue_size=settings.queue_size,
                                      tick_s=SIM_DT / settings.time_scale, errors=errors,
                                      mission_duty=settings.mission_parse_share, auth=auth, shard=shard,
                                      adopt_grace_s=settings.shard_adopt_grace_s,
                                      yield_share=settings.ingest_yield_share,
                                      gc_full_period_s=settings.gc_full_period_s or None, discovery=discovery)
            vehicles = ConsoleVehicles(core, service.lock, repo, published=service.views.current)
            app = create_app(settings, repo=repo, vehicles=vehicles,
                             readiness=lambda: {**service.readiness(), "database": repo.writable()},
                             registry=registry, errors=errors, in_flight=service.requests)
            with ApiServer(app, settings.api_host, settings.api_port, name="detector-api"):
                # everything built so far (modules, the app, the models) lives as long as the process: out of the
                # cyclic collector's full passes, which stop every thread (the REST API's p99 under ingest load:
                # ~330k -> ~150k objects scanned per pass, pauses 0.8 -> 0.4 s per 12 s at 1,000 vehicles); the
                # remaining full passes are the ingest worker's (--gc-full-period-s, tod_detector.gcpolicy)
                gc.collect()
                gc.freeze()
                service.run(stop)
    finally:
        repo.close()


def cli(argv: list[str] | None = None) -> int:
    try:
        settings = parse_settings(argv)
    except SystemExit as exc:  # --help, or a flag or value refused (the parser said which)
        return int(exc.code or 0) if isinstance(exc.code, int) else 2
    setup_logging("detector", settings.log_level)
    try:  # a bad token configuration is a start-up error (exit 2), not a traceback inside the app
        token_config("detector")
    except TokenConfigError as exc:
        print(f"tod-detector: {exc}", file=sys.stderr)
        return 2
    auth = load_auth_or_exit(settings, "tod-detector", log)
    stop = stop_on_signals()
    try:
        main(settings, stop, auth)
    except StoreStartError as exc:  # bad URL, unreachable server, refused login: a start-up error, no traceback
        print(f"tod-detector: cannot open the alert store: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(cli())
