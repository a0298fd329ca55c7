"""The core's input events (tod_detector.events): every field of the wire message, unchanged, read once at the edge."""

from __future__ import annotations

import math
from typing import Any

import pytest
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message

from tod_detector import events
from tod_detector.core import DetectorCore
from tod_proto import codec, tod_pb2

#: Wire fields an event leaves out: the authenticator (the shell verified and consumed it) and what the core never
#: reads (a context event's closed grid edges).
LEFT_OUT = {"auth", "closed_edges"}


def _fill(msg: Message, k: int = 1) -> None:
    """A distinct non-default value in every field (sub-messages recursively, two elements per repeated field)."""
    for f in msg.DESCRIPTOR.fields:
        if f.name in LEFT_OUT:
            continue
        k += 1
        if f.type == FieldDescriptor.TYPE_MESSAGE:
            if f.is_repeated:
                for j in range(2):
                    _fill(getattr(msg, f.name).add(), 10 * k + j)
            else:
                _fill(getattr(msg, f.name), 10 * k)
            continue
        if f.type == FieldDescriptor.TYPE_ENUM:
            value: Any = f.enum_type.values[-1].number
        elif f.type == FieldDescriptor.TYPE_STRING:
            value = f"s{k}"
        elif f.type == FieldDescriptor.TYPE_BOOL:
            value = True
        elif f.type in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT):
            value = k + 0.25
        else:
            value = k
        if f.is_repeated:
            getattr(msg, f.name).extend([value, value])
        else:
            setattr(msg, f.name, value)


def _same(event: Any, msg: Message, path: str = "") -> None:
    """``event`` holds each of ``msg``'s fields (but :data:`LEFT_OUT` and the header's schema version) under its
    name with the same value."""
    skip = LEFT_OUT | ({"schema_version"} if path.endswith("header.") else set())
    wire = {f.name for f in msg.DESCRIPTOR.fields} - skip
    for name in wire:
        f = msg.DESCRIPTOR.fields_by_name[name]
        got, want = getattr(event, name), getattr(msg, name)
        if f.type == FieldDescriptor.TYPE_MESSAGE and f.is_repeated:
            assert isinstance(got, tuple) and len(got) == len(want), path + name
            for g, w in zip(got, want, strict=True):
                _same(g, w, f"{path}{name}[].")
        elif f.type == FieldDescriptor.TYPE_MESSAGE:
            _same(got, want, f"{path}{name}.")
        elif f.is_repeated:
            assert got == tuple(want) and isinstance(got, tuple), path + name
        else:
            assert got == want and type(got) is type(want if f.type != FieldDescriptor.TYPE_ENUM else 0), path + name


@pytest.mark.parametrize(("cls", "convert"), [(tod_pb2.Telemetry, events.telemetry),
                                              (tod_pb2.ControlCommand, events.command),
                                              (tod_pb2.ContextEvent, events.context)])
def test_an_event_holds_every_field_of_its_message_unchanged(cls: type[Message], convert: Any) -> None:
    msg = cls()
    _fill(msg)
    _same(convert(msg), msg)


def test_an_absent_echo_is_none_and_repeated_fields_may_be_empty() -> None:
    msg = tod_pb2.Telemetry(header=codec.header("van-1", 3, 0.3))
    ev = events.telemetry(msg)
    assert ev.echo is None and ev.motors == () and ev.faults == () and ev.wheel_speed_radps == ()
    msg.echo.seq = 0  # present with default values: a sub-message that is set
    echo = events.telemetry(msg).echo
    assert echo is not None
    assert (echo.seq, echo.steering_wheel_deg, echo.accelerator_pct, echo.brake_pct) == (0, 0.0, 0.0, 0.0)


def test_values_are_carried_bit_for_bit_non_finite_ones_included() -> None:
    """The codec rejects non-finite values before the hand-over; the conversion itself never changes one."""
    values = (math.nextafter(1.0, 2.0), -0.0, 5e-324, math.inf, 1e300)
    for v in values:
        ev = events.telemetry(tod_pb2.Telemetry(header=codec.header("van-1", 1, 0.1), yaw_rate_radps=v))
        assert math.copysign(1.0, ev.yaw_rate_radps) == math.copysign(1.0, v) and ev.yaw_rate_radps == v
    nan = events.telemetry(tod_pb2.Telemetry(header=codec.header("van-1", 1, 0.1), ay_mps2=math.nan))
    assert math.isnan(nan.ay_mps2)


def test_the_core_reads_the_events_fields() -> None:
    msg = tod_pb2.Telemetry(header=codec.header("van-1", 1, 0.1), velocity_mps=3.0, heading_rad=0.5,
                            health=tod_pb2.HEALTH_STATUS_DEGRADED, config=tod_pb2.DRIVETRAIN_CONFIG_EV2,
                            faults=["motor_overtemp"])
    core = DetectorCore()
    core.on_telemetry("van-1", events.telemetry(msg), 0.0)
    last = core.tracks["van-1"].last
    assert last is not None
    assert (last.t_sim, last.speed_mps, last.heading_rad, last.health, last.config, last.faults) == (
        0.1, 3.0, 0.5, "degraded", "ev2", ["motor_overtemp"])
