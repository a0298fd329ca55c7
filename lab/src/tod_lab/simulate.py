"""One vehicle, its operator and the MITM relay in one process, tick by tick.

The loop is the live stack's, without the network: the vehicle is vehicle-sim's
own :class:`~tod_vehicle_sim.loop.StepLoop` (the same code as the live service,
failsafe included): every 100 ms of simulation time it applies the last
*delivered* command, steps the plant of its profile (``SimSpec.plant``; the
physics core plus what it does not model for ``spread``/``adverse``), adds sensor
noise and emits Telemetry; the MITM relay (its real :class:`Relay`, with
the attack model and stealth rewriting) delivers it; the operator's driver
reacts and sends a command, which the relay delivers. Messages are the real
protobuf bytes, so the detector can be fed exactly what it sees live.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from prometheus_client import CollectorRegistry

from tod_common.clock import SIM_DT
from tod_common.maneuver import Pose
from tod_mitm_proxy.attacks import AttackSpec
from tod_mitm_proxy.relay import AttackController, AttackView, Relay, RelayMetrics
from tod_operator_sim.context import RoadClosure
from tod_operator_sim.driver import Driver, DriverProfile, DriverStyle, Observation, check_driver_profile
from tod_operator_sim.mission import Mission, to_geojson
from tod_proto import codec, keys, tod_pb2
from tod_vehicle_sim.loop import StepLoop
from tod_vehicle_sim.params import Config
from tod_vehicle_sim.plant import PlantProfile, World, check_profile, draw_vehicle
from tod_vehicle_sim.service import start_pose

_quiet = logging.getLogger("tod.lab.relay")
_quiet.setLevel(logging.WARNING)


@dataclass(frozen=True)
class SimSpec:
    mission: Mission
    config: Config = "ev4"
    vehicle_id: str = "sim-1"
    driver_seed: int = 0
    noise_seed: int = 0
    attacks: tuple[AttackSpec, ...] = ()
    closures: tuple[RoadClosure, ...] = ()
    max_t_s: float = 900.0
    #: after the mission is completed, keep simulating this long (the vehicle stands still)
    tail_s: float = 0.5
    #: plant profile of the vehicle (tod_vehicle_sim.plant); "nominal" is the physics core as is
    plant: PlantProfile = "nominal"
    #: which van of the profile's fleet, and which world (road, weather); None: the noise seed
    plant_seed: int | None = None
    #: driver profile (tod_operator_sim.driver); "auto": "fixed" for a nominal plant, "drawn" otherwise
    driver_profile: DriverProfile | Literal["auto"] = "auto"
    #: vehicle-sim's command timeout (sim seconds) before its failsafe brakes
    command_timeout_s: float = 0.5
    #: link outages [t0, t1) (sim s): commands delivered by the MITM then never reach the vehicle
    link_outages: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        check_profile(self.plant)
        if self.driver_profile != "auto":
            check_driver_profile(self.driver_profile)

    @property
    def effective_plant_seed(self) -> int:
        return self.noise_seed if self.plant_seed is None else self.plant_seed

    @property
    def effective_driver_profile(self) -> DriverProfile:
        if self.driver_profile == "auto":
            return "fixed" if self.plant == "nominal" else "drawn"
        return self.driver_profile


@dataclass
class Trace:
    """Everything that crossed the (simulated) wire, in order, one entry per tick."""

    spec: SimSpec
    sent: list[tod_pb2.ControlCommand] = field(default_factory=list)  # cmd/operator
    delivered: list[tod_pb2.ControlCommand] = field(default_factory=list)  # cmd/vehicle
    telemetry: list[tod_pb2.Telemetry] = field(default_factory=list)  # telemetry as delivered
    attacked: list[bool] = field(default_factory=list)  # command modified by an attack (ground truth)
    lost: list[bool] = field(default_factory=list)  # delivered command lost on the link (SimSpec.link_outages)
    attacks: list[AttackView] = field(default_factory=list)
    completed: bool = False

    @property
    def t(self) -> np.ndarray:
        return np.array([m.header.t_sim for m in self.telemetry])

    def poses(self) -> list[Pose]:
        o = self.spec.mission.origin
        out = []
        for m in self.telemetry:
            x, y = o.to_xy(m.longitude_deg, m.latitude_deg)
            out.append(Pose(m.header.t_sim, x, y, m.heading_rad))
        return out


def simulate(spec: SimSpec, on_tick: Callable[[int, Trace], None] | None = None) -> Trace:
    """Run the closed loop until the mission is completed (plus ``tail_s``) or ``max_t_s``."""
    vid = spec.vehicle_id
    m = spec.mission
    rng = np.random.default_rng(spec.driver_seed)
    driver = Driver(m, style=DriverStyle.for_profile(spec.effective_driver_profile, rng), rng=rng)
    origin, x0, y0, h0 = start_pose(json.dumps(to_geojson(m)))
    vehicle = StepLoop(command_timeout_s=spec.command_timeout_s, noise_rng=np.random.default_rng(spec.noise_seed),
                       world=World(spec.effective_plant_seed))
    vehicle.join(vid, spec.config, origin, x0, y0, h0,
                 draw_vehicle(spec.config, spec.plant, spec.effective_plant_seed))
    controller = AttackController()
    relay = Relay(controller, RelayMetrics(CollectorRegistry(), controller, _quiet), _quiet)
    for a in spec.attacks:
        controller.start(a.model_copy(update={"vehicle_id": vid}))
    cmd_key, tlm_key = keys.vehicle_key(vid, keys.CMD_OPERATOR), keys.vehicle_key(vid, keys.TELEMETRY_RAW)
    pending = sorted(spec.closures, key=lambda c: c.t_start_s)
    trace = Trace(spec)
    done_at: float | None = None
    n_max = round(spec.max_t_s / SIM_DT)
    for k in range(1, n_max + 1):
        t = round(k * SIM_DT, 6)
        wall_ns = int(t * 1e9)
        (raw,) = vehicle.tick(t_wall_ns=wall_ns)
        assert raw.header.t_sim == t, "the vehicle's clock and the lab's disagree"
        out = relay.on_telemetry(tlm_key, raw.SerializeToString())
        assert out is not None, "the relay rejected simulated telemetry"
        tlm = codec.decode(tod_pb2.Telemetry, out.payload, key_vehicle=vid)
        trace.telemetry.append(tlm)
        while pending and pending[0].t_start_s <= t:
            driver.apply_closure(pending.pop(0))
        x, y = origin.to_xy(tlm.longitude_deg, tlm.latitude_deg)
        c = driver.observe(Observation(t, x, y, tlm.heading_rad, tlm.velocity_mps))
        sent = tod_pb2.ControlCommand(header=codec.header(vid, k - 1, t, wall_ns), steering_wheel_deg=c.sw_deg,
                                      accelerator_pct=c.accel_pct, brake_pct=c.brake_pct)
        trace.sent.append(sent)
        dout = relay.on_command(cmd_key, sent.SerializeToString())
        assert dout is not None, "the relay rejected a simulated command"
        last = codec.decode(tod_pb2.ControlCommand, dout.payload, key_vehicle=vid)
        lost = any(a <= t < b for a, b in spec.link_outages)
        if not lost:
            vehicle.command(0, last)
        trace.lost.append(lost)
        trace.delivered.append(last)
        trace.attacked.append(dout.modified)
        if on_tick is not None:
            on_tick(k, trace)
        if driver.completed and done_at is None:
            done_at = t
        if done_at is not None and t >= done_at + spec.tail_s:
            break
    trace.completed = driver.completed
    trace.attacks = controller.list()
    return trace
