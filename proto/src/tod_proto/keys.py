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


#: Bound of the two caches below (entries; a cache that is full is emptied, then refilled). Each holds a pure
#: function of a string only (whether an id is valid, the id of a key), never a verdict on a payload, and only
#: positive answers: an invalid id or key always takes the full check (a flood of them cannot evict the fleet's).
MAX_CACHED_KEYS = 65536
#: The ids found valid (a dict lookup, ~30 ns, instead of the regex, ~150 ns: two to three checks per message).
_VALID_IDS: dict[str, None] = {}
#: key -> (stream, vehicle id) of the keys :func:`parse_vehicle_key` found valid (~0.5 us saved per message).
_PARSED_KEYS: dict[str, tuple[str, str]] = {}


def valid_vehicle_id(vehicle_id: str) -> bool:
    """``[A-Za-z0-9_-]{1,64}`` and not reserved (``mitm``)."""
    if type(vehicle_id) is str and vehicle_id in _VALID_IDS:
        return True
    if VEHICLE_ID_RE.fullmatch(vehicle_id) is None or vehicle_id in RESERVED_VEHICLE_IDS:
        return False
    if type(vehicle_id) is str:  # a str subclass could redefine equality: never cached
        if len(_VALID_IDS) >= MAX_CACHED_KEYS:
            _VALID_IDS.clear()
        _VALID_IDS[vehicle_id] = None
    return True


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
    hit = _PARSED_KEYS.get(key) if type(key) is str else None
    if hit is not None and hit[0] == stream:
        return hit[1]
    prefix, suffix = f"{ROOT}/", f"/{stream}"
    if not (key.startswith(prefix) and key.endswith(suffix)):
        return None
    vid = key[len(prefix) : len(key) - len(suffix)]
    if not valid_vehicle_id(vid):
        return None
    if type(key) is str and type(stream) is str:
        if len(_PARSED_KEYS) >= MAX_CACHED_KEYS:
            _PARSED_KEYS.clear()
        _PARSED_KEYS[key] = (stream, vid)
    return vid


def alive_key(vehicle_id: str) -> str:
    """``tod/<vehicle>/alive``, the vehicle's liveliness token; raises ValueError on an invalid id."""
    return vehicle_key(vehicle_id, ALIVE)


def parse_alive_key(key: str) -> str | None:
    """The vehicle id of a liveliness token key ``tod/<vehicle>/alive``, or None."""
    return parse_vehicle_key(key, ALIVE)
