"""The vehicle step loop, shared by the vehicle-sim Zenoh shell and ``tod_lab.simulate``.

Pure apart from the noise generators it owns: commands go in (:meth:`StepLoop.command`),
every :meth:`StepLoop.tick` applies each vehicle's latest delivered command, steps the
plant (physics core + profile, :class:`~tod_vehicle_sim.plant.FleetPlant`) by one 100 ms
tick and returns the Telemetry messages to publish. No I/O, no clock (``t_wall_ns`` is
given, or the header's default "now").

Failsafe: a vehicle that has received at least one command and then receives none for
more than ``command_timeout_s`` of simulation time holds its steering, releases the
accelerator and brakes at ``FAILSAFE_BRAKE_PCT``; its telemetry reports health DEGRADED
with the fault ``command_timeout`` until commands arrive again. Before its first command
a vehicle stands still (pedals released) and reports OK.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tod_common.clock import SIM_DT
from tod_common.geo import GeoOrigin
from tod_proto import tod_pb2
from tod_vehicle_sim.params import Config
from tod_vehicle_sim.physics import Controls
from tod_vehicle_sim.plant import FleetPlant, VehicleDraw, World
from tod_vehicle_sim.telemetry import Row, build_fleet_telemetry

FAILSAFE_BRAKE_PCT = 30.0
COMMAND_TIMEOUT_FAULT = "command_timeout"


@dataclass
class VehicleSlot:
    vehicle_id: str
    config: Config
    origin: GeoOrigin
    draw: VehicleDraw
    t_sim: float = 0.0
    seq: int = 0
    commands_received: int = 0
    #: Commands refused because they failed authentication (reported in Telemetry.commands_rejected_auth).
    commands_rejected_auth: int = 0
    last_cmd: tod_pb2.ControlCommand | None = None
    last_cmd_t_sim: float = 0.0
    started: bool = False
    faults: list[str] = field(default_factory=list)


class StepLoop:
    def __init__(self, *, command_timeout_s: float, noise_rng: np.random.Generator,
                 world: World | None = None, dt: float = SIM_DT) -> None:
        if not command_timeout_s > 0.0:
            raise ValueError("command_timeout_s must be > 0")
        self.command_timeout_s = command_timeout_s
        self.dt = dt
        self.plant = FleetPlant(noise_rng, world)
        self.slots: list[VehicleSlot] = []
        self.failsafe_count = 0

    def join(self, vehicle_id: str, config: Config, origin: GeoOrigin, x: float, y: float, heading: float,
             draw: VehicleDraw) -> int:
        """Add a vehicle standing at (x, y, heading); returns its index."""
        i = self.plant.add(draw, x0=x, y0=y, psi0=heading)
        self.slots.append(VehicleSlot(vehicle_id, config, origin, draw))
        return i

    def command(self, i: int, cmd: tod_pb2.ControlCommand) -> bool:
        """Deliver a command to vehicle ``i``; False (ignored) if its seq is not newer than the last."""
        s = self.slots[i]
        if s.last_cmd is not None and cmd.header.seq <= s.last_cmd.header.seq:
            return False
        s.last_cmd = cmd
        s.last_cmd_t_sim = s.t_sim
        s.commands_received += 1
        return True

    def command_rejected(self, i: int) -> None:
        """A command for vehicle ``i`` failed authentication: not executed (as if it was lost), counted in its
        telemetry's ``commands_rejected_auth``."""
        self.slots[i].commands_rejected_auth += 1

    def controls(self) -> Controls:
        """What each vehicle executes this tick (its last command, or the failsafe)."""
        n = len(self.slots)
        sw, acc, brk = np.zeros(n), np.zeros(n), np.zeros(n)
        failsafe = 0
        for i, s in enumerate(self.slots):
            c = s.last_cmd
            timed_out = c is None or s.t_sim - s.last_cmd_t_sim > self.command_timeout_s
            if c is not None:
                sw[i] = c.steering_wheel_deg
            if timed_out and s.started:
                brk[i] = FAILSAFE_BRAKE_PCT
                s.faults = [COMMAND_TIMEOUT_FAULT]
                failsafe += 1
            else:
                s.faults = []
                if c is not None:
                    acc[i], brk[i] = c.accelerator_pct, c.brake_pct
            s.started = s.started or c is not None
        self.failsafe_count = failsafe
        return Controls(sw_deg=sw, accel_pct=acc, brake_pct=brk)

    def tick(self, controls: Controls | None = None, t_wall_ns: int | None = None) -> list[tod_pb2.Telemetry]:
        """One tick of every vehicle: the telemetry each publishes (index order).

        ``controls`` is what :meth:`controls` returns (computed here when None).
        """
        if not self.slots:
            return []
        sig = self.plant.step(self.controls() if controls is None else controls, self.dt)
        rows = []
        for s in self.slots:
            s.t_sim = round(s.t_sim + self.dt, 6)
            echo = None
            if s.last_cmd is not None:
                c = s.last_cmd
                echo = tod_pb2.CommandEcho(seq=c.header.seq, steering_wheel_deg=c.steering_wheel_deg,
                                           accelerator_pct=c.accelerator_pct, brake_pct=c.brake_pct)
            rows.append(Row(s.vehicle_id, s.config, s.seq, s.t_sim, s.origin, echo, s.commands_received,
                            s.faults, s.commands_rejected_auth))
            s.seq += 1
        out = build_fleet_telemetry(sig, rows)  # the whole tick's field packing at once
        if t_wall_ns is not None:
            for msg in out:
                msg.header.t_wall_ns = t_wall_ns
        return out
