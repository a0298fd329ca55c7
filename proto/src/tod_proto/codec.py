"""Validating decoder for every message on the wire.

``decode(kind, payload, key_vehicle=...)`` returns the message or raises
:class:`BadMessage` whose ``reason`` is one of the bounded label values in
:data:`REASONS` (services count rejections by reason, never by vehicle).
"""

from __future__ import annotations

import math
import time
from typing import Final, TypeVar

from google.protobuf.message import DecodeError, Message

from tod_proto import SCHEMA_VERSION, tod_pb2
from tod_proto.keys import valid_vehicle_id

MAX_PAYLOAD_BYTES: Final = 64 * 1024
MAX_MISSION_BYTES: Final = 2 * 1024 * 1024

REASONS: Final = (
    "oversized",
    "malformed",
    "schema_version",
    "bad_vehicle_id",
    "key_mismatch",
    "non_finite",
    "out_of_range",
)

M = TypeVar("M", bound=Message)


class BadMessage(ValueError):
    """A payload that must be rejected; ``reason`` is a bounded metric label."""

    def __init__(self, reason: str, detail: str) -> None:
        assert reason in REASONS, reason
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def _check_finite(msg: Message, path: str = "") -> None:
    for field, value in msg.ListFields():
        name = f"{path}{field.name}"
        if field.type in (field.TYPE_DOUBLE, field.TYPE_FLOAT):
            values = value if field.is_repeated else (value,)
            for v in values:
                if not math.isfinite(v):
                    raise BadMessage("non_finite", f"{name} is {v}")
        elif field.type == field.TYPE_MESSAGE:
            children = value if field.is_repeated else (value,)
            for child in children:
                _check_finite(child, f"{name}.")


def _range(name: str, v: float, lo: float, hi: float) -> None:
    if not lo <= v <= hi:
        raise BadMessage("out_of_range", f"{name}={v} not in [{lo}, {hi}]")


def _check_ranges(msg: Message) -> None:
    if isinstance(msg, tod_pb2.ControlCommand):
        _range("steering_wheel_deg", msg.steering_wheel_deg, -720.0, 720.0)
        _range("accelerator_pct", msg.accelerator_pct, 0.0, 100.0)
        _range("brake_pct", msg.brake_pct, 0.0, 100.0)
    elif isinstance(msg, tod_pb2.Telemetry):
        _range("battery_soc", msg.battery_soc, 0.0, 1.0)
        _range("latitude_deg", msg.latitude_deg, -90.0, 90.0)
        _range("longitude_deg", msg.longitude_deg, -180.0, 180.0)
        _range("velocity_mps", msg.velocity_mps, -100.0, 100.0)
        if len(msg.motors) > 8 or len(msg.wheel_speed_radps) > 8 or len(msg.faults) > 32:
            raise BadMessage("out_of_range", "too many motors, wheels or faults")
    elif isinstance(msg, tod_pb2.ContextEvent):
        _range("radius_m", msg.radius_m, 0.0, 50_000.0)
        if len(msg.closed_edges) > 256:
            raise BadMessage("out_of_range", "too many closed edges")


def decode(
    cls: type[M],
    payload: bytes,
    *,
    key_vehicle: str | None = None,
    max_bytes: int | None = None,
) -> M:
    """Parse and validate ``payload`` as ``cls``.

    ``key_vehicle`` is the vehicle chunk of the key the sample arrived on (already
    validated by the caller or None); the header's vehicle id must equal it.
    """
    limit = max_bytes if max_bytes is not None else (
        MAX_MISSION_BYTES if cls is tod_pb2.Mission else MAX_PAYLOAD_BYTES
    )
    if len(payload) > limit:
        raise BadMessage("oversized", f"{len(payload)} bytes > {limit}")
    msg = cls()
    try:
        msg.ParseFromString(payload)
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise BadMessage("malformed", f"not a {cls.__name__}: {exc}") from None
    header = getattr(msg, "header", None)
    if header is not None:
        if header.schema_version != SCHEMA_VERSION:
            raise BadMessage("schema_version", f"schema_version={header.schema_version}")
        if not valid_vehicle_id(header.vehicle_id):
            raise BadMessage("bad_vehicle_id", "header.vehicle_id invalid")
        if key_vehicle is not None and header.vehicle_id != key_vehicle:
            raise BadMessage("key_mismatch", "header.vehicle_id differs from the key")
    _check_finite(msg)
    _check_ranges(msg)
    return msg


def header(vehicle_id: str, seq: int, t_sim: float, t_wall_ns: int | None = None) -> tod_pb2.Header:
    """A filled header (``t_wall_ns`` defaults to now)."""
    return tod_pb2.Header(
        schema_version=SCHEMA_VERSION,
        vehicle_id=vehicle_id,
        seq=seq,
        t_sim=t_sim,
        t_wall_ns=time.time_ns() if t_wall_ns is None else t_wall_ns,
    )
