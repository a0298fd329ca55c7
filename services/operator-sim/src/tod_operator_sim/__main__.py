"""``python -m tod_operator_sim``: run the simulated operator station."""

from __future__ import annotations

import argparse
import logging
import sys
import threading

import zenoh
from prometheus_client import CollectorRegistry

from tod_common.lifecycle import settings_or_exit, stop_on_signals
from tod_common.logs import setup_logging
from tod_common.metrics_http import serve_metrics
from tod_common.secoc import AuthConfig, add_auth_args, load_auth_or_exit
from tod_common.settings import add_common_args
from tod_common.zenoh_io import make_config
from tod_operator_sim.driver import DRIVER_PROFILES
from tod_operator_sim.mission import Mission
from tod_operator_sim.service import OperatorSimService, load_missions
from tod_operator_sim.settings import OperatorSimSettings

log = logging.getLogger("tod.operator_sim")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="tod-operator-sim", description="Simulated remote operator station")
    p.add_argument(
        "--mission",
        dest="missions",
        action="append",
        metavar="ID=FILE|ID=seed:N",
        help="a vehicle's mission (repeatable)",
    )
    p.add_argument("--driver-seed", dest="driver_seeds", action="append", metavar="ID=N")
    p.add_argument("--driver-profile", choices=DRIVER_PROFILES, help="driver behaviour (default: fixed)")
    p.add_argument("--fleet", dest="fleet_size", type=int, metavar="N",
                   help="also drive fleet-0001..fleet-N on generated missions (one process, one queryable)")
    add_common_args(p)
    add_auth_args(p)
    return p.parse_args(argv)


def main(settings: OperatorSimSettings, missions: dict[str, Mission], stop: threading.Event,
         auth: AuthConfig | None = None) -> None:
    """``auth``: the keys (loaded from the settings when None)."""
    if auth is None:
        auth = load_auth_or_exit(settings, "tod-operator-sim", log)
    registry = CollectorRegistry()
    server = (
        serve_metrics(registry, settings.metrics_port, settings.metrics_addr)
        if settings.metrics_port
        else None
    )
    try:
        with zenoh.open(
            make_config(settings.zenoh_mode, settings.zenoh_connect, settings.zenoh_listen)
        ) as session:
            OperatorSimService(settings, session, registry, missions, auth=auth).run(stop)
    finally:
        if server is not None:
            server.shutdown()


def cli(argv: list[str] | None = None) -> int:
    settings = settings_or_exit(OperatorSimSettings, parse_args(argv), "tod-operator-sim")
    setup_logging("operator-sim", settings.log_level)
    missions = load_missions(settings)
    auth = load_auth_or_exit(settings, "tod-operator-sim", log)
    stop = stop_on_signals()
    main(settings, missions, stop, auth)
    return 0


if __name__ == "__main__":
    sys.exit(cli())
