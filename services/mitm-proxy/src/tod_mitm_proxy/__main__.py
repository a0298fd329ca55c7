"""``python -m tod_mitm_proxy``: run the MITM relay (flags at the edge, settings in the core)."""

from __future__ import annotations

import sys

import zenoh
from prometheus_client import CollectorRegistry

from tod_common.cli_settings import parse_cli, settings_from_cli
from tod_common.keyring import KeyFileError, Keyring
from tod_common.lifecycle import stop_on_signals
from tod_common.logs import setup_logging
from tod_common.secoc import load_auth
from tod_common.tokens import TokenConfigError, token_config
from tod_common.zenoh_io import companion_config, make_config
from tod_mitm_proxy.service import MitmService, load_attacks_file
from tod_mitm_proxy.settings import MitmSettings
from tod_mitm_proxy.specwire import SpecError


def parse_settings(argv: list[str] | None) -> MitmSettings:
    """Flags (pydantic-settings' CLI: one per field, see ``--help``), then ``TOD_MITM_*``, then defaults."""
    return parse_cli(MitmSettings, argv, "tod-mitm-proxy")


def zenoh_config(settings: MitmSettings) -> zenoh.Config:
    """The process's Zenoh config (make_config: scouting off, explicit endpoints, fast reconnect)."""
    return make_config(settings.zenoh_mode, settings.zenoh_connect, settings.zenoh_listen)


def main(argv: list[str] | None = None) -> int:
    try:
        settings = settings_from_cli(MitmSettings, argv, "tod-mitm-proxy")
    except SystemExit as exc:  # --help, or a flag or value refused (the parser said which)
        return int(exc.code or 0) if isinstance(exc.code, int) else 2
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
    # two sessions: the relayed streams' per-vehicle publishers on one, the fleet's subscriptions on the other
    egress_conf = companion_config(settings.zenoh_mode, settings.zenoh_connect, settings.zenoh_listen)
    with zenoh.open(zenoh_config(settings)) as session, zenoh.open(egress_conf) as egress:
        MitmService(settings, session, registry, insider=insider, egress=egress).run(stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
