"""Adapter from the physics core's arrays to the Telemetry wire message."""

from __future__ import annotations

import math

from tod_common.geo import GeoOrigin
from tod_proto import codec, tod_pb2
from tod_vehicle_sim.physics import Signals

CONFIG_ENUM = {
    "ev1": tod_pb2.DRIVETRAIN_CONFIG_EV1,
    "ev2": tod_pb2.DRIVETRAIN_CONFIG_EV2,
    "ev4": tod_pb2.DRIVETRAIN_CONFIG_EV4,
}

#: Motor slot -> position, per configuration (see tod_vehicle_sim.params).
MOTOR_POSITIONS = {
    "ev1": (tod_pb2.MOTOR_POSITION_REAR,),
    "ev2": (tod_pb2.MOTOR_POSITION_FRONT, tod_pb2.MOTOR_POSITION_REAR),
    "ev4": (
        tod_pb2.MOTOR_POSITION_FRONT_LEFT,
        tod_pb2.MOTOR_POSITION_FRONT_RIGHT,
        tod_pb2.MOTOR_POSITION_REAR_LEFT,
        tod_pb2.MOTOR_POSITION_REAR_RIGHT,
    ),
}


def build_telemetry(
    sig: Signals,
    i: int,
    *,
    vehicle_id: str,
    config: str,
    seq: int,
    t_sim: float,
    origin: GeoOrigin,
    echo: tod_pb2.CommandEcho | None,
    commands_received: int,
    faults: list[str],
    commands_rejected_auth: int = 0,
) -> tod_pb2.Telemetry:
    lon, lat = origin.to_lonlat(float(sig.x[i]), float(sig.y[i]))
    msg = tod_pb2.Telemetry(
        header=codec.header(vehicle_id, seq, t_sim),
        config=CONFIG_ENUM[config],
        battery_soc=min(1.0, max(0.0, float(sig.soc[i]))),
        battery_voltage_v=float(sig.battery_voltage_v[i]),
        battery_current_a=float(sig.battery_current_a[i]),
        velocity_mps=float(sig.vx_mps[i]),
        ax_mps2=float(sig.ax[i]),
        ay_mps2=float(sig.ay[i]),
        az_mps2=float(sig.az[i]),
        yaw_rate_radps=float(sig.yaw_rate[i]),
        roll_rad=float(sig.roll[i]),
        pitch_rad=float(sig.pitch[i]),
        heading_rad=math.remainder(float(sig.heading[i]), 2.0 * math.pi),
        steering_wheel_deg=float(sig.sw_deg_executed[i]),
        accelerator_pct=float(sig.accel_pct[i]),
        brake_pct=float(sig.brake_pct[i]),
        wheel_speed_radps=[float(w) for w in sig.wheel_speed_radps[i]],
        latitude_deg=lat,
        longitude_deg=lon,
        health=tod_pb2.HEALTH_STATUS_DEGRADED if faults else tod_pb2.HEALTH_STATUS_OK,
        faults=faults,
        commands_received=commands_received,
        commands_rejected_auth=commands_rejected_auth,
    )
    for slot, position in enumerate(MOTOR_POSITIONS[config]):
        msg.motors.add(
            position=position,
            speed_rpm=float(sig.motor_speed_rpm[i, slot]),
            torque_nm=float(sig.motor_torque_nm[i, slot]),
            power_w=float(sig.motor_power_w[i, slot]),
        )
    if echo is not None:
        msg.echo.CopyFrom(echo)
    return msg
