"""``python -m tod_vehicle_sim``: run the vehicle simulator (flags at the edge, settings in the core).

Every setting of :class:`~tod_vehicle_sim.settings.VehicleSimSettings` is a flag (``--help`` lists them with
their types and defaults), parsed by pydantic-settings (:mod:`tod_common.cli_settings`).
"""

from __future__ import annotations

import logging
import sys
import threading

import zenoh
from prometheus_client import CollectorRegistry

from tod_common.cli_settings import parse_cli, settings_from_cli
from tod_common.lifecycle import stop_on_signals
from tod_common.logs import setup_logging
from tod_common.metrics_http import serve_metrics
from tod_common.secoc import AuthConfig, load_auth_or_exit
from tod_common.zenoh_io import companion_config, make_config
from tod_vehicle_sim.service import VehicleSimService
from tod_vehicle_sim.settings import VehicleSimSettings

log = logging.getLogger("tod.vehicle_sim")

PROG = "tod-vehicle-sim"
#: the historical flag names kept beside the fields' own (--vehicles, --fleet-size)
SHORTCUTS = {"vehicles": "vehicle", "fleet-size": "fleet"}


def parse_settings(argv: list[str] | None) -> VehicleSimSettings:
    """Flags (pydantic-settings' CLI: one per field, see ``--help``), then ``TOD_VEHICLE_SIM_*``, then defaults;
    ``ValidationError`` for a bad value, ``SystemExit(2)`` for a flag the parser refuses."""
    return parse_cli(VehicleSimSettings, argv, PROG, SHORTCUTS)


def main(settings: VehicleSimSettings, stop: threading.Event, auth: AuthConfig | None = None) -> None:
    """``auth``: the keys (loaded from the settings when None)."""
    if auth is None:
        auth = load_auth_or_exit(settings, PROG, log)
    registry = CollectorRegistry()
    server = serve_metrics(registry, settings.metrics_port, settings.metrics_addr) if settings.metrics_port else None
    conf = make_config(settings.zenoh_mode, settings.zenoh_connect, settings.zenoh_listen)
    try:
        # two sessions: the fleet's per-vehicle publishers and tokens on one, its subscriptions on the other
        egress_conf = companion_config(settings.zenoh_mode, settings.zenoh_connect, settings.zenoh_listen)
        with zenoh.open(conf) as session, zenoh.open(egress_conf) as egress:
            VehicleSimService(settings, session, registry, auth=auth, egress=egress).run(stop)
    finally:
        if server is not None:
            server.shutdown()


def cli(argv: list[str] | None = None) -> int:
    try:
        settings = settings_from_cli(VehicleSimSettings, argv, PROG, SHORTCUTS)
    except SystemExit as exc:  # --help, or a flag or value refused (the parser said which)
        return int(exc.code or 0) if isinstance(exc.code, int) else 2
    setup_logging("vehicle-sim", settings.log_level)
    auth = load_auth_or_exit(settings, PROG, log)
    stop = stop_on_signals()
    main(settings, stop, auth)
    return 0


if __name__ == "__main__":
    sys.exit(cli())
