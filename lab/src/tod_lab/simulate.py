"""Vehicles, their operators and the MITM relay in one process, tick by tick.

The loop is the live stack's, without the network: the vehicle is vehicle-sim's
own :class:`~tod_vehicle_sim.loop.StepLoop` (the same code as the live service,
failsafe included): every 100 ms of simulation time it applies the last
*delivered* command, steps the plant of its profile (``SimSpec.plant``; the
physics core plus what it does not model for ``spread``/``adverse``), adds sensor
noise and emits Telemetry; the MITM relay (its real :class:`Relay`, with
the attack model and stealth rewriting) delivers it; the operator's driver
reacts and sends a command, which the relay delivers. Messages are the real
protobuf bytes, so the detector can be fed exactly what it sees live.

:func:`simulate` runs one vehicle (a pure function of its :class:`SimSpec`).
:func:`simulate_fleet` runs many independent vehicles in ONE step loop, so the
numpy physics core is vectorised over the fleet (one vehicle alone is almost all
numpy overhead on arrays of length 1); each lane has its own driver, MITM relay
(its spec's attacks), plant draw and trace, and both functions run the same
per-lane code (:class:`_Lane`). What the lanes share is the world (road,
weather) and the sensor-noise generator, both seeded by ``batch_seed``: a fleet
trace is reproducible from ``(specs, batch_seed)``, not lane by lane (the same
spec in another batch, or alone, sees other noise and another road). A fleet of
one lane with ``batch_seed == spec.noise_seed`` (and ``plant_seed`` None or equal)
is exactly ``simulate(spec)``.

Open loop (``SimSpec.playback``): the driver is replaced by a recorded command
series, as in the paper, which injected FDI into recorded clean driver inputs
with no driver reaction. The commands still go through the lane's relay (attacks
and stealth rewriting apply exactly as live) and the vehicle's step loop; the
trace ends when the recording ends. See :mod:`tod_lab.paper_protocol`.

Message authentication (``SimSpec.auth``, issue 8). The lab does not sign every message: it
records, per message, whether the relay changed its content, and decides from that what the
live receivers' verification (:mod:`tod_common.secoc`) would say. That is exact because the
SecOC tag covers the message's deterministic serialization with the authenticator cleared,
under a binding (vehicle + stream family) and a freshness value (header ``seq``/``t_sim``) the
relay never changes: a relayed message verifies iff its content is byte for byte what the
publisher signed (or an insider re-signed it). ``tests/robustness/test_auth_wire.py`` and
``tests/e2e/test_auth_e2e.py`` prove that of the live services (an outsider MITM's rewrites
rejected as ``bad_tag``, an insider's verify, forged context events rejected as ``missing``).
The modes:

- ``insider`` (the default): the MITM holds the symmetric keys and re-signs every command and
  telemetry sample it modifies, so everything verifies and the vehicle executes every command
  it is delivered: the physics is that of the unauthenticated wire, and the detector receives
  every message authenticated. This is what the demo and compose run (keys everywhere, the MITM
  ``--insider``), and it keeps every published figure's meaning: the paper's attacks reach the
  physics and context-aware stages, the echo check stays blind to stealth.
- ``outsider``: the MITM has no keys. A command whose content it changed fails the vehicle's
  verification and is not executed (vehicle-sim's ``command_rejected``: counted in
  ``Telemetry.commands_rejected_auth``, the command-timeout failsafe applies as if it was lost);
  telemetry whose content it changed fails the operator's verification (the operator drops it and
  sends no command that tick, as operator-sim does) and the detector's (``bad_tag``).
- ``off``: no keys anywhere: nothing is verified, everything is accepted unauthenticated
  (the lab's evaluations before issue 8).

In every mode the context events the relay forges (``context_forge``: :attr:`Outgoing.extra`) are
recorded in :attr:`Trace.context`; they carry no authenticator (the MITM never holds the Ed25519
keys), so with keys (insider, outsider) every receiver rejects them as ``missing``. The trace
records the facts (:attr:`Trace.tlm_tampered`, :attr:`Trace.cmd_tampered`, ...);
:func:`tod_lab.eval_replay.replay` turns them into the detector service's verdicts.

``python -m tod_lab.simulate --bench`` prints the cost per vehicle-tick by fleet size.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, TypeVar

import numpy as np
import numpy.typing as npt
from prometheus_client import CollectorRegistry

from tod_common.clock import SIM_DT
from tod_common.maneuver import Pose
from tod_mitm_proxy.attacks import AttackSpec
from tod_mitm_proxy.relay import AttackController, AttackView, Outgoing, Relay, RelayMetrics
from tod_operator_sim.context import RoadClosure
from tod_operator_sim.driver import Driver, DriverProfile, DriverStyle, Observation, check_driver_profile
from tod_operator_sim.mission import Mission, generate_mission, to_geojson
from tod_proto import codec, keys, tod_pb2
from tod_vehicle_sim.loop import StepLoop
from tod_vehicle_sim.params import Config
from tod_vehicle_sim.plant import PlantProfile, World, check_profile, draw_vehicle
from tod_vehicle_sim.service import start_pose

_quiet = logging.getLogger("tod.lab.relay")
_quiet.setLevel(logging.WARNING)
M = TypeVar("M", tod_pb2.Telemetry, tod_pb2.ControlCommand)

#: A recorded operator command series: (steering_wheel_deg, accelerator_pct, brake_pct) per tick.
Playback = tuple[tuple[float, float, float], ...]
#: Message authentication on the simulated wire (see the module docstring).
AuthMode = Literal["off", "outsider", "insider"]
AUTH_MODES: tuple[AuthMode, ...] = ("off", "outsider", "insider")
DEFAULT_AUTH: AuthMode = "insider"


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
    #: open loop: the operator's commands are this recording (tick k sends entry k-1) instead of the
    #: driver's (driver_seed and driver_profile are then unused); the trace ends with the recording
    playback: Playback | None = None
    #: message authentication on the wire: insider (default), outsider or off (see the module docstring)
    auth: AuthMode = DEFAULT_AUTH

    def __post_init__(self) -> None:
        check_profile(self.plant)
        if self.auth not in AUTH_MODES:
            raise ValueError(f"auth must be one of {', '.join(AUTH_MODES)}, got {self.auth!r}")
        if self.driver_profile != "auto":
            check_driver_profile(self.driver_profile)
        if self.playback is not None:
            if not self.playback:
                raise ValueError("playback needs at least one command")
            if any(len(c) != 3 for c in self.playback):
                raise ValueError("playback entries are (steering_wheel_deg, accelerator_pct, brake_pct)")
            if self.closures:
                raise ValueError("road closures re-plan the driver; a playback has no driver to re-plan")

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
    #: Authentication facts per tick (empty lists = all False: e.g. a trace rebuilt from a dataset, whose
    #: runs are recorded as insider/off, where every delivered message is executed and accepted).
    #: The delivered telemetry's content differs from what the vehicle published (the relay rewrote it).
    tlm_tampered: list[bool] = field(default_factory=list)
    #: ... and its health or faults differ (a spoofed health report).
    health_spoofed: list[bool] = field(default_factory=list)
    #: The delivered command's content differs from what the operator sent.
    cmd_tampered: list[bool] = field(default_factory=list)
    #: The vehicle refused the delivered command (outsider: it failed verification; not executed).
    rejected: list[bool] = field(default_factory=list)
    #: The operator sent no command this tick (outsider: the telemetry it got failed verification). Then
    #: ``sent``/``delivered`` hold the previous command as a placeholder: never fed to anyone.
    silent: list[bool] = field(default_factory=list)
    #: Context events the relay published beside the telemetry of tick ``k`` (forged: no authenticator).
    context: list[tuple[int, tod_pb2.ContextEvent]] = field(default_factory=list)

    def flag(self, name: str, k: int) -> bool:
        """Tick ``k`` of the flag list ``name`` (False when the trace does not record it)."""
        lst: list[bool] = getattr(self, name)
        return k < len(lst) and lst[k]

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


def recorded_commands(sent: npt.ArrayLike) -> Playback:
    """A :data:`Playback` from an ``(N, 3)`` array (e.g. a dataset's ``sent`` of one sample)."""
    a = np.asarray(sent, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 1:
        raise ValueError(f"expected an (N >= 1, 3) command array, got shape {a.shape}")
    return tuple((r[0], r[1], r[2]) for r in a.tolist())


def _content(msg: tod_pb2.Telemetry | tod_pb2.ControlCommand) -> bytes:
    """What a SecOC tag covers of a message besides its binding: the deterministic serialization without
    the authenticator (tod_common.secoc.auth_input)."""
    if msg.HasField("auth"):
        msg = type(msg).FromString(msg.SerializeToString())
        msg.ClearField("auth")
    return msg.SerializeToString(deterministic=True)


def _delivered(cls: type[M], out: Outgoing, vid: str) -> M:
    """The message the relay published: bytes it forwarded unchanged it has validated already (parse
    only, the lab's hot path), bytes it re-encoded are validated here."""
    if out.modified:
        return codec.decode(cls, out.payload, key_vehicle=vid)
    return cls.FromString(out.payload)


class _Lane:
    """One vehicle's side of the loop: its slot in the step loop, its operator (the driver, or the
    playback), its MITM relay with the spec's attacks, and the trace it records."""

    def __init__(self, spec: SimSpec, loop: StepLoop) -> None:
        self.spec = spec
        self.loop = loop
        self.op_seq = 0  # the operator's command seq: it advances only when a command is sent
        vid = spec.vehicle_id
        m = spec.mission
        self.driver: Driver | None = None
        if spec.playback is None:
            rng = np.random.default_rng(spec.driver_seed)
            self.driver = Driver(m, style=DriverStyle.for_profile(spec.effective_driver_profile, rng), rng=rng)
        self.origin, x0, y0, h0 = start_pose(json.dumps(to_geojson(m)))
        self.slot = loop.join(vid, spec.config, self.origin, x0, y0, h0,
                              draw_vehicle(spec.config, spec.plant, spec.effective_plant_seed))
        self.controller = AttackController()
        self.relay = Relay(self.controller, RelayMetrics(CollectorRegistry(), self.controller, _quiet), _quiet)
        for a in spec.attacks:
            self.controller.start(a.model_copy(update={"vehicle_id": vid}))
        self.cmd_key = keys.vehicle_key(vid, keys.CMD_OPERATOR)
        self.tlm_key = keys.vehicle_key(vid, keys.TELEMETRY_RAW)
        self.pending = sorted(spec.closures, key=lambda c: c.t_start_s)
        self.trace = Trace(spec)
        self.done_at: float | None = None
        n_max = round(spec.max_t_s / SIM_DT)
        self.n_ticks = n_max if spec.playback is None else min(n_max, len(spec.playback))
        self.finished = False
        if self.n_ticks < 1:
            self._finish()

    def step(self, k: int, t: float, wall_ns: int, raw: tod_pb2.Telemetry) -> tod_pb2.ControlCommand | None:
        """Tick ``k``: the vehicle's telemetry through the relay to the operator, the operator's command
        through the relay; returns the command that reaches the vehicle (None: lost on the link, refused by
        the vehicle's verification, or not sent)."""
        vid, tr = self.spec.vehicle_id, self.trace
        outsider = self.spec.auth == "outsider"
        assert raw.header.t_sim == t, "the vehicle's clock and the lab's disagree"
        out = self.relay.on_telemetry(self.tlm_key, raw.SerializeToString())
        assert out is not None, "the relay rejected simulated telemetry"
        tlm = _delivered(tod_pb2.Telemetry, out, vid)
        tampered = out.modified and _content(tlm) != _content(raw)
        tr.telemetry.append(tlm)
        tr.tlm_tampered.append(tampered)
        tr.health_spoofed.append(tampered and (tlm.health != raw.health or list(tlm.faults) != list(raw.faults)))
        for extra in out.extra:
            if extra.key == keys.vehicle_key(vid, keys.CONTEXT):
                tr.context.append((len(tr.telemetry) - 1, codec.decode(tod_pb2.ContextEvent, extra.payload,
                                                                       key_vehicle=vid)))
        if outsider and tampered:  # the operator's verification drops it: no reaction, no command this tick
            prev = tr.sent[-1] if tr.sent else tod_pb2.ControlCommand(header=codec.header(vid, 0, t, wall_ns))
            tr.sent.append(prev)
            tr.delivered.append(tr.delivered[-1] if tr.delivered else prev)
            for name in ("attacked", "lost", "cmd_tampered", "rejected"):
                getattr(tr, name).append(False)
            tr.silent.append(True)
            return None
        sw, acc, brk = self._operator(k, t, tlm)
        sent = tod_pb2.ControlCommand(header=codec.header(vid, self.op_seq, t, wall_ns), steering_wheel_deg=sw,
                                      accelerator_pct=acc, brake_pct=brk)
        self.op_seq += 1
        tr.sent.append(sent)
        tr.silent.append(False)
        dout = self.relay.on_command(self.cmd_key, sent.SerializeToString())
        assert dout is not None, "the relay rejected a simulated command"
        last = _delivered(tod_pb2.ControlCommand, dout, vid)
        lost = any(a <= t < b for a, b in self.spec.link_outages)
        cmd_tampered = dout.modified and _content(last) != _content(sent)
        refused = outsider and cmd_tampered and not lost
        tr.lost.append(lost)
        tr.delivered.append(last)
        tr.attacked.append(dout.modified)
        tr.cmd_tampered.append(cmd_tampered)
        tr.rejected.append(refused)
        if refused:  # vehicle-sim: not executed (as if lost), counted in Telemetry.commands_rejected_auth
            self.loop.command_rejected(self.slot)
            return None
        return None if lost else last

    def _operator(self, k: int, t: float, tlm: tod_pb2.Telemetry) -> tuple[float, float, float]:
        if self.driver is None:
            assert self.spec.playback is not None
            return self.spec.playback[k - 1]
        while self.pending and self.pending[0].t_start_s <= t:
            self.driver.apply_closure(self.pending.pop(0))
        x, y = self.origin.to_xy(tlm.longitude_deg, tlm.latitude_deg)
        c = self.driver.observe(Observation(t, x, y, tlm.heading_rad, tlm.velocity_mps))
        return c.sw_deg, c.accel_pct, c.brake_pct

    def end_tick(self, k: int, t: float) -> None:
        """After tick ``k``: stop at the mission's completion plus ``tail_s``, the end of the playback or
        ``max_t_s``."""
        if self.driver is not None:
            if self.driver.completed and self.done_at is None:
                self.done_at = t
            if self.done_at is not None and t >= self.done_at + self.spec.tail_s:
                self._finish()
                return
        if k >= self.n_ticks:
            self._finish()

    def _finish(self) -> None:
        self.finished = True
        tr = self.trace
        tr.completed = self.driver.completed if self.driver is not None else self._arrived()
        tr.attacks = self.controller.list()

    def _arrived(self) -> bool:
        """Playback: the vehicle ends standing at the end of the route (the driver's own criterion)."""
        if not self.trace.telemetry:
            return False
        last = self.trace.telemetry[-1]
        x, y = self.origin.to_xy(last.longitude_deg, last.latitude_deg)
        xe, ye = self.spec.mission.route[-1]
        return math.hypot(x - xe, y - ye) < Driver.arrive_m and last.velocity_mps < 0.3


def _run(loop: StepLoop, lanes: Sequence[_Lane], on_tick: Callable[[int, Trace], None] | None,
         progress: Callable[[], None] | None) -> None:
    """Tick the loop until every lane has finished; a finished lane records nothing more (its vehicle
    keeps standing in the loop without commands: its failsafe never reaches a trace)."""
    live = [ln for ln in lanes if not ln.finished]
    if progress is not None:
        for _ in range(len(lanes) - len(live)):
            progress()
    k = 0
    while live:
        k += 1
        t = round(k * SIM_DT, 6)
        wall_ns = int(t * 1e9)
        msgs = loop.tick(t_wall_ns=wall_ns)
        for ln in live:
            cmd = ln.step(k, t, wall_ns, msgs[ln.slot])
            if cmd is not None:
                loop.command(ln.slot, cmd)
            if on_tick is not None:
                on_tick(k, ln.trace)
            ln.end_tick(k, t)
            if ln.finished and progress is not None:
                progress()
        if any(ln.finished for ln in live):
            live = [ln for ln in live if not ln.finished]


def simulate(spec: SimSpec, on_tick: Callable[[int, Trace], None] | None = None) -> Trace:
    """Run the closed loop until the mission is completed (plus ``tail_s``) or ``max_t_s``
    (open loop with ``spec.playback``: until the recording ends, or ``max_t_s``)."""
    loop = StepLoop(command_timeout_s=spec.command_timeout_s, noise_rng=np.random.default_rng(spec.noise_seed),
                    world=World(spec.effective_plant_seed))
    lane = _Lane(spec, loop)
    _run(loop, [lane], on_tick, None)
    return lane.trace


def simulate_fleet(specs: Sequence[SimSpec], *, batch_seed: int,
                   progress: Callable[[], None] | None = None) -> list[Trace]:
    """Run independent vehicles in one step loop (vectorised physics); one trace per spec, in order.

    Each lane is what :func:`simulate` makes of its spec (driver or playback, relay and attacks, plant
    draw, vehicle id, stop rule), except that the lanes share the world and the sensor-noise generator,
    both seeded by ``batch_seed`` (and ``spec.noise_seed`` is unused): the traces are reproducible from
    ``(specs, batch_seed)``, not lane by lane. Lanes may share vehicle ids (each has its own relay).
    ``progress`` is called once per lane when it has finished. The lanes share vehicle-sim's command
    timeout, so it must be the same in every spec.
    """
    if not specs:
        return []
    timeouts = {s.command_timeout_s for s in specs}
    if len(timeouts) != 1:
        raise ValueError(f"the lanes of a fleet share one command timeout, got {sorted(timeouts)}")
    loop = StepLoop(command_timeout_s=timeouts.pop(), noise_rng=np.random.default_rng(batch_seed),
                    world=World(batch_seed))
    lanes = [_Lane(s, loop) for s in specs]
    _run(loop, lanes, None, progress)
    return [ln.trace for ln in lanes]


# ---------------------------------------------------------------------------------------- benchmark


@dataclass(frozen=True)
class BenchRow:
    size: int
    #: median over the repeats of wall time / recorded vehicle-ticks, microseconds
    us_per_vehicle_tick: float
    #: every repeat's figure, microseconds
    runs_us: tuple[float, ...]
    #: recorded vehicle-ticks and loop ticks (the longest lane) of one run
    vehicle_ticks: int
    loop_ticks: int


def bench_specs(size: int, *, plant: PlantProfile = "spread", config: Config = "ev2",
                max_t_s: float = 900.0) -> list[SimSpec]:
    """``size`` clean full missions (``generate_mission(j, "sim-1")``) on ``plant`` vans j = 0..size-1."""
    return [SimSpec(generate_mission(j, "sim-1"), config, "sim-1", driver_seed=j, noise_seed=j, plant=plant,
                    plant_seed=j, max_t_s=max_t_s) for j in range(size)]


def bench(sizes: Sequence[int] = (1, 8, 32, 64), *, repeats: int = 3, plant: PlantProfile = "spread",
          config: Config = "ev2", max_t_s: float = 900.0,
          report: Callable[[BenchRow], None] | None = None) -> list[BenchRow]:
    """Cost per recorded vehicle-tick of :func:`simulate_fleet` by fleet size (medians of ``repeats``)."""
    rows = []
    for n in sizes:
        specs = bench_specs(n, plant=plant, config=config, max_t_s=max_t_s)
        runs, vt, lt = [], 0, 0
        for _ in range(repeats):
            t0 = time.perf_counter()
            traces = simulate_fleet(specs, batch_seed=n)
            dt = time.perf_counter() - t0
            vt = sum(len(tr.telemetry) for tr in traces)
            lt = max(len(tr.telemetry) for tr in traces)
            runs.append(dt / vt * 1e6)
        row = BenchRow(n, statistics.median(runs), tuple(runs), vt, lt)
        rows.append(row)
        if report is not None:
            report(row)
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_lab.simulate",
                                description="Benchmark the in-process simulation by fleet size.")
    p.add_argument("--bench", action="store_true", help="run the fleet-size benchmark")
    p.add_argument("--sizes", default="1,8,32,64", help="fleet sizes (default: 1,8,32,64)")
    p.add_argument("--repeats", type=int, default=3, help="runs per size; the median is quoted (default: 3)")
    p.add_argument("--plant", default="spread", choices=["nominal", "spread", "adverse"])
    p.add_argument("--config", default="ev2", choices=["ev1", "ev2", "ev4"])
    p.add_argument("--max-t", type=float, default=900.0, help="cut missions at this sim time, s (default: 900)")
    a = p.parse_args(argv)
    if not a.bench:
        p.print_help()
        return 2
    sizes = [int(s) for s in a.sizes.split(",") if s.strip()]
    if not sizes or min(sizes) < 1 or a.repeats < 1:
        p.error("sizes and repeats must be >= 1")
    print(f"clean full missions on {a.plant} {a.config} vans, {a.repeats} runs per size (median quoted)")
    print(f"{'size':>5} {'us/vehicle-tick':>16} {'vs size ' + str(sizes[0]):>12} {'vehicle-ticks':>14} "
          f"{'loop ticks':>11}  runs (us)")
    base: list[float] = []

    def show(r: BenchRow) -> None:
        if not base:
            base.append(r.us_per_vehicle_tick)
        print(f"{r.size:>5} {r.us_per_vehicle_tick:>16.1f} {r.us_per_vehicle_tick / base[0]:>12.3f} "
              f"{r.vehicle_ticks:>14} {r.loop_ticks:>11}  {', '.join(f'{x:.1f}' for x in r.runs_us)}", flush=True)

    bench(sizes, repeats=a.repeats, plant=a.plant, config=a.config, max_t_s=a.max_t, report=show)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
