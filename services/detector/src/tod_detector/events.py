"""The detector's input events: plain typed snapshots of the decoded wire messages (issue 9: decode at the edge).

The shell (:mod:`tod_detector.service`) decodes and verifies a sample as protobuf (the authenticator is checked
over the message's canonical encoding), then hands the core one of these instead: :func:`telemetry`,
:func:`command`, :func:`context`. The core (:mod:`tod_detector.core`, the physics stage, the features) never
touches a protobuf object: compiled (:mod:`tod_detector.native`), its reads of an event's fields are native
attribute loads instead of calls into the protobuf runtime, each field is read from the wire message once, here.

The field names are the wire's (``t.header.t_sim``, ``t.motors[0].speed_rpm``), so a reader of the proto reads
the core; an absent sub-message is ``None`` (``t.echo``), repeated fields are tuples, enums their wire numbers
(:data:`HEALTH`, :data:`CONFIG`, :data:`CONTEXT_KIND` name them). The values are the message's, unchanged: the
core's answers are the same bit for bit (the golden digest, ``tests/detector/test_core_golden.py``).
"""

from __future__ import annotations

from typing import Any, Final

from tod_proto import tod_pb2

#: Wire enum numbers -> the names the core uses.
HEALTH: Final[dict[int, str]] = {
    tod_pb2.HEALTH_STATUS_OK: "ok",
    tod_pb2.HEALTH_STATUS_DEGRADED: "degraded",
    tod_pb2.HEALTH_STATUS_FAULT: "fault",
    tod_pb2.HEALTH_STATUS_UNSPECIFIED: "unknown",
}
CONFIG: Final[dict[int, str]] = {
    tod_pb2.DRIVETRAIN_CONFIG_EV1: "ev1",
    tod_pb2.DRIVETRAIN_CONFIG_EV2: "ev2",
    tod_pb2.DRIVETRAIN_CONFIG_EV4: "ev4",
}
CONFIG_UNSPECIFIED: Final = int(tod_pb2.DRIVETRAIN_CONFIG_UNSPECIFIED)
CONTEXT_KIND: Final[dict[int, str]] = {
    tod_pb2.CONTEXT_KIND_ROAD_CLOSURE: "road_closure",
    tod_pb2.CONTEXT_KIND_DETOUR: "detour",
    tod_pb2.CONTEXT_KIND_EMERGENCY_VEHICLE: "emergency_vehicle",
    tod_pb2.CONTEXT_KIND_WEATHER: "weather",
}


class Header:
    """A wire ``Header``'s fields but its schema version (the codec checked it)."""

    __slots__ = ("seq", "t_sim", "t_wall_ns", "vehicle_id")

    def __init__(self, vehicle_id: str, seq: int, t_sim: float, t_wall_ns: int) -> None:
        self.vehicle_id: Final = vehicle_id
        self.seq: Final = seq
        self.t_sim: Final = t_sim
        self.t_wall_ns: Final = t_wall_ns


class Motor:
    """One ``Motor`` of a telemetry sample."""

    __slots__ = ("position", "power_w", "speed_rpm", "torque_nm")

    def __init__(self, position: int, speed_rpm: float, torque_nm: float, power_w: float) -> None:
        self.position: Final = position
        self.speed_rpm: Final = speed_rpm
        self.torque_nm: Final = torque_nm
        self.power_w: Final = power_w


class CommandEcho:
    """The command the vehicle executed, as its telemetry echoes it."""

    __slots__ = ("accelerator_pct", "brake_pct", "seq", "steering_wheel_deg")

    def __init__(self, seq: int, steering_wheel_deg: float, accelerator_pct: float, brake_pct: float) -> None:
        self.seq: Final = seq
        self.steering_wheel_deg: Final = steering_wheel_deg
        self.accelerator_pct: Final = accelerator_pct
        self.brake_pct: Final = brake_pct


class Telemetry:
    """A telemetry sample: every field of ``tod.v1.Telemetry`` but the authenticator."""

    __slots__ = (
        "accelerator_pct",
        "ax_mps2",
        "ay_mps2",
        "az_mps2",
        "battery_current_a",
        "battery_soc",
        "battery_voltage_v",
        "brake_pct",
        "commands_received",
        "commands_rejected_auth",
        "config",
        "echo",
        "faults",
        "header",
        "heading_rad",
        "health",
        "latitude_deg",
        "longitude_deg",
        "motors",
        "pitch_rad",
        "roll_rad",
        "steering_wheel_deg",
        "velocity_mps",
        "wheel_speed_radps",
        "yaw_rate_radps",
    )

    def __init__(
        self,
        header: Header,
        config: int,
        battery_soc: float,
        battery_voltage_v: float,
        battery_current_a: float,
        velocity_mps: float,
        ax_mps2: float,
        ay_mps2: float,
        az_mps2: float,
        yaw_rate_radps: float,
        roll_rad: float,
        pitch_rad: float,
        heading_rad: float,
        steering_wheel_deg: float,
        accelerator_pct: float,
        brake_pct: float,
        motors: tuple[Motor, ...],
        wheel_speed_radps: tuple[float, ...],
        latitude_deg: float,
        longitude_deg: float,
        health: int,
        faults: tuple[str, ...],
        echo: CommandEcho | None,
        commands_received: int,
        commands_rejected_auth: int,
    ) -> None:
        self.header: Final = header
        self.config: Final = config
        self.battery_soc: Final = battery_soc
        self.battery_voltage_v: Final = battery_voltage_v
        self.battery_current_a: Final = battery_current_a
        self.velocity_mps: Final = velocity_mps
        self.ax_mps2: Final = ax_mps2
        self.ay_mps2: Final = ay_mps2
        self.az_mps2: Final = az_mps2
        self.yaw_rate_radps: Final = yaw_rate_radps
        self.roll_rad: Final = roll_rad
        self.pitch_rad: Final = pitch_rad
        self.heading_rad: Final = heading_rad
        self.steering_wheel_deg: Final = steering_wheel_deg
        self.accelerator_pct: Final = accelerator_pct
        self.brake_pct: Final = brake_pct
        self.motors: Final = motors
        self.wheel_speed_radps: Final = wheel_speed_radps
        self.latitude_deg: Final = latitude_deg
        self.longitude_deg: Final = longitude_deg
        self.health: Final = health
        self.faults: Final = faults
        self.echo: Final = echo
        self.commands_received: Final = commands_received
        self.commands_rejected_auth: Final = commands_rejected_auth


class Command:
    """An operator command as sent: ``tod.v1.ControlCommand`` but the authenticator."""

    __slots__ = ("accelerator_pct", "brake_pct", "header", "steering_wheel_deg")

    def __init__(self, header: Header, steering_wheel_deg: float, accelerator_pct: float, brake_pct: float) -> None:
        self.header: Final = header
        self.steering_wheel_deg: Final = steering_wheel_deg
        self.accelerator_pct: Final = accelerator_pct
        self.brake_pct: Final = brake_pct


class ContextEvent:
    """A context event: ``tod.v1.ContextEvent`` but the authenticator and the closed grid edges."""

    __slots__ = (
        "active",
        "description",
        "event_id",
        "header",
        "intersection_id",
        "kind",
        "latitude_deg",
        "longitude_deg",
        "radius_m",
        "t_end",
        "t_start",
    )

    def __init__(
        self,
        header: Header,
        event_id: str,
        kind: int,
        intersection_id: str,
        latitude_deg: float,
        longitude_deg: float,
        radius_m: float,
        t_start: float,
        t_end: float,
        active: bool,
        description: str,
    ) -> None:
        self.header: Final = header
        self.event_id: Final = event_id
        self.kind: Final = kind
        self.intersection_id: Final = intersection_id
        self.latitude_deg: Final = latitude_deg
        self.longitude_deg: Final = longitude_deg
        self.radius_m: Final = radius_m
        self.t_start: Final = t_start
        self.t_end: Final = t_end
        self.active: Final = active
        self.description: Final = description


# The conversions read each field once and pass the protobuf runtime's values on as they are (a double is a float,
# an integer or enum an int, a string a str); compiled, each assignment to a typed attribute checks the type.
def header(h: Any) -> Header:
    """A wire ``Header``'s fields but its schema version (the codec checked it)."""
    return Header(h.vehicle_id, h.seq, h.t_sim, h.t_wall_ns)


def telemetry(msg: tod_pb2.Telemetry) -> Telemetry:
    """The event of a decoded ``Telemetry`` (every field but the authenticator, which the shell consumed)."""
    m: Any = msg
    e = m.echo if m.HasField("echo") else None
    return Telemetry(
        header(m.header), m.config, m.battery_soc, m.battery_voltage_v, m.battery_current_a, m.velocity_mps,
        m.ax_mps2, m.ay_mps2, m.az_mps2, m.yaw_rate_radps, m.roll_rad, m.pitch_rad, m.heading_rad,
        m.steering_wheel_deg, m.accelerator_pct, m.brake_pct,
        tuple([Motor(x.position, x.speed_rpm, x.torque_nm, x.power_w) for x in m.motors]),
        tuple(m.wheel_speed_radps), m.latitude_deg, m.longitude_deg, m.health, tuple(m.faults),
        None if e is None else CommandEcho(e.seq, e.steering_wheel_deg, e.accelerator_pct, e.brake_pct),
        m.commands_received, m.commands_rejected_auth)


def command(msg: tod_pb2.ControlCommand) -> Command:
    """The event of a decoded ``ControlCommand``."""
    m: Any = msg
    return Command(header(m.header), m.steering_wheel_deg, m.accelerator_pct, m.brake_pct)


def context(msg: tod_pb2.ContextEvent) -> ContextEvent:
    """The event of a decoded ``ContextEvent``."""
    m: Any = msg
    return ContextEvent(header(m.header), m.event_id, m.kind, m.intersection_id, m.latitude_deg, m.longitude_deg,
                        m.radius_m, m.t_start, m.t_end, m.active, m.description)
