"""``python -m tod_vehicle_sim``: run the vehicle simulator (flags at the edge, settings in the core)."""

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
from tod_vehicle_sim.plant import PLANTS
from tod_vehicle_sim.service import VehicleSimService
from tod_vehicle_sim.settings import VehicleSimSettings

log = logging.getLogger("tod.vehicle_sim")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="tod-vehicle-sim", description="Electric delivery-vehicle simulator")
    p.add_argument("--vehicle", dest="vehicles", action="append", metavar="ID:CONFIG",
                   help="vehicle to simulate, e.g. van-1:ev4 or van-1:ev4:spread (repeatable)")
    p.add_argument("--plant", choices=PLANTS,
                   help="plant profile: nominal (the physics core as is, default), spread (each van drawn from "
                        "the fleet distribution), adverse (spread plus low friction, gusts, grades, 3x noise)")
    p.add_argument("--seed", type=int)
    p.add_argument("--fleet", dest="fleet_size", type=int, metavar="N",
                   help="also simulate fleet-0001..fleet-N (one process)")
    p.add_argument("--command-timeout-s", type=float)
    p.add_argument("--telemetry-direct", action="store_true", default=None,
                   help="publish on tod/<v>/telemetry (no MITM relay in the path)")
    add_common_args(p)
    add_auth_args(p)
    return p.parse_args(argv)


def main(settings: VehicleSimSettings, stop: threading.Event, auth: AuthConfig | None = None) -> None:
    """``auth``: the keys (loaded from the settings when None)."""
    if auth is None:
        auth = load_auth_or_exit(settings, "tod-vehicle-sim", log)
    registry = CollectorRegistry()
    server = serve_metrics(registry, settings.metrics_port, settings.metrics_addr) if settings.metrics_port else None
    conf = make_config(settings.zenoh_mode, settings.zenoh_connect, settings.zenoh_listen)
    try:
        with zenoh.open(conf) as session:
            VehicleSimService(settings, session, registry, auth=auth).run(stop)
    finally:
        if server is not None:
            server.shutdown()


def cli(argv: list[str] | None = None) -> int:
    settings = settings_or_exit(VehicleSimSettings, parse_args(argv), "tod-vehicle-sim")
    setup_logging("vehicle-sim", settings.log_level)
    auth = load_auth_or_exit(settings, "tod-vehicle-sim", log)
    stop = stop_on_signals()
    main(settings, stop, auth)
    return 0


if __name__ == "__main__":
    sys.exit(cli())
