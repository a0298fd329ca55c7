"""Property tests of ``tod_proto.codec.decode`` (issue 11).

Whatever the bytes, ``decode`` returns a message or raises ``BadMessage`` with a
reason in ``REASONS``, nothing else; and what it returns is inside the
documented ranges (``RANGES``, ``MAX_COUNT``, ``MAX_STR``), finite, with a valid
header. Messages are built from the descriptors, so a field added to the
``.proto`` is fuzzed without touching this file.
"""

from __future__ import annotations

import math
from typing import Any

import pytest
from google.protobuf.descriptor import Descriptor, FieldDescriptor
from google.protobuf.message import Message
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tod_proto import SCHEMA_VERSION, codec, keys, tod_pb2

SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

#: Every message type on the wire (decoded by some service) plus the MITM's control twins.
KINDS: list[type[Message]] = [tod_pb2.ControlCommand, tod_pb2.Telemetry, tod_pb2.Mission, tod_pb2.ContextEvent,
                              tod_pb2.Alert, tod_pb2.AttackSpec, tod_pb2.AttackStatus]
HEADED = [k for k in KINDS if "header" in k.DESCRIPTOR.fields_by_name]
VID = "van-1"

INT_RANGES = {
    FieldDescriptor.TYPE_INT64: (-(2**63), 2**63 - 1), FieldDescriptor.TYPE_SINT64: (-(2**63), 2**63 - 1),
    FieldDescriptor.TYPE_SFIXED64: (-(2**63), 2**63 - 1), FieldDescriptor.TYPE_UINT64: (0, 2**64 - 1),
    FieldDescriptor.TYPE_FIXED64: (0, 2**64 - 1), FieldDescriptor.TYPE_INT32: (-(2**31), 2**31 - 1),
    FieldDescriptor.TYPE_SINT32: (-(2**31), 2**31 - 1), FieldDescriptor.TYPE_SFIXED32: (-(2**31), 2**31 - 1),
    FieldDescriptor.TYPE_ENUM: (-(2**31), 2**31 - 1), FieldDescriptor.TYPE_UINT32: (0, 2**32 - 1),
    FieldDescriptor.TYPE_FIXED32: (0, 2**32 - 1),
}
EXTREME_FLOATS = [0.0, -0.0, 5e-324, 1e-300, 1.0, -1.0, 1e200, -1e200, 1.7976931348623157e308,
                  -1.7976931348623157e308, math.inf, -math.inf, math.nan, 720.0, -720.0, 720.000001, 100.0,
                  100.000001, 1e9, 1e9 + 1.0, 50.0, math.pi, -math.pi, 2 * math.pi]
EXTREME_INTS = [0, 1, -1, 2**31 - 1, -(2**31), 2**32 - 1, 2**53, 2**63 - 1, -(2**63), 2**64 - 1,
                codec.T_WALL_NS_MAX, codec.T_WALL_NS_MAX + 1]
HOSTILE_IDS = [VID, VID, VID, "", "x" * 65, "../etc", "a/b", "*", "van 1", "vän", "van-2", "\x00"]


def _int(ftype: int) -> st.SearchStrategy[int]:
    lo, hi = INT_RANGES[ftype]
    return st.one_of(st.integers(lo, hi), st.sampled_from([v for v in EXTREME_INTS if lo <= v <= hi]),
                     st.integers(0, 1000))


def _float(ftype: int) -> st.SearchStrategy[float]:
    width = 32 if ftype == FieldDescriptor.TYPE_FLOAT else 64
    return st.one_of(st.floats(width=width), st.sampled_from(EXTREME_FLOATS if width == 64 else [0.0, 1.0, -1.0]),
                     st.floats(-1.0, 1.0, width=width), st.floats(-1000.0, 1000.0, width=width))


def _scalar(owner: str, f: FieldDescriptor, wild: bool) -> st.SearchStrategy[Any]:
    """A value for one field: ``wild`` = anything the wire type can carry, else a tame (mostly valid) one."""
    if (owner, f.name) == ("Header", "schema_version"):
        return st.sampled_from([SCHEMA_VERSION, 0, 2, 2**32 - 1]) if wild else st.just(SCHEMA_VERSION)
    if (owner, f.name) == ("Header", "vehicle_id"):
        return st.sampled_from(HOSTILE_IDS) if wild else st.just(VID)
    if f.type in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT):
        return _float(f.type) if wild else st.floats(0.0, 1.0, width=32)
    if f.type in INT_RANGES:
        return _int(f.type) if wild else st.integers(0, 1000)
    if f.type == FieldDescriptor.TYPE_BOOL:
        return st.booleans()
    if f.type == FieldDescriptor.TYPE_BYTES:
        return st.binary(max_size=64)
    if not wild:
        return st.text(max_size=20)
    return st.one_of(st.text(max_size=40), st.text(max_size=300), st.sampled_from(["", VID, "lt", "{}"]))


@st.composite
def messages(draw: st.DrawFn, desc: Descriptor, depth: int = 0) -> dict[str, Any]:
    """The fields of a random ``desc`` message: a random subset of its fields (the header's always), each
    tame or (one in eight) wild, sub-messages recursively."""
    out: dict[str, Any] = {}
    for f in desc.fields:
        if desc.name != "Header" and f.name != "header" and not draw(st.booleans()):
            continue
        if f.type == FieldDescriptor.TYPE_MESSAGE:
            assert f.message_type is not None
            if depth >= 3:
                continue
            sub = messages(f.message_type, depth + 1)
            out[f.name] = draw(st.lists(sub, max_size=10) if f.is_repeated else sub)
        else:
            scalar = _scalar(desc.name, f, wild=draw(st.integers(0, 7)) == 0)
            out[f.name] = draw(st.lists(scalar, max_size=40) if f.is_repeated else scalar)
    return out


def _build(cls: type[Message], fields: dict[str, Any]) -> Message:
    msg = cls()
    _fill(msg, fields)
    return msg


def _fill(msg: Message, fields: dict[str, Any]) -> None:
    for name, value in fields.items():
        f = msg.DESCRIPTOR.fields_by_name[name]
        target = getattr(msg, name)
        if f.type == FieldDescriptor.TYPE_MESSAGE:
            for v in (value if f.is_repeated else [value]):
                _fill(target.add() if f.is_repeated else target, v)
                if not f.is_repeated:
                    target.SetInParent()
        elif f.is_repeated:
            target.extend(value)
        else:
            setattr(msg, name, value)


def assert_in_contract(msg: Message, key_vehicle: str | None = VID) -> None:
    """Everything the codec promises about a message it returned (an independent walk of the public tables)."""
    header = getattr(msg, "header", None)
    if header is not None:
        assert header.schema_version == SCHEMA_VERSION
        assert keys.valid_vehicle_id(header.vehicle_id)
        assert key_vehicle is None or header.vehicle_id == key_vehicle
    _walk(msg)


def _walk(msg: Message) -> None:
    kind = msg.DESCRIPTOR.name
    ranges, counts, lengths = (codec.RANGES.get(kind, {}), codec.MAX_COUNT.get(kind, {}),
                               codec.MAX_STR.get(kind, {}))
    for f in msg.DESCRIPTOR.fields:  # unset fields too: their default must be valid as well
        value = getattr(msg, f.name)
        values = list(value) if f.is_repeated else [value]
        if f.name in counts:
            assert len(values) <= counts[f.name], (kind, f.name)
        if f.type == FieldDescriptor.TYPE_MESSAGE:
            for v in values:
                _walk(v)
            continue
        for v in values:
            if isinstance(v, float):
                assert math.isfinite(v), (kind, f.name, v)
            if f.name in ranges:
                lo, hi = ranges[f.name]
                assert lo <= v <= hi, (kind, f.name, v)
            if f.name in lengths:
                assert len(v) <= lengths[f.name], (kind, f.name)


def decode_ok(cls: type[Message], payload: bytes, key_vehicle: str | None = VID) -> Message | None:
    """The property: a message in the contract, or BadMessage with a bounded reason; anything else fails."""
    try:
        msg = codec.decode(cls, payload, key_vehicle=key_vehicle)
    except codec.BadMessage as exc:
        assert exc.reason in codec.REASONS
        return None
    assert type(msg) is cls
    assert_in_contract(msg, key_vehicle)
    return msg


@SETTINGS
@given(cls=st.sampled_from(KINDS), payload=st.binary(max_size=4096))
def test_arbitrary_bytes(cls: type[Message], payload: bytes) -> None:
    decode_ok(cls, payload)
    decode_ok(cls, payload, key_vehicle=None)


@SETTINGS
@given(cls=st.sampled_from(KINDS), data=st.data())
def test_structurally_random_messages(cls: type[Message], data: st.DataObject) -> None:
    msg = _build(cls, data.draw(messages(cls.DESCRIPTOR)))
    decode_ok(cls, msg.SerializeToString())


@SETTINGS
@given(cls=st.sampled_from(HEADED), data=st.data())
def test_a_message_decoded_as_another_type(cls: type[Message], data: st.DataObject) -> None:
    """Wrong types on keys: a valid-looking payload of one type arriving on another type's key."""
    other = data.draw(st.sampled_from(KINDS))
    payload = _build(other, data.draw(messages(other.DESCRIPTOR))).SerializeToString()
    decode_ok(cls, payload)


@SETTINGS
@given(data=st.data(), cls=st.sampled_from(HEADED))
def test_mutated_valid_messages(data: st.DataObject, cls: type[Message]) -> None:
    msg = cls()
    msg.header.CopyFrom(codec.header(VID, data.draw(st.integers(0, 2**63 - 1)), data.draw(st.floats(0.0, 1e9)),
                                     data.draw(st.integers(0, codec.T_WALL_NS_MAX))))
    payload = bytearray(msg.SerializeToString() + _build(cls, data.draw(messages(cls.DESCRIPTOR))).SerializeToString())
    for _ in range(data.draw(st.integers(0, 8))):  # bit flips
        if payload:
            i = data.draw(st.integers(0, len(payload) - 1))
            payload[i] ^= 1 << data.draw(st.integers(0, 7))
    cut = data.draw(st.integers(0, len(payload)))  # truncation
    decode_ok(cls, bytes(payload[:cut]))


def _in_range(lo: float, hi: float, integer: bool) -> st.SearchStrategy[Any]:
    if integer:
        return st.one_of(st.sampled_from([int(lo), int(hi), 0]), st.integers(int(lo), int(hi)))
    return st.one_of(st.sampled_from([lo, hi, 0.0]), st.floats(lo, hi))


@SETTINGS
@given(data=st.data())
def test_every_telemetry_inside_the_ranges_is_accepted(data: st.DataObject) -> None:
    """No false rejections: a message whose every field lies in the documented ranges decodes unchanged."""
    def fill(msg: Message) -> None:
        ranges = codec.RANGES.get(msg.DESCRIPTOR.name, {})
        for name, (lo, hi) in ranges.items():
            f = msg.DESCRIPTOR.fields_by_name[name]
            integer = f.type not in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT)
            if f.is_repeated:
                getattr(msg, name).extend(data.draw(st.lists(_in_range(lo, hi, integer), max_size=4)))
            else:
                setattr(msg, name, data.draw(_in_range(lo, hi, integer)))

    t = tod_pb2.Telemetry(header=codec.header(VID, 0, 0.0), faults=data.draw(st.lists(st.text(max_size=256),
                                                                                      max_size=32)))
    fill(t)
    fill(t.header)
    fill(t.echo)
    for _ in range(data.draw(st.integers(0, 8))):
        fill(t.motors.add())
    got = codec.decode(tod_pb2.Telemetry, t.SerializeToString(), key_vehicle=VID)
    assert got == t
    assert_in_contract(got)


@pytest.mark.parametrize("cls", KINDS, ids=[k.DESCRIPTOR.name for k in KINDS])
def test_the_defaults_are_inside_the_ranges(cls: type[Message]) -> None:
    msg = cls()
    if "header" in cls.DESCRIPTOR.fields_by_name:
        msg.header.CopyFrom(codec.header(VID, 0, 0.0, 0))  # type: ignore[attr-defined]
    got = codec.decode(cls, msg.SerializeToString(), key_vehicle=VID)
    assert_in_contract(got)


def test_the_issue_11_regressions_are_rejected_with_out_of_range() -> None:
    for field, value in (("yaw_rate_radps", 1e200), ("ax_mps2", 1.7e308), ("battery_voltage_v", -1.0)):
        t = tod_pb2.Telemetry(header=codec.header(VID, 1, 0.1), **{field: value})
        with pytest.raises(codec.BadMessage) as err:
            codec.decode(tod_pb2.Telemetry, t.SerializeToString(), key_vehicle=VID)
        assert err.value.reason == "out_of_range"
    t = tod_pb2.Telemetry(header=codec.header(VID, 1, 0.1, 2**63 - 1))
    with pytest.raises(codec.BadMessage) as err:
        codec.decode(tod_pb2.Telemetry, t.SerializeToString(), key_vehicle=VID)
    assert err.value.reason == "out_of_range"


# -- the compiled checker (codec._valid_fn) against the generic walk (codec._check, the reference) -------------

def _reference_decode(cls: type[Message], payload: bytes, key_vehicle: str | None = VID) -> tuple[str, str] | None:
    """What ``decode`` answered before the compiled checker: the same steps with the generic walk only."""
    limit = codec.MAX_MISSION_BYTES if cls is tod_pb2.Mission else codec.MAX_PAYLOAD_BYTES
    if len(payload) > limit:
        return ("oversized", f"{len(payload)} bytes > {limit}")
    try:
        msg = cls.FromString(payload)
    except Exception:
        return None  # malformed: decided before any check, the same code in both
    header = getattr(msg, "header", None)
    try:
        if header is not None:
            if header.schema_version != SCHEMA_VERSION:
                return ("schema_version", f"schema_version={header.schema_version}")
            if not keys.valid_vehicle_id(header.vehicle_id):
                return ("bad_vehicle_id", "header.vehicle_id invalid")
            if key_vehicle is not None and header.vehicle_id != key_vehicle:
                return ("key_mismatch", "header.vehicle_id differs from the key")
        codec._check(msg)
    except codec.BadMessage as exc:
        return (exc.reason, exc.detail)
    return ("ok", "")


def _same_verdict(cls: type[Message], msg: Message) -> None:
    ref_ok = True
    try:
        codec._check(msg)
    except codec.BadMessage:
        ref_ok = False
    assert codec._valid_fn(cls)(msg) is ref_ok, msg
    payload = msg.SerializeToString()
    want = _reference_decode(cls, payload)
    try:
        codec.decode(cls, payload, key_vehicle=VID)
        got: tuple[str, str] | None = ("ok", "")
    except codec.BadMessage as exc:
        got = None if exc.reason == "malformed" else (exc.reason, exc.detail)
    assert got == want, (got, want)


@SETTINGS
@given(cls=st.sampled_from(KINDS), data=st.data())
def test_the_compiled_checker_agrees_with_the_generic_walk(cls: type[Message], data: st.DataObject) -> None:
    """Same verdict, reason and detail (first offending field) for structurally random messages with wild values."""
    _same_verdict(cls, _build(cls, data.draw(messages(cls.DESCRIPTOR))))


def _leaf_paths(desc: Descriptor, depth: int = 0) -> list[tuple[FieldDescriptor, ...]]:
    out: list[tuple[FieldDescriptor, ...]] = []
    for f in desc.fields:
        if f.type == FieldDescriptor.TYPE_MESSAGE:
            assert f.message_type is not None
            if depth < 3:
                out += [(f, *rest) for rest in _leaf_paths(f.message_type, depth + 1)]
        else:
            out.append((f,))
    return out


def _edge_values(f: FieldDescriptor) -> list[Any]:
    owner = f.containing_type.name
    if f.type in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT):
        vals = list(EXTREME_FLOATS)
        lo_hi = codec.RANGES.get(owner, {}).get(f.name)
        if lo_hi is not None:
            for b in lo_hi:
                vals += [b, math.nextafter(b, math.inf), math.nextafter(b, -math.inf)]
        if f.type == FieldDescriptor.TYPE_FLOAT:
            vals = [v for v in vals if not math.isfinite(v) or abs(v) < 3e38]
        return vals
    if f.type in INT_RANGES:
        lo, hi = INT_RANGES[f.type]
        vals = [v for v in EXTREME_INTS if lo <= v <= hi]
        lo_hi = codec.RANGES.get(owner, {}).get(f.name)
        if lo_hi is not None:
            vals += [int(b) + d for b in lo_hi for d in (-1, 0, 1) if lo <= int(b) + d <= hi]
        return vals
    if f.type == FieldDescriptor.TYPE_STRING:
        n = codec.MAX_STR.get(owner, {}).get(f.name, 300)
        return ["", "x" * n, "x" * (n + 1), "é" * n]
    return []


@pytest.mark.parametrize("cls", KINDS, ids=[k.DESCRIPTOR.name for k in KINDS])
def test_the_compiled_checker_agrees_on_every_field_at_its_edges(cls: type[Message]) -> None:
    """Every leaf field (nested too, singular and repeated) at its bounds, one step beyond, NaN, +-inf, huge ints
    and strings at and over their limit; repeated fields with :data:`COUNTS` elements."""
    for path in _leaf_paths(cls.DESCRIPTOR):
        for value in _edge_values(path[-1]):
            for count in (COUNTS if any(f.is_repeated for f in path) else (1,)):
                msg = cls()
                if "header" in cls.DESCRIPTOR.fields_by_name:
                    msg.header.CopyFrom(codec.header(VID, 1, 1.0, 1))  # type: ignore[attr-defined]
                _set_path(msg, path, value, count)
                _same_verdict(cls, msg)


#: Element counts of repeated fields: 1, 2 and at and one over every count limit.
COUNTS = sorted({1, 2, *(n + d for lim in codec.MAX_COUNT.values() for n in lim.values() for d in (0, 1))})


def _set_path(target: Any, path: tuple[FieldDescriptor, ...], value: Any, count: int) -> None:
    """``value`` at ``path``; every repeated field on the way gets ``count`` elements."""
    f = path[0]
    if len(path) == 1:
        if f.is_repeated:
            getattr(target, f.name).extend([value] * count)
        else:
            setattr(target, f.name, value)
    elif f.is_repeated:
        for _ in range(count):
            _set_path(getattr(target, f.name).add(), path[1:], value, count)
    else:
        sub = getattr(target, f.name)
        sub.SetInParent()
        _set_path(sub, path[1:], value, count)
