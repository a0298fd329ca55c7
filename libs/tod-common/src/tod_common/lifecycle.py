"""Process edges shared by every service: clear settings errors and a stop event on SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import TypeVar

from pydantic import ValidationError

from tod_common.settings import ServiceSettings, settings_from_args

S = TypeVar("S", bound=ServiceSettings)


def settings_or_exit(cls: type[S], ns: argparse.Namespace, prog: str) -> S:
    """Settings from flags and environment; a bad value exits with status 2 and names the field."""
    try:
        return settings_from_args(cls, ns)
    except ValidationError as exc:
        print(f"{prog}: invalid settings:\n{exc}", file=sys.stderr)
        raise SystemExit(2) from None


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM: the service loops watch it and shut down cleanly."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop
