"""Settings shared by every service: Zenoh endpoints, metrics, time scale, logging.

Each service subclasses :class:`ServiceSettings` with its own ``TOD_<SERVICE>_``
environment prefix. Command-line flags are parsed at the edge and passed as init
arguments, which take precedence over the environment.
"""

from __future__ import annotations

import argparse
from typing import Any, Literal, TypeVar

from pydantic import Field
from pydantic_settings import BaseSettings

S = TypeVar("S", bound="ServiceSettings")


class ServiceSettings(BaseSettings):
    zenoh_mode: Literal["peer", "client"] = "client"
    zenoh_connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    zenoh_listen: list[str] = Field(default_factory=list)
    metrics_addr: str = "127.0.0.1"
    metrics_port: int = Field(default=0, ge=0, le=65535, description="0 disables the /metrics server")
    time_scale: float = Field(default=1.0, gt=0.0, le=200.0)
    log_level: str = "INFO"


def add_common_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("common")
    g.add_argument("--zenoh-mode", choices=["peer", "client"])
    g.add_argument("--connect", dest="zenoh_connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", dest="zenoh_listen", action="append", metavar="ENDPOINT")
    g.add_argument("--metrics-addr")
    g.add_argument("--metrics-port", type=int)
    g.add_argument("--time-scale", type=float, help="run K times faster than real time")
    g.add_argument("--log-level")


def settings_from_args(cls: type[S], ns: argparse.Namespace) -> S:
    """Build settings from parsed flags (flags left unset fall back to env, then defaults)."""
    given: dict[str, Any] = {k: v for k, v in vars(ns).items() if v is not None and k in cls.model_fields}
    return cls(**given)
