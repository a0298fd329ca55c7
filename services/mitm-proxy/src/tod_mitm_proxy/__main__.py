"""``python -m tod_mitm_proxy``: run the MITM relay (flags at the edge, settings in the core)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import zenoh
from prometheus_client import CollectorRegistry

from tod_common.keyring import KeyFileError, Keyring
from tod_common.lifecycle import settings_or_exit, stop_on_signals
from tod_common.logs import setup_logging
from tod_common.secoc import add_auth_args, load_auth
from tod_common.settings import add_common_args
from tod_common.tokens import TokenConfigError, token_config
from tod_common.zenoh_io import make_config
from tod_mitm_proxy.service import MitmService, load_attacks_file
from tod_mitm_proxy.settings import MitmSettings
from tod_mitm_proxy.specwire import SpecError


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="tod-mitm-proxy",
        description="Transparent relay cmd/operator -> cmd/vehicle (and telemetry/raw -> telemetry) "
        "that injects FDI on the steering command when an attack is armed",
    )
    p.add_argument("--api-host", help="REST API bind address (default 127.0.0.1)")
    p.add_argument("--api-port", type=int, help="REST API port (default 8082, 0 = free port)")
    p.add_argument("--max-vehicles", type=int, help="per-vehicle state kept (default 1024; least recent forgotten)")
    p.add_argument("--vehicle-idle-s", type=float, help="forget a vehicle not heard from for this long (default 60)")
    p.add_argument("--max-live-attacks", type=int)
    p.add_argument(
        "--attacks-file",
        type=Path,
        help='AttackSpec to arm at start-up: JSON list or {"attacks": [...]} (snake_case or proto JSON), '
        "or a binary tod.v1.AttackList",
    )
    p.add_argument("--insider", action="store_true", default=None,
                   help="hold the symmetric keys (--keys-file / TOD_KEYS_FILE) and re-sign what the attacks modify")
    add_common_args(p)
    add_auth_args(p)
    return p.parse_args(argv)


def zenoh_config(settings: MitmSettings) -> zenoh.Config:
    """The process's Zenoh config (make_config: scouting off, explicit endpoints, fast reconnect)."""
    return make_config(settings.zenoh_mode, settings.zenoh_connect, settings.zenoh_listen)


def main(argv: list[str] | None = None) -> int:
    try:
        settings = settings_or_exit(MitmSettings, parse_args(argv), "tod-mitm-proxy")
    except SystemExit as exc:
        return int(exc.code or 2)
    setup_logging("mitm-proxy", settings.log_level)
    try:  # a bad token configuration is a start-up error (exit 2), not a traceback inside the app
        token_config("mitm")
    except TokenConfigError as exc:
        print(f"tod-mitm-proxy: {exc}", file=sys.stderr)
        return 2
    if settings.attacks_file is not None:
        try:
            load_attacks_file(settings.attacks_file)
        except (OSError, SpecError) as exc:
            print(f"tod-mitm-proxy: invalid --attacks-file {settings.attacks_file}: {exc}", file=sys.stderr)
            return 2
    insider: Keyring | None = None
    if settings.insider:
        try:
            insider = load_auth(settings.keys_file, False).keyring
        except KeyFileError as exc:
            print(f"tod-mitm-proxy: {exc}", file=sys.stderr)
            return 2
        if insider is None:
            print("tod-mitm-proxy: --insider needs the keys (--keys-file, TOD_KEYS_FILE or TOD_KEYS)", file=sys.stderr)
            return 2
    stop = stop_on_signals()
    registry = CollectorRegistry()
    with zenoh.open(zenoh_config(settings)) as session:
        MitmService(settings, session, registry, insider=insider).run(stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
