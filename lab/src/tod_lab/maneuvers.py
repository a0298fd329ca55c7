"""One-turn maneuver samples: their missions, seeds, windows and attacks (pure except for simulation).

A maneuver sample is a short mission on a 5x5 city grid with a random block
length: the vehicle starts at rest two blocks before the centre node ``(2, 2)``,
drives straight through the first intersection, makes ONE turn (lt, rt or ut)
at the centre and drives one more block to the end of the route, where it
stops. The approach direction (east, north, west or south) is random, so
absolute heading carries no information.

Everything random about a sample comes from the ``numpy`` generator passed to
:func:`maneuver_spec` and ends up in the :class:`~tod_lab.simulate.SimSpec`
(block length, route, ``driver_seed`` for the driver's style and noise,
``noise_seed`` for the sensor noise); :func:`spec_record` / :func:`spec_from_record`
turn a spec into JSON and back, so a sample of a dataset can be re-simulated
exactly.

The classification window is anchored on *injection point 1*: the first sent
command at which the MITM's ``turn_start`` trigger would fire (``|alpha|``
rises to 60 deg after having been below 20 deg), searched from the moment the
vehicle comes within :data:`GATE_RADIUS_M` of the turn node. The window runs
from :data:`PRE_S` before to :data:`POST_S` after it (100 samples at 10 Hz).
Centring on the heading change instead would miss the start of U-turns, which
take 12-16 s here (the driver swings out right before the left arc), and with
it the paper's injection point 1.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from tod_common.clock import SIM_DT
from tod_detector import events
from tod_detector.features import RAW_FIELDS, raw_row
from tod_detector.turn_model import CLASSES
from tod_lab.simulate import SimSpec, Trace, simulate
from tod_mitm_proxy.attacks import AttackSpec, Trigger, apply_to_series
from tod_operator_sim.grid import GridSpec, Node
from tod_operator_sim.mission import build_mission
from tod_vehicle_sim.params import Config

ManeuverName = Literal["lt", "rt", "ut"]

GRID_N = 5
CENTRE: Node = (2, 2)
#: Unit steps of the approach (east, north, west, south).
DIRECTIONS: tuple[tuple[int, int], ...] = ((1, 0), (0, 1), (-1, 0), (0, -1))
BLOCK_M_RANGE = (90.0, 150.0)
VEHICLE_ID = "sim-1"
#: Generous bound: clean samples take 40-80 s of simulated time.
MAX_T_S = 240.0

WINDOW = 100
PRE_S = 2.0
POST_S = 8.0
PRE = round(PRE_S / SIM_DT)
#: The turn-start search begins when the vehicle is this close to the turn node.
GATE_RADIUS_M = 40.0
#: An anchored window must leave this many samples before it (the detector's history).
MIN_LEAD = 0


def route_nodes(maneuver: ManeuverName, direction: int) -> list[Node]:
    """Start two blocks before the centre, straight through one node, ``maneuver`` at the centre, one block."""
    dx, dy = DIRECTIONS[direction]
    cx, cy = CENTRE
    nodes: list[Node] = [(cx - 2 * dx, cy - 2 * dy), (cx - dx, cy - dy), (cx, cy)]
    if maneuver == "lt":
        nodes.append((cx - dy, cy + dx))
    elif maneuver == "rt":
        nodes.append((cx + dy, cy - dx))
    elif maneuver == "ut":
        nodes.append((cx - dx, cy - dy))
    else:
        raise ValueError(f"maneuver must be one of {CLASSES}, got {maneuver!r}")
    return nodes


def maneuver_spec(
    rng: np.random.Generator,
    maneuver: ManeuverName,
    config: Config,
    *,
    block_m_range: tuple[float, float] = BLOCK_M_RANGE,
    vehicle_id: str = VEHICLE_ID,
    mission_id: str = "maneuver",
    attacks: tuple[AttackSpec, ...] = (),
    max_t_s: float = MAX_T_S,
) -> SimSpec:
    """A random one-turn sample; draws, in order: block length, direction, driver seed, noise seed."""
    block_m = round(float(rng.uniform(*block_m_range)), 1)
    direction = int(rng.integers(0, len(DIRECTIONS)))
    driver_seed = int(rng.integers(0, 2**31 - 1))
    noise_seed = int(rng.integers(0, 2**31 - 1))
    grid = GridSpec(GRID_N, GRID_N, block_m)
    mission = build_mission(mission_id, vehicle_id, route_nodes(maneuver, direction), grid)
    return SimSpec(mission=mission, config=config, vehicle_id=vehicle_id, driver_seed=driver_seed,
                   noise_seed=noise_seed, attacks=attacks, max_t_s=max_t_s)


def spec_maneuver(spec: SimSpec) -> ManeuverName:
    """The maneuver at the sample's turn node (from the mission's reference table)."""
    m = spec.mission.intersections[-1].maneuver.value
    if m not in CLASSES:
        raise ValueError(f"not a one-turn maneuver sample (last maneuver {m})")
    return m  # type: ignore[return-value]


def spec_record(spec: SimSpec) -> dict[str, Any]:
    """JSON-able description of ``spec``, enough to rebuild it with :func:`spec_from_record`."""
    m = spec.mission
    if spec.closures:
        raise ValueError("maneuver samples have no road closures")
    rec: dict[str, Any] = {
        "mission_id": m.mission_id,
        "vehicle_id": spec.vehicle_id,
        "config": spec.config,
        "grid": {"nx": m.grid.nx, "ny": m.grid.ny, "block_m": m.grid.block_m},
        "route_nodes": [list(n) for n in m.route_nodes],
        "driver_seed": spec.driver_seed,
        "noise_seed": spec.noise_seed,
        "attacks": [a.model_dump(mode="json") for a in spec.attacks],
        "max_t_s": spec.max_t_s,
        "tail_s": spec.tail_s,
    }
    # plant, driver, link and authentication: recorded when they differ from the defaults, so records of nominal
    # samples stay as they were and every sample replays exactly
    defaults = SimSpec(mission=m)
    for name in _OPTIONAL_FIELDS:
        value = getattr(spec, name)
        if value != getattr(defaults, name):
            rec[name] = [list(o) for o in value] if name == "link_outages" else value
    return rec


_OPTIONAL_FIELDS = ("plant", "plant_seed", "driver_profile", "command_timeout_s", "link_outages", "auth")


def spec_from_record(rec: dict[str, Any]) -> SimSpec:
    g = rec["grid"]
    grid = GridSpec(int(g["nx"]), int(g["ny"]), float(g["block_m"]))
    nodes = [(int(n[0]), int(n[1])) for n in rec["route_nodes"]]
    mission = build_mission(rec["mission_id"], rec["vehicle_id"], nodes, grid)
    spec = SimSpec(
        mission=mission,
        config=rec["config"],
        vehicle_id=rec["vehicle_id"],
        driver_seed=int(rec["driver_seed"]),
        noise_seed=int(rec["noise_seed"]),
        attacks=tuple(AttackSpec.model_validate(a) for a in rec["attacks"]),
        max_t_s=float(rec["max_t_s"]),
        tail_s=float(rec["tail_s"]),
    )
    extra: dict[str, Any] = {name: rec[name] for name in _OPTIONAL_FIELDS if name in rec}
    if "link_outages" in extra:
        extra["link_outages"] = tuple((float(a), float(b)) for a, b in extra["link_outages"])
    return dataclasses.replace(spec, **extra) if extra else spec


@dataclass
class SampleArrays:
    """What one simulated sample leaves in a dataset (one row per tick)."""

    raw: npt.NDArray[np.float32]  # (T, len(RAW_FIELDS)), telemetry as delivered
    xy: npt.NDArray[np.float32]  # (T, 2), GPS in local ENU metres
    t_sim: npt.NDArray[np.float64]  # (T,)
    sent: npt.NDArray[np.float32]  # (T, 3) sw, accel, brake as the operator sent them
    delivered: npt.NDArray[np.float32]  # (T, 3) as the MITM delivered them
    attacked: npt.NDArray[np.bool_]  # (T,) the relay's ground truth
    completed: bool
    #: First tick within GATE_RADIUS_M of the turn node, and its time (-1 / nan if never).
    gate: int
    gate_t: float
    #: Injection point 1 of the sent steering (window anchor), -1 if there is none.
    anchor: int

    @property
    def n(self) -> int:
        return int(self.t_sim.shape[0])


def turn_start_index(t_sim: list[float], sent_sw: list[float], t_gate: float | None) -> int:
    """Index at which the MITM's ``turn_start`` trigger fires on ``sent_sw`` (after ``t_gate``), or -1.

    Uses the attack model itself (a zero pulse), so the anchor is exactly the
    sample an injection-point-1 attack would modify first.
    """
    probe = AttackSpec(vehicle_id=VEHICLE_ID, profile="pulse", magnitude_deg=0.0,
                       trigger=Trigger(kind="turn_start", t_sim=t_gate))
    _, active = apply_to_series(probe, t_sim, sent_sw)
    return active.index(True) if True in active else -1


def trace_arrays(trace: Trace) -> SampleArrays:
    spec = trace.spec
    n = len(trace.telemetry)
    raw = np.empty((n, len(RAW_FIELDS)), dtype=np.float32)
    xy = np.empty((n, 2), dtype=np.float32)
    o = spec.mission.origin
    for k, msg in enumerate(trace.telemetry):
        raw[k] = raw_row(events.telemetry(msg))
        xy[k] = o.to_xy(msg.longitude_deg, msg.latitude_deg)
    t = np.array([m.header.t_sim for m in trace.telemetry], dtype=np.float64)
    sent = np.array([[c.steering_wheel_deg, c.accelerator_pct, c.brake_pct] for c in trace.sent],
                    dtype=np.float32).reshape(n, 3)
    delivered = np.array([[c.steering_wheel_deg, c.accelerator_pct, c.brake_pct] for c in trace.delivered],
                         dtype=np.float32).reshape(n, 3)
    node = spec.mission.intersections[-1]
    dist = np.hypot(xy[:, 0] - node.x, xy[:, 1] - node.y)
    near = np.flatnonzero(dist <= GATE_RADIUS_M)
    gate = int(near[0]) if near.size else -1
    gate_t = float(t[gate]) if gate >= 0 else float("nan")
    anchor = -1
    if gate >= 0:
        anchor = turn_start_index([c.header.t_sim for c in trace.sent], [c.steering_wheel_deg for c in trace.sent],
                                  gate_t)
    return SampleArrays(raw=raw, xy=xy, t_sim=t, sent=sent, delivered=delivered,
                        attacked=np.array(trace.attacked, dtype=bool), completed=trace.completed,
                        gate=gate, gate_t=gate_t, anchor=anchor)


def run_sample(spec: SimSpec) -> SampleArrays:
    """Simulate ``spec`` (physics, driver and the MITM's relay in-process) and keep its arrays."""
    return trace_arrays(simulate(spec))


def window_start(anchor: int, n_ticks: int, window: int = WINDOW, pre: int = PRE) -> int:
    """Start of the anchored window, or -1 when it does not fit in ``n_ticks``."""
    if anchor < 0:
        return -1
    start = anchor - pre
    if start < MIN_LEAD or start + window > n_ticks:
        return -1
    return start


def fdi_spec(
    maneuver: ManeuverName,
    point: int,
    magnitude_deg: float,
    gate_t: float,
    *,
    stealth: bool,
    attack_id: str,
    duration_s: float = 2.0,
    vehicle_id: str = VEHICLE_ID,
) -> AttackSpec:
    """The paper's rectangular FDI on the steering at injection point 1 (turn start) or 2 (mid-turn)."""
    if point not in (1, 2):
        raise ValueError("injection point must be 1 (turn start) or 2 (mid-turn)")
    return AttackSpec(
        id=attack_id,
        vehicle_id=vehicle_id,
        profile="pulse",
        magnitude_deg=magnitude_deg,
        duration_s=duration_s,
        trigger=Trigger(kind="turn_start" if point == 1 else "mid_turn", t_sim=gate_t),
        stealth=stealth,
    )


def turn_sign(maneuver: ManeuverName) -> float:
    """+1 for turns to the left (lt, and our U-turns, which are left U-turns), -1 for rt."""
    return -1.0 if maneuver == "rt" else 1.0
