"""Adapter from the physics core's arrays to the Telemetry wire message.

:func:`build_fleet_telemetry` builds a whole tick's messages (what the step loop uses);
:func:`build_telemetry` is the one-vehicle reference it equals bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from tod_common.geo import EARTH_RADIUS_M, GeoOrigin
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


@dataclass(frozen=True, slots=True)
class Row:
    """What one vehicle's telemetry needs beyond the physics signals (its slot's bookkeeping)."""

    vehicle_id: str
    config: str
    seq: int
    t_sim: float
    origin: GeoOrigin
    echo: tod_pb2.CommandEcho | None
    commands_received: int
    faults: list[str]
    commands_rejected_auth: int = 0


_DEG = 180.0 / math.pi  # CPython's math.degrees(x) is (180 / pi) * x: the same IEEE operations here


def lonlat(origins: Sequence[GeoOrigin], x: npt.NDArray[np.float64],
           y: npt.NDArray[np.float64]) -> tuple[list[float], list[float]]:
    """``GeoOrigin.to_lonlat`` of every vehicle at once, bit for bit the scalar formula."""
    lat0 = np.array([o.lat for o in origins])
    lon0 = np.array([o.lon for o in origins])
    k = np.array([EARTH_RADIUS_M * math.cos(math.radians(o.lat)) for o in origins])
    lat = lat0 + _DEG * (y / EARTH_RADIUS_M)
    lon = lon0 + _DEG * (x / k)
    return lon.tolist(), lat.tolist()


def build_fleet_telemetry(sig: Signals, rows: Sequence[Row]) -> list[tod_pb2.Telemetry]:
    """The Telemetry of every vehicle of one tick (``rows[i]`` is vehicle ``i`` of ``sig``).

    The same messages as :func:`build_telemetry` vehicle by vehicle (bit for bit: the lab's traces
    are unchanged), with the per-field work done once per array instead of once per vehicle: each
    signal is converted to Python floats in one ``tolist``, positions in one numpy expression.
    """
    n = len(rows)
    if n == 0:
        return []
    lon, lat = lonlat([r.origin for r in rows], sig.x[:n], sig.y[:n])
    soc = sig.soc[:n].tolist()
    volt, amp = sig.battery_voltage_v[:n].tolist(), sig.battery_current_a[:n].tolist()
    vx, ax, ay, az = (a[:n].tolist() for a in (sig.vx_mps, sig.ax, sig.ay, sig.az))
    yaw, roll, pitch, heading = (a[:n].tolist() for a in (sig.yaw_rate, sig.roll, sig.pitch, sig.heading))
    sw, acc, brk = (a[:n].tolist() for a in (sig.sw_deg_executed, sig.accel_pct, sig.brake_pct))
    wheels = sig.wheel_speed_radps[:n].tolist()
    m_speed, m_torque, m_power = (a[:n].tolist() for a in (sig.motor_speed_rpm, sig.motor_torque_nm,
                                                           sig.motor_power_w))
    two_pi = 2.0 * math.pi
    out = []
    for i, r in enumerate(rows):
        msg = tod_pb2.Telemetry(
            header=codec.header(r.vehicle_id, r.seq, r.t_sim),
            config=CONFIG_ENUM[r.config],
            battery_soc=min(1.0, max(0.0, soc[i])),
            battery_voltage_v=volt[i], battery_current_a=amp[i],
            velocity_mps=vx[i], ax_mps2=ax[i], ay_mps2=ay[i], az_mps2=az[i],
            yaw_rate_radps=yaw[i], roll_rad=roll[i], pitch_rad=pitch[i],
            heading_rad=math.remainder(heading[i], two_pi),
            steering_wheel_deg=sw[i], accelerator_pct=acc[i], brake_pct=brk[i],
            wheel_speed_radps=wheels[i],
            latitude_deg=lat[i], longitude_deg=lon[i],
            health=tod_pb2.HEALTH_STATUS_DEGRADED if r.faults else tod_pb2.HEALTH_STATUS_OK,
            faults=r.faults,
            commands_received=r.commands_received,
            commands_rejected_auth=r.commands_rejected_auth,
            motors=[tod_pb2.Motor(position=pos, speed_rpm=m_speed[i][slot], torque_nm=m_torque[i][slot],
                                  power_w=m_power[i][slot])
                    for slot, pos in enumerate(MOTOR_POSITIONS[r.config])],
            echo=r.echo,
        )
        out.append(msg)
    return out
