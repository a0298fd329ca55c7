"""Validating decoder for every message on the wire.

``decode(kind, payload, key_vehicle=...)`` returns the message or raises
:class:`BadMessage` whose ``reason`` is one of the bounded label values in
:data:`REASONS` (services count rejections by reason, never by vehicle).

Every numeric field of every message has a bounded physical range
(:data:`RANGES`): generous for real delivery vans, but finite, so that whatever
a receiver computes from a decoded message (squares, products, float32 casts,
datetimes, SQLite integers) cannot overflow. Repeated fields and strings have
bounded lengths (:data:`MAX_COUNT`, :data:`MAX_STR`). A value outside is
rejected as ``out_of_range``; NaN and infinities as ``non_finite``.

Cost: the checks run as a predicate compiled per message type from its descriptor
(straight-line field reads and comparisons with constants, ~3 us for a telemetry sample
against ~11 us for the generic recursive walk :func:`_check`); only a message the predicate
finds invalid is walked by :func:`_check`, which names the first offending field, so the
reasons and details are the walk's (the two agree on every message: property tests).
"""

from __future__ import annotations

import keyword
import math
import time
from collections.abc import Callable
from typing import Any, Final, TypeVar, cast

from google.protobuf.descriptor import Descriptor, FieldDescriptor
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

#: Largest simulation time accepted (s): ~31.7 years of continuous operation.
T_SIM_MAX: Final = 1e9
#: Largest wall-clock time accepted (ns since the Unix epoch): 2200-01-01T00:00:00Z
#: (every datetime, an int64 of nanoseconds and SQLite's INTEGER hold it).
T_WALL_NS_MAX: Final = 7_258_118_400 * 1_000_000_000
#: Largest sequence number / counter accepted (fits a signed 64-bit integer).
SEQ_MAX: Final = 2**63 - 1
STEERING_MAX_DEG: Final = 720.0

_PCT = (0.0, 100.0)
_SW = (-STEERING_MAX_DEG, STEERING_MAX_DEG)
_T_SIM = (0.0, T_SIM_MAX)
_SEQ = (0, SEQ_MAX)
_LAT = (-90.0, 90.0)
_LON = (-180.0, 180.0)
_ANGLE = (-math.pi, math.pi)

#: Accepted range of every numeric field, by message type then field name (inclusive; 0 is always inside).
RANGES: Final[dict[str, dict[str, tuple[float, float]]]] = {
    "Header": {"seq": _SEQ, "t_sim": _T_SIM, "t_wall_ns": (0, T_WALL_NS_MAX)},
    "ControlCommand": {"steering_wheel_deg": _SW, "accelerator_pct": _PCT, "brake_pct": _PCT},
    "Telemetry": {
        "battery_soc": (0.0, 1.0),
        "battery_voltage_v": (0.0, 2000.0),
        "battery_current_a": (-5000.0, 5000.0),
        "velocity_mps": (-100.0, 100.0),
        "ax_mps2": (-500.0, 500.0),
        "ay_mps2": (-500.0, 500.0),
        "az_mps2": (-500.0, 500.0),
        "yaw_rate_radps": (-50.0, 50.0),
        "roll_rad": _ANGLE,
        "pitch_rad": _ANGLE,
        "heading_rad": (-2.0 * math.pi, 2.0 * math.pi),
        "steering_wheel_deg": _SW,
        "accelerator_pct": _PCT,
        "brake_pct": _PCT,
        "wheel_speed_radps": (-1000.0, 1000.0),
        "latitude_deg": _LAT,
        "longitude_deg": _LON,
        "commands_received": _SEQ,
        "commands_rejected_auth": _SEQ,
    },
    "Motor": {"speed_rpm": (-50_000.0, 50_000.0), "torque_nm": (-20_000.0, 20_000.0),
              "power_w": (-2e6, 2e6)},
    "CommandEcho": {"seq": _SEQ, "steering_wheel_deg": _SW, "accelerator_pct": _PCT, "brake_pct": _PCT},
    "ContextEvent": {"latitude_deg": _LAT, "longitude_deg": _LON, "radius_m": (0.0, 50_000.0),
                     "t_start": _T_SIM, "t_end": _T_SIM},
    "Alert": {"starts_at_sim": _T_SIM, "ends_at_sim": _T_SIM, "starts_at_wall_ns": (0, T_WALL_NS_MAX),
              "ends_at_wall_ns": (0, T_WALL_NS_MAX), "latitude_deg": _LAT, "longitude_deg": _LON},
}
#: Most elements a repeated field may carry, by message type then field name.
MAX_COUNT: Final[dict[str, dict[str, int]]] = {
    "Telemetry": {"motors": 8, "wheel_speed_radps": 8, "faults": 32},
    "ContextEvent": {"closed_edges": 256},
}
#: Longest string (characters) of the bounded string fields (others are bounded by the payload size).
MAX_STR: Final[dict[str, dict[str, int]]] = {
    "Telemetry": {"faults": 256},
    "GridEdge": {"from_node": 64, "to_node": 64},
    "ContextEvent": {"event_id": 256, "intersection_id": 256},
    "Authenticator": {"key_id": 64, "alg": 32},
}

M = TypeVar("M", bound=Message)

_FLOATS = (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT)


class BadMessage(ValueError):
    """A payload that must be rejected; ``reason`` is a bounded metric label."""

    def __init__(self, reason: str, detail: str) -> None:
        assert reason in REASONS, reason
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


_MSG, _STR, _FLOAT, _INT = range(4)
#: Per field: (kind, repeated, (lo, hi) or None, max count or None, max string length or None), built lazily.
_Plan = tuple[int, bool, tuple[float, float] | None, int | None, int | None]
_PLANS: dict[FieldDescriptor, _Plan] = {}


def _plan(field: FieldDescriptor) -> _Plan:
    plan = _PLANS.get(field)
    if plan is None:
        owner = field.containing_type.name if field.containing_type is not None else ""
        name = field.name
        ft = field.type
        kind = (_MSG if ft == FieldDescriptor.TYPE_MESSAGE else _STR if ft == FieldDescriptor.TYPE_STRING
                else _FLOAT if ft in _FLOATS else _INT)
        plan = _PLANS[field] = (kind, field.is_repeated, RANGES.get(owner, {}).get(name),
                                MAX_COUNT.get(owner, {}).get(name), MAX_STR.get(owner, {}).get(name))
    return plan


def _check(msg: Message, path: str = "") -> None:
    """Finite numbers, ranges, counts and string lengths, recursively (the first offending field wins)."""
    for field, value in msg.ListFields():
        kind, repeated, bounds, max_count, max_str = _PLANS.get(field) or _plan(field)
        values = value if repeated else (value,)
        if max_count is not None and len(values) > max_count:
            raise BadMessage("out_of_range", f"{path}{field.name} has {len(values)} elements > {max_count}")
        if kind == _MSG:
            for child in values:
                _check(child, f"{path}{field.name}.")
        elif kind == _STR:
            if max_str is not None and any(len(s) > max_str for s in values):
                raise BadMessage("out_of_range", f"{path}{field.name} longer than {max_str} characters")
        else:
            if kind == _FLOAT:
                for v in values:
                    if not math.isfinite(v):
                        raise BadMessage("non_finite", f"{path}{field.name} is {v}")
            if bounds is not None:
                lo, hi = bounds
                for v in values:
                    if not lo <= v <= hi:
                        raise BadMessage("out_of_range", f"{path}{field.name}={v:.6g} not in [{lo:.6g}, {hi:.6g}]")


#: Per message class: a predicate compiled from its descriptor, True iff :func:`_check` raises nothing.
_VALID: dict[type[Message], Callable[[Message], bool]] = {}


def _valid_fn(cls: type[Message]) -> Callable[[Message], bool]:
    fn = _VALID.get(cls)
    if fn is None:
        fn = _VALID[cls] = _compile(cast(Descriptor, cls.DESCRIPTOR))
    return fn


def _compile(desc: Descriptor) -> Callable[[Message], bool]:
    """The validity predicate of ``desc``'s messages as straight-line Python: every field with a constraint
    (:data:`RANGES`, :data:`MAX_COUNT`, :data:`MAX_STR`, floats' finiteness, sub-messages that have one) read
    once and compared with constants; fields without one are never read. :func:`decode` lets :func:`_check`
    have the last word on a message the predicate finds invalid, so the reasons and details stay the generic
    walk's (first offending field first); the two agree on every message (a property test pins it)."""
    src: list[str] = []
    names: dict[Descriptor, str | None] = {}
    busy: set[Descriptor] = set()

    def emit(d: Descriptor) -> str | None:  # the function's name, None when no field of d can fail
        if d in names:
            return names[d]
        if d in busy or d.GetOptions().map_entry:
            raise _Generic  # recursive types and maps are left to the generic walk
        busy.add(d)
        body: list[str] = []
        scalars: list[str] = []
        for f in sorted(d.fields, key=lambda f: f.number):
            kind, repeated, bounds, max_count, max_str = _plan(f)
            if not f.name.isidentifier() or keyword.iskeyword(f.name):
                raise _Generic
            attr = f"m.{f.name}"
            if kind == _MSG:
                assert f.message_type is not None
                sub = emit(f.message_type)
                test = f"{sub}(x)" if sub is not None else None
            else:
                test = _value_test(kind, bounds, max_str)
            if repeated:
                if max_count is None and test is None:
                    continue
                body.append(f"    v = {attr}")
                if max_count is not None:
                    body.append(f"    if len(v) > {max_count}: return False")
                if test is not None:
                    body += ["    for x in v:", f"        if not ({test}): return False"]
            elif test is not None and kind == _MSG:  # a sub-message the generic walk sees only when present
                body += [f"    if m.HasField({f.name!r}):", f"        x = {attr}",
                         f"        if not ({test}): return False"]
            elif test is not None:
                scalars.append(f"({_value_test(kind, bounds, max_str, attr)})")
        if scalars:  # one condition for every singular scalar (each field read once)
            body.insert(0, "    if not (" + "\n            and ".join(scalars) + "): return False")
        busy.discard(d)
        name = "_ok_" + d.full_name.replace(".", "_") if body else None
        names[d] = name
        if body:
            src.append(f"def {name}(m):\n" + "\n".join(body) + "\n    return True\n")
        return name

    try:
        top = emit(desc)
    except _Generic:
        return _generic_valid
    if top is None:
        return _always_valid
    env: dict[str, Any] = {"_INF": math.inf}
    exec(compile("\n".join(src), f"<tod_proto.codec checker of {desc.full_name}>", "exec"), env)
    fn: Callable[[Message], bool] = env[top]
    return fn


class _Generic(Exception):
    """A type the compiler leaves to the generic walk (maps, recursive types, odd names, infinite bounds)."""


def _value_test(kind: int, bounds: tuple[float, float] | None, max_str: int | None, x: str = "x") -> str | None:
    """The Python condition the scalar expression ``x`` (evaluated once) must meet (None: it always does)."""
    if kind == _STR:
        return f"len({x}) <= {max_str}" if max_str is not None else None
    if bounds is not None and not all(math.isfinite(b) for b in bounds):
        raise _Generic
    if kind == _FLOAT:  # a finite range also rejects NaN (every comparison is False) and the infinities
        return f"{bounds[0]!r} <= {x} <= {bounds[1]!r}" if bounds is not None else f"-_INF < {x} < _INF"
    if kind == _INT and bounds is not None:
        return f"{bounds[0]!r} <= {x} <= {bounds[1]!r}"
    return None


def _always_valid(msg: Message) -> bool:
    return True


def _generic_valid(msg: Message) -> bool:
    try:
        _check(msg)
    except BadMessage:
        return False
    return True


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
    Raises :class:`BadMessage` (and nothing else) for any payload that is not valid.
    """
    limit = max_bytes if max_bytes is not None else (
        MAX_MISSION_BYTES if cls is tod_pb2.Mission else MAX_PAYLOAD_BYTES
    )
    if len(payload) > limit:
        raise BadMessage("oversized", f"{len(payload)} bytes > {limit}")
    msg = cls()
    try:
        msg.ParseFromString(payload)
    except (DecodeError, RuntimeError, ValueError, TypeError, RecursionError) as exc:
        raise BadMessage("malformed", f"not a {cls.__name__}: {exc}") from None
    header = getattr(msg, "header", None)
    if header is not None:
        if header.schema_version != SCHEMA_VERSION:
            raise BadMessage("schema_version", f"schema_version={header.schema_version}")
        if not valid_vehicle_id(header.vehicle_id):
            raise BadMessage("bad_vehicle_id", "header.vehicle_id invalid")
        if key_vehicle is not None and header.vehicle_id != key_vehicle:
            raise BadMessage("key_mismatch", "header.vehicle_id differs from the key")
    if not (_VALID.get(cls) or _valid_fn(cls))(msg):
        _check(msg)  # raises the first offending field's error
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
