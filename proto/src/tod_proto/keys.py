"""Zenoh key expressions of the contract (see proto/README.md) and vehicle-id rules."""

from __future__ import annotations

import re

ROOT = "tod"
VEHICLE_ID_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")

# stream name -> key suffix after tod/<vehicle>/
CMD_OPERATOR = "cmd/operator"
CMD_VEHICLE = "cmd/vehicle"
TELEMETRY_RAW = "telemetry/raw"
TELEMETRY = "telemetry"
MISSION = "mission"
CONTEXT = "context"
ALERTS = "alerts"
#: Liveliness token ``tod/<vehicle>/alive``: declared by the vehicle while it is simulated/online.
ALIVE = "alive"

MITM_CHUNK = "mitm"
MITM_PREFIX = f"{ROOT}/{MITM_CHUNK}"
#: Ids that would collide with a service namespace under ``tod/`` (``tod/mitm/**`` is attack control).
RESERVED_VEHICLE_IDS = frozenset({MITM_CHUNK})


def valid_vehicle_id(vehicle_id: str) -> bool:
    """``[A-Za-z0-9_-]{1,64}`` and not reserved (``mitm``)."""
    return VEHICLE_ID_RE.fullmatch(vehicle_id) is not None and vehicle_id not in RESERVED_VEHICLE_IDS


def vehicle_key(vehicle_id: str, stream: str) -> str:
    """``tod/<vehicle>/<stream>``; raises ValueError on an invalid vehicle id."""
    if not valid_vehicle_id(vehicle_id):
        raise ValueError(
            f"invalid vehicle id {vehicle_id[:80]!r}: must match [A-Za-z0-9_-]{{1,64}} and not be 'mitm'"
        )
    return f"{ROOT}/{vehicle_id}/{stream}"


def wildcard(stream: str) -> str:
    """``tod/*/<stream>``: the stream of every vehicle."""
    return f"{ROOT}/*/{stream}"


def parse_vehicle_key(key: str, stream: str) -> str | None:
    """The vehicle id of ``tod/<vehicle>/<stream>``, or None if the key is not that or the id is invalid."""
    prefix, suffix = f"{ROOT}/", f"/{stream}"
    if not (key.startswith(prefix) and key.endswith(suffix)):
        return None
    vid = key[len(prefix) : len(key) - len(suffix)]
    return vid if valid_vehicle_id(vid) else None


def alive_key(vehicle_id: str) -> str:
    """``tod/<vehicle>/alive``, the vehicle's liveliness token; raises ValueError on an invalid id."""
    return vehicle_key(vehicle_id, ALIVE)


def parse_alive_key(key: str) -> str | None:
    """The vehicle id of a liveliness token key ``tod/<vehicle>/alive``, or None."""
    return parse_vehicle_key(key, ALIVE)
