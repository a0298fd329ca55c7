"""Settings shared by every service: Zenoh endpoints, metrics, time scale, logging.

Each service subclasses :class:`ServiceSettings` with its own ``TOD_<SERVICE>_``
environment prefix. Its command line is parsed by pydantic-settings' own CLI support
(:mod:`tod_common.cli_settings`: one ``--kebab-case`` flag per field, documented from the
field's description), and flags take precedence over the environment, then the defaults.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings


class ServiceSettings(BaseSettings):
    zenoh_mode: Literal["peer", "client"] = Field(
        default="client", description="Zenoh session mode: client (through a router) or peer")
    zenoh_connect: list[str] = Field(
        default=["tcp/127.0.0.1:7447"],
        description="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 or tls/zenohd:7447 (repeatable)")
    zenoh_listen: list[str] = Field(default=[], description="Zenoh endpoint to listen on (repeatable)")
    metrics_addr: str = Field(default="127.0.0.1", description="bind address of the /metrics server")
    metrics_port: int = Field(default=0, ge=0, le=65535, description="0 disables the /metrics server")
    time_scale: float = Field(default=1.0, gt=0.0, le=200.0, description="run K times faster than real time")
    log_level: str = Field(default="INFO", description="logging level: DEBUG, INFO, WARNING, ERROR")
